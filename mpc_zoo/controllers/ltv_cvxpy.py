"""CEC as a linear time-varying MPC written in cvxpy (one convex QP per step).

The finite-horizon problem is the shared one of :mod:`mpc_zoo.cec`, convexified about a
nominal trajectory ``(xbar, ubar)``:

* dynamics: ``x_{i+1} = f(xbar_i, ubar_i) + A_i (x_i - xbar_i) + B_i (u_i - ubar_i)`` with
  the model's analytic Jacobians (:func:`mpc_zoo.model.jacobians`); the entries that do
  not vary with the nominal (:func:`mpc_zoo.cec_problem.jacobian_structure`) are
  constants of the QP;
* heading term: the Gauss-Newton model of the residual ``sqrt(q) (1 - cos(th - alpha))``,
  linearised about ``thbar`` and squared, so the QP stays convex;
* each obstacle: the half-space tangent to the margin-inflated circle at the projection of
  the nominal point (:func:`mpc_zoo.cec.obstacle_halfspaces`), softened by a slack with the
  exact-L1 weight ``gamma^i * slack_penalty``;
* map: hard bounds on the predicted positions ``p_1 .. p_T``, the values of
  :func:`mpc_zoo.cec.map_bounds` at the current state (the map shrunk by ``map_margin``,
  widened to contain the current position, so the QP stays feasible off the map).

The linearisation is the shared one (:meth:`mpc_zoo.cec_problem.CECProblem.linearise`,
about the nominal of :class:`~mpc_zoo.controllers.planning.PlanningController`: the
previous plan shifted by one step and rolled out from the measured state, or the
proportional-law guess); this module only maps its
:class:`~mpc_zoo.cec_problem.LinearisedQP` onto the cvxpy parameters.

The cvxpy problem is built once with Parameters and is DPP, so cvxpy compiles it at the
first solve and each later step only writes parameter values. Expressions are stacked over
the horizon: only the Jacobian entries that vary with the nominal become (T,) parameter
columns multiplied elementwise into the state columns, which keeps the compiled parameter
map small. All per-step data (state, affine offsets, Jacobian columns, weighted reference,
heading model, half-space normals and offsets, map bounds) live in one flat packed
Parameter.
The heading is recentred by a multiple of 2*pi before the QP is filled (dynamics and cost
are periodic in it), so the QP data stay small however far the robot has turned.

Re-solves after the first take cvxpy's route for a compiled DPP problem (``fast_path``,
:class:`_FastPath`; for OSQP the parameter map as one gather, :class:`_DirectOSQP`): the
solver gets the same numbers in the same calls as under ``problem.solve``, without its
per-call checks and full unpacking. ``fast_path=False`` keeps ``problem.solve``.

Timings: ``solve_time`` is the ``perf_counter`` span of the solve call, the solver's
own reported time is ``solver_reported_time``, ``info["cvxpy_overhead"]`` the difference
(parameter map, data hand-over, unpacking), ``info["cvxpy_compile"]`` cvxpy's compilation
time of that call. The first call compiles the problem: that compile is
``setup_info["setup_time"]`` and counts as that step's ``build_time``, not its solve.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass
from typing import Any, ClassVar

import cvxpy as cp
import numpy as np
from cvxpy.error import SolverError
from cvxpy.reductions.solvers import defines as cvxpy_solvers

from mpc_zoo.cec import DEFAULT_PRESET, CECSettings
from mpc_zoo.cec_problem import CECProblem, LinearisedQP, Nominal
from mpc_zoo.controllers import qp_fill
from mpc_zoo.controllers.base import Status, StepResult
from mpc_zoo.controllers.planning import PlanningController, StepTimes
from mpc_zoo.model import FloatArray, Problem
from mpc_zoo.validation import MAX_QP_ITERATIONS, integer

# Solvers cvxpy can hand this QP to but that are not meant for it: ECOS_BB is the
# branch-and-bound wrapper of ECOS for integer programs.
_EXCLUDED_SOLVERS = frozenset({"ECOS_BB"})

# Defaults per backend (user solver_options override them). OSQP: a fixed rho-adaptation
# interval, because OSQP 1.x's default (0) adapts rho on a timer, which makes iteration
# counts and solutions depend on machine load; eps 1e-4 without polishing tracks as well
# as cvxpy's eps 1e-5 with polishing on seed 10 (aligned error 20.25 both) and is faster
# (studies.bench_cvxpy --tricks).
_DEFAULT_SOLVER_OPTIONS: dict[str, dict[str, Any]] = {
    "OSQP": {"eps_abs": 1e-4, "eps_rel": 1e-4, "polishing": False, "adaptive_rho_interval": 25},
}

# Solvers whose cvxpy interface reuses the previous solution as a starting point.
_WARM_STARTABLE = frozenset({"OSQP", "SCS", "PIQP", "PROXQP", "DAQP", "HIGHS"})


def fitting_solvers() -> list[str]:
    """Installed cvxpy solvers that can solve this QP (QP solvers and SOC-capable conic
    solvers for continuous problems)."""
    fits = []
    for name in cvxpy_solvers.INSTALLED_SOLVERS:
        if name in _EXCLUDED_SOLVERS:
            continue
        if name in cvxpy_solvers.QP_SOLVERS:
            fits.append(name)
            continue
        conic = cvxpy_solvers.SOLVER_MAP_CONIC.get(name)
        if conic is not None and any(c.__name__ == "SOC" for c in conic.SUPPORTED_CONSTRAINTS):
            fits.append(name)
    return fits


def check_solver(solver: str) -> str:
    """The canonical (upper-case) cvxpy name of ``solver``; ValueError if it does not fit."""
    fits = fitting_solvers()
    name = solver.upper() if isinstance(solver, str) else None
    if name not in fits:
        raise ValueError(
            f"solver {solver!r} is not an installed cvxpy solver that fits this QP; "
            f"installed solvers that fit: {', '.join(fits)} "
            f"(all installed: {', '.join(cp.installed_solvers())})"
        )
    return name


class _ParameterPack:
    """All per-step data of the QP in one flat cvxpy Parameter, with named views.

    Assigning ``Parameter.value`` costs cvxpy a validation pass (~20 us) per parameter, so
    one parameter instead of a dozen saves a noticeable share of a ~2 ms step. The numpy
    ``buffers`` are views into one array; :meth:`commit` hands it to cvxpy. Slices and
    reshapes of a parameter are parameter-affine, so the problem stays DPP.
    """

    def __init__(self, layout: dict[str, tuple[int, ...]], name: str = "step_data") -> None:
        sizes = {key: int(np.prod(shape)) for key, shape in layout.items()}
        self.size = sum(sizes.values())
        self.parameter = cp.Parameter(self.size, name=name)
        self._data = np.zeros(self.size)
        self.buffers: dict[str, FloatArray] = {}
        self.expressions: dict[str, cp.Expression] = {}
        start = 0
        for key, shape in layout.items():
            stop = start + sizes[key]
            # C order on both sides, so buffer view and cvxpy expression agree entry by entry.
            self.buffers[key] = self._data[start:stop].reshape(shape)
            piece = self.parameter[start:stop]
            self.expressions[key] = piece if len(shape) == 1 else cp.reshape(piece, shape, "C")
            start = stop

    def commit(self) -> None:
        # cvxpy keeps the array it was given as the value (checked: the same object),
        # so the buffers' in-place writes are the value already; the setter's
        # validation pass runs only when that does not hold.
        if self.parameter.value is not self._data:
            self.parameter.value = self._data


def _parameter_layout(
    problem: CECProblem, a_entries: list[tuple[int, int]], b_entries: list[tuple[int, int]]
) -> dict[str, tuple[int, ...]]:
    """The named blocks of the one packed parameter."""
    T, n_obs = problem.horizon, problem.n_obstacles
    layout: dict[str, tuple[int, ...]] = {
        "x0": (3,),
        "offsets": (T, 3),
        "ref_weighted": (T, 2),
        "heading_gain": (T,),
        "heading_offset": (T,),
        **{f"A{r}{c}": (T,) for r, c in a_entries},
        **{f"B{r}{c}": (T,) for r, c in b_entries},
        **{f"normal{j}": (T, 2) for j in range(n_obs)},
        "map_lower": (2,),
        "map_upper": (2,),
    }
    if n_obs:
        layout["bounds"] = (T, n_obs)
    if problem.linearised_heading_room:
        layout.update({f"heading{j}": (T,) for j in range(n_obs)})
        layout.update({f"base_normal{j}": (T, 2) for j in range(n_obs)})
        layout["base_bounds"] = (T, n_obs)
    if n_obs and problem.settings.hard_obstacles:
        layout["slack_caps"] = (T, n_obs)
        layout["first_speed_limit"] = (1,)
    return layout


def _entries(mask: Any) -> list[tuple[int, int]]:
    return [(int(r), int(c)) for r, c in np.argwhere(mask)]


@dataclass
class _CvxpyQP:
    """The DPP cvxpy problem of the linearised CEC problem and the map from a
    :class:`LinearisedQP` onto its parameters."""

    problem: cp.Problem
    variables: dict[str, cp.Variable]
    pack: _ParameterPack
    a_entries: list[tuple[int, int]]
    b_entries: list[tuple[int, int]]
    heading_scale: FloatArray  # sqrt(w_i q): the heading residual's weight
    v_upper: float  # the speed bound, which caps the first-step speed limit

    @classmethod
    def build(cls, problem: CECProblem) -> _CvxpyQP:
        structure = problem.jacobians
        a_entries, b_entries = _entries(structure.A_varies), _entries(structure.B_varies)
        pack = _ParameterPack(_parameter_layout(problem, a_entries, b_entries))
        par = pack.expressions
        T, n_obs = problem.horizon, problem.n_obstacles
        # x_0 is a variable pinned to the state parameter: a Jacobian parameter times the
        # state parameter would be a parameter-parameter product, which DPP forbids.
        x_all = cp.Variable((T + 1, 3), name="x")  # x_0 .. x_T
        u = cp.Variable((T, 2), name="u")  # u_0 .. u_{T-1}
        variables = {"x": x_all, "u": u}
        constraints = [
            x_all[0, :] == par["x0"],
            *_dynamics(problem, par, x_all, u, a_entries, b_entries),
            *_bounds(problem, par, x_all, u),
        ]
        penalty: cp.Expression | float = 0.0
        if n_obs:
            slack = cp.Variable((T, n_obs), nonneg=True, name="obstacle_slack")
            variables["obstacle_slack"] = slack
            constraints += _obstacles(problem, par, x_all, slack)
            if "slack_caps" in par:
                constraints.append(slack <= par["slack_caps"])
                constraints.append(u[0, 0] <= par["first_speed_limit"][0])
            penalty = penalty + problem.slack_weights @ cp.sum(slack, axis=1)
        cost = _tracking_cost(problem, par, x_all, u) + penalty
        return cls(
            problem=cp.Problem(cp.Minimize(cost), constraints),
            variables=variables,
            pack=pack,
            a_entries=a_entries,
            b_entries=b_entries,
            heading_scale=np.sqrt(problem.state_weights) * problem.sqrt_q,
            v_upper=float(problem.u_upper[0]),
        )

    def fill(self, lin: LinearisedQP) -> None:
        """Write the linearised problem into the parameter and hand it to cvxpy."""
        buf = self.pack.buffers
        buf["x0"][:] = lin.x0
        buf["map_lower"][:], buf["map_upper"][:] = lin.map_lower, lin.map_upper
        # lin.offsets in einsum's summation order rather than its matmul's: the same numbers
        # to rounding, but ltv-osqp's closed loop moves by up to 1e-2 relative under a one-ulp
        # change of its data (measured on the golden seeds), and the golden record
        # (tests/golden) pins this order.
        xb, ub = lin.nominal.states[:-1], lin.nominal.controls
        buf["offsets"][:] = (
            lin.nominal_next
            - np.einsum("tij,tj->ti", lin.A, xb)
            - np.einsum("tij,tj->ti", lin.B, ub)
        )
        for r, c in self.a_entries:
            buf[f"A{r}{c}"][:] = lin.A[:, r, c]
        for r, c in self.b_entries:
            buf[f"B{r}{c}"][:] = lin.B[:, r, c]
        buf["ref_weighted"][:] = lin.reference.weighted_references
        # The heading residual sqrt(w q) (versine + sine (theta - theta_bar)) as gain * theta
        # + offset.
        theta_bar = lin.nominal.states[1:, 2]
        buf["heading_gain"][:] = self.heading_scale * lin.heading_sine
        buf["heading_offset"][:] = self.heading_scale * (
            lin.heading_versine - lin.heading_sine * theta_bar
        )
        if "bounds" in buf:
            buf["bounds"][:] = lin.bounds
            if "slack_caps" in buf and lin.slack_caps is not None:
                buf["slack_caps"][:] = lin.slack_caps
                # a finite number for the solver: no faster than the control bound allows
                buf["first_speed_limit"][0] = min(lin.first_speed_limit, self.v_upper)
            for j in range(lin.normals.shape[1]):
                buf[f"normal{j}"][:] = lin.normals[:, j]
                if lin.heading_coefficients is not None:
                    buf[f"heading{j}"][:] = lin.heading_coefficients[:, j]
                if lin.base_normals is not None:
                    buf[f"base_normal{j}"][:] = lin.base_normals[:, j]
            if lin.base_bounds is not None:
                buf["base_bounds"][:] = lin.base_bounds
        self.pack.commit()


def _dynamics(
    problem: CECProblem,
    par: dict[str, cp.Expression],
    x_all: cp.Variable,
    u: cp.Variable,
    a_entries: list[tuple[int, int]],
    b_entries: list[tuple[int, int]],
) -> list[cp.Constraint]:
    """``x_{i+1} = offsets_i + A_i x_i + B_i u_i`` row by row over the horizon: the varying
    Jacobian entries are (T,) parameter columns, the constant ones numbers."""
    A_constant, B_constant = problem.jacobians.A_constant, problem.jacobians.B_constant
    x_pred, x_prev = x_all[1:, :], x_all[:-1, :]
    rows = []
    for r in range(3):
        rhs: cp.Expression = par["offsets"][:, r]
        for c in range(3):
            if (r, c) in a_entries:
                rhs = rhs + cp.multiply(par[f"A{r}{c}"], x_prev[:, c])
            elif A_constant[r, c] != 0.0:
                rhs = rhs + A_constant[r, c] * x_prev[:, c]
        for c in range(2):
            if (r, c) in b_entries:
                rhs = rhs + cp.multiply(par[f"B{r}{c}"], u[:, c])
            elif B_constant[r, c] != 0.0:
                rhs = rhs + B_constant[r, c] * u[:, c]
        rows.append(x_pred[:, r] == rhs)
    return rows


def _bounds(
    problem: CECProblem, par: dict[str, cp.Expression], x_all: cp.Variable, u: cp.Variable
) -> list[cp.Constraint]:
    """The control bounds, and the hard map bounds on p_1 .. p_T: two (2,) parameters
    broadcast over the horizon."""
    T = problem.horizon
    x_pred = x_all[1:, :]
    return [
        u >= np.tile(problem.u_lower, (T, 1)),
        u <= np.tile(problem.u_upper, (T, 1)),
        x_pred[:, :2] >= par["map_lower"],
        x_pred[:, :2] <= par["map_upper"],
    ]


def _obstacles(
    problem: CECProblem, par: dict[str, cp.Expression], x_all: cp.Variable, slack: cp.Variable
) -> list[cp.Constraint]:
    """``n_ij' p_{i+1} + s_ij >= b_ij``, one stacked constraint per obstacle (plus
    ``h_ij th_{i+1}`` on the left with ``heading_room_gradient``)."""
    x_pred = x_all[1:, :]
    rows = []
    for j in range(problem.n_obstacles):
        lhs = cp.sum(cp.multiply(par[f"normal{j}"], x_pred[:, :2]), axis=1) + slack[:, j]
        if f"heading{j}" in par:
            lhs = lhs + cp.multiply(par[f"heading{j}"], x_pred[:, 2])
        rows.append(lhs >= par["bounds"][:, j])
        if f"base_normal{j}" in par:  # the base margin's row, sharing the slack
            base = cp.sum(cp.multiply(par[f"base_normal{j}"], x_pred[:, :2]), axis=1)
            rows.append(base + slack[:, j] >= par["base_bounds"][:, j])
    return rows


def _tracking_cost(
    problem: CECProblem, par: dict[str, cp.Expression], x_all: cp.Variable, u: cp.Variable
) -> cp.Expression:
    """The Gauss-Newton cost as sums of squares: position residuals ``sqrt(w_i) p' L``
    against their weighted references (``Q = L L'``), the heading residual model and the
    control residuals ``sqrt(gamma^i) u' L_R``."""
    x_pred = x_all[1:, :]
    sqrt_state = np.diag(np.sqrt(problem.state_weights))
    sqrt_control = np.diag(np.sqrt(problem.discounts))
    return (
        cp.sum_squares(sqrt_state @ x_pred[:, :2] @ problem.Q_factor - par["ref_weighted"])
        + cp.sum_squares(cp.multiply(par["heading_gain"], x_pred[:, 2]) + par["heading_offset"])
        + cp.sum_squares(sqrt_control @ u @ problem.R_factor)
    )


@dataclass
class _SolveOutcome:
    """What one ``problem.solve`` gave."""

    status: str
    message: str
    iterations: int
    info: dict[str, float]
    states: FloatArray | None = None
    """The solution's x_0 .. x_T (recentred heading), None without one."""
    controls: FloatArray | None = None
    plan: Nominal | None = None
    """The QP's plan (its predicted states, its controls inside U) when it solved."""


class LTVController(PlanningController):
    """Receding-horizon CEC as a DPP-compiled cvxpy QP, linearised about the shifted plan.

    Parameters
    ----------
    problem:
        The tracking problem (default: the course's).
    preset, **cec_overrides:
        The shared CEC settings (:func:`mpc_zoo.cec.resolve_settings`).
    solver:
        Any installed cvxpy solver that fits (``fitting_solvers()``), case-insensitive.
    solver_options:
        Keyword options passed to the solver through ``problem.solve``.
    canon_backend:
        cvxpy's canonicalisation backend ("COO", "CPP", "SCIPY", or ``None`` for cvxpy's
        choice); it only affects the one-off compile. "COO" compiled this QP fastest
        (median 48 ms against 67 ms for cvxpy's default on a loaded 2-core machine).
    fast_path:
        After the first solve (``problem.solve``, which compiles), re-solve through the
        compiled problem (:class:`_FastPath`): the same solver calls on the same data,
        without ``problem.solve``'s per-call checks and its full unpacking. False keeps
        ``problem.solve`` at every step (the benchmark's comparison row).
    """

    name: ClassVar[str] = "ltv"

    def __init__(
        self,
        problem: Problem | None = None,
        preset: str | CECSettings = DEFAULT_PRESET,
        solver: str = "OSQP",
        solver_options: dict[str, Any] | None = None,
        canon_backend: str | None = "COO",
        fast_path: bool = True,
        **cec_overrides: Any,
    ) -> None:
        super().__init__(problem, preset, cec_overrides)
        if not isinstance(fast_path, bool):
            raise ValueError(f"fast_path must be True or False, got {fast_path!r}")
        self.fast_path = fast_path
        self.solver = check_solver(solver)
        if solver_options is not None and not isinstance(solver_options, dict):
            raise ValueError(f"solver_options must be a dict or None, got {solver_options!r}")
        # The solvers' iteration caps (OSQP's max_iter, SCS's and ECOS' max_iters) bound one
        # step's time: held to the QP controllers' bound (mpc_zoo.validation).
        for key in ("max_iter", "max_iters"):
            if solver_options is not None and key in solver_options:
                integer(solver_options[key], f"solver_options[{key!r}]", 1, MAX_QP_ITERATIONS)
        self.solver_options: dict[str, Any] = {
            **_DEFAULT_SOLVER_OPTIONS.get(self.solver, {}),
            **(solver_options or {}),
        }
        if canon_backend is not None and canon_backend not in ("SCIPY", "CPP", "COO", "NUMPY"):
            raise ValueError(
                f"canon_backend must be None, 'SCIPY', 'CPP', 'COO' or 'NUMPY', "
                f"got {canon_backend!r}"
            )
        self.canon_backend = canon_backend
        self._build()

    # -- construction --------------------------------------------------------------------
    def _build(self) -> None:
        start = time.perf_counter()
        self._qp = _CvxpyQP.build(self.cec)
        self.cvx_problem = self._qp.problem
        self._vars = self._qp.variables
        self._pack = self._qp.pack
        self._compiled = False
        self._fast: _FastPath | None = None
        self._rollout = qp_fill.compiled_rollout(self.cec)
        self.setup_info = {"construct_time": time.perf_counter() - start}

    def rollout(self, x: FloatArray, controls: FloatArray) -> FloatArray:
        if self._rollout is not None:
            return self._rollout(x, controls)
        return self.cec.rollout(x, controls)

    def on_rebind(self) -> None:
        # Input bounds, weights, margins, dt and the obstacle count are constants of the QP.
        self._build()

    # -- one step ------------------------------------------------------------------------
    def compute(self, t: int, x: FloatArray) -> StepResult:
        times = StepTimes()
        with times.building():
            nominal = self.nominal(t, x)
        outcome = self._solve_about(t, x, nominal, times)
        outcome.info["nominal_from_plan"] = float(nominal.source == "shifted-plan")
        if outcome.plan is None:
            return self.fall_back(
                t,
                x,
                outcome.message or f"solver status {outcome.status!r}",
                times,
                iterations=outcome.iterations,
                solver_status=outcome.status,
                info=outcome.info,
            )
        self.keep_plan(t, outcome.plan.states, outcome.plan.controls)
        return self._solved(outcome, outcome.plan, times)

    def solve_linearised(
        self,
        t: int,
        x: FloatArray,
        nominal_states: FloatArray,
        nominal_controls: FloatArray,
    ) -> StepResult:
        """Solve the QP linearised about ``(nominal_states (T+1,3), nominal_controls (T,2))``
        from state ``x``. A non-optimal status (or a solver error) returns the nominal
        controls (FALLBACK). The controller's plan is left untouched."""
        x, nominal = self.given_nominal(x, nominal_states, nominal_controls)
        times = StepTimes()
        outcome = self._solve_about(int(t), x, nominal, times)
        if outcome.plan is None:
            reason = outcome.message or f"solver status {outcome.status!r}"
            return self.nominal_returned(
                nominal, reason, times, iterations=outcome.iterations, solver_status=outcome.status
            )
        return self._solved(outcome, outcome.plan, times)

    def _solved(self, outcome: _SolveOutcome, plan: Nominal, times: StepTimes) -> StepResult:
        return times.apply(
            StepResult(
                control=plan.controls[0].copy(),
                status=Status.OK,
                iterations=outcome.iterations,
                plan_states=plan.states,
                plan_controls=plan.controls,
                solver_status=outcome.status,
                message=outcome.message,
                info=outcome.info,
            )
        )

    def _solve_about(
        self, t: int, x: FloatArray, nominal: Nominal, times: StepTimes
    ) -> _SolveOutcome:
        """Fill the QP linearised about ``nominal`` and solve it; the outcome's plan is
        None unless the solver reached an optimal, finite solution."""
        with times.building():
            # Dynamics and cost are 2*pi-periodic in the heading, which grows without bound
            # over an episode: solving with the heading recentred near zero keeps the QP
            # data small.
            turns = 2.0 * np.pi * np.round(x[2] / (2.0 * np.pi))
            shift = np.array([0.0, 0.0, turns])
            centred = Nominal(nominal.states - shift, nominal.controls, nominal.source)
            self._qp.fill(self.cec.linearise(t, x - shift, centred))
        outcome = self._solve(times)
        X_all, U = outcome.states, outcome.controls
        if (
            outcome.status == cp.OPTIMAL
            and X_all is not None
            and U is not None
            and np.all(np.isfinite(X_all))
            and np.all(np.isfinite(U))
        ):
            outcome.plan = Nominal(
                np.vstack([x, X_all[1:] + shift]),
                np.clip(U, self.problem.u_lower, self.problem.u_upper),
                "given",
            )
        return outcome

    def _solve(self, times: StepTimes) -> _SolveOutcome:
        """One solve on the filled parameters, timed: through the fast path once it is
        set up, else ``problem.solve`` (the first call's compile counts as building, the
        rest of the call as solving)."""
        if self._fast is not None:
            return self._solve_fast(self._fast, times)
        first_solve = not self._compiled
        solve_kwargs: dict[str, Any] = {
            "solver": self.solver,
            "warm_start": self.solver in _WARM_STARTABLE,
            **self.solver_options,
        }
        if self.canon_backend is not None:
            solve_kwargs["canon_backend"] = self.canon_backend
        message = ""
        start = time.perf_counter()
        try:
            with warnings.catch_warnings():
                # cvxpy warns on inaccurate solutions; the status is handled below instead.
                warnings.simplefilter("ignore", UserWarning)
                self.cvx_problem.solve(**solve_kwargs)
            status = str(self.cvx_problem.status)
        except SolverError as exc:
            status = "solver_error"
            message = f"SolverError: {exc}"
        wall = time.perf_counter() - start
        self._compiled = True
        # cvxpy's own clock may differ from perf_counter: never more than the call.
        compile_time = min(float(self.cvx_problem.compilation_time or 0.0), wall)
        if first_solve:
            self.setup_info["setup_time"] = compile_time
            times.build += compile_time
            times.solve += wall - compile_time
            if self.fast_path:
                self._fast = _FastPath.attach(self.cvx_problem, self._vars, solve_kwargs)
                if self._fast is not None and status == cp.OPTIMAL:
                    self._fast.direct = _DirectOSQP.attach(self._fast, self.solver_options)
        else:
            times.solve += wall
        stats = self.cvx_problem.solver_stats
        reported = stats.solve_time if stats is not None else None
        iterations = int(stats.num_iters) if stats is not None and stats.num_iters else -1
        outcome = _outcome(status, message, iterations, wall, compile_time, reported, times)
        outcome.states, outcome.controls = self._vars["x"].value, self._vars["u"].value
        return outcome

    def _solve_fast(self, fast: _FastPath, times: StepTimes) -> _SolveOutcome:
        start = time.perf_counter()
        message = ""
        try:
            states, controls, status, iterations, reported = fast.solve(self.solver_options)
        except SolverError as exc:
            states = controls = None
            status, iterations, reported = "solver_error", -1, None
            message = f"SolverError: {exc}"
        wall = time.perf_counter() - start
        times.solve += wall
        outcome = _outcome(status, message, iterations, wall, 0.0, reported, times)
        outcome.states, outcome.controls = states, controls
        return outcome


def _outcome(
    status: str,
    message: str,
    iterations: int,
    wall: float,
    compile_time: float,
    reported: float | None,
    times: StepTimes,
) -> _SolveOutcome:
    # cvxpy's overhead (parameter map, hand-over, unpacking): known only when the solver
    # reports its own time.
    info = {"cvxpy_compile": compile_time, "solve_wall": wall, "cvxpy_overhead": math.nan}
    if reported is not None and math.isfinite(reported):
        times.add_reported(float(reported))
        info["cvxpy_overhead"] = max(0.0, wall - float(reported))
    return _SolveOutcome(status, message, iterations, info)


class _FastPath:
    """cvxpy's documented route for re-solving a compiled DPP problem, step by step.

    ``problem.solve`` on a problem it has compiled already does: update the parameters of
    the reductions, apply the cached parameter-to-data map (``ParamConicProg``: the
    solver's ``apply`` calls ``apply_parameters``), hand the data to the solver
    (``SolvingChain.solve_via_data``, which warm-starts from the solver it cached), invert
    the whole reduction chain and write every variable's value and the objective's.
    This does the same first three with the same objects, so the solver receives the same
    numbers in the same calls, and then inverts only the solver's reduction and reads the
    two variables the controller needs out of the stacked solution vector
    (``ParamConicProg.split_solution``'s columns), skipping the rest of the unpacking and
    ``problem.solve``'s per-call checks (parameter values, cache keys, DPP).
    """

    def __init__(
        self,
        problem: cp.Problem,
        chain: Any,
        param_prog: Any,
        columns: dict[str, tuple[int, tuple[int, ...]]],
        warm_start: bool,
    ) -> None:
        self.problem = problem
        self.chain = chain
        self.param_prog = param_prog
        self.columns = columns
        self.warm_start = warm_start

    @classmethod
    def attach(
        cls, problem: cp.Problem, variables: dict[str, cp.Variable], solve_kwargs: dict[str, Any]
    ) -> _FastPath | None:
        """The fast path of a problem ``problem.solve(**solve_kwargs)`` has compiled (None
        when cvxpy has no cached parameter map for it or reduced one of the variables)."""
        solver = solve_kwargs["solver"]
        warm_start = bool(solve_kwargs["warm_start"])
        canon_backend = solve_kwargs.get("canon_backend")
        data, chain, _ = problem.get_problem_data(solver, canon_backend=canon_backend)
        param_prog = data.get(cp.settings.PARAM_PROB) if isinstance(data, dict) else None
        if param_prog is None:
            return None
        columns = {}
        for key in ("x", "u"):
            var = variables[key]
            col = param_prog.var_id_to_col.get(var.id)
            if col is None:
                return None
            columns[key] = (int(col), var.shape)
        return cls(problem, chain, param_prog, columns, warm_start)

    direct: _DirectOSQP | None = None
    """For cvxpy's OSQP interface: the parameter map applied by a fixed gather
    (:class:`_DirectOSQP`), set by the controller after the first solve."""

    def solve(
        self, solver_options: dict[str, Any]
    ) -> tuple[FloatArray | None, FloatArray | None, str, int, float | None]:
        """Solve with the parameters' current values and these solver options (a copy
        is handed over, as ``problem.solve`` hands its keyword arguments): the states and
        controls (None without a solution), cvxpy's status, the iterations and the
        solver's own time."""
        chain = self.chain
        for reduction in chain.reductions:
            reduction.update_parameters(self.problem)
        if self.direct is not None:
            status, iterations, reported, stacked = self.direct.solve(solver_options)
            return (*self.split(stacked), status, iterations, reported)
        data, solver_inverse = chain.solver.apply(self.param_prog)
        raw = chain.solve_via_data(self.problem, data, self.warm_start, False, dict(solver_options))
        solution = chain.solver.invert(raw, solver_inverse)
        status = str(solution.status)
        if status in cp.settings.ERROR:
            raise SolverError(f"Solver '{chain.solver.name()}' failed.")
        attr = solution.attr
        reported = attr.get(cp.settings.SOLVE_TIME)
        iterations = int(attr[cp.settings.NUM_ITERS]) if attr.get(cp.settings.NUM_ITERS) else -1
        # The stacked variable of the compiled program, keyed by its id (conic solvers) or
        # by the solver's VAR_ID (cvxpy's QP solvers).
        primal = solution.primal_vars or {}
        stacked = primal.get(self.param_prog.x.id, primal.get(chain.solver.VAR_ID))
        return (*self.split(stacked), status, iterations, reported)

    def split(self, stacked: Any) -> tuple[FloatArray | None, FloatArray | None]:
        """The states and controls out of the stacked solution vector (None, None
        without one): ``ParamConicProg.split_solution``'s columns and Fortran order."""
        if stacked is None:
            return None, None
        vector = np.asarray(stacked).ravel()
        values = []
        for col, shape in self.columns.values():
            size = int(np.prod(shape))
            values.append(np.reshape(vector[col : col + size], shape, order="F"))
        return values[0], values[1]


def _parameter_vector(param_prog: Any) -> FloatArray:
    """The compiled program's parameter vector (its last entry the constant 1), as
    ``ParamConicProg.apply_parameters`` forms it."""
    from cvxpy.cvxcore.python import canonInterface

    return np.asarray(
        canonInterface.get_parameter_vector(
            param_prog.total_param_size,
            param_prog.param_id_to_col,
            param_prog.param_id_to_size,
            lambda idx: np.array(param_prog.id_to_param[idx].value),
        )
    )


class _DirectOSQP:
    """cvxpy's OSQP re-solve with the parameter map applied as one fixed gather.

    cvxpy's ``apply`` multiplies the compiled (reduced) tensors by the parameter vector,
    wraps the values in sparse matrices, splits them into equality and inequality rows
    (negating the latter) and its OSQP interface stacks them again, takes P's upper
    triangle and compares every array with the last solve's: about 1 ms of scipy
    bookkeeping here, for a pattern that never changes. This does the same two products
    (``reduced_mat @ parameter_vector``, the same calls, so the same numbers) and then a
    gather with signs that it derived once by passing codes (1, 2, 3, ...) instead of
    values through cvxpy's own ``apply`` and the same stacking, so every entry lands where
    cvxpy puts it. The OSQP object is cvxpy's (from its solver cache) and is driven by the
    same calls in the same order as ``OSQP.solve_via_data`` on a warm start: update
    what changed, warm start from the last solution when it was optimal, the same
    settings, solve. :meth:`attach` checks the gathered arrays against cvxpy's own, bit for
    bit, and returns None (cvxpy's path stays) when they differ or the problem is not
    one it knows (another solver, parametric bounds or linear term).
    """

    def __init__(self, fast: _FastPath, maps: dict[str, tuple[Any, Any]], q: FloatArray) -> None:
        self.fast = fast
        self.maps = maps
        self.q = q
        solver, old_data, results = fast.problem._solver_cache["OSQP"]
        self.solver = solver
        self.results = results
        self.old = {
            "q": np.asarray(old_data["q"]),
            "l": np.asarray(old_data["l"]),
            "u": np.asarray(old_data["u"]),
            "P": np.asarray(old_data[cp.settings.P].data),
            "A": np.asarray(old_data["Ax"].data),
        }
        from cvxpy.reductions.solvers.qp_solvers.osqp_qpif import OSQP as CvxpyOSQP

        self.status_map = CvxpyOSQP.STATUS_MAP

    @classmethod
    def attach(cls, fast: _FastPath, solver_options: dict[str, Any]) -> _DirectOSQP | None:
        from cvxpy.reductions.solvers.qp_solvers.osqp_qpif import OSQP as CvxpyOSQP

        prog = fast.param_prog
        if (
            type(fast.chain.solver) is not CvxpyOSQP
            or "OSQP" not in fast.problem._solver_cache
            or getattr(prog, "lb_tensor", None) is not None
            or getattr(prog, "ub_tensor", None) is not None
            or prog.q[:, :-1].nnz != 0
            or prog.reduced_A.reduced_mat is None
            or prog.reduced_P.reduced_mat is None
        ):
            return None
        pvec = _parameter_vector(prog)
        if pvec[-1] != 1.0:
            return None
        actual = _osqp_arrays(fast)
        coded = _osqp_arrays(fast, coded=True)
        maps: dict[str, tuple[Any, Any]] = {}
        for key, values in coded.items():
            source = "P" if key in ("P", "P_triu") else "A"
            code = np.asarray(values)
            finite = np.isfinite(code)
            index = np.where(finite, np.abs(code) - 1, 0).astype(np.intp)
            sign = np.where(finite, np.sign(code), code)  # -inf rows stay -inf
            maps[key] = (source, (index, sign, finite))
        direct = cls(fast, maps, np.asarray(actual["q"]))
        gathered = direct.arrays(pvec)
        for key, want in actual.items():
            if not np.array_equal(np.asarray(want), gathered[key]):
                return None
        return direct

    def arrays(self, pvec: FloatArray) -> dict[str, FloatArray]:
        """OSQP's data for this parameter vector: P (all of it and its upper triangle),
        A, q, l, u."""
        prog = self.fast.param_prog
        values = {"A": prog.reduced_A.reduced_mat @ pvec, "P": prog.reduced_P.reduced_mat @ pvec}
        out = {"q": self.q}
        for key, (source, (index, sign, finite)) in self.maps.items():
            if key == "q":
                continue
            gathered = values[source][index] * sign
            out[key] = np.where(finite, gathered, sign) if not finite.all() else gathered
        return out

    def solve(self, solver_options: dict[str, Any]) -> tuple[str, int, float | None, Any]:
        """``OSQP.solve_via_data``'s warm branch and ``OSQP.invert``'s status, on the
        gathered arrays: cvxpy's status, iterations, the solver's time, the stacked x."""
        data = self.arrays(_parameter_vector(self.fast.param_prog))
        old = self.old
        new_args: dict[str, FloatArray] = {}
        for key in ("q", "l", "u"):
            if np.any(data[key] != old[key]):
                new_args[key] = data[key]
        factorizing = False
        if data["P"].shape != old["P"].shape or np.any(data["P"] != old["P"]):
            new_args["Px"] = data["P_triu"]
            factorizing = True
        if data["A"].shape != old["A"].shape or np.any(data["A"] != old["A"]):
            new_args["Ax"] = data["A"]
            factorizing = True
        solver = self.solver
        if new_args:
            solver.update(**new_args)
        if self.status_map.get(self.results.info.status_val, cp.settings.SOLVER_ERROR) == (
            cp.settings.OPTIMAL
        ):
            solver.warm_start(self.results.x, self.results.y)
        opts = dict(solver_options)
        opts["eps_abs"] = opts.get("eps_abs", 1e-5)
        opts["eps_rel"] = opts.get("eps_rel", 1e-5)
        opts["max_iter"] = opts.get("max_iter", 10000)
        opts["polishing"] = opts.get("polishing", factorizing)
        solver.update_settings(verbose=False, **opts)
        results = solver.solve(raise_error=False)
        self.results = results
        self.old = {key: data[key] for key in ("q", "l", "u", "P", "A")}
        status = self.status_map.get(results.info.status_val, cp.settings.SOLVER_ERROR)
        if status in cp.settings.ERROR:
            raise SolverError("Solver 'OSQP' failed.")
        reported = float(results.info.run_time)
        if status not in cp.settings.SOLUTION_PRESENT:
            return str(status), -1, reported, None
        return str(status), int(results.info.iter), reported, np.array(results.x)


def _osqp_arrays(fast: _FastPath, coded: bool = False) -> dict[str, Any]:
    """The arrays cvxpy's OSQP interface hands to OSQP, built by cvxpy's own ``apply``
    and its interface's stacking; with ``coded`` the compiled tensors are swapped, for
    this one call, for ones that give each value's 1-based position instead of it."""
    import scipy.sparse as sp

    prog = fast.param_prog
    swapped = []
    if coded:
        for reduced in (prog.reduced_A, prog.reduced_P):
            rows = reduced.reduced_mat.shape[0]
            cols = reduced.reduced_mat.shape[1]
            codes = sp.csr_matrix(
                (np.arange(1.0, rows + 1.0), (np.arange(rows), np.full(rows, cols - 1))),
                shape=(rows, cols),
            )
            swapped.append((reduced, reduced.reduced_mat))
            reduced.reduced_mat = codes
    try:
        data, _ = fast.chain.solver.apply(prog)
    finally:
        for reduced, original in swapped:
            reduced.reduced_mat = original
    P = data[cp.settings.P]
    A = sp.vstack([data[cp.settings.A], data[cp.settings.F]]).tocsc()
    b, g = data[cp.settings.B], data[cp.settings.G]
    P_csc = sp.csc_matrix((P.data, P.indices, P.indptr), shape=P.shape)
    return {
        "q": data[cp.settings.Q],
        "l": np.concatenate([b, -np.inf * np.ones(g.shape)]),
        "u": np.concatenate((b, g)),
        "P": P_csc.data,
        "P_triu": sp.csc_array(sp.triu(P_csc, format="csc")).data,
        "A": sp.csc_matrix((A.data, A.indices, A.indptr), shape=A.shape).data,
    }
