"""The cvxpy LTV-MPC: DPP, the convexification, solver handling and failure fallback."""

from __future__ import annotations

import importlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import mpc_zoo.controllers as controllers
from mpc_zoo.cec import (
    Nominal,
    feasible_guess,
    horizon_references,
    map_bounds,
    objective,
    obstacle_halfspace,
)
from mpc_zoo.controllers.base import Status
from mpc_zoo.controllers.ltv import LTVController, check_solver, fitting_solvers
from mpc_zoo.model import Problem, rollout_nominal
from mpc_zoo.simulate import simulate

PLAIN_MARGIN = "tuned-sigma"
"""The fixed stage margins: these tests check the plain tangent half-spaces (the default's
heading-aware rows are checked in test_heading_gradient)."""
TIGHT_OSQP = {"eps_abs": 1e-9, "eps_rel": 1e-9, "max_iter": 200_000, "polishing": True}


def _x_near_obstacle() -> np.ndarray:
    # Heading toward C2 (centre (1, 2), radius 0.5) from below, so the half-space binds.
    return np.array([1.0, 1.1, np.pi / 2])


@pytest.mark.parametrize("name", ["ltv-osqp", "ltv-clarabel"])
def test_registered_backends_are_dpp(name: str) -> None:
    ctrl = controllers.make(name)
    assert isinstance(ctrl, LTVController)
    assert ctrl.cvx_problem.is_dpp()
    assert ctrl.cvx_problem.is_dcp()


def test_compiled_once_and_re_solved_from_parameters() -> None:
    ctrl = LTVController()
    first = ctrl.step(0, np.array(ctrl.problem.x0))
    assert first.status == Status.OK
    assert ctrl.setup.setup_time > 0
    assert first.build_time >= ctrl.setup.setup_time
    compiled = ctrl.cvx_problem._cache.param_prog
    assert compiled is not None
    second = ctrl.step(1, first.plan_states[1])
    # The cached parameter map is re-applied instead of re-running the reduction chain:
    # the same compiled program, only new parameter values.
    assert ctrl.cvx_problem._cache.param_prog is compiled
    assert second.info["nominal_from_plan"] == 1.0
    assert second.info["cvxpy_overhead"] >= 0 and second.solve_time > 0
    # One clock, nested spans: the solver's own time is reported apart and is part of
    # the solve call.
    assert second.build_time + second.solve_time <= second.step_time
    assert 0 < second.solver_reported_time <= second.solve_time


@settings(max_examples=60, deadline=None)
@given(
    px=st.floats(-3.0, 3.0),
    py=st.floats(-3.0, 3.0),
    radius=st.floats(0.1, 1.5),
)
def test_halfspace_is_tangent_to_the_inflated_circle(px: float, py: float, radius: float) -> None:
    center = np.array([0.3, -0.2])
    point = np.array([px, py])
    normal, offset = obstacle_halfspace(center, radius, point)
    assert np.linalg.norm(normal) == pytest.approx(1.0)
    # The projection of the point onto the circle lies on the boundary line (tangency) ...
    projection = center + radius * normal
    assert normal @ projection == pytest.approx(offset, abs=1e-12)
    # ... the normal is radial there, so the whole circle is on the excluded side ...
    angles = np.linspace(0.0, 2.0 * np.pi, 73)
    circle = center + radius * np.stack([np.cos(angles), np.sin(angles)], axis=1)
    assert np.all(circle @ normal <= offset + 1e-12)
    # ... and the projected point (and the point itself when outside) is feasible.
    assert normal @ projection >= offset - 1e-12
    if np.linalg.norm(point - center) >= radius:
        assert normal @ point >= offset - 1e-12


def test_controller_fills_the_halfspaces_of_the_nominal() -> None:
    ctrl = LTVController(preset=PLAIN_MARGIN)
    x = _x_near_obstacle()
    states, controls = feasible_guess(ctrl.problem, ctrl.settings, 0, x)
    ctrl.solve_linearised(0, x, states, controls)
    buffers = ctrl._pack.buffers
    for j, obstacle in enumerate(ctrl.problem.obstacles):
        for i in range(ctrl.settings.horizon):
            inflated = obstacle.radius + ctrl.cec.margins[i]
            normal, offset = obstacle_halfspace(np.array(obstacle.center), inflated, states[i + 1])
            np.testing.assert_allclose(buffers[f"normal{j}"][i], normal)
            assert buffers["bounds"][i, j] == pytest.approx(offset)


