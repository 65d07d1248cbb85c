"""Sparse QP backends with a fixed sparsity pattern, filled with numbers at every solve.

The QP is held in OSQP's form::

    min 1/2 z' P z + q' z   s.t.   l <= A z <= u

with ``P`` given by its upper-triangular entries. :class:`QPStructure` fixes, once, the
coordinates (row, column) of every entry of ``P`` and ``A`` and which rows are equalities
or one-sided; a solve passes only the numeric values in that triplet order. Each backend
precomputes, at set-up, a gather index (and a sign) from the triplet values into the data
array of its own CSC matrices, so a solve costs one numpy gather per matrix and no sparse
matrix construction:

- ``osqp``: OSQP 1.x, ``setup`` once, then ``update(Px=, Ax=, q=, l=, u=)`` and an explicit
  warm start;
- ``clarabel``: Clarabel's ``DefaultSolver`` once (presolve off so that data updates are
  allowed), then ``update(P=, q=, A=, b=)``; equality rows go to a zero cone, the finite
  sides of the other rows to the nonnegative cone;
- any solver :mod:`qpsolvers` knows (daqp, piqp, proxqp, highs, quadprog, ecos, scs, ...)
  through ``qpsolvers.solve_problem`` with ``G z <= h``, ``A_eq z = b`` assembled into
  pre-built CSC matrices (converted to dense for the dense-only solvers).
"""

from __future__ import annotations

import importlib.util
import math
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mpc_zoo.validation import MAX_QP_ITERATIONS, integer, real

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

NATIVE_BACKENDS: tuple[str, ...] = ("osqp", "clarabel")

# Solvers that need a positive definite P (the slack columns of the CEC QP have no
# curvature, the heading none where it is aligned): diagonal entries below this floor are
# raised to it. P is block diagonal with positive definite 2x2 blocks, so that makes it
# positive definite while the solution moves far less than the backends' agreement
# tolerance (a much smaller floor leaves daqp and quadprog ill-conditioned: measured).
PD_REGULARISATION: dict[str, float] = {"quadprog": 1e-5, "daqp": 1e-5, "ecos": 1e-5}

# How each qpsolvers backend takes a tolerance (solvers absent here run at their defaults;
# the active-set ones, daqp and quadprog, solve to machine precision anyway).
_QPSOLVERS_TOLERANCE: dict[str, tuple[str, ...]] = {
    "osqp": ("eps_abs", "eps_rel"),
    "scs": ("eps_abs", "eps_rel"),
    "proxqp": ("eps_abs", "eps_rel"),
    "piqp": ("eps_abs", "eps_rel"),
    "clarabel": ("tol_gap_abs", "tol_gap_rel", "tol_feas"),
    "ecos": ("abstol", "reltol", "feastol"),
    "highs": ("primal_feasibility_tolerance", "dual_feasibility_tolerance"),
}


def installed_backends() -> list[str]:
    """Every backend name usable here: the native OSQP and Clarabel adapters (when their
    modules are installed) and every solver in ``qpsolvers.available_solvers``."""
    names = [n for n in NATIVE_BACKENDS if importlib.util.find_spec(n) is not None]
    if importlib.util.find_spec("qpsolvers") is not None:
        import qpsolvers

        names.extend(n for n in qpsolvers.available_solvers if n not in names)
    return names


@dataclass(frozen=True)
class QPStructure:
    """The fixed shape of the QP: triplet coordinates of ``P`` (upper) and ``A``."""

    n: int
    m: int
    P_rows: IntArray
    P_cols: IntArray
    A_rows: IntArray
    A_cols: IntArray
    equality: NDArray[np.bool_]
    """Rows with ``l == u`` at every solve."""
    lower_finite: NDArray[np.bool_]
    upper_finite: NDArray[np.bool_]

    def __post_init__(self) -> None:
        if np.any(self.P_rows > self.P_cols):
            raise ValueError("P triplets must be upper-triangular (row <= col)")
        for name, rows, cols, n_rows in (
            ("P", self.P_rows, self.P_cols, self.n),
            ("A", self.A_rows, self.A_cols, self.m),
        ):
            if rows.shape != cols.shape:
                raise ValueError(f"{name} rows and cols must have the same shape")
            if rows.size and (rows.min() < 0 or rows.max() >= n_rows or cols.max() >= self.n):
                raise ValueError(f"{name} triplets out of range")
            keys = rows * self.n + cols
            if np.unique(keys).size != keys.size:
                raise ValueError(f"{name} triplets must not repeat an entry")

    @property
    def nnz_P(self) -> int:
        return int(self.P_rows.size)

    @property
    def nnz_A(self) -> int:
        return int(self.A_rows.size)


@dataclass
class QPData:
    """Numeric values of one QP instance, in the triplet order of its structure."""

    P_vals: FloatArray
    q: FloatArray
    A_vals: FloatArray
    l: FloatArray
    u: FloatArray


