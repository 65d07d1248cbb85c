"""The bridge to every solver :mod:`qpsolvers` knows (daqp, piqp, proxqp, highs, quadprog,
ecos, scs, ...): ``qpsolvers.solve_problem`` with ``G z <= h`` and ``A_eq z = b``
assembled into pre-built CSC matrices (converted to dense for the dense-only solvers).

One class serves every name in ``qpsolvers.available_solvers`` that the table of native
backends does not hold; :data:`QPSOLVERS_TOLERANCE` says how each takes a tolerance and
:data:`PD_REGULARISATION` which need a positive definite P.
"""

from __future__ import annotations

import importlib.util
import time
from typing import Any, ClassVar

import numpy as np

from mpc_zoo.controllers.qp.backends.base import QPBackend, csc, inequality_stack
from mpc_zoo.controllers.qp.structure import QPData, QPResult, QPStructure

# Solvers that need a positive definite P (the slack columns of the CEC QP have no
# curvature, the heading none where it is aligned): diagonal entries below this floor are
# raised to it. P is block diagonal with positive definite 2x2 blocks, so that makes it
# positive definite while the solution moves far less than the backends' agreement
# tolerance (a much smaller floor leaves daqp and quadprog ill-conditioned: measured).
PD_REGULARISATION: dict[str, float] = {"quadprog": 1e-5, "daqp": 1e-5, "ecos": 1e-5}

# How each qpsolvers backend takes a tolerance (solvers absent here run at their defaults;
# the active-set ones, daqp and quadprog, solve to machine precision anyway).
QPSOLVERS_TOLERANCE: dict[str, tuple[str, ...]] = {
    "osqp": ("eps_abs", "eps_rel"),
    "scs": ("eps_abs", "eps_rel"),
    "proxqp": ("eps_abs", "eps_rel"),
    "piqp": ("eps_abs", "eps_rel"),
    "clarabel": ("tol_gap_abs", "tol_gap_rel", "tol_feas"),
    "ecos": ("abstol", "reltol", "feastol"),
    "highs": ("primal_feasibility_tolerance", "dual_feasibility_tolerance"),
}

# How each qpsolvers backend takes an iteration cap (the others run at their defaults).
QPSOLVERS_ITERATION_KEY: dict[str, str] = {
    "osqp": "max_iter",
    "proxqp": "max_iter",
    "piqp": "max_iter",
    "clarabel": "max_iter",
    "scs": "max_iters",
    "ecos": "max_iters",
}


