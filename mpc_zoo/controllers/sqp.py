"""CEC by successive linearisation: sparse QPs, as the real-time iteration or full SQP.

The optimal control problem is the one of :mod:`mpc_zoo.cec` (the NLP controller solves the
same one). At every control step it is linearised about a nominal trajectory, the previous
plan shifted by one step and rolled out from the measured state (the first step starts
from :func:`mpc_zoo.cec.feasible_guess`), which gives the QP in
``z = (u_0..u_{T-1}, x_1..x_T, s)``:

- dynamics ``x_{i+1} = f(xb_i, ub_i) + A_i (x_i - xb_i) + B_i (u_i - ub_i)`` with ``x_0`` the
  measured state and ``A_i, B_i`` from :func:`mpc_zoo.model.jacobians`;
- Gauss-Newton cost, weight ``c_i = gamma^i`` (plus ``terminal_weight * gamma^T`` on x_T):
  residuals ``sqrt(Q) (p_{i+1} - r_{t+i+1})``, ``sqrt(R) u_i`` and the heading residual
  ``sqrt(q) (1 - cos(theta - alpha))`` linearised at the nominal heading (derivative
  ``sqrt(q) sin(theta - alpha)``), so the angle term ``q (1 - cos)^2`` is exact at the
  nominal point with its exact gradient;
- control bounds ``u_min <= u_i <= u_max``;
- each obstacle constraint as the tangent half-space at the projection of the nominal
  predicted point onto the circle inflated by its margin
  (:func:`mpc_zoo.cec.obstacle_halfspace`), ``n' p_{i+1} + s_{ij} >= b_{ij}``, ``s >= 0``,
  charged ``gamma^i * slack_penalty * s_{ij}`` (the exact L1 penalty of the NLP), so every
  QP is feasible;
- hard map bounds ``lower <= p_{i+1} <= upper``, one row per axis and predicted position,
  with ``(lower, upper) = cec.map_bounds(problem, settings, x)`` at the measured state:
  the map shrunk by ``map_margin``, widened to contain the current position. ``v = 0``
  with the nominal's turn rates keeps every linearised p_{i+1} at the measured position
  (the nominal is rolled out from it), so the QP stays feasible when noise has pushed the
  robot out of the map (or inside the margin).

``mode="rti"`` solves one QP per control step and applies its first control (the real-time
iteration). ``mode="sqp"`` iterates, each QP linearised about the last iterate, with a
backtracking line search on the exact L1 merit function :func:`mpc_zoo.cec.objective`
(nothing for the map: its bounds are hard in every QP) until the step ``max |du|`` falls
below ``tol`` or the model's predicted decrease is negligible, or ``max_sqp_iter`` QPs
have been solved.

The linearisation itself is the shared one, :meth:`mpc_zoo.cec_problem.CECProblem.linearise`;
this module only translates its :class:`~mpc_zoo.cec_problem.LinearisedQP` into the
triplets of the QP. The sparsity pattern is fixed at construction (:class:`QPStructure`,
the Jacobians' pattern from :func:`mpc_zoo.cec_problem.jacobian_structure`); a step only
writes numbers into preallocated triplet arrays and hands them to the backend
(:mod:`mpc_zoo.controllers.qp_backends`), which gathers them into its own CSC data arrays.
With ``fill="auto"`` (the default) and the OSQP or Clarabel backend, one compiled C call
(:mod:`mpc_zoo.controllers.qp_fill`) does the linearisation, the fill and those gathers
in place, with numbers equal to the numpy path's bit for bit (checked when it is built);
the plans' rollouts run in it too.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mpc_zoo.cec import DEFAULT_PRESET, CECSettings
from mpc_zoo.cec_problem import CECProblem, LinearisedQP, Nominal
from mpc_zoo.controllers.base import ControllerError, Status, StepResult, stage_shift_index
from mpc_zoo.controllers.planning import PlanningController, StepTimes
from mpc_zoo.controllers.qp_backends import (
    QPBackend,
    QPData,
    QPResult,
    QPStructure,
    installed_backends,
    make_backend,
)
from mpc_zoo.controllers.qp_fill import CompiledFill, compiled_fill
from mpc_zoo.model import FloatArray, Problem
from mpc_zoo.validation import MAX_QP_ITERATIONS, MAX_SOLVER_ITERATIONS, integer, real

MODES: tuple[str, ...] = ("rti", "sqp")
FILLS: tuple[str, ...] = ("auto", "compiled", "numpy")
"""How the QP's numbers are written at each step: ``numpy`` (:class:`_QPFill`, then the
backend's own gathers), ``compiled`` (:mod:`mpc_zoo.controllers.qp_fill`: one C call
into the backend's arrays, the same numbers bit for bit; an error where it is not
available) or ``auto`` (compiled where available, else numpy)."""

# Default QP tolerances: loose enough for real time in RTI, tight in SQP so that the step
# norm can converge below ``tol``.
DEFAULT_QP_TOL: dict[tuple[str, str], float] = {
    ("rti", "osqp"): 1e-4,
    # 1e-7, not tighter: at 1e-8 and 1e-9 ADMM hit its iteration cap in 1-2 of 240 steps
    # of the seed-10 episode; SQP stops once the predicted decrease is below the QP's
    # accuracy (measured controls within ~1e-4 of IPOPT's).
    ("sqp", "osqp"): 1e-7,
}
DEFAULT_QP_TOL_OTHER: dict[str, float] = {"rti": 1e-7, "sqp": 1e-9}

ARMIJO = 1e-4
MIN_STEP = 2.0**-12

IndexArray = NDArray[np.intp]


@dataclass(frozen=True)
class _Layout:
    """Index maps of the QP: variable blocks, row blocks and triplet slices."""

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


def _layout(horizon: int, n_obs: int, base_rows: bool = False) -> _Layout:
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
    return _Layout(U, X, S, D, UB, O, MB, SP, OB, n, m, stage_shift_index(n, [U, X, S]))


@dataclass
class _Triplets:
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


def _constraint_triplets(problem: CECProblem, lay: _Layout) -> _Triplets:
    """A's pattern: ``x_{i+1} - A_i x_i - B_i u_i`` (A_0 x_0 goes to the right-hand side),
    the control bounds, ``n' p_{i+1} + s``, the map bounds and ``s >= 0``."""
    a_rows, a_cols = np.nonzero(problem.jacobians.A_nonzero)
    b_rows, b_cols = np.nonzero(problem.jacobians.B_nonzero)
    A = _Triplets()
    A.add("dyn_self", lay.D, lay.X, 1.0)
    A.add("dyn_A", lay.D[1:, a_rows], lay.X[:-1, a_cols], 0.0)
    A.add("dyn_B", lay.D[:, b_rows], lay.U[:, b_cols], 0.0)
    A.add("u_bounds", lay.UB, lay.U, 1.0)
    # with heading_room_gradient an obstacle row also holds th_{i+1}'s coefficient
    width = _obstacle_row_width(problem)
    A.add("obs_p", lay.O[:, :, None], lay.X[:, None, :width], 0.0)
    A.add("obs_s", lay.O, lay.S, 1.0)
    A.add("map_bounds", lay.MB, lay.X[:, :2], 1.0)
    A.add("slack_pos", lay.SP, lay.S, 1.0)
    # the base-margin rows share their obstacle's slack (none without the gradient)
    A.add("obs_base_p", lay.OB[:, :, None], lay.X[:, None, :2], 0.0)
    A.add("obs_base_s", lay.OB, lay.S[:, : lay.OB.shape[1]], 1.0)
    return A


