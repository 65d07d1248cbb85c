"""DAQP (dual active set) on the condensed QP, warm-started from the last active set.

The sparse QP's states are eliminated through its dynamics rows
(:mod:`mpc_zoo.controllers.qp.condense`), which leaves a dense QP in the controls and
slacks, 60 variables and 90 rows beside the bounds for the course problem. This backend
hands that QP to one ``daqp.Model`` in the form DAQP factorises cheapest: with
``H_uu = L L'`` and ``v = L' u`` the Hessian is diagonal (``diag(h_s)`` on the slacks,
the identity on ``v``), the slacks' bounds stay DAQP's simple bounds and the controls'
bounds become the rows ``L^{-T} v``. DAQP then skips its own Cholesky factor and the
product ``A R^{-1}`` (measured: a data update of 290 us with the dense Hessian, 50 us
with the diagonal one, on a loaded 2-core machine). The problem is the one ``rti-daqp``
solves on the sparse QP (the same regularisation of P's diagonal,
:data:`~mpc_zoo.controllers.qp.backends.qpsolvers.PD_REGULARISATION`), so the two agree
to the solver's precision.

Warm start: DAQP starts from a working set (``sense``: bit 1 active, bit 2 at the lower
side). After each solve the active set is read from the multipliers; a warm primal that
is the last solution moved one stage on (what the real-time iteration passes) moves the
active set one stage on with it, the last solution itself keeps it, anything else starts
cold. A warm-started solve that fails is repeated cold. Measured over the seed-10
episode (240 steps): a median of 2 DAQP iterations a step shifted, 4 kept, 35 cold.

Timing: the controller's build counts the condensing, the factorisation above, DAQP's
data update and the recovery of the states from the controls; its solve the DAQP call.
"""

from __future__ import annotations

import time
from typing import Any, ClassVar

import numpy as np
from scipy.linalg import lapack

from mpc_zoo.controllers.qp.backends.base import Gather, QPBackend
from mpc_zoo.controllers.qp.backends.qpsolvers import PD_REGULARISATION
from mpc_zoo.controllers.qp.condense import Condenser, DenseQP
from mpc_zoo.controllers.qp.structure import FloatArray, QPData, QPResult, QPStructure

ACTIVE, LOWER = 1, 2
"""DAQP's constraint flags (``sense``): in the working set, and there at its lower side."""
EXIT_FLAGS: dict[int, str] = {
    2: "soft optimal",
    1: "optimal",
    -1: "infeasible",
    -2: "cycling",
    -3: "unbounded",
    -4: "iteration limit",
    -5: "nonconvex",
    -6: "overdetermined initial active set",
}
_SENSE_OF_SIGN = np.array([ACTIVE | LOWER, 0, ACTIVE], dtype=np.intc)
"""``sense`` of a constraint by the sign of its multiplier (-1, 0, +1) plus one."""
WARM_STARTS: tuple[str, ...] = ("shift", "keep", "cold")
"""How the next solve starts: from the last active set moved one stage on, from the last
active set as it is, or from an empty one."""


