"""CEC as a linear time-varying MPC written in cvxpy (one convex QP per step).

The finite-horizon problem is the shared one of :mod:`mpc_zoo.cec`, convexified about a
nominal trajectory ``(xbar, ubar)``:

* dynamics: ``x_{i+1} = f(xbar_i, ubar_i) + A_i (x_i - xbar_i) + B_i (u_i - ubar_i)`` with
  the model's analytic Jacobians (:func:`mpc_zoo.model.jacobians`);
* heading term: the Gauss-Newton model of the residual ``sqrt(q) (1 - cos(th - alpha))``,
  linearised about ``thbar`` and squared, so the QP stays convex;
* each obstacle: the half-space tangent to the margin-inflated circle at the projection of
  the nominal point (:func:`mpc_zoo.cec.obstacle_halfspaces`), softened by a slack with the
  exact-L1 weight ``gamma^i * slack_penalty``;
* map: hard bounds on the predicted positions ``p_1 .. p_T``, the values of
  :func:`mpc_zoo.cec.map_bounds` at the current state (the map shrunk by ``map_margin``,
  widened to contain the current position, so the QP stays feasible off the map).

The nominal is the previous plan shifted by one step (its controls rolled out on the
noise-free model from the measured state, so it starts where the robot is). With no plan
(first step, or after a failure with nothing to shift) it is :func:`mpc_zoo.cec.feasible_guess`,
the course's proportional law rolled out along the reference.

The cvxpy problem is built once with Parameters and is DPP, so cvxpy compiles it at the
first solve and each later step only writes parameter values. Expressions are stacked over
the horizon: only the Jacobian entries that vary with the nominal become (T,) parameter
columns multiplied elementwise into the state columns, which keeps the compiled parameter
map small. All per-step data (state, affine offsets, Jacobian columns, weighted reference,
heading model, half-space normals and offsets, map bounds) live in one flat packed
Parameter.
The heading is recentred by a multiple of 2*pi before the QP is filled (dynamics and cost
are periodic in it), so the QP data stay small however far the robot has turned.

Timings: ``solve_time`` is the solver's own reported time, ``info["cvxpy_overhead"]`` the
rest of ``problem.solve`` (parameter map, data hand-over, unpacking), ``info["cvxpy_compile"]``
cvxpy's compilation time of that call; the first call's compile is also
``setup_info["setup_time"]`` and is included in that step's ``build_time``.
"""

from __future__ import annotations

import time
import warnings
from typing import Any, ClassVar

import cvxpy as cp
import numpy as np
from cvxpy.error import SolverError
from cvxpy.reductions.solvers import defines as cvxpy_solvers

from mpc_zoo.cec import (
    CECSettings,
    feasible_guess,
    horizon_references,
    map_bounds,
    margins,
    obstacle_halfspaces,
    resolve_settings,
    weights,
)
from mpc_zoo.controllers.base import Controller, Status, StepResult, fallback_result, shifted_plan
from mpc_zoo.model import FloatArray, Problem, jacobians, rollout_nominal, step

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
        self.parameter.value = self._data


