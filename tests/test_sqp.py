"""Successive-linearisation CEC (mpc_zoo.controllers.sqp) and its QP backends."""

from __future__ import annotations

import importlib.util
import math

import numpy as np
import pytest

from mpc_zoo import cec
from mpc_zoo.controllers.base import Status
from mpc_zoo.controllers.qp.backends import installed_backends
from mpc_zoo.controllers.qp.structure import QPResult
from mpc_zoo.controllers.sqp import SQPController
from mpc_zoo.model import Problem, jacobians, step
from mpc_zoo.simulate import simulate

# States met in a closed-loop RTI episode (seed 10): next to C1 inside its margin while the
# reference runs through it (t = 58), and in free space (t = 70).
NEAR_OBSTACLE = (58, np.array([-1.412, -1.93, 6.185]))
FREE_SPACE = (70, np.array([-0.537, 1.15, 7.587]))

BACKENDS = installed_backends()
# Agreement of the first-stage-to-last controls with a tight Clarabel solve. ECOS is
# reached through qpsolvers' SOCP reformulation and only gets ~1e-4 (why it is not
# registered as a controller); every other backend is held to 1e-5.
BACKEND_TOL = {"ecos": 5e-4}
DEFAULT_BACKEND_TOL = 1e-5
# The fixed QP of the backend comparison: explicit weights, so the instance does not move
# when the default preset is retuned.
FIXED_QP_SETTINGS = cec.CECSettings(
    Q=((10.0, 0.0), (0.0, 10.0)), R=((0.1, 0.0), (0.0, 0.1)), q=5.0, terminal_weight=5.0
)


@pytest.fixture(scope="module")
def problem() -> Problem:
    return Problem()


def _nominal(problem: Problem, settings: cec.CECSettings, t: int, x: np.ndarray):
    return cec.feasible_guess(problem, settings, t, x)


@pytest.mark.parametrize("backend", BACKENDS)
def test_every_backend_solves_the_fixed_qp_alike(problem, backend):
    t, x = NEAR_OBSTACLE
    reference = SQPController(problem, preset=FIXED_QP_SETTINGS, backend="clarabel", qp_tol=1e-10)
    states, controls = _nominal(problem, reference.settings, t, x)
    expected = reference.solve_linearised(t, x, states, controls)
    assert expected.status == Status.OK

    ctrl = SQPController(problem, preset=FIXED_QP_SETTINGS, backend=backend, qp_tol=1e-9)
    got = ctrl.solve_linearised(t, x, states, controls)
    assert got.status == Status.OK, got.solver_status
    tol = BACKEND_TOL.get(backend, DEFAULT_BACKEND_TOL)
    np.testing.assert_allclose(got.plan_controls, expected.plan_controls, atol=tol)
    assert got.info["qp_objective"] == pytest.approx(
        expected.info["qp_objective"], abs=1e-4 * abs(expected.info["qp_objective"])
    )


@pytest.mark.parametrize("backend", ["osqp", "clarabel"])
def test_qp_is_the_linearisation_of_the_shared_problem(problem, backend):
    """The QP solution obeys the dynamics linearised with model.jacobians about the
    nominal, the tangent half-spaces of cec.obstacle_halfspace and the control bounds."""
    t, x = NEAR_OBSTACLE
    ctrl = SQPController(problem, backend=backend, qp_tol=1e-9)
    states, controls = _nominal(problem, ctrl.settings, t, x)
    result = ctrl.solve_linearised(t, x, states, controls)
    assert result.status == Status.OK
    X, U = result.plan_states, result.plan_controls
    A, B = jacobians(problem, states[:-1], controls)
    f = step(problem, states[:-1], controls)
    X_prev = np.vstack([x, X[1:-1]])
    predicted = (
        f
        + np.einsum("tij,tj->ti", A, X_prev - states[:-1])
        + np.einsum("tij,tj->ti", B, U - controls)
    )
    np.testing.assert_allclose(X[1:], predicted, atol=1e-6)
    assert np.all(problem.u_lower <= U) and np.all(problem.u_upper >= U)
    margins = cec.margins(problem, ctrl.settings)
    for i in range(ctrl.settings.horizon):
        for obstacle in problem.obstacles:
            normal, offset = cec.obstacle_halfspace(
                np.array(obstacle.center), obstacle.radius + margins[i], states[i + 1]
            )
            # n'p >= offset - s, and s is charged at 1000/m: it must be (nearly) zero here
            assert normal @ X[i + 1, :2] >= offset - 1e-5
    assert result.info["max_slack"] < 1e-6


@pytest.fixture(scope="module")
def ipopt_optima(problem):
    pytest.importorskip("casadi")
    if importlib.util.find_spec("mpc_zoo.controllers.nlp") is None:
        pytest.skip("the NLP controller is not in this tree")
    from mpc_zoo.controllers.nlp import NLPController

    optima = {}
    for t, x in (NEAR_OBSTACLE, FREE_SPACE):
        nlp = NLPController(
            problem,
            solver="ipopt",
            solver_options={"tol": 1e-10, "acceptable_iter": 0},
            max_iter=500,
        )
        result = nlp.step(t, x)
        assert result.status == Status.OK, result.solver_status
        optima[t] = result.plan_controls
    return optima