def test_qp_model_equals_the_exact_objective_at_the_nominal() -> None:
    """At the linearisation point the convex model is exact: dynamics, the Gauss-Newton
    heading residual and the half-space slacks all reproduce the true CEC objective (the
    map bounds are hard, so they add nothing to it)."""
    ctrl = LTVController(preset=PLAIN_MARGIN)
    x = _x_near_obstacle()
    t = 7
    states, controls = feasible_guess(ctrl.problem, ctrl.settings, t, x)
    ctrl._qp.fill(ctrl.cec.linearise(t, x, Nominal(states, controls, "given")))
    v = ctrl._vars
    v["x"].value = states
    v["u"].value = controls
    buffers = ctrl._pack.buffers
    slack = np.stack(
        [
            np.maximum(
                0.0, buffers["bounds"][:, j] - np.sum(buffers[f"normal{j}"] * states[1:, :2], 1)
            )
            for j in range(len(ctrl.problem.obstacles))
        ],
        axis=1,
    )
    assert slack.max() > 0, "the test point should violate a margin somewhere"
    v["obstacle_slack"].value = slack
    exact = objective(ctrl.problem, ctrl.settings, t, x, controls)
    assert ctrl.cvx_problem.objective.value == pytest.approx(exact, rel=1e-9)
    assert all(np.all(c.violation() < 1e-9) for c in ctrl.cvx_problem.constraints)


def test_plan_is_consistent_with_the_model_and_improves_on_the_guess() -> None:
    ctrl = LTVController(preset=PLAIN_MARGIN, solver_options=TIGHT_OSQP)
    x = _x_near_obstacle()
    states, controls = feasible_guess(ctrl.problem, ctrl.settings, 0, x)
    # Relinearise a few times about the last plan: a converged QP plan is feasible for the
    # nonlinear dynamics and better than the proportional-law guess.
    for _ in range(14):
        result = ctrl.solve_linearised(0, x, states, controls)
        assert result.status == Status.OK
        states = rollout_nominal(ctrl.problem, x, result.plan_controls)
        controls = result.plan_controls
    np.testing.assert_allclose(result.plan_states, states, atol=1e-6)
    guess = feasible_guess(ctrl.problem, ctrl.settings, 0, x)[1]
    assert objective(ctrl.problem, ctrl.settings, 0, x, controls) < objective(
        ctrl.problem, ctrl.settings, 0, x, guess
    )


def test_map_bounds_are_hard_bounds_on_the_predicted_positions() -> None:
    """With a map margin large enough to bind, every predicted position stays within
    :func:`mpc_zoo.cec.map_bounds` (no slack), and the bound is active somewhere."""
    ctrl = LTVController(map_margin=1.2, solver_options=TIGHT_OSQP)
    assert "map_slack" not in ctrl._vars
    assert ctrl.cvx_problem.is_dpp()
    x = np.array(ctrl.problem.x0)
    lower, upper = map_bounds(ctrl.problem, ctrl.settings, x)
    np.testing.assert_allclose(ctrl._pack.buffers["map_lower"], 0.0)  # not yet filled
    result = ctrl.step(0, x)
    assert result.status == Status.OK
    np.testing.assert_allclose(ctrl._pack.buffers["map_lower"], lower)
    np.testing.assert_allclose(ctrl._pack.buffers["map_upper"], upper)
    positions = result.plan_states[1:, :2]
    assert np.all(positions >= lower - 1e-7) and np.all(positions <= upper + 1e-7)
    # The free problem (no margin) plans past the shrunk map, so the bound is active.
    free = LTVController(solver_options=TIGHT_OSQP).step(0, x)
    free_positions = free.plan_states[1:, :2]
    assert np.any(free_positions < lower - 1e-3) or np.any(free_positions > upper + 1e-3)
    active = np.minimum(positions - lower, upper - positions)
    assert active.min() < 1e-6


def test_state_outside_the_map_keeps_the_qp_feasible() -> None:
    """A state slightly outside the map widens the bounds to contain it: still optimal, and
    the plan stays within the widened bounds."""
    ctrl = LTVController(solver_options=TIGHT_OSQP)
    problem = ctrl.problem
    x = np.array([problem.map_max[0] + 0.05, 0.5 * (problem.map_min[1] + problem.map_max[1]), 0.0])
    lower, upper = map_bounds(problem, ctrl.settings, x)
    assert upper[0] == pytest.approx(x[0])
    states, controls = feasible_guess(problem, ctrl.settings, 0, x)
    result = ctrl.solve_linearised(0, x, states, controls)
    assert result.status == Status.OK and result.solver_status == "optimal"
    positions = result.plan_states[1:, :2]
    assert np.all(positions >= lower - 1e-7) and np.all(positions <= upper + 1e-7)


