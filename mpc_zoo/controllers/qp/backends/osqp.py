"""OSQP 1.x (ADMM) as a QP backend: ``setup`` once, then ``update`` and a warm start."""

from __future__ import annotations

import time
from typing import Any, ClassVar

import numpy as np

from mpc_zoo.controllers.qp.backends.base import Gather, QPBackend, csc
from mpc_zoo.controllers.qp.structure import FloatArray, QPData, QPResult, QPStructure


class OSQPBackend(QPBackend):
    """OSQP 1.x: one ``setup``, then ``update`` of the numeric arrays and a warm start."""

    name = "osqp"
    requires: ClassVar[tuple[str, ...]] = ("osqp",)
    install_hint: ClassVar[str] = "pip install osqp"
    default_tol: ClassVar[dict[str, float]] = {
        # loose enough for real time in RTI
        "rti": 1e-4,
        # 1e-7, not tighter: at 1e-8 and 1e-9 ADMM hit its iteration cap in 1-2 of 240 steps
        # of the seed-10 episode; SQP stops once the predicted decrease is below the QP's
        # accuracy (measured controls within ~1e-4 of IPOPT's).
        "sqp": 1e-7,
    }

    def __init__(
        self,
        structure: QPStructure,
        tol: float = 1e-4,
        max_iter: int | None = None,
        polish: bool | None = None,
    ) -> None:
        # ADMM needs many more iterations for tight tolerances when slacks are active
        # (measured: 1e-8 took ~15000 on a penetrating start where 1e-4 took ~750).
        if max_iter is None:
            max_iter = 4000 if tol > 1e-6 else 50000
        super().__init__(structure, tol, max_iter)
        import osqp

        self._osqp = osqp
        self._P, self._P_order = csc(structure.n, structure.n, structure.P_rows, structure.P_cols)
        self._A, self._A_order = csc(structure.m, structure.n, structure.A_rows, structure.A_cols)
        self._infinity = float(osqp.constant("OSQP_INFTY"))
        self._solver: Any = None
        # Polishing (a reduced KKT solve on the guessed active set) is what makes OSQP
        # exact when a tight tolerance is asked for; at real-time tolerances it costs time.
        self.polish = bool(polish) if polish is not None else self.tol <= 1e-6

    def prepare(self, data: QPData) -> None:
        self._setup(data)

    def reset(self) -> None:
        super().reset()
        if self._solver is not None:
            # Cold start with the initial ADMM step size: OSQP adapts rho across solves.
            self._solver.update_settings(rho=self._initial_rho)
            n, m = self.structure.n, self.structure.m
            self._solver.warm_start(x=np.zeros(n), y=np.zeros(m))

    def _setup(self, data: QPData) -> None:
        self._P.data[:] = data.P_vals[self._P_order]
        self._A.data[:] = data.A_vals[self._A_order]
        solver = self._osqp.OSQP()
        self._initial_rho = 0.1  # OSQP's default, set explicitly so that reset restores it
        solver.setup(
            self._P,
            data.q,
            self._A,
            np.maximum(data.l, -self._infinity),
            np.minimum(data.u, self._infinity),
            verbose=False,
            eps_abs=self.tol,
            eps_rel=self.tol,
            eps_prim_inf=min(1e-5, self.tol),
            eps_dual_inf=min(1e-5, self.tol),
            max_iter=self.max_iter,
            polishing=self.polish,
            polish_refine_iter=5,
            warm_starting=True,
            # Checking convergence every 5 ADMM iterations (default 25) stops a warm-started
            # solve soon after it has converged; the residual check is cheap at this size.
            check_termination=5,
            rho=self._initial_rho,
        )
        self._solver = solver

    def bind(self) -> list[Gather]:
        structure = self.structure
        self._bound = (
            np.zeros(structure.nnz_P),
            np.zeros(structure.nnz_A),
            np.zeros(structure.m),
            np.zeros(structure.m),
        )
        Px, Ax, lower, upper = self._bound
        rows = np.arange(structure.m)
        inf = self._infinity
        return [
            Gather("P", self._P_order, Px),
            Gather("A", self._A_order, Ax),
            Gather("lu", rows, lower, lower=-inf),
            Gather("lu", structure.m + rows, upper, upper=inf),
        ]

    def solve(self, data: QPData) -> QPResult:
        start = time.perf_counter()
        if self._solver is None:
            self._setup(data)
        else:
            self._solver.update(
                Px=data.P_vals[self._P_order],
                Ax=data.A_vals[self._A_order],
                q=data.q,
                l=np.maximum(data.l, -self._infinity),
                u=np.minimum(data.u, self._infinity),
            )
        self._apply_warm_start(self._solver)
        prep = time.perf_counter() - start
        start = time.perf_counter()
        result = self._solver.solve(raise_error=False)
        elapsed = time.perf_counter() - start
        return self._result(result.info, result.x, result.y, elapsed, prep)

    def solve_bound(self, q: FloatArray) -> QPResult:
        """The bound arrays handed to OSQP's extension object directly: the same calls,
        in the same order, as ``OSQP.update`` and ``OSQP.solve`` make, without their
        per-call copies (the bounds are clamped to OSQP's infinity already) and the
        info namespace they build."""
        start = time.perf_counter()
        Px, Ax, lower, upper = self._bound
        ext = self._solver._solver
        ext.update_data_vec(q=q, l=lower, u=upper)
        ext.update_data_mat(P_x=Px, P_i=None, A_x=Ax, A_i=None)
        self._apply_warm_start(ext)
        prep = time.perf_counter() - start
        start = time.perf_counter()
        ext.solve()
        elapsed = time.perf_counter() - start
        solution = ext.solution
        return self._result(ext.info, solution.x, solution.y, elapsed, prep)

    def _apply_warm_start(self, solver: Any) -> None:
        if self.warm_x is not None:
            # The extension object and the OSQP wrapper both take (x, y), y may be None.
            solver.warm_start(self.warm_x, self.warm_y)
            # A warm start applies to the next solve only; later solves continue from
            # OSQP's own last iterate unless given a new one.
            self.warm_x = self.warm_y = None

    def _result(self, info: Any, x_raw: Any, y_raw: Any, elapsed: float, prep: float) -> QPResult:
        # "solved inaccurate" met the looser inaccurate-tolerances: still a usable step.
        ok = info.status_val in (
            self._osqp.SolverStatus.OSQP_SOLVED,
            self._osqp.SolverStatus.OSQP_SOLVED_INACCURATE,
        )
        x = np.array(x_raw, dtype=float) if x_raw is not None else None
        y = np.array(y_raw, dtype=float) if y_raw is not None else None
        if x is None or not np.isfinite(x).all():
            ok = False
        return QPResult(
            x=x,
            ok=ok,
            status=str(info.status),
            iterations=int(info.iter),
            solve_time=elapsed,
            prep_time=prep,
            y=y,
            reported_time=float(info.solve_time + info.polish_time),
        )