class CondensedDAQPBackend(QPBackend):
    """DAQP on the condensed QP (states eliminated), warm-started from the active set."""

    name = "condensed-daqp"
    requires: ClassVar[tuple[str, ...]] = ("daqp",)
    install_hint: ClassVar[str] = "pip install daqp"
    # DAQP's primal feasibility tolerance (an active-set solution is exact on its active
    # set): its own default in RTI, as rti-daqp runs it; tight in SQP, where the
    # predicted decrease is compared with the QP's tolerance.
    default_tol: ClassVar[dict[str, float]] = {"rti": 1e-6, "sqp": 1e-9}

    def __init__(
        self,
        structure: QPStructure,
        tol: float = 1e-6,
        max_iter: int = 1000,
        warm_start: str = "shift",
    ) -> None:
        super().__init__(structure, tol, max_iter)
        import daqp

        if warm_start not in WARM_STARTS:
            raise ValueError(f"warm_start must be one of {WARM_STARTS}, got {warm_start!r}")
        self.warm_start_mode = warm_start
        self._daqp = daqp
        self.condenser = Condenser(structure, PD_REGULARISATION["daqp"])
        c = self.condenser
        nu, ns = c.n_u, c.n_s
        self._H = np.eye(ns + nu)
        self._H[np.arange(ns), np.arange(ns)] = c.pd_floor
        self._f = np.zeros(ns + nu)
        self._A = np.zeros((nu + c.n_g, ns + nu))
        self._cold = np.zeros(c.n_constraints, dtype=np.intc)
        self._sense = self._cold.copy()
        self._model: Any = None
        self._last_z: FloatArray | None = None
        self._last_active: np.ndarray | None = None
        self._next = "cold"
        self._Linv_T = np.zeros((nu, nu))

    # -- the QP in DAQP's form ---------------------------------------------------------
    def _ldp(self, dense: DenseQP) -> bool:
        """Write DAQP's arrays (variables ``(s, v)``, ``v = L' u``) from the condensed QP;
        False where ``H_uu`` is not positive definite."""
        c = self.condenser
        nu, ns = c.n_u, c.n_s
        L, info = lapack.dpotrf(dense.H_uu, lower=1, clean=1)
        if info != 0:
            return False
        Linv, info = lapack.dtrtri(L, lower=1)
        if info != 0:
            return False
        LinvT = Linv.T
        self._Linv_T = LinvT
        A = self._A
        A[:nu, ns:] = LinvT
        np.matmul(dense.G_u, LinvT, out=A[nu:, ns:])
        A[nu:, :ns] = dense.G_s
        self._f[:ns] = dense.f_s
        np.matmul(Linv, dense.f_u, out=self._f[ns:])
        return True

    def _setup(self, dense: DenseQP) -> None:
        model = self._daqp.Model()
        flag, _ = model.setup(self._H, self._f, self._A, dense.upper, dense.lower, self._cold)
        if flag < 0:
            raise RuntimeError(f"daqp setup failed ({EXIT_FLAGS.get(flag, flag)})")
        model.settings = {"primal_tol": self.tol, "iter_limit": self.max_iter}
        self._model = model

    def prepare(self, data: QPData) -> None:
        self.condenser.load(data)
        coef = self.condenser.views["coef"]
        if not np.all(coef > 0):
            raise ValueError("the condensed-daqp backend needs positive bound-row coefficients")
        dense = self.condenser.condense()
        if not self._ldp(dense):
            raise ValueError(
                "the condensed Hessian of the representative QP is not positive definite"
            )
        self._setup(dense)

    def bind(self) -> list[Gather]:
        return [
            Gather(b.source, b.index, b.dest, b.sign, b.lower, b.upper)
            for b in self.condenser.blocks
        ]

    # -- warm starts -------------------------------------------------------------------
    def set_warm_start(self, x: FloatArray | None, y: FloatArray | None = None) -> None:
        super().set_warm_start(x, y)
        last = self._last_z
        if x is None or last is None or self._last_active is None:
            self._next = "cold"
        elif np.array_equal(x, last[self.condenser.layout.var_shift]):
            self._next = "shift"
        elif np.array_equal(x, last):
            self._next = "keep"
        else:
            self._next = "cold"
        if self.warm_start_mode == "cold":
            self._next = "cold"
        elif self.warm_start_mode == "keep" and self._next == "shift":
            self._next = "keep"

    def reset(self) -> None:
        super().reset()
        self._last_z = self._last_active = None
        self._next = "cold"

    def _start_sense(self) -> np.ndarray:
        active = self._last_active
        if self._next == "cold" or active is None:
            return self._cold
        if self._next == "shift":
            active = active[self.condenser.constraint_shift]
        self._sense[:] = active
        return self._sense

    # -- solving -----------------------------------------------------------------------
    def solve(self, data: QPData) -> QPResult:
        start = time.perf_counter()
        self.condenser.load(data)
        return self._solve(start)

    def solve_bound(self, q: FloatArray) -> QPResult:
        # the compiled fill has written every block (q's included) already
        return self._solve(time.perf_counter())

    def _solve(self, start: float) -> QPResult:
        c = self.condenser
        dense = c.condense()
        if not self._ldp(dense):
            return self._failed("condensed Hessian not positive definite", start)
        if self._model is None:
            self._setup(dense)
        sense = self._start_sense()
        warm = sense is not self._cold
        prep = time.perf_counter() - start
        solve_time, reported, iterations = 0.0, 0.0, 0
        x: Any = None
        info: dict[str, Any] = {}
        for attempt in (sense, self._cold) if warm else (sense,):
            begin = time.perf_counter()
            flag = self._model.update(
                f=self._f, A=self._A, bupper=dense.upper, blower=dense.lower, sense=attempt
            )
            prep += time.perf_counter() - begin
            if flag >= 0:
                begin = time.perf_counter()
                x, _, flag, info = self._model.solve()
                solve_time += time.perf_counter() - begin
                iterations += int(info["iterations"])
                reported += float(info["solve_time"])
            if flag > 0:
                break
        # the next step's default: a cold start unless a warm primal says otherwise
        self._next = "cold"
        if flag <= 0 or not np.all(np.isfinite(x)):
            self._last_z = self._last_active = None
            return QPResult(
                x=None,
                ok=False,
                status=EXIT_FLAGS.get(flag, f"exit flag {flag}"),
                iterations=iterations,
                solve_time=solve_time,
                prep_time=prep,
                reported_time=reported,
            )
        begin = time.perf_counter()
        ns = c.n_s
        # the working set from the multipliers' signs: < 0 at the lower side, > 0 upper
        self._last_active = _SENSE_OF_SIGN[np.sign(info["lam"]).astype(np.intp) + 1]
        z = c.expand(self._Linv_T @ x[ns:], x[:ns], dense)
        self._last_z = z
        prep += time.perf_counter() - begin
        return QPResult(
            x=z,
            ok=True,
            status=EXIT_FLAGS.get(flag, f"exit flag {flag}"),
            iterations=iterations,
            solve_time=solve_time,
            prep_time=prep,
            reported_time=reported,
        )

    def _failed(self, status: str, start: float) -> QPResult:
        self._last_z = self._last_active = None
        return QPResult(x=None, ok=False, status=status, prep_time=time.perf_counter() - start)