def test_backends_agree_on_the_same_linearisation() -> None:
    x = _x_near_obstacle()
    osqp = LTVController(solver="osqp", solver_options=TIGHT_OSQP)
    clarabel = LTVController(
        solver="CLARABEL", solver_options={"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10}
    )
    states, controls = feasible_guess(osqp.problem, osqp.settings, 3, x)
    a = osqp.solve_linearised(3, x, states, controls)
    b = clarabel.solve_linearised(3, x, states, controls)
    assert a.status == b.status == Status.OK
    np.testing.assert_allclose(a.plan_controls, b.plan_controls, atol=1e-5)


@pytest.mark.parametrize("bad", ["NOT_A_SOLVER", "SCIPY", "ECOS_BB", 3])
def test_bad_solver_names_list_the_installed_ones(bad: object) -> None:
    with pytest.raises(ValueError, match=r"installed solvers that fit: .*OSQP") as info:
        LTVController(solver=bad)  # type: ignore[arg-type]
    assert "CLARABEL" in str(info.value)


def test_fitting_solvers_are_installed_and_checked_case_insensitively() -> None:
    import cvxpy as cp

    fits = fitting_solvers()
    assert {"OSQP", "CLARABEL"} <= set(fits) <= set(cp.installed_solvers())
    assert check_solver("clarabel") == "CLARABEL"


def test_bad_settings_name_the_field() -> None:
    with pytest.raises(ValueError, match="horizonn"):
        LTVController(horizonn=5)
    with pytest.raises(ValueError, match="solver_options"):
        LTVController(solver_options=[("eps_abs", 1e-3)])  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="canon_backend"):
        LTVController(canon_backend="FAST")


def test_iteration_limit_falls_back_to_the_shifted_plan() -> None:
    ctrl = LTVController()
    x = np.array(ctrl.problem.x0)
    first = ctrl.step(0, x)
    assert first.status == Status.OK
    # A real solver failure: OSQP stopped after one iteration reports a non-optimal status.
    ctrl.solver_options = {"max_iter": 1}
    second = ctrl.step(1, first.plan_states[1])
    assert second.status == Status.FALLBACK
    assert second.solver_status != "optimal"
    np.testing.assert_allclose(second.control, first.plan_controls[1])
    assert second.plan_controls.shape == (ctrl.settings.horizon, 2)
    third = ctrl.step(2, second.plan_states[1])
    assert third.status == Status.FALLBACK
    np.testing.assert_allclose(third.control, first.plan_controls[2])
    for result in (first, second, third):
        assert np.all(np.isfinite(result.control))
        assert np.all(np.isfinite(result.plan_states))


def test_failure_without_a_plan_applies_the_safe_control() -> None:
    ctrl = LTVController(solver_options={"max_iter": 1})
    result = ctrl.step(0, np.array(ctrl.problem.x0))
    assert result.status == Status.FAILED
    np.testing.assert_array_equal(result.control, ctrl.problem.safe_control)


def test_solver_errors_and_non_finite_solutions_fall_back(monkeypatch: pytest.MonkeyPatch) -> None:
    from cvxpy.error import SolverError

    ctrl = LTVController(fast_path=False)
    x = np.array(ctrl.problem.x0)
    first = ctrl.step(0, x)

    def raise_error(**_: object) -> None:
        raise SolverError("injected")

    monkeypatch.setattr(ctrl.cvx_problem, "solve", raise_error)
    crashed = ctrl.step(1, first.plan_states[1])
    assert crashed.status == Status.FALLBACK and "injected" in crashed.message
    np.testing.assert_allclose(crashed.control, first.plan_controls[1])

    def nan_solution(**_: object) -> None:
        ctrl._vars["u"].save_value(np.full((ctrl.settings.horizon, 2), np.nan))

    monkeypatch.setattr(ctrl.cvx_problem, "solve", nan_solution)
    monkeypatch.setattr(type(ctrl.cvx_problem), "status", property(lambda _: "optimal"))
    poisoned = ctrl.step(2, crashed.plan_states[1])
    assert poisoned.status == Status.FALLBACK
    assert np.all(np.isfinite(poisoned.control))