class QPSolversBackend(QPBackend):
    """Any solver known to :mod:`qpsolvers`, through ``qpsolvers.solve_problem``."""

    name = "qpsolvers"
    requires: ClassVar[tuple[str, ...]] = ("qpsolvers",)
    install_hint: ClassVar[str] = "pip install mpc_zoo[qp]"
    default_tol: ClassVar[dict[str, float]] = {"rti": 1e-7, "sqp": 1e-9}

    @classmethod
    def solvers(cls) -> list[str]:
        """Every solver qpsolvers can call here (none without qpsolvers)."""
        if importlib.util.find_spec("qpsolvers") is None:
            return []
        import qpsolvers

        return list(qpsolvers.available_solvers)

    @classmethod
    def create(cls, name: str, structure: QPStructure, **kwargs: Any) -> QPBackend:
        return cls(structure, name, **kwargs)

    def __init__(
        self, structure: QPStructure, solver: str, tol: float = 1e-7, max_iter: int = 4000
    ) -> None:
        super().__init__(structure, tol, max_iter)
        import qpsolvers

        if solver not in qpsolvers.available_solvers:
            raise ValueError(
                f"unknown or uninstalled QP backend {solver!r}; qpsolvers can call: "
                f"{', '.join(qpsolvers.available_solvers)}"
            )
        self._qpsolvers = qpsolvers
        self.name = solver
        self._dense = solver not in qpsolvers.sparse_solvers
        # qpsolvers wants the full symmetric P: mirror the strict upper triangle.
        off = structure.P_rows != structure.P_cols
        rows = np.concatenate([structure.P_rows, structure.P_cols[off]])
        cols = np.concatenate([structure.P_cols, structure.P_rows[off]])
        src = np.concatenate([np.arange(structure.nnz_P), np.flatnonzero(off)])
        self._reg = PD_REGULARISATION.get(solver, 0.0)
        if self._reg:
            diag_missing = np.setdiff1d(np.arange(structure.n), structure.P_rows[~off])
            rows = np.concatenate([rows, diag_missing])
            cols = np.concatenate([cols, diag_missing])
            src = np.concatenate([src, np.full(diag_missing.size, -1)])
        self._P, order = csc(structure.n, structure.n, rows, cols)
        self._P_src = src[order]
        self._P_diag = np.flatnonzero(rows[order] == cols[order])
        eq_rows = np.flatnonzero(structure.equality)
        eq_pos = np.full(structure.m, -1)
        eq_pos[eq_rows] = np.arange(eq_rows.size)
        k_eq = np.flatnonzero(eq_pos[structure.A_rows] >= 0)
        self._Aeq, order = csc(
            eq_rows.size, structure.n, eq_pos[structure.A_rows[k_eq]], structure.A_cols[k_eq]
        )
        self._Aeq_src = k_eq[order]
        g_src, g_rows, g_sign, g_source_rows = inequality_stack(structure)
        self._G, order = csc(g_source_rows.size, structure.n, g_rows, structure.A_cols[g_src])
        self._G_src = g_src[order]
        self._G_sign = g_sign[order]
        n_upper = int(np.count_nonzero(structure.upper_finite & ~structure.equality))
        self._eq_rows = eq_rows
        self._ub_rows = g_source_rows[:n_upper]
        self._lb_rows = g_source_rows[n_upper:]
        keys = QPSOLVERS_TOLERANCE.get(solver, ())
        self._kwargs: dict[str, Any] = {key: self.tol for key in keys}
        iteration_key = QPSOLVERS_ITERATION_KEY.get(solver)
        if iteration_key is not None:
            self._kwargs[iteration_key] = self.max_iter
        if solver == "osqp":
            self._kwargs["polishing"] = self.tol <= 1e-6

    def solve(self, data: QPData) -> QPResult:
        start = time.perf_counter()
        P_vals = np.concatenate([data.P_vals, [0.0]])  # index -1 reads the added zero
        self._P.data[:] = P_vals[self._P_src]
        if self._reg:
            diag = self._P.data[self._P_diag]
            self._P.data[self._P_diag] = np.maximum(diag, self._reg)
        self._Aeq.data[:] = data.A_vals[self._Aeq_src]
        self._G.data[:] = data.A_vals[self._G_src] * self._G_sign
        h = np.concatenate([data.u[self._ub_rows], -data.l[self._lb_rows]])
        b = data.u[self._eq_rows]
        if self._dense:
            P: Any = self._P.toarray()
            G: Any = self._G.toarray()
            Aeq: Any = self._Aeq.toarray()
        else:
            P, G, Aeq = self._P, self._G, self._Aeq
        problem = self._qpsolvers.Problem(P, data.q, G, h, Aeq, b)
        prep = time.perf_counter() - start
        start = time.perf_counter()
        try:
            solution = self._qpsolvers.solve_problem(problem, solver=self.name, **self._kwargs)
        except Exception as exc:  # a solver error is a failed QP, not a crash of the step
            return QPResult(
                x=None,
                ok=False,
                status=f"error: {type(exc).__name__}: {exc}",
                solve_time=time.perf_counter() - start,
                prep_time=prep,
            )
        elapsed = time.perf_counter() - start
        x = solution.x
        ok = bool(solution.found) and x is not None and bool(np.all(np.isfinite(x)))
        extra = solution.extras if isinstance(solution.extras, dict) else {}
        iterations = _iterations_from_extras(extra)
        return QPResult(
            x=np.asarray(x, dtype=float) if x is not None else None,
            ok=ok,
            status="found" if ok else "not found",
            iterations=iterations,
            solve_time=elapsed,
            prep_time=prep,
        )


def _iterations_from_extras(extras: dict[str, Any]) -> int:
    """The iteration count from a qpsolvers ``Solution.extras``, where the solver gives one."""
    for key in ("iter", "iterations", "num_iter", "iter_count"):
        if key in extras:
            try:
                return int(extras[key])
            except (TypeError, ValueError):
                pass
    info = extras.get("info")
    for attr in ("iter", "iterations", "niter"):
        if info is not None and hasattr(info, attr):
            try:
                return int(getattr(info, attr))
            except (TypeError, ValueError):
                pass
    return -1