@dataclass
class QPResult:
    """What a backend returns for one solve."""

    x: FloatArray | None
    ok: bool
    status: str
    iterations: int = -1
    solve_time: float = 0.0
    """The ``time.perf_counter`` span of the solver call."""
    prep_time: float = 0.0
    """The ``time.perf_counter`` span of the adapter converting the data into the solver's
    format (before the solver call, disjoint from it)."""
    y: FloatArray | None = None
    reported_time: float = math.nan
    """The solver's own account of its time, on its own clock; NaN where it gives none."""


@dataclass(frozen=True)
class Gather:
    """One of a backend's data arrays as a gather from the QP's values: ``dest[k] =
    clip(sign[k] * source[index[k]], lower, upper)``, ``source`` one of P's or A's
    values (triplet order), q, or l and u side by side ("lu": l then u). A compiled fill
    (:mod:`mpc_zoo.controllers.qp_fill`) writes the backend's arrays with these."""

    source: str
    index: IntArray
    dest: FloatArray
    sign: FloatArray | None = None
    lower: float = -math.inf
    upper: float = math.inf

    def expected(self, data: QPData) -> FloatArray:
        """The gather in numpy (what the backend's own conversion computes)."""
        sources = {
            "P": data.P_vals,
            "A": data.A_vals,
            "q": data.q,
            "lu": np.concatenate([data.l, data.u]),
        }
        values = sources[self.source][self.index]
        if self.sign is not None:
            values = values * self.sign
        return np.minimum(np.maximum(values, self.lower), self.upper)


def csc_gather(
    n_rows: int, n_cols: int, rows: IntArray, cols: IntArray
) -> tuple[IntArray, IntArray, IntArray]:
    """CSC ``(indptr, indices)`` of the triplets and the gather ``order`` such that
    ``data = values[order]``; entries are sorted by column, then row."""
    order = np.lexsort((rows, cols)).astype(np.int64)
    indices = rows[order].astype(np.int64)
    counts = np.bincount(cols, minlength=n_cols)
    indptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    return indptr, indices, order


def _csc(n_rows: int, n_cols: int, rows: IntArray, cols: IntArray) -> tuple[Any, IntArray]:
    """A scipy CSC matrix with the triplets' pattern (data zero) and its gather order."""
    from scipy import sparse

    indptr, indices, order = csc_gather(n_rows, n_cols, rows, cols)
    matrix = sparse.csc_matrix(
        (np.zeros(order.size), indices, indptr), shape=(n_rows, n_cols), copy=False
    )
    matrix.has_sorted_indices = True
    return matrix, order


def _inequality_stack(structure: QPStructure) -> tuple[IntArray, IntArray, FloatArray, IntArray]:
    """Rows of ``G z <= h`` from the finite sides of the non-equality rows.

    Returns the triplet source index, the G row and sign of every G entry, and for every
    G row the original row it comes from (its sign is +1 for upper, -1 for lower rows)."""
    eq = structure.equality
    upper_rows = np.flatnonzero(structure.upper_finite & ~eq)
    lower_rows = np.flatnonzero(structure.lower_finite & ~eq)
    g_row_of_upper = np.full(structure.m, -1)
    g_row_of_upper[upper_rows] = np.arange(upper_rows.size)
    g_row_of_lower = np.full(structure.m, -1)
    g_row_of_lower[lower_rows] = upper_rows.size + np.arange(lower_rows.size)
    src_parts, row_parts, sign_parts = [], [], []
    for g_row_of, sign in ((g_row_of_upper, 1.0), (g_row_of_lower, -1.0)):
        k = np.flatnonzero(g_row_of[structure.A_rows] >= 0)
        src_parts.append(k)
        row_parts.append(g_row_of[structure.A_rows[k]])
        sign_parts.append(np.full(k.size, sign))
    source_rows = np.concatenate([upper_rows, lower_rows])
    return (
        np.concatenate(src_parts),
        np.concatenate(row_parts),
        np.concatenate(sign_parts),
        source_rows,
    )


class QPBackend(ABC):
    """A QP solver bound to one :class:`QPStructure`."""

    name: str = "backend"

    def __init__(self, structure: QPStructure, tol: float, max_iter: int) -> None:
        # Named as the controllers' settings name them (SQPController's qp_tol, qp_max_iter).
        self.tol = real(tol, "qp_tol", 0.0, low_open=True)
        self.max_iter = integer(max_iter, "qp_max_iter", 1, MAX_QP_ITERATIONS)
        self.structure = structure
        self.warm_x: FloatArray | None = None
        self.warm_y: FloatArray | None = None

    def set_warm_start(self, x: FloatArray | None, y: FloatArray | None = None) -> None:
        """Primal (and dual) guess for the next solve; backends that cannot use it ignore it.
        Zeros for both make the next solve a cold start."""
        self.warm_x = x
        self.warm_y = y

    def reset(self) -> None:
        """Forget everything carried from earlier solves (warm starts, adapted step sizes)."""
        self.warm_x = self.warm_y = None

    def prepare(self, data: QPData) -> None:  # noqa: B027 - optional, empty by default
        """One-off set-up with representative values (factorisation structures, solver
        objects), so that the first control step is timed like every other one."""

    @abstractmethod
    def solve(self, data: QPData) -> QPResult:
        """Solve the QP with these values."""

    def bind(self) -> list[Gather] | None:
        """The gathers that fill this backend's own data arrays from the QP's values, for a
        compiled fill to run; None when the backend has no such arrays (then
        :meth:`solve` converts the values itself). After binding, :meth:`solve_bound`
        solves with whatever those arrays hold."""
        return None

    def solve_bound(self, q: FloatArray) -> QPResult:
        """Solve with the bound arrays as the compiled fill left them and the linear term
        ``q`` (the QP's own, in variable order)."""
        raise NotImplementedError(f"the {self.name} backend has no bound data arrays")