def test_fast_path_solver_errors_and_non_finite_solutions_fall_back(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from cvxpy.error import SolverError

    ctrl = LTVController()
    first = ctrl.step(0, np.array(ctrl.problem.x0))
    assert ctrl._fast is not None
    assert first.plan_states is not None and first.plan_controls is not None
    T = ctrl.settings.horizon

    def raise_error(_options: object) -> None:
        raise SolverError("injected")

    monkeypatch.setattr(ctrl._fast, "solve", raise_error)
    crashed = ctrl.step(1, first.plan_states[1])
    assert crashed.status == Status.FALLBACK and "injected" in crashed.message
    assert crashed.plan_states is not None
    np.testing.assert_allclose(crashed.control, first.plan_controls[1])

    def nan_solution(_options: object) -> tuple[object, ...]:
        return np.zeros((T + 1, 3)), np.full((T, 2), np.nan), "optimal", 3, 1e-4

    monkeypatch.setattr(ctrl._fast, "solve", nan_solution)
    poisoned = ctrl.step(2, crashed.plan_states[1])
    assert poisoned.status == Status.FALLBACK
    assert np.all(np.isfinite(poisoned.control))


@pytest.mark.parametrize("name", ["ltv-osqp", "ltv-clarabel"])
def test_fast_path_gives_problem_solves_closed_loop_bit_for_bit(name: str) -> None:
    runs = {}
    for fast in (True, False):
        ctrl = controllers.make(name, fast_path=fast)
        rollout = simulate(ctrl, seed=4, n_steps=50)
        assert isinstance(ctrl, LTVController) and (ctrl._fast is not None) == fast
        if fast:
            # OSQP's data come from the gathered parameter map, other solvers' from cvxpy.
            assert ctrl._fast is not None
            assert (ctrl._fast.direct is not None) == (name == "ltv-osqp")
        runs[fast] = rollout
    for a, b in zip(runs[True].results, runs[False].results, strict=True):
        np.testing.assert_array_equal(a.control, b.control)
        np.testing.assert_array_equal(a.plan_states, b.plan_states)
        assert a.iterations == b.iterations and a.solver_status == b.solver_status
    later = runs[True].results[1:]
    # The fast path reports the solver's own time, inside the solve span.
    assert all(0 < r.solver_reported_time <= r.solve_time for r in later)


@pytest.mark.parametrize("fast", [True, False])
@pytest.mark.parametrize("name", ["ltv-osqp", "ltv-scs"])
def test_after_reset_the_next_steps_equal_a_new_controllers_bit_for_bit(
    name: str, fast: bool
) -> None:
    """cvxpy warm-starts OSQP and SCS from the solver it keeps between solves: reset()
    drops it, so a used controller's next episode is a new controller's, to the bit."""
    if name not in controllers.available():
        pytest.skip(f"{name} is not installed")
    used = controllers.make(name, fast_path=fast)
    simulate(used, seed=4, n_steps=20)  # its solver now holds the last step's iterate
    used.reset()
    new = controllers.make(name, fast_path=fast)
    x = np.array(new.problem.x0)
    a, b = used.step(0, x), new.step(0, x)
    assert a.status == b.status == Status.OK
    np.testing.assert_array_equal(a.control, b.control)
    np.testing.assert_array_equal(a.plan_states, b.plan_states)
    assert a.iterations == b.iterations and a.solver_status == b.solver_status
    # ... and so are the steps after it, through the fast path set up again
    again = simulate(used, seed=5, n_steps=20)
    fresh = simulate(controllers.make(name, fast_path=fast), seed=5, n_steps=20)
    assert isinstance(used, LTVController) and (used._fast is not None) == fast
    for r, f in zip(again.results, fresh.results, strict=True):
        np.testing.assert_array_equal(r.control, f.control)
        np.testing.assert_array_equal(r.plan_states, f.plan_states)
        assert r.iterations == f.iterations


def test_a_gathered_parameter_map_that_differs_from_cvxpys_is_refused(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from mpc_zoo.controllers.ltv import bypass

    arrays = bypass.DirectOSQP.arrays

    def off_by_an_ulp(self: object, pvec: np.ndarray) -> dict[str, np.ndarray]:
        out = dict(arrays(self, pvec))  # type: ignore[arg-type]
        out["A"] = out["A"].copy()
        out["A"][-1] = np.nextafter(out["A"][-1], np.inf)
        return out

    monkeypatch.setattr(bypass.DirectOSQP, "arrays", off_by_an_ulp)
    ctrl = LTVController()
    assert ctrl.step(0, np.array(ctrl.problem.x0)).status == Status.OK
    assert ctrl._fast is not None and ctrl._fast.direct is None  # cvxpy's own apply stays
    first = ctrl.step(1, np.array(ctrl.problem.x0))
    assert first.status == Status.OK


def test_fast_path_must_be_a_bool() -> None:
    with pytest.raises(ValueError, match="fast_path must be True or False"):
        LTVController(fast_path="yes")  # type: ignore[arg-type]


def test_first_nominal_is_the_feasible_guess_then_the_shifted_plan() -> None:
    ctrl = LTVController()
    x = np.array(ctrl.problem.x0)
    nominal = ctrl.nominal(0, x)
    assert nominal.source == "feasible-guess"
    np.testing.assert_allclose(
        nominal.controls, feasible_guess(ctrl.problem, ctrl.settings, 0, x)[1]
    )
    result = ctrl.step(0, x)
    nominal = ctrl.nominal(1, result.plan_states[1])
    assert nominal.source == "shifted-plan"
    np.testing.assert_allclose(nominal.controls[:-1], result.plan_controls[1:])
    np.testing.assert_allclose(nominal.states[0], result.plan_states[1])
    np.testing.assert_allclose(
        nominal.states, rollout_nominal(ctrl.problem, nominal.states[0], nominal.controls)
    )
    ctrl.reset()
    assert ctrl.nominal(1, x).source == "feasible-guess"


def test_short_closed_loop_tracks_without_collision() -> None:
    rollout = simulate(LTVController(), seed=10, n_steps=60)
    metrics = rollout.metrics()
    assert metrics["collision_steps"] == 0
    assert metrics["n_fallback"] == 0 and metrics["n_failed"] == 0
    refs = horizon_references(rollout.problem, 0, 60)
    pos_error = np.linalg.norm(rollout.states[1:, :2] - refs[1:, :2], axis=1)
    # After the initial transient the robot follows the reference closely.
    assert np.median(pos_error[10:]) < 0.15


@pytest.mark.parametrize("map_margin", [0.0, 1.2])
def test_cvxpy_qp_matches_the_sqp_qp_on_the_same_linearisation(map_margin: float) -> None:
    """With the same nominal the cvxpy QP and the successive-linearisation QP of
    :mod:`mpc_zoo.controllers.sqp` are the same problem: same first control. With
    ``map_margin=1.2`` the hard map bounds are active in the plans."""
    sqp = importlib.import_module("mpc_zoo.controllers.sqp")
    x = _x_near_obstacle()
    problem = Problem()
    ltv = LTVController(problem, solver_options=TIGHT_OSQP, map_margin=map_margin)
    # Tight tolerances on both sides (an interior-point QP on the SQP side), so that the
    # comparison measures the formulations, not solver round-off.
    other = sqp.SQPController(problem, backend="clarabel", qp_tol=1e-10, map_margin=map_margin)
    for t in (0, 5, 40):
        states, controls = feasible_guess(problem, ltv.settings, t, x)
        a = ltv.solve_linearised(t, x, states, controls)
        b = other.solve_linearised(t, x, states, controls)
        assert a.status == Status.OK and b.status == Status.OK
        # Measured agreement is 1e-7 to 1.2e-6 (the default's heading-aware rows are the
        # least well conditioned); 5e-6 leaves room for solver round-off only.
        np.testing.assert_allclose(a.control, b.control, atol=5e-6)
        np.testing.assert_allclose(a.plan_controls, b.plan_controls, atol=5e-6)


def test_solving_about_a_given_nominal_leaves_the_plan_alone(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from cvxpy.error import SolverError

    ctrl = LTVController()
    x = np.array(ctrl.problem.x0)
    first = ctrl.step(0, x)
    kept = ctrl.nominal(1, first.plan_states[1])
    states, controls = feasible_guess(ctrl.problem, ctrl.settings, 1, first.plan_states[1])
    result = ctrl.solve_linearised(1, first.plan_states[1], states, controls)
    assert result.status == Status.OK
    again = ctrl.nominal(1, first.plan_states[1])
    np.testing.assert_array_equal(again.controls, kept.controls)

    # a failed solve about a given nominal returns that nominal's controls
    assert ctrl._fast is not None  # re-solves go through the fast path

    def raise_fast_error(_options: object) -> None:
        raise SolverError("injected")

    monkeypatch.setattr(ctrl._fast, "solve", raise_fast_error)
    failed = ctrl.solve_linearised(1, first.plan_states[1], states, controls)
    assert failed.status == Status.FALLBACK and "nominal controls returned" in failed.message
    np.testing.assert_array_equal(failed.control, controls[0])
    np.testing.assert_array_equal(ctrl.nominal(1, first.plan_states[1]).controls, kept.controls)
