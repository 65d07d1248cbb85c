"""HPIPM (Riccati-based interior point on the stage structure) through CasADi's conic.

The sparse QP is handed to HPIPM in its stage form (:mod:`mpc_zoo.controllers.qp.stages`:
the variables stage by stage, the dynamics rows as HPIPM's dynamics, the obstacle rows
as stage constraints, the slacks as stage controls, the single-entry rows as boxes).
CasADi 3.6 and later ship the ``hpipm`` conic plugin with BLASFEO; this backend creates
one ``casadi.conic(..., "hpipm", ...)`` Function with the stage sizes (``N``, ``nx``,
``nu``, ``ng``) and evaluates it through a :meth:`casadi.Function.buffer` on numpy
arrays of this backend, so that a solve is a few numpy gathers (or the compiled fill's,
through :meth:`HPIPMBackend.bind`), one C call and the scatter of the solution back
into the QP's variable order.

What the plugin's defects ask of this backend:

- The conic Function segfaults when it is called inside an MX Function (casadi#3921):
  it is only ever evaluated directly, on numeric buffers.
- A buffer evaluated again solves the QP of its first evaluation again, whatever its
  arrays hold now: every solve evaluates a new buffer (:meth:`HPIPMBackend._buffer`).
- The plugin replaces infinite sides by its ``inf`` option over spans sized by other
  counts in its published runtime (the general rows' lower sides over the controls'
  count): every side and box is clipped to +-:data:`INFINITY` here instead.
- The plugin allocates HPIPM's workspace at every call; that cost is inside the solve
  time, and the plugin gives no way to keep a workspace.

Warm start: HPIPM's ``warm_start`` option starts from the primal guess, the last solution
shifted by one stage (what the real-time iteration passes) or, without one, the last
solution: 7.5 iterations a step against 11.4 cold over 40 closed-loop steps (seed 0, at
:data:`MU0`; 10.4 against 11.1 at HPIPM's default 10), the same controls to 2e-6.

Status: HPIPM's return status 0 is a solution; every other (iteration cap, minimum step
length, NaN, inconsistent equalities; an infeasible QP ends in one of them, as HPIPM
detects no infeasibility) is a failed solve without a solution. A solve that stops at the
iteration cap or the minimum step length is tried once more in :data:`RETRY_MODE` from
the same start before it counts as failed: warm-started "speed" solves stall so on some
of full SQP's QPs near convergence, which "robust" solves.
"""

from __future__ import annotations

import time
from typing import Any, ClassVar

import numpy as np

from mpc_zoo.controllers.qp.backends.base import Gather, QPBackend
from mpc_zoo.controllers.qp.stages import StageForm, stage_form
from mpc_zoo.controllers.qp.structure import FloatArray, QPData, QPResult, QPStructure
from mpc_zoo.validation import real

INFINITY = 1e6
"""Infinite sides and boxes as HPIPM gets them. Not the plugin's default 1e8: boxes that
large cost the residuals their last digits (measured over 40 closed-loop steps in speed
mode at 1e-8: controls within 3e-6 of a tight Clarabel with 1e6 or 1e4, every step at
the iteration cap with 1e8)."""
MODES: tuple[str, ...] = ("speed", "speed_abs", "balance", "robust")
"""HPIPM's solver modes (``d_ocp_qp_ipm_arg_set_default``). The default, "speed", stops on
the residuals; "speed_abs" stops on the duality measure alone, which left controls up to
2e-2 off at steps with an active slack (the L1 penalty's kink) over 40 closed-loop steps."""
MU0 = 30.0
"""HPIPM's initial barrier parameter ``mu0`` (its "speed" mode's default is 10), for both
modes and the retry. Chosen on the course problem's seeds 100-119 (``rti-hpipm-c``, mean
iterations a step: 10.8 at 10, 9.4 at 15, 8.1 at 20, 7.8 at 30, 8.0 at 50, 8.1 at 100,
8.5 at 300, 8.8 at 1000) and confirmed on seeds 0-19: 7.7 iterations a step against
10.7 at 10, the mean aligned error the same to 1e-5 (paired difference 6e-6, SE 1e-5).
Full SQP (``sqp-hpipm``, seeds 100-104): 74.8 QP iterations a step against 100.8, the same
aligned error. HPIPM starts each inequality's multiplier at ``mu0`` over its slack
(``t0_init`` 2, the default), so ``mu0`` sets how far from complementarity the path
starts."""
RETRY_MODE = "robust"
"""The mode of the one retry after a solve that stops at the iteration cap or the minimum
step length. Over two full-SQP episodes (seeds 0 and 1, the SQP default tolerance 1e-9)
"speed" stalled at the cap on 9 of 3949 warm-started QPs, each near the end of a step's
SQP iterations, and the retry solved every one (8-14 iterations); without it those steps
fell back. The real-time iteration's QPs (seeds 0, 1 and 10) never stalled."""
RETRIED_STATUSES: tuple[int, ...] = (1, 2)
"""The return statuses a retry follows: the iteration cap and the minimum step length."""
STATUSES: dict[int, str] = {
    0: "success",
    1: "iteration limit",
    2: "minimum step length",
    3: "NaN in the solution",
    4: "inconsistent equality constraints",
}