def _jacobian_structure(problem: Problem) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Which entries of A and B vary with the linearisation point.

    Evaluates the model Jacobians at scattered points: an entry that is the same everywhere
    is a constant of the QP (zero entries drop out), the others become parameters. Returns
    ``(A_const, A_varies, B_const, B_varies)``.
    """
    rng = np.random.default_rng(0)
    lo, hi = problem.u_lower, problem.u_upper
    xs = rng.uniform([-3.0, -3.0, -4.0 * np.pi], [3.0, 3.0, 4.0 * np.pi], size=(16, 3))
    us = rng.uniform(lo - 1.0, hi + 1.0, size=(16, 2))
    A, B = jacobians(problem, xs, us)
    A_varies = np.ptp(A, axis=0) > 0.0
    B_varies = np.ptp(B, axis=0) > 0.0
    return A[0] * ~A_varies, A_varies, B[0] * ~B_varies, B_varies


class LTVController(Controller):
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
    """

    name: ClassVar[str] = "ltv"

    def __init__(
        self,
        problem: Problem | None = None,
        preset: str | CECSettings = "tuned",
        solver: str = "OSQP",
        solver_options: dict[str, Any] | None = None,
        canon_backend: str | None = "COO",
        **cec_overrides: Any,
    ) -> None:
        super().__init__(problem)
        self.settings = resolve_settings(preset, **cec_overrides)
        self.solver = check_solver(solver)
        if solver_options is not None and not isinstance(solver_options, dict):
            raise ValueError(f"solver_options must be a dict or None, got {solver_options!r}")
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
        self.on_reset()

    # -- construction --------------------------------------------------------------------
    def _build(self) -> None:
        start = time.perf_counter()
        problem, settings = self.problem, self.settings
        w = weights(problem, settings)
        T = settings.horizon
        n_obs = len(problem.obstacles)
        self._T, self._n_obs = T, n_obs
        self._margins = margins(problem, settings)
        disc = w.discounts  # gamma^i weighs u_i and x_{i+1}
        state_weight = disc.copy()
        state_weight[-1] += w.terminal_discount
        self._sqrt_state_weight = np.sqrt(state_weight)
        self._sqrt_q = float(np.sqrt(w.q))
        # Row-vector residuals: ||e' L||^2 = e' Q e for Q = L L'.
        self._chol_Q = np.linalg.cholesky(w.Q)
        chol_R = np.linalg.cholesky(w.R)
        self._A_const, self._A_varies, self._B_const, self._B_varies = _jacobian_structure(problem)

        a_entries = [(int(r), int(c)) for r, c in np.argwhere(self._A_varies)]
        b_entries = [(int(r), int(c)) for r, c in np.argwhere(self._B_varies)]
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
        pack = _ParameterPack(layout)
        par = pack.expressions

        # x_0 is a variable pinned to the state parameter: a Jacobian parameter times the
        # state parameter would be a parameter-parameter product, which DPP forbids.
        x_all = cp.Variable((T + 1, 3), name="x")  # x_0 .. x_T
        x_pred, x_prev = x_all[1:, :], x_all[:-1, :]
        u = cp.Variable((T, 2), name="u")  # u_0 .. u_{T-1}

        constraints: list[cp.Constraint] = [x_all[0, :] == par["x0"]]
        for r in range(3):
            rhs: cp.Expression = par["offsets"][:, r]
            for c in range(3):
                if (r, c) in a_entries:
                    rhs = rhs + cp.multiply(par[f"A{r}{c}"], x_prev[:, c])
                elif self._A_const[r, c] != 0.0:
                    rhs = rhs + self._A_const[r, c] * x_prev[:, c]
            for c in range(2):
                if (r, c) in b_entries:
                    rhs = rhs + cp.multiply(par[f"B{r}{c}"], u[:, c])
                elif self._B_const[r, c] != 0.0:
                    rhs = rhs + self._B_const[r, c] * u[:, c]
            constraints.append(x_pred[:, r] == rhs)
        # Hard map bounds on p_1 .. p_T: two (2,) parameters broadcast over the horizon.
        constraints += [
            u >= np.tile(problem.u_lower, (T, 1)),
            u <= np.tile(problem.u_upper, (T, 1)),
            x_pred[:, :2] >= par["map_lower"],
            x_pred[:, :2] <= par["map_upper"],
        ]
        slack_weight = w.slack_penalty * disc
        penalty: cp.Expression | float = 0.0
        if n_obs:
            obs_slack = cp.Variable((T, n_obs), nonneg=True, name="obstacle_slack")
            for j in range(n_obs):
                constraints.append(
                    cp.sum(cp.multiply(par[f"normal{j}"], x_pred[:, :2]), axis=1) + obs_slack[:, j]
                    >= par["bounds"][:, j]
                )
            penalty = penalty + slack_weight @ cp.sum(obs_slack, axis=1)

        sqrt_state = np.diag(self._sqrt_state_weight)
        sqrt_control = np.diag(np.sqrt(disc))
        cost = (
            cp.sum_squares(sqrt_state @ x_pred[:, :2] @ self._chol_Q - par["ref_weighted"])
            + cp.sum_squares(cp.multiply(par["heading_gain"], x_pred[:, 2]) + par["heading_offset"])
            + cp.sum_squares(sqrt_control @ u @ chol_R)
            + penalty
        )
        self.cvx_problem = cp.Problem(cp.Minimize(cost), constraints)
        self._vars = {"x": x_all, "u": u}
        if n_obs:
            self._vars["obstacle_slack"] = obs_slack
        self._pack = pack
        self._a_entries, self._b_entries = a_entries, b_entries
        self._compiled = False
        self.setup_info = {"construct_time": time.perf_counter() - start}

    def rebind(self, problem: Problem) -> None:
        # Input bounds, weights, margins, dt and the obstacle count are constants of the QP
        # (the map bounds are parameters, filled from ``self.problem`` each step).
        self.problem = problem
        self._build()

    def on_reset(self) -> None:
        self._plan_controls: FloatArray | None = None
        self._plan_t: int | None = None

    # -- one step ------------------------------------------------------------------------
    def nominal(self, t: int, x: FloatArray) -> tuple[FloatArray, FloatArray, str]:
        """The linearisation trajectory at step ``t``: ``(states (T+1,3), controls (T,2),
        source)`` with source "shifted-plan" or "feasible-guess"."""
        if self._plan_controls is not None and self._plan_t is not None:
            shift = t - self._plan_t
            if 0 <= shift < self._T:
                controls = (
                    self._plan_controls.copy()
                    if shift == 0
                    else shifted_plan(self._plan_controls, shift)
                )
                if controls is not None:
                    return rollout_nominal(self.problem, x, controls), controls, "shifted-plan"
        states, controls = feasible_guess(self.problem, self.settings, t, x)
        return states, controls, "feasible-guess"

    def compute(self, t: int, x: FloatArray) -> StepResult:
        nominal_start = time.perf_counter()
        states, controls, source = self.nominal(t, x)
        nominal_time = time.perf_counter() - nominal_start
        result = self.solve_linearised(t, x, states, controls)
        result.build_time += nominal_time
        result.info["nominal_from_plan"] = float(source == "shifted-plan")
        if result.plan_controls is not None and result.status != Status.FAILED:
            self._plan_controls = result.plan_controls
            self._plan_t = t
        else:
            self.on_reset()
        return result

    def _fill_parameters(
        self, t: int, x: FloatArray, states: FloatArray, controls: FloatArray
    ) -> None:
        problem, T = self.problem, self._T
        xs, us = states[:-1], controls
        A, B = jacobians(problem, xs, us)
        predicted = step(problem, xs, us)
        buf = self._pack.buffers
        buf["x0"][:] = x
        buf["map_lower"][:], buf["map_upper"][:] = map_bounds(problem, self.settings, x)
        buf["offsets"][:] = (
            predicted - np.einsum("tij,tj->ti", A, xs) - np.einsum("tij,tj->ti", B, us)
        )
        for r, c in self._a_entries:
            buf[f"A{r}{c}"][:] = A[:, r, c]
        for r, c in self._b_entries:
            buf[f"B{r}{c}"][:] = B[:, r, c]
        refs = horizon_references(problem, t, T)[1:]
        buf["ref_weighted"][:] = self._sqrt_state_weight[:, None] * (refs[:, :2] @ self._chol_Q)
        theta_bar = states[1:, 2]
        heading_error = theta_bar - refs[:, 2]
        sin_e = np.sin(heading_error)
        scale = self._sqrt_state_weight * self._sqrt_q
        buf["heading_gain"][:] = scale * sin_e
        buf["heading_offset"][:] = scale * (1.0 - np.cos(heading_error) - sin_e * theta_bar)
        if self._n_obs:
            normals, offsets = obstacle_halfspaces(
                problem.obstacle_centers,
                problem.obstacle_radii[None, :] + self._margins[:, None],
                states[1:, :2],
            )
            buf["bounds"][:] = offsets
            for j in range(self._n_obs):
                buf[f"normal{j}"][:] = normals[:, j]
        self._pack.commit()

    def solve_linearised(
        self,
        t: int,
        x: FloatArray,
        nominal_states: FloatArray,
        nominal_controls: FloatArray,
    ) -> StepResult:
        """Solve the QP linearised about ``(nominal_states (T+1,3), nominal_controls (T,2))``.

        On a non-optimal status (or a solver error) the previous plan shifted by one step is
        applied (FALLBACK); with no previous plan, the problem's safe control (FAILED).
        """
        T = self._T
        x = np.asarray(x, dtype=float).reshape(3)
        nominal_states = np.asarray(nominal_states, dtype=float)
        nominal_controls = np.asarray(nominal_controls, dtype=float)
        if nominal_states.shape != (T + 1, 3):
            raise ValueError(
                f"nominal_states must have shape ({T + 1}, 3), got {nominal_states.shape}"
            )
        if nominal_controls.shape != (T, 2):
            raise ValueError(
                f"nominal_controls must have shape ({T}, 2), got {nominal_controls.shape}"
            )
        if not (np.all(np.isfinite(nominal_states)) and np.all(np.isfinite(nominal_controls))):
            raise ValueError("nominal_states and nominal_controls must be finite")

        fill_start = time.perf_counter()
        # Dynamics and cost are 2*pi-periodic in the heading, which grows without bound over
        # an episode: solving with the heading recentred near zero keeps the QP data small.
        turns = 2.0 * np.pi * np.round(x[2] / (2.0 * np.pi))
        shift = np.array([0.0, 0.0, turns])
        self._fill_parameters(t, x - shift, nominal_states - shift, nominal_controls)
        build_time = time.perf_counter() - fill_start

        first_solve = not self._compiled
        solve_kwargs: dict[str, Any] = {
            "solver": self.solver,
            "warm_start": self.solver in _WARM_STARTABLE,
            **self.solver_options,
        }
        if self.canon_backend is not None:
            solve_kwargs["canon_backend"] = self.canon_backend
        message = ""
        solve_start = time.perf_counter()
        try:
            with warnings.catch_warnings():
                # cvxpy warns on inaccurate solutions; the status is handled below instead.
                warnings.simplefilter("ignore", UserWarning)
                self.cvx_problem.solve(**solve_kwargs)
            status = str(self.cvx_problem.status)
        except SolverError as exc:
            status = "solver_error"
            message = f"SolverError: {exc}"
        wall = time.perf_counter() - solve_start
        self._compiled = True

        stats = self.cvx_problem.solver_stats
        solver_time = (
            float(stats.solve_time)
            if stats is not None and stats.solve_time is not None
            else float("nan")
        )
        if not np.isfinite(solver_time):
            solver_time = wall  # a solver that reports no time: charge it all to the solver
        iterations = int(stats.num_iters) if stats is not None and stats.num_iters else -1
        compile_time = float(self.cvx_problem.compilation_time or 0.0)
        if first_solve:
            self.setup_info["setup_time"] = compile_time
            build_time += compile_time
        info = {
            "cvxpy_overhead": max(0.0, wall - solver_time),
            "cvxpy_compile": compile_time,
            "solve_wall": wall,
        }

        X_all, U = self._vars["x"].value, self._vars["u"].value
        if (
            status == cp.OPTIMAL
            and X_all is not None
            and U is not None
            and np.all(np.isfinite(X_all))
            and np.all(np.isfinite(U))
        ):
            plan_states = np.vstack([x, X_all[1:] + shift])
            plan_controls = np.clip(U, self.problem.u_lower, self.problem.u_upper)
            return StepResult(
                control=plan_controls[0].copy(),
                status=Status.OK,
                solve_time=solver_time,
                build_time=build_time,
                iterations=iterations,
                plan_states=plan_states,
                plan_controls=plan_controls,
                solver_status=status,
                message=message,
                info=info,
            )
        return self._fallback(t, x, status, message, solver_time, build_time, iterations, info)

    def _fallback(
        self,
        t: int,
        x: FloatArray,
        status: str,
        message: str,
        solver_time: float,
        build_time: float,
        iterations: int,
        info: dict[str, float],
    ) -> StepResult:
        reason = message or f"solver status {status!r}"
        previous = None
        if self._plan_controls is not None and self._plan_t is not None:
            shift = t - self._plan_t
            if 0 < shift < self._T:
                previous = shifted_plan(self._plan_controls, shift)
            elif shift == 0:
                previous = self._plan_controls.copy()
        return fallback_result(
            self.problem,
            x,
            previous,
            reason,
            solve_time=solver_time,
            build_time=build_time,
            iterations=iterations,
            solver_status=status,
            info=info,
        )