def _obstacle_row_width(problem: CECProblem) -> int:
    """The state entries of x_{i+1} in an obstacle row: p, and th with the gradient."""
    return 3 if problem.linearised_heading_room else 2


def _cost_triplets(problem: CECProblem, lay: _Layout) -> _Triplets:
    """P's upper triangle: 2 x the Gauss-Newton weights (OSQP's 1/2 z'Pz convention) of
    the controls, the positions and (filled each step) the heading."""
    R2 = 2.0 * problem.weights.R
    Q2 = 2.0 * problem.weights.Q
    P = _Triplets()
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


def _row_bounds(problem: CECProblem, lay: _Layout) -> tuple[FloatArray, FloatArray]:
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


class _QPFill:
    """The QP's value arrays and their translation from a :class:`LinearisedQP`."""

    def __init__(self, problem: CECProblem) -> None:
        T, n_obs = problem.horizon, problem.n_obstacles
        lay = _layout(T, n_obs, base_rows=problem.linearised_heading_room)
        A = _constraint_triplets(problem, lay)
        P = _cost_triplets(problem, lay)
        A_rows, A_cols, self.A_vals = A.arrays()
        P_rows, P_cols, self.P_vals = P.arrays()
        lower, upper = _row_bounds(problem, lay)
        # l and u side by side in one buffer (a compiled fill's gathers read both).
        self.lu = np.concatenate([lower, upper])
        self.l, self.u = self.lu[: lay.m], self.lu[lay.m :]
        self.slices = {**A.slices, **P.slices}
        equality = np.zeros(lay.m, dtype=bool)
        equality[lay.D.ravel()] = True
        self.q = np.zeros(lay.n)
        self.q[lay.S] = problem.slack_weights[:, None]
        self.structure = QPStructure(
            n=lay.n,
            m=lay.m,
            P_rows=P_rows,
            P_cols=P_cols,
            A_rows=A_rows,
            A_cols=A_cols,
            equality=equality,
            lower_finite=np.isfinite(self.l),
            upper_finite=np.isfinite(self.u),
        )
        self.layout = lay
        self.horizon, self.n_obs = T, n_obs
        self.sqrt_q = problem.sqrt_q
        self.two_state_weights = 2.0 * problem.state_weights
        a_rows, a_cols = np.nonzero(problem.jacobians.A_nonzero)
        b_rows, b_cols = np.nonzero(problem.jacobians.B_nonzero)
        self._a_take = (slice(1, None), a_rows, a_cols)
        self._b_take = (slice(None), b_rows, b_cols)
        self._A_dyn, self._B_dyn = A.slices["dyn_A"], A.slices["dyn_B"]
        self._A_obs, self._P_theta = A.slices["obs_p"], P.slices["heading"]
        self._dyn_flat = lay.D.ravel()
        self._dyn_first = lay.D[0]
        self._obs_flat = lay.O.ravel()
        self._slack_flat = lay.SP.ravel()
        self._first_speed_row = int(lay.UB[0, 0])
        self._v_upper = float(problem.u_upper[0])
        self._pos_flat = lay.X[:, :2].ravel()
        self._theta_flat = lay.X[:, 2].copy()
        self._obs_width = _obstacle_row_width(problem)
        self._obs_rows = np.zeros((T, n_obs, self._obs_width))
        self._A_obs_base = A.slices["obs_base_p"]
        self._obs_base_flat = lay.OB.ravel()

    def fill(self, lin: LinearisedQP) -> QPData:
        """Write the linearised problem into the value arrays (views, not copies)."""
        # Dynamics rows x_{i+1} - A_i x_i - B_i u_i = offsets_i, with A_0 x_0 moved to the
        # right-hand side (x_0 is the measured state, not a variable).
        self.l[self._dyn_flat] = lin.offsets.ravel()
        self.l[self._dyn_first] += lin.A[0] @ lin.x0
        self.u[self._dyn_flat] = self.l[self._dyn_flat]
        self.A_vals[self._A_dyn] = lin.A[self._a_take].ravel()
        self.A_vals[self._A_dyn] *= -1.0
        self.A_vals[self._B_dyn] = lin.B[self._b_take].ravel()
        self.A_vals[self._B_dyn] *= -1.0
        self.l[self.layout.MB], self.u[self.layout.MB] = lin.map_lower, lin.map_upper
        if lin.heading_coefficients is None:
            self.A_vals[self._A_obs] = lin.normals.ravel()
        else:
            self._obs_rows[..., :2] = lin.normals
            self._obs_rows[..., 2] = lin.heading_coefficients
            self.A_vals[self._A_obs] = self._obs_rows.ravel()
        if lin.base_normals is not None and lin.base_bounds is not None:
            self.A_vals[self._A_obs_base] = lin.base_normals.ravel()
            self.l[self._obs_base_flat] = lin.base_bounds.ravel()
        self.l[self._obs_flat] = lin.bounds.ravel()
        if lin.slack_caps is not None:
            self.u[self._slack_flat] = lin.slack_caps.ravel()
            self.u[self._first_speed_row] = min(self._v_upper, lin.first_speed_limit)
        self.q[self._pos_flat] = lin.reference.position_linear.ravel()
        # The heading residual rho + jac (theta - theta_bar), squared and weighted.
        theta = lin.nominal.states[1:, 2]
        rho = self.sqrt_q * lin.heading_versine
        jac = self.sqrt_q * lin.heading_sine
        cw2 = self.two_state_weights
        self.P_vals[self._P_theta] = cw2 * jac * jac
        self.q[self._theta_flat] = cw2 * jac * (rho - jac * theta)
        return self.data()

    def data(self) -> QPData:
        return QPData(P_vals=self.P_vals, q=self.q, A_vals=self.A_vals, l=self.l, u=self.u)

    def objective(self, z: FloatArray) -> float:
        """``1/2 z'Pz + q'z`` with the current values."""
        s = self.structure
        quad = self.P_vals * z[s.P_rows] * z[s.P_cols]
        quad = np.where(s.P_rows == s.P_cols, quad, 2.0 * quad)
        return float(0.5 * quad.sum() + self.q @ z)

    def point(self, nominal: Nominal) -> FloatArray:
        """The nominal trajectory as a point of the QP, slacks at their least values."""
        lay = self.layout
        z = np.zeros(self.structure.n)
        z[lay.U] = nominal.controls
        z[lay.X] = nominal.states[1:]
        width = self._obs_width
        rows = self.A_vals[self._A_obs].reshape(self.horizon, self.n_obs, width)
        offsets = self.l[lay.O]
        z[lay.S] = np.maximum(
            0.0, offsets - np.einsum("toi,ti->to", rows, nominal.states[1:, :width])
        )
        if lay.OB.size:
            base = self.A_vals[self._A_obs_base].reshape(self.horizon, self.n_obs, 2)
            needed = self.l[lay.OB] - np.einsum("toi,ti->to", base, nominal.states[1:, :2])
            z[lay.S] = np.maximum(z[lay.S], needed)
        return z