class OSQPBackend(QPBackend):
    """OSQP 1.x: one ``setup``, then ``update`` of the numeric arrays and a warm start."""

    name = "osqp"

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
        self._P, self._P_order = _csc(structure.n, structure.n, structure.P_rows, structure.P_cols)
        self._A, self._A_order = _csc(structure.m, structure.n, structure.A_rows, structure.A_cols)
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


class ClarabelBackend(QPBackend):
    """Clarabel (interior point): one ``DefaultSolver``, then data updates in place."""

    name = "clarabel"

    def __init__(self, structure: QPStructure, tol: float = 1e-7, max_iter: int = 200) -> None:
        super().__init__(structure, tol, max_iter)
        import clarabel

        self._clarabel = clarabel
        eq_rows = np.flatnonzero(structure.equality)
        eq_pos = np.full(structure.m, -1)
        eq_pos[eq_rows] = np.arange(eq_rows.size)
        k_eq = np.flatnonzero(eq_pos[structure.A_rows] >= 0)
        g_src, g_rows, g_sign, g_source_rows = _inequality_stack(structure)
        n_eq = eq_rows.size
        src = np.concatenate([k_eq, g_src])
        rows = np.concatenate([eq_pos[structure.A_rows[k_eq]], n_eq + g_rows])
        self._sign_all = np.concatenate([np.ones(k_eq.size), g_sign])
        self._A, order = _csc(n_eq + g_source_rows.size, structure.n, rows, structure.A_cols[src])
        self._A_src = src[order]
        self._A_sign = self._sign_all[order]
        self._P, self._P_order = _csc(structure.n, structure.n, structure.P_rows, structure.P_cols)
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


class QPSolversBackend(QPBackend):
    """Any solver known to :mod:`qpsolvers`, through ``qpsolvers.solve_problem``."""

    def __init__(
        self, structure: QPStructure, solver: str, tol: float = 1e-7, max_iter: int = 4000
    ) -> None:
        super().__init__(structure, tol, max_iter)
        import qpsolvers

        if solver not in qpsolvers.available_solvers:
            raise ValueError(
                f"unknown or uninstalled QP backend {solver!r}; installed: "
                f"{', '.join(installed_backends())}"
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
        self._P, order = _csc(structure.n, structure.n, rows, cols)
        self._P_src = src[order]
        self._P_diag = np.flatnonzero(rows[order] == cols[order])
        eq_rows = np.flatnonzero(structure.equality)
        eq_pos = np.full(structure.m, -1)
        eq_pos[eq_rows] = np.arange(eq_rows.size)
        k_eq = np.flatnonzero(eq_pos[structure.A_rows] >= 0)
        self._Aeq, order = _csc(
            eq_rows.size, structure.n, eq_pos[structure.A_rows[k_eq]], structure.A_cols[k_eq]
        )
        self._Aeq_src = k_eq[order]
        g_src, g_rows, g_sign, g_source_rows = _inequality_stack(structure)
        self._G, order = _csc(g_source_rows.size, structure.n, g_rows, structure.A_cols[g_src])
        self._G_src = g_src[order]
        self._G_sign = g_sign[order]
        n_upper = int(np.count_nonzero(structure.upper_finite & ~structure.equality))
        self._eq_rows = eq_rows
        self._ub_rows = g_source_rows[:n_upper]
        self._lb_rows = g_source_rows[n_upper:]
        keys = _QPSOLVERS_TOLERANCE.get(solver, ())
        self._kwargs: dict[str, Any] = {key: self.tol for key in keys}
        iteration_key = {
            "osqp": "max_iter",
            "proxqp": "max_iter",
            "piqp": "max_iter",
            "clarabel": "max_iter",
            "scs": "max_iters",
            "ecos": "max_iters",
        }.get(solver)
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


def make_backend(
    name: str, structure: QPStructure, tol: float | None = None, max_iter: int | None = None
) -> QPBackend:
    """The backend called ``name`` for ``structure``; unknown or uninstalled names raise
    :class:`ValueError` listing the installed ones."""
    installed = installed_backends()
    if not isinstance(name, str) or name not in installed:
        raise ValueError(
            f"unknown or uninstalled QP backend {name!r}; installed: {', '.join(installed)}"
        )
    kwargs: dict[str, Any] = {}
    if tol is not None:
        kwargs["tol"] = tol
    if max_iter is not None:
        kwargs["max_iter"] = max_iter
    if name == "osqp":
        return OSQPBackend(structure, **kwargs)
    if name == "clarabel":
        return ClarabelBackend(structure, **kwargs)
    return QPSolversBackend(structure, name, **kwargs)