def has_hpipm() -> bool:
    """Whether the installed CasADi has the ``hpipm`` conic plugin."""
    try:
        import casadi
    except ImportError:
        return False
    try:
        return bool(casadi.has_conic("hpipm"))
    except Exception:  # a plugin that fails to load is a missing plugin
        return False


class HPIPMBackend(QPBackend):
    """HPIPM on the QP's stage form, through CasADi's conic plugin and a Function buffer."""

    name = "hpipm"
    requires: ClassVar[tuple[str, ...]] = ("casadi",)
    install_hint: ClassVar[str] = "pip install 'casadi>=3.6' (its wheels ship the hpipm plugin)"
    # HPIPM's residual tolerances (stationarity, equalities, inequalities, complementarity)
    # in "speed" mode. RTI: 1e-8 costs ~2% more iterations than 1e-7 (11.1 against 11.0 a
    # step over 40 closed-loop steps, at mu0 10) for controls 30x closer to a tight
    # Clarabel's. SQP: tighter, as the predicted decrease is compared with the QP's
    # tolerance.
    default_tol: ClassVar[dict[str, float]] = {"rti": 1e-8, "sqp": 1e-9}

    def __init__(
        self,
        structure: QPStructure,
        tol: float = 1e-8,
        max_iter: int = 100,
        mode: str = "speed",
        warm_start: bool = True,
        mu0: float = MU0,
    ) -> None:
        super().__init__(structure, tol, max_iter)
        import casadi

        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        self.mode = mode
        self.mu0 = real(mu0, "mu0", 0.0, low_open=True)
        """HPIPM's initial barrier parameter (:data:`MU0`)."""
        self.warm_start_primal = bool(warm_start)
        form = stage_form(structure)
        self.form: StageForm = form
        n, na, nb = form.n, form.na, form.box_k.size
        self._nb = nb
        H_sp = casadi.Sparsity.triplet(n, n, form.H_rows.tolist(), form.H_cols.tolist())
        A_sp = casadi.Sparsity.triplet(na, n, form.A_rows.tolist(), form.A_cols.tolist())
        if H_sp.nnz() != form.H_src.size or A_sp.nnz() != form.A_src.size:
            raise ValueError("the stage form's triplets repeat an entry")
        options: dict[str, Any] = {
            "N": form.N,
            "nx": form.nx,
            "nu": form.nu,
            "ng": form.ng,
            "inf": INFINITY,
            "error_on_fail": False,
            "hpipm": {
                "mode": mode,
                "iter_max": self.max_iter,
                "res_g_max": self.tol,
                "res_b_max": self.tol,
                "res_d_max": self.tol,
                "res_m_max": self.tol,
                "warm_start": int(self.warm_start_primal),
                "mu0": self.mu0,
            },
        }
        self.solver: Any = casadi.conic("hpipm_qp", "hpipm", {"h": H_sp, "a": A_sp}, options)
        self.retry_solver: Any = None
        """The same conic in :data:`RETRY_MODE`, for the retry of a stalled solve (None
        when ``mode`` is that mode already)."""
        if mode != RETRY_MODE:
            retry_options = {**options, "hpipm": {**options["hpipm"], "mode": RETRY_MODE}}
            self.retry_solver = casadi.conic(
                "hpipm_qp_retry", "hpipm", {"h": H_sp, "a": A_sp}, retry_options
            )
        # The buffers the conic reads and writes, set once (numpy owns them).
        self._h = np.zeros(form.H_src.size)
        self._a_all = np.zeros(form.A_src.size + nb)
        self._a, self._coef = self._a_all[: form.A_src.size], self._a_all[form.A_src.size :]
        self._g = np.zeros(n)
        self._lu_all = np.zeros(2 * na + 2 * nb)
        self._lba, self._uba = self._lu_all[:na], self._lu_all[na : 2 * na]
        self._box_l = self._lu_all[2 * na : 2 * na + nb]
        self._box_u = self._lu_all[2 * na + nb :]
        self._lbx = np.full(n, -INFINITY)
        self._ubx = np.full(n, INFINITY)
        self._x0 = np.zeros(n)
        self._lam_x0 = np.zeros(n)
        self._lam_a0 = np.zeros(na)
        self._x = np.zeros(n)
        self._cost = np.zeros(1)
        self._lam_a = np.zeros(na)
        self._lam_x = np.zeros(n)
        inputs = {
            "h": self._h,
            "g": self._g,
            "a": self._a,
            "lba": self._lba,
            "uba": self._uba,
            "lbx": self._lbx,
            "ubx": self._ubx,
            "x0": self._x0,
            "lam_x0": self._lam_x0,
            "lam_a0": self._lam_a0,
        }
        outputs = {"x": self._x, "cost": self._cost, "lam_a": self._lam_a, "lam_x": self._lam_x}
        self._args = [
            (index, inputs[input_name].data)
            for index, input_name in enumerate(self.solver.name_in())
            if input_name in inputs
        ]
        self._results = [
            (index, outputs[output_name].data)
            for index, output_name in enumerate(self.solver.name_out())
        ]
        self._a_index = np.concatenate([form.A_src, form.box_k])

    @classmethod
    def installed(cls) -> bool:
        return super().installed() and has_hpipm()

    def reset(self) -> None:
        super().reset()
        self._x0[:] = 0.0

    def prepare(self, data: QPData) -> None:
        self._load(data)
        if not np.all(self._coef > 0):
            raise ValueError("the hpipm backend needs positive single-entry row coefficients")
        # One solve, so that the plugin's lazy set-up is not the first step's (nor the
        # first retry's).
        self._solve(time.perf_counter())
        if self.retry_solver is not None:
            buffer, evaluate = self._buffer(self.retry_solver)  # evaluate needs buffer alive
            evaluate()
            del buffer
        self.reset()

    def bind(self) -> list[Gather]:
        form, m = self.form, self.structure.m
        lu_index = np.concatenate(
            [form.rows, m + form.rows, form.box_rows, m + form.box_rows]
        ).astype(np.int64)
        return [
            Gather("P", form.H_src.astype(np.int64), self._h),
            Gather("A", self._a_index.astype(np.int64), self._a_all),
            Gather("q", form.order.astype(np.int64), self._g),
            Gather("lu", lu_index, self._lu_all, lower=-INFINITY, upper=INFINITY),
        ]

    def _load(self, data: QPData) -> None:
        """The numpy gathers (what the compiled fill writes through :meth:`bind`)."""
        form = self.form
        np.take(data.P_vals, form.H_src, out=self._h)
        np.take(data.A_vals, self._a_index, out=self._a_all)
        np.take(data.q, form.order, out=self._g)
        np.take(data.l, form.rows, out=self._lba)
        np.take(data.u, form.rows, out=self._uba)
        np.take(data.l, form.box_rows, out=self._box_l)
        np.take(data.u, form.box_rows, out=self._box_u)
        np.clip(self._lu_all, -INFINITY, INFINITY, out=self._lu_all)

    def _buffer(self, solver: Any = None) -> tuple[Any, Any]:
        """A new evaluation buffer of the conic on this backend's arrays. A buffer
        evaluated a second time solves the QP of its first evaluation again (the plugin
        keeps its converted data in the buffer's memory), so every solve takes a new one
        (measured on a loaded 2-core machine: a new buffer adds ~40 us to an evaluation
        of ~260 us; a direct call on DM inputs took ~580 us). ``solver`` defaults to
        :attr:`solver`."""
        buffer, evaluate = (self.solver if solver is None else solver).buffer()
        for index, view in self._args:
            buffer.set_arg(index, view)
        for index, view in self._results:
            buffer.set_res(index, view)
        return buffer, evaluate

    def solve(self, data: QPData) -> QPResult:
        start = time.perf_counter()
        self._load(data)
        return self._solve(start)

    def solve_bound(self, q: FloatArray) -> QPResult:
        # the compiled fill has written every buffer (q's gather included) already
        return self._solve(time.perf_counter())

    def _solve(self, start: float) -> QPResult:
        form = self.form
        self._lbx[form.box_var] = self._box_l / self._coef
        self._ubx[form.box_var] = self._box_u / self._coef
        if self.warm_start_primal and self.warm_x is not None:
            np.take(self.warm_x, form.order, out=self._x0)
            self.warm_x = self.warm_y = None
        prep = time.perf_counter() - start
        begin = time.perf_counter()
        buffer, evaluate = self._buffer()
        prep += time.perf_counter() - begin
        begin = time.perf_counter()
        evaluate()
        solve_time = time.perf_counter() - begin
        begin = time.perf_counter()
        stats = buffer.stats()
        status = int(stats["return_status"])
        iterations = int(stats["iter_count"])
        retried = ""
        if status in RETRIED_STATUSES and self.retry_solver is not None:
            # The same QP from the same start (x0 is written only after a solution).
            retried = f"{STATUSES[status]}, retried in {RETRY_MODE} mode: "
            buffer, evaluate = self._buffer(self.retry_solver)
            prep += time.perf_counter() - begin
            begin = time.perf_counter()
            evaluate()
            solve_time += time.perf_counter() - begin
            begin = time.perf_counter()
            stats = buffer.stats()
            status = int(stats["return_status"])
            iterations += int(stats["iter_count"])
        x: FloatArray | None = None
        ok = status == 0 and bool(np.all(np.isfinite(self._x)))
        text = STATUSES.get(status, f"status {status}") if ok or status else STATUSES[3]
        text = retried + text
        if ok:
            x = form.expand(self._x)
            if self.warm_start_primal:
                self._x0[:] = self._x
        prep += time.perf_counter() - begin
        return QPResult(
            x=x,
            ok=ok,
            status=text,
            iterations=iterations,
            solve_time=solve_time,
            prep_time=prep,
            # none: the plugin's own solver timer of a new buffer reads no real span
        )
