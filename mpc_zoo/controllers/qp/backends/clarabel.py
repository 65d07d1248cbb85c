"""Clarabel (interior point) as a QP backend: one ``DefaultSolver``, then data updates.

Presolve stays off so that data updates are allowed; equality rows go to a zero cone, the
finite sides of the other rows to the nonnegative cone.
"""

from __future__ import annotations

import time
from typing import Any, ClassVar

import numpy as np

from mpc_zoo.controllers.qp.backends.base import Gather, QPBackend, csc, inequality_stack
from mpc_zoo.controllers.qp.structure import FloatArray, QPData, QPResult, QPStructure


class ClarabelBackend(QPBackend):
    """Clarabel (interior point): one ``DefaultSolver``, then data updates in place."""

    name = "clarabel"
    requires: ClassVar[tuple[str, ...]] = ("clarabel",)
    install_hint: ClassVar[str] = "pip install clarabel"
    # tight in SQP, so that the step norm can converge below the controller's tol
    default_tol: ClassVar[dict[str, float]] = {"rti": 1e-7, "sqp": 1e-9}

    def __init__(self, structure: QPStructure, tol: float = 1e-7, max_iter: int = 200) -> None:
        super().__init__(structure, tol, max_iter)
        import clarabel

        self._clarabel = clarabel
        eq_rows = np.flatnonzero(structure.equality)
        eq_pos = np.full(structure.m, -1)
        eq_pos[eq_rows] = np.arange(eq_rows.size)
        k_eq = np.flatnonzero(eq_pos[structure.A_rows] >= 0)
        g_src, g_rows, g_sign, g_source_rows = inequality_stack(structure)
        n_eq = eq_rows.size
        src = np.concatenate([k_eq, g_src])
        rows = np.concatenate([eq_pos[structure.A_rows[k_eq]], n_eq + g_rows])
        self._sign_all = np.concatenate([np.ones(k_eq.size), g_sign])
        self._A, order = csc(n_eq + g_source_rows.size, structure.n, rows, structure.A_cols[src])
        self._A_src = src[order]
        self._A_sign = self._sign_all[order]
        self._P, self._P_order = csc(structure.n, structure.n, structure.P_rows, structure.P_cols)
        self._eq_rows = eq_rows
        n_upper = int(np.count_nonzero(structure.upper_finite & ~structure.equality))
        self._ub_rows = g_source_rows[:n_upper]
        self._lb_rows = g_source_rows[n_upper:]
        self._cones = [
            clarabel.ZeroConeT(int(n_eq)),
            clarabel.NonnegativeConeT(int(g_source_rows.size)),
        ]
        self._solver: Any = None

    def _clarabel_data(self, data: QPData) -> tuple[FloatArray, FloatArray, FloatArray]:
        """P's and A's values in Clarabel's CSC order (A's inequality rows negated where
        they bound from below) and the right-hand side b."""
        P_data = data.P_vals[self._P_order]
        A_data = data.A_vals[self._A_src] * self._A_sign
        b = np.concatenate([data.u[self._eq_rows], data.u[self._ub_rows], -data.l[self._lb_rows]])
        return P_data, A_data, b

    def solve(self, data: QPData) -> QPResult:
        start = time.perf_counter()
        P_data, A_data, b = self._clarabel_data(data)
        if self._solver is None:
            self._create(P_data, data.q, A_data, b)
        else:
            self._solver.update(P=P_data, q=data.q, A=A_data, b=b)
        prep = time.perf_counter() - start
        return self._run(prep)

    def prepare(self, data: QPData) -> None:
        P_data, A_data, b = self._clarabel_data(data)
        self._create(P_data, data.q, A_data, b)

    def bind(self) -> list[Gather]:
        m = self.structure.m
        self._bound = (np.zeros(self._P_order.size), np.zeros(self._A_src.size))
        b_index = np.concatenate([m + self._eq_rows, m + self._ub_rows, self._lb_rows])
        b_sign = np.concatenate(
            [np.ones(self._eq_rows.size + self._ub_rows.size), -np.ones(self._lb_rows.size)]
        )
        self._bound_b = np.zeros(b_index.size)
        return [
            Gather("P", self._P_order, self._bound[0]),
            Gather("A", self._A_src, self._bound[1], sign=self._A_sign),
            Gather("lu", b_index, self._bound_b, sign=b_sign),
        ]

    def solve_bound(self, q: FloatArray) -> QPResult:
        start = time.perf_counter()
        P_data, A_data = self._bound
        self._solver.update(P=P_data, q=q, A=A_data, b=self._bound_b)
        prep = time.perf_counter() - start
        return self._run(prep)

    def _create(self, P_data: FloatArray, q: FloatArray, A_data: FloatArray, b: FloatArray) -> None:
        settings = self._clarabel.DefaultSettings()
        settings.verbose = False
        # Data updates are refused when presolve may have removed rows or when structural
        # zeros were dropped; both stay off so that the pattern is fixed.
        settings.presolve_enable = False
        settings.input_sparse_dropzeros = False
        settings.max_iter = self.max_iter
        settings.tol_gap_abs = self.tol
        settings.tol_gap_rel = self.tol
        settings.tol_feas = self.tol
        settings.tol_ktratio = min(1e-6, self.tol)
        self._P.data[:] = P_data
        self._A.data[:] = A_data
        self._solver = self._clarabel.DefaultSolver(self._P, q, self._A, b, self._cones, settings)

    def _run(self, prep: float) -> QPResult:
        start = time.perf_counter()
        solution = self._solver.solve()
        elapsed = time.perf_counter() - start
        status = str(solution.status)
        ok = status in ("Solved", "AlmostSolved")
        x = np.array(solution.x, dtype=float)
        if not np.all(np.isfinite(x)):
            ok = False
        return QPResult(
            x=x,
            ok=ok,
            status=status,
            iterations=int(solution.iterations),
            solve_time=elapsed,
            prep_time=prep,
            reported_time=float(solution.solve_time),
        )
