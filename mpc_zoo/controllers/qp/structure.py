"""The sparse QP's shape: its data types and the layout that fixes its sparsity pattern.

The QP is held in OSQP's form::

    min 1/2 z' P z + q' z   s.t.   l <= A z <= u

with ``P`` given by its upper-triangular entries. :class:`QPStructure` fixes, once, the
coordinates (row, column) of every entry of ``P`` and ``A`` and which rows are equalities
or one-sided; a solve passes only the numeric values in that triplet order
(:class:`QPData`) and gets a :class:`QPResult` back.

For the CEC problem the variables are ``z = (u_0..u_{T-1}, x_1..x_T, s)``: the layout
(:func:`qp_layout`) numbers the variable and row blocks stage by stage, and the triplet
builders (:func:`constraint_triplets`, :func:`cost_triplets`) lay out A's and P's entries
block by block, each block's slice by name, which the fills
(:mod:`mpc_zoo.controllers.qp.fill`, :mod:`mpc_zoo.controllers.qp.compiled_fill`) write.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mpc_zoo.cec import CECProblem
from mpc_zoo.controllers.base import stage_shift_index

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
IndexArray = NDArray[np.intp]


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
class QPLayout:
    """Index maps of the CEC QP: variable blocks, row blocks and triplet slices."""

    U: IndexArray  # (T, 2) variable index of u_i
    X: IndexArray  # (T, 3) variable index of x_{i+1}
    S: IndexArray  # (T, n_obs) obstacle slacks
    D: IndexArray  # (T, 3) dynamics rows
    UB: IndexArray  # (T, 2) control-bound rows
    O: IndexArray  # (T, n_obs) obstacle rows
    MB: IndexArray  # (T, 2) map-bound rows, l <= p_{i+1} <= u
    SP: IndexArray  # (T, n_obs) slack-sign rows, s >= 0
    OB: IndexArray  # (T, n_obs) base-margin obstacle rows (heading_room_gradient), else (T, 0)
    n: int
    m: int
    var_shift: IndexArray  # z index of the same entity one stage later (last repeated)


def qp_layout(horizon: int, n_obs: int, base_rows: bool = False) -> QPLayout:
    """Variables ``z = (u, x_1..x_T, s)`` and rows (dynamics, control bounds, obstacles,
    map bounds, slack signs and, with ``base_rows``, the base-margin obstacle rows), each
    block numbered stage by stage."""

    def blocks(*widths: int) -> tuple[list[IndexArray], int]:
        out, start = [], 0
        for width in widths:
            out.append(np.arange(start, start + horizon * width).reshape(horizon, width))
            start += horizon * width
        return out, start

    (U, X, S), n = blocks(2, 3, n_obs)
    (D, UB, O, MB, SP, OB), m = blocks(3, 2, n_obs, 2, n_obs, n_obs if base_rows else 0)
    return QPLayout(U, X, S, D, UB, O, MB, SP, OB, n, m, stage_shift_index(n, [U, X, S]))


@dataclass
class Triplets:
    """Triplets of one matrix, appended block by block; each block's slice by name."""

    rows: list[IndexArray] = field(default_factory=list)
    cols: list[IndexArray] = field(default_factory=list)
    values: list[FloatArray] = field(default_factory=list)
    slices: dict[str, slice] = field(default_factory=dict)
    size: int = 0

    def add(self, name: str, rows: Any, cols: Any, value: Any) -> None:
        rows, cols = np.broadcast_arrays(rows, cols)
        self.rows.append(rows.ravel())
        self.cols.append(cols.ravel())
        self.values.append(np.broadcast_to(np.asarray(value, dtype=float), rows.shape).ravel())
        self.slices[name] = slice(self.size, self.size + rows.size)
        self.size += rows.size

    def arrays(self) -> tuple[IndexArray, IndexArray, FloatArray]:
        return np.concatenate(self.rows), np.concatenate(self.cols), np.concatenate(self.values)