@pytest.mark.parametrize("backend", ["osqp", "clarabel"])
@pytest.mark.parametrize("instance", [NEAR_OBSTACLE, FREE_SPACE], ids=["obstacle", "free"])
def test_full_sqp_converges_to_the_ipopt_optimum(problem, ipopt_optima, backend, instance):
    t, x = instance
    # Controls to 1e-3 need QPs solved well below that: polished OSQP (qp_tol <= 1e-6).
    ctrl = SQPController(
        problem, mode="sqp", backend=backend, tol=1e-9, max_sqp_iter=100, qp_tol=1e-9
    )
    result = ctrl.step(t, x)
    assert result.status == Status.OK
    assert "converged" in result.solver_status
    np.testing.assert_allclose(result.plan_controls, ipopt_optima[t], atol=1e-3)
    settings = ctrl.settings
    sqp_value = cec.objective(problem, settings, t, x, result.plan_controls)
    ipopt_value = cec.objective(problem, settings, t, x, ipopt_optima[t])
    # SQP stops once the predicted decrease is below the QP's accuracy (here 1e-9)
    assert sqp_value == pytest.approx(ipopt_value, rel=1e-4)


def test_sqp_improves_on_one_rti_iteration(problem):
    t, x = NEAR_OBSTACLE
    settings = cec.resolve_settings()
    rti = SQPController(problem, mode="rti").step(t, x)
    sqp = SQPController(problem, mode="sqp", backend="clarabel").step(t, x)
    guess = cec.feasible_guess(problem, settings, t, x)[1]
    values = [
        cec.objective(problem, settings, t, x, c)
        for c in (guess, rti.plan_controls, sqp.plan_controls)
    ]
    assert values[2] <= values[1] + 1e-9
    assert values[2] < values[0]
    assert sqp.info["sqp_iterations"] > 1


@pytest.mark.parametrize("backend", ["osqp", "clarabel"])
def test_infeasible_linearisation_is_absorbed_by_the_slacks(problem, backend):
    """The robot 0.05 m from C1's edge (margin 0.16 m) and facing its centre: v >= 0, so
    no control puts x_1 outside the inflated circle. The QP is still solved: the slack of
    the first stage pays at least the unavoidable 0.16 - 0.05 = 0.11 m."""
    obstacle = problem.obstacles[0]
    center = np.array(obstacle.center)
    x = np.array([center[0] + obstacle.radius + 0.05, center[1], math.pi])
    ctrl = SQPController(problem, backend=backend, qp_tol=1e-8)
    result = ctrl.step(10, x)
    assert result.status == Status.OK, result.solver_status
    margin = cec.margins(problem, ctrl.settings)[0]
    assert result.info["first_stage_slack"] >= margin - 0.05 - 1e-4
    assert np.all(np.isfinite(result.control)) and np.all(np.isfinite(result.plan_states))


@pytest.mark.parametrize("backend", ["osqp", "clarabel"])
def test_map_bounds_are_hard_bounds_of_the_qp(problem, backend):
    """With the map shrunk to [-1.5, 1.5]^2 the free-space plan (which reaches y = 1.91
    without it) runs along the upper bound instead of crossing it: no slack, no penalty."""
    t, x = FREE_SPACE
    ctrl = SQPController(problem, backend=backend, qp_tol=1e-9, map_margin=1.5)
    lower, upper = cec.map_bounds(problem, ctrl.settings, x)
    np.testing.assert_allclose(upper, [1.5, 1.5])
    states, controls = _nominal(problem, ctrl.settings, t, x)
    result = ctrl.solve_linearised(t, x, states, controls)
    assert result.status == Status.OK, result.solver_status
    assert "max_map_slack" not in result.info
    p = result.plan_states[1:, :2]
    assert np.all(p >= lower - 1e-7) and np.all(p <= upper + 1e-7)
    assert p[:, 1].max() == pytest.approx(1.5, abs=1e-7)  # active
    free = SQPController(problem, backend=backend, qp_tol=1e-9).solve_linearised(
        t, x, states, controls
    )
    assert free.plan_states[1:, 1].max() > 1.5 + 0.1  # the bound changed the plan


@pytest.mark.parametrize("mode", ["rti", "sqp"])
@pytest.mark.parametrize("backend", ["osqp", "clarabel"])
def test_a_state_outside_the_map_still_solves(problem, backend, mode):
    """Noise has pushed the robot 0.05 m past the map edge, facing out. The bounds are
    widened to contain it (cec.map_bounds), so the QP is feasible: it stops (v = 0) and
    turns, and the plan does not go further out."""
    x = np.array([problem.map_max[0] + 0.05, 0.0, 0.0])
    ctrl = SQPController(problem, backend=backend, mode=mode, map_margin=0.1)
    lower, upper = cec.map_bounds(problem, ctrl.settings, x)
    assert upper[0] == pytest.approx(x[0]) and upper[1] == pytest.approx(2.9)
    result = ctrl.step(10, x)
    assert result.status == Status.OK, result.solver_status
    p = result.plan_states[1:, :2]
    assert np.all(p >= lower - 1e-4) and np.all(p <= upper + 1e-4)
    assert result.control[0] == pytest.approx(0.0, abs=1e-4)
    if mode == "sqp":
        # the merit is the shared objective, with nothing added for the map
        assert result.info["merit"] == pytest.approx(
            cec.objective(problem, ctrl.settings, 10, x, result.plan_controls)
        )