@dataclass
class _Iterate:
    """Where the step's QP iterations stand."""

    nominal: Nominal
    merit: float = math.nan
    qp_solves: int = 0
    qp_iterations: int = 0
    accepted: int = 0
    outcome: str = ""
    statuses: list[str] = field(default_factory=list)
    last: QPResult | None = None
    failed: bool = False


class SQPController(PlanningController):
    """Successive-linearisation CEC on sparse QPs (RTI or full SQP)."""

    name = "sqp"

    def __init__(
        self,
        problem: Problem | None = None,
        preset: str | CECSettings = DEFAULT_PRESET,
        *,
        mode: str = "rti",
        backend: str = "osqp",
        tol: float = 1e-6,
        max_sqp_iter: int = 30,
        qp_tol: float | None = None,
        qp_max_iter: int | None = None,
        fill: str = "auto",
        **cec_overrides: Any,
    ) -> None:
        super().__init__(problem, preset, cec_overrides)
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        installed = installed_backends()
        if not isinstance(backend, str) or backend not in installed:
            raise ValueError(
                f"unknown or uninstalled QP backend {backend!r}; installed: {', '.join(installed)}"
            )
        tol = real(tol, "tol", 0.0, low_open=True)
        # The caps bound one step's time (mpc_zoo.validation); checked before the QP is built.
        max_sqp_iter = integer(max_sqp_iter, "max_sqp_iter", 1, MAX_SOLVER_ITERATIONS)
        if qp_tol is not None:
            qp_tol = real(qp_tol, "qp_tol", 0.0, low_open=True)
        if qp_max_iter is not None:
            qp_max_iter = integer(qp_max_iter, "qp_max_iter", 1, MAX_QP_ITERATIONS)
        if fill not in FILLS:
            raise ValueError(f"fill must be one of {FILLS}, got {fill!r}")
        self.fill = fill
        self.mode = mode
        self.backend_name = backend
        self.tol = tol
        self.max_sqp_iter = max_sqp_iter
        if qp_tol is None:
            qp_tol = DEFAULT_QP_TOL.get((mode, backend), DEFAULT_QP_TOL_OTHER[mode])
        self.qp_tol = float(qp_tol)
        self.qp_max_iter = qp_max_iter
        self._build()

    # -- construction ------------------------------------------------------------------
    def _build(self) -> None:
        start = time.perf_counter()
        self._qp = _QPFill(self.cec)
        self.structure = self._qp.structure
        self._layout = self._qp.layout
        self._backend: QPBackend = make_backend(
            self.backend_name, self.structure, tol=self.qp_tol, max_iter=self.qp_max_iter
        )
        # Solver set-up (OSQP's setup and factorisation, Clarabel's solver object) on a
        # representative instance, so that it is a one-off cost and not the first step's.
        x0 = self.problem.x0_array
        self._backend.prepare(
            self._qp.fill(self.cec.linearise(0, x0, self.cec.feasible_guess(0, x0)))
        )
        self._compiled = self._compiled_fill()
        self._u_lower, self._u_upper = self.problem.u_lower, self.problem.u_upper
        self._last_z: FloatArray | None = None
        self.setup_info = {
            "setup_time": time.perf_counter() - start,
            "n_variables": float(self.structure.n),
            "n_constraints": float(self.structure.m),
            "nnz_P": float(self.structure.nnz_P),
            "nnz_A": float(self.structure.nnz_A),
            "compiled_fill": float(self._compiled is not None),
        }

    def _compiled_fill(self) -> CompiledFill | None:
        """The compiled fill bound to the backend's arrays, per :data:`FILLS`."""
        if self.fill == "numpy":
            return None
        gathers = self._backend.bind()
        compiled = None if gathers is None else compiled_fill(self._qp, self.cec, gathers)
        if compiled is None and self.fill == "compiled":
            raise ControllerError(
                f"fill='compiled' is not available for backend {self.backend_name!r} here "
                "(it needs the osqp or clarabel backend, a C compiler, the obstacle rows "
                "of fixed margins or of the default preset, and numbers equal to the numpy "
                "fill's)"
            )
        return compiled

    def on_rebind(self) -> None:
        self._build()

    def rollout(self, x: FloatArray, controls: FloatArray) -> FloatArray:
        if self._compiled is not None:
            return self._compiled.rollout(x, controls)
        return self.cec.rollout(x, controls)

    def on_reset(self) -> None:
        super().on_reset()
        self._last_z = None
        # Cold start, so that an episode does not depend on the one before.
        self._backend.reset()

    # -- one QP ------------------------------------------------------------------------
    def _solve_about(self, t: int, x: FloatArray, nominal: Nominal, times: StepTimes) -> QPResult:
        """Fill the QP linearised about ``nominal`` and solve it."""
        if self._compiled is not None:
            with times.building():
                self._compiled.fill(t, x, nominal.states, nominal.controls)
            result = self._backend.solve_bound(self._qp.q)
        else:
            with times.building():
                data = self._qp.fill(self.cec.linearise(t, x, nominal))
            result = self._backend.solve(data)
        # The backend's own spans (perf_counter): converting the data, calling the solver.
        times.build += result.prep_time
        times.solve += result.solve_time
        if not math.isnan(result.reported_time):
            times.add_reported(result.reported_time)
        return result

    def _controls_of(self, z: FloatArray) -> FloatArray:
        # The QP meets the bounds to its tolerance only; the plan must lie inside U.
        # np.clip's numbers (max, then min) without its Python-level dispatch.
        return np.minimum(np.maximum(z[self._layout.U], self._u_lower), self._u_upper)

    def merit(self, t: int, x: FloatArray, controls: FloatArray) -> float:
        """The exact L1 merit, :func:`mpc_zoo.cec.objective`. The map bounds add nothing:
        they are hard bounds of every QP, so no QP step leaves them."""
        return self.cec.objective(t, x, controls)

    def solve_linearised(
        self, t: int, x: Any, nominal_states: Any, nominal_controls: Any
    ) -> StepResult:
        """Build and solve the QP linearised about the given nominal trajectory.

        ``nominal_states`` (T+1, 3) gives the linearisation points ``xb_0 .. xb_T``
        (``xb_0`` linearises the first step, ``xb_1 .. xb_T`` the cost, the heading
        residual and the obstacle half-spaces), ``nominal_controls`` (T, 2) ``ub_i``.
        ``x`` is the initial state. The result's ``plan_states`` are the QP's own
        (linearised) predictions, which keep to the hard map bounds
        :func:`mpc_zoo.cec.map_bounds` at ``x`` (to the QP's tolerance); a failed QP
        returns the nominal controls (FALLBACK).
        The controller's plan and warm start across steps are left untouched.
        """
        x, nominal = self.given_nominal(x, nominal_states, nominal_controls)
        times = StepTimes()
        res = self._solve_about(int(t), x, nominal, times)
        if not res.ok or res.x is None:
            return self.nominal_returned(
                nominal,
                f"QP failed ({res.status})",
                times,
                iterations=res.iterations,
                solver_status=res.status,
            )
        z = res.x
        plan = self._controls_of(z)
        return times.apply(
            StepResult(
                control=plan[0].copy(),
                status=Status.OK,
                iterations=res.iterations,
                plan_controls=plan,
                plan_states=np.vstack([x, z[self._layout.X]]),
                solver_status=res.status,
                info={
                    "qp_objective": self._qp.objective(z),
                    "max_slack": float(np.max(z[self._layout.S], initial=0.0)),
                },
            )
        )

    # -- one control step --------------------------------------------------------------
    def compute(self, t: int, x: FloatArray) -> StepResult:
        times = StepTimes()
        with times.building():
            start = self.nominal(t, x)
            if self._last_z is not None:
                # Primal only: a shifted dual start measured slower (OSQP took ~3x the
                # iterations of a primal-only warm start over an episode).
                self._backend.set_warm_start(self._last_z[self._layout.var_shift], None)
        it = _Iterate(nominal=start, outcome="max_sqp_iter" if self.mode == "sqp" else "rti")
        while it.qp_solves < self.max_sqp_iter:
            it.qp_solves += 1
            res = self._solve_about(t, x, it.nominal, times)
            it.qp_iterations += max(res.iterations, 0)
            it.statuses.append(res.status)
            if not res.ok or res.x is None:
                it.failed, it.outcome = True, "qp_failed"
                break
            it.last = res
            if self.mode == "rti":
                self._accept(x, it, self._controls_of(res.x))
                break
            if self._sqp_iteration(t, x, it, res):
                break
        if it.last is not None:
            self._last_z = it.last.x
        return self._step_result(t, x, start, it, times)

    def _accept(self, x: FloatArray, it: _Iterate, controls: FloatArray) -> None:
        it.nominal = Nominal(self.rollout(x, controls), controls, "given")
        it.accepted += 1

    def _sqp_iteration(self, t: int, x: FloatArray, it: _Iterate, res: QPResult) -> bool:
        """One full-SQP iteration after a solved QP: the convergence test, then a
        backtracking line search on the L1 merit. True when the iteration is over."""
        assert res.x is not None
        controls = it.nominal.controls
        new_controls = self._controls_of(res.x)
        if math.isnan(it.merit):
            it.merit = self.merit(t, x, controls)
        qp_value = self._qp.objective(res.x)
        predicted = self._qp.objective(self._qp.point(it.nominal)) - qp_value
        du = new_controls - controls
        step_norm = float(np.max(np.abs(du)))
        # Below the QP's own accuracy the predicted decrease is noise: the model cannot
        # improve the nominal any further, which is convergence to that accuracy.
        if step_norm <= self.tol or predicted <= self.qp_tol * (1.0 + abs(qp_value)):
            it.outcome = "converged"
            if step_norm > 0:
                self._accept(x, it, new_controls)
                it.merit = self.merit(t, x, new_controls)
            return True
        alpha = 1.0
        trial_merit = math.inf
        while alpha >= MIN_STEP:
            trial_merit = self.merit(t, x, controls + alpha * du)
            if trial_merit <= it.merit - ARMIJO * alpha * max(predicted, 0.0):
                break
            alpha *= 0.5
        if alpha < MIN_STEP:
            it.outcome = "line_search_stalled"
            return True
        self._accept(x, it, controls + alpha * du)
        it.merit = trial_merit
        self._backend.set_warm_start(res.x, res.y)
        if alpha * step_norm <= self.tol:
            it.outcome = "converged"
            return True
        return False

    def _step_result(
        self, t: int, x: FloatArray, start: Nominal, it: _Iterate, times: StepTimes
    ) -> StepResult:
        status_text = f"{self.backend_name}: {it.statuses[-1] if it.statuses else 'not solved'}"
        if self.mode == "sqp":
            status_text += f"; sqp: {it.outcome}"
        info: dict[str, float] = {
            "sqp_iterations": float(it.qp_solves),
            "accepted_steps": float(it.accepted),
        }
        if it.last is not None and it.last.x is not None:
            slacks = it.last.x[self._layout.S]
            if slacks.size:
                info["max_slack"] = max(float(slacks.max()), 0.0)
                info["first_stage_slack"] = max(float(slacks[0].max()), 0.0)
            else:
                info["max_slack"] = info["first_stage_slack"] = 0.0
        if it.failed and it.accepted == 0:
            return self.fall_back(
                t,
                x,
                "QP failed",
                times,
                iterations=it.qp_iterations,
                solver_status=status_text,
                info=info,
            )
        plan = it.nominal
        self.keep_plan(t, plan.states, plan.controls)
        if self.mode == "sqp":
            info["merit"] = (
                it.merit if not math.isnan(it.merit) else self.merit(t, x, plan.controls)
            )
        message = ""
        if it.failed:
            message = "a later SQP iteration's QP failed: last accepted iterate applied"
        return times.apply(
            StepResult(
                control=plan.controls[0].copy(),
                status=Status.FALLBACK if it.failed else Status.OK,
                iterations=it.qp_iterations,
                plan_states=plan.states,
                plan_controls=plan.controls.copy(),
                solver_status=status_text,
                message=message,
                info=info,
            )
        )