def constraint_triplets(problem: CECProblem, lay: QPLayout) -> Triplets:
    """A's pattern: ``x_{i+1} - A_i x_i - B_i u_i`` (A_0 x_0 goes to the right-hand side),
    the control bounds, ``n' p_{i+1} + s``, the map bounds and ``s >= 0``."""
    a_rows, a_cols = np.nonzero(problem.jacobians.A_nonzero)
    b_rows, b_cols = np.nonzero(problem.jacobians.B_nonzero)
    A = Triplets()
    A.add("dyn_self", lay.D, lay.X, 1.0)
    A.add("dyn_A", lay.D[1:, a_rows], lay.X[:-1, a_cols], 0.0)
    A.add("dyn_B", lay.D[:, b_rows], lay.U[:, b_cols], 0.0)
    A.add("u_bounds", lay.UB, lay.U, 1.0)
    # with heading_room_gradient an obstacle row also holds th_{i+1}'s coefficient
    width = obstacle_row_width(problem)
    A.add("obs_p", lay.O[:, :, None], lay.X[:, None, :width], 0.0)
    A.add("obs_s", lay.O, lay.S, 1.0)
    A.add("map_bounds", lay.MB, lay.X[:, :2], 1.0)
    A.add("slack_pos", lay.SP, lay.S, 1.0)
    # the base-margin rows share their obstacle's slack (none without the gradient)
    A.add("obs_base_p", lay.OB[:, :, None], lay.X[:, None, :2], 0.0)
    A.add("obs_base_s", lay.OB, lay.S[:, : lay.OB.shape[1]], 1.0)
    return A


def obstacle_row_width(problem: CECProblem) -> int:
    """The state entries of x_{i+1} in an obstacle row: p, and th with the gradient."""
    return 3 if problem.linearised_heading_room else 2


def cost_triplets(problem: CECProblem, lay: QPLayout) -> Triplets:
    """P's upper triangle: 2 x the Gauss-Newton weights (OSQP's 1/2 z'Pz convention) of
    the controls, the positions and (filled each step) the heading."""
    R2 = 2.0 * problem.weights.R
    Q2 = 2.0 * problem.weights.Q
    P = Triplets()
    upper = np.array([[0, 0, 1], [0, 1, 1]])  # (row, col) of a 2x2 block's upper triangle
    P.add(
        "controls",
        lay.U[:, upper[0]],
        lay.U[:, upper[1]],
        problem.discounts[:, None] * R2[upper[0], upper[1]],
    )
    P.add(
        "positions",
        lay.X[:, upper[0]],
        lay.X[:, upper[1]],
        problem.state_weights[:, None] * Q2[upper[0], upper[1]],
    )
    P.add("heading", lay.X[:, 2], lay.X[:, 2], 0.0)
    return P


def row_bounds(problem: CECProblem, lay: QPLayout) -> tuple[FloatArray, FloatArray]:
    """l and u of every row; the dynamics, obstacle and map rows are rewritten each step."""
    lower = np.full(lay.m, -np.inf)
    upper = np.full(lay.m, np.inf)
    lower[lay.UB] = problem.u_lower
    upper[lay.UB] = problem.u_upper
    # Map rows: both sides finite; the numbers, cec.map_bounds at the measured state,
    # are written at every step (until then they hold the plain map).
    lower[lay.MB] = np.asarray(problem.problem.map_min, dtype=float)
    upper[lay.MB] = np.asarray(problem.problem.map_max, dtype=float)
    lower[lay.SP] = 0.0
    if problem.settings.hard_obstacles:
        # capped slacks (CECProblem.slack_caps), written at every step; finite from the
        # start so that every backend is told these rows have an upper side
        upper[lay.SP] = problem.margins[:, None]
    lower[lay.O] = 0.0  # obstacle rows: l is written at every step, u stays +inf
    lower[lay.OB] = 0.0
    return lower, upper