def _fail_qp_solves_at(monkeypatch, ctrl: SQPController, steps: set[int]) -> None:
    """Make the backend report a failed QP at the given control steps (counted by the
    controller's step calls, t = 0, 1, ...), on the numpy fill's path (``solve``) and on
    the compiled fill's (``solve_bound``) alike."""
    step = ctrl.step
    current = {"t": -1}

    def counting_step(t, x):
        current["t"] = int(t)
        return step(t, x)

    def failing(solve):
        def wrapped(data):
            if current["t"] in steps:
                return QPResult(x=None, ok=False, status="injected failure")
            return solve(data)

        return wrapped

    monkeypatch.setattr(ctrl, "step", counting_step)
    for method in ("solve", "solve_bound"):
        monkeypatch.setattr(ctrl._backend, method, failing(getattr(ctrl._backend, method)))


def test_injected_failure_falls_back_to_the_shifted_plan(problem, monkeypatch):
    ctrl = SQPController(problem)
    _fail_qp_solves_at(monkeypatch, ctrl, {3})
    rollout = simulate(ctrl, seed=0, n_steps=6)
    statuses = [r.status for r in rollout.results]
    assert statuses == [Status.OK] * 3 + [Status.FALLBACK] + [Status.OK] * 2
    before, failed = rollout.results[2], rollout.results[3]
    np.testing.assert_allclose(failed.control, before.plan_controls[1])
    assert failed.solver_status.endswith("injected failure")
    assert np.all(np.isfinite(rollout.controls))
    assert failed.plan_controls is not None and np.all(np.isfinite(failed.plan_controls))


def test_failure_without_a_plan_gives_the_safe_control(problem, monkeypatch):
    ctrl = SQPController(problem)
    _fail_qp_solves_at(monkeypatch, ctrl, {0})
    result = ctrl.step(0, np.array(problem.x0))
    assert result.status == Status.FAILED
    np.testing.assert_array_equal(result.control, problem.safe_control)


def test_a_real_iteration_limit_is_a_failure(problem):
    ctrl = SQPController(problem, backend="osqp", qp_max_iter=1)
    result = ctrl.step(0, np.array(problem.x0))
    assert result.status == Status.FAILED
    assert "maximum iterations" in result.solver_status
    assert np.all(np.isfinite(result.control))


def test_unknown_backend_lists_the_installed_ones(problem):
    with pytest.raises(ValueError, match=r"installed: .*osqp.*clarabel"):
        SQPController(problem, backend="no-such-qp-solver")


@pytest.mark.parametrize(
    ("setting", "value"),
    [("mode", "newton"), ("tol", -1.0), ("max_sqp_iter", 0), ("qp_tol", 0.0), ("horizont", 3)],
)
def test_bad_settings_name_the_field(problem, setting, value):
    with pytest.raises(ValueError, match=setting):
        SQPController(problem, **{setting: value})


def test_solve_linearised_checks_shapes(problem):
    ctrl = SQPController(problem)
    with pytest.raises(ValueError, match="nominal_states"):
        ctrl.solve_linearised(0, problem.x0, np.zeros((3, 3)), np.zeros((15, 2)))


def test_shorter_horizon_and_rebind(problem):
    ctrl = SQPController(problem, horizon=5)
    result = ctrl.step(0, np.array(problem.x0))
    assert result.plan_controls.shape == (5, 2) and result.plan_states.shape == (6, 3)
    other = Problem(obstacles=(((-2.0, -2.0), 0.5),))
    ctrl.reset(problem=other)
    result = ctrl.step(0, np.array(other.x0))
    assert result.status == Status.OK and ctrl.structure.n == 5 * (2 + 3 + 1)


def test_an_episode_does_not_depend_on_the_one_before(problem):
    ctrl = SQPController(problem)
    first = simulate(ctrl, seed=3, n_steps=10)
    simulate(ctrl, seed=4, n_steps=10)
    again = simulate(ctrl, seed=3, n_steps=10)
    # equal to round-off: OSQP's factorisation is redone after a reset
    np.testing.assert_allclose(first.controls, again.controls, rtol=0, atol=1e-9)


def test_clarabel_time_is_the_solver_call_and_its_own_clock_is_reported_apart(problem):
    """solve_time is the perf_counter span of the solver call, inside the step; Clarabel's
    own reported time is kept in its own field."""
    ctrl = SQPController(problem, mode="sqp", backend="clarabel")
    x = np.array(problem.x0)
    for t in range(3):
        result = ctrl.step(t, x)
        assert result.status == Status.OK
        assert result.build_time + result.solve_time <= result.step_time
        assert np.isfinite(result.solver_reported_time) and result.solver_reported_time > 0
        x = result.plan_states[1]
