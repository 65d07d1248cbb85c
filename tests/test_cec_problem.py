"""The CEC problem object: one formulation that every solver family translates."""

from __future__ import annotations

import numpy as np
import pytest

from mpc_zoo import cec
from mpc_zoo.cec import CECProblem, LinearisedQP, jacobian_structure
from mpc_zoo.model import Problem, error_state, jacobians, rollout_nominal, step
from mpc_zoo.presets import COST_WEIGHTS
from mpc_zoo.proportional import SPEED_GAIN, proportional_law

# Next to C1 inside its margin while the reference runs through it (a closed-loop state).
NEAR_OBSTACLE = (58, np.array([-1.412, -1.93, 6.185]))
# Heading for C2 (centre (1, 2), radius 0.5) from below: the guess enters its margin.
TOWARD_C2 = (7, np.array([1.0, 1.1, np.pi / 2]))


@pytest.fixture(scope="module")
def problem() -> CECProblem:
    # the plain tangent half-spaces (the default's heading-aware rows: test_heading_gradient)
    return CECProblem(Problem(), cec.resolve_settings("sigma-margin"))


def test_rollout_is_the_models_dynamics_to_the_last_bit(problem: CECProblem) -> None:
    rng = np.random.default_rng(3)
    for _ in range(20):
        x = rng.uniform(-3.0, 3.0, 3) * [1.0, 1.0, 5.0]
        controls = rng.uniform(problem.u_lower, problem.u_upper, (problem.horizon, 2))
        np.testing.assert_array_equal(
            problem.rollout(x, controls), rollout_nominal(problem.problem, x, controls)
        )


def test_jacobian_structure_agrees_with_the_analytic_jacobians() -> None:
    model = Problem(dt=0.3)
    structure = jacobian_structure(model)
    rng = np.random.default_rng(0)
    A, B = jacobians(model, rng.normal(size=(50, 3)), rng.normal(size=(50, 2)))
    for J, varies, constant in (
        (A, structure.A_varies, structure.A_constant),
        (B, structure.B_varies, structure.B_constant),
    ):
        np.testing.assert_array_equal(J[:, ~varies], np.tile(constant[~varies], (50, 1)))
        assert np.all(np.ptp(J[:, varies], axis=0) > 0)
    assert structure.B_constant[2, 1] == pytest.approx(0.3)  # omega enters as dt * omega


def _linearised(problem: CECProblem) -> tuple[int, np.ndarray, LinearisedQP]:
    t, x = TOWARD_C2
    return t, x, problem.linearise(t, x, problem.feasible_guess(t, x))


def test_linearisation_is_exact_at_the_nominal(problem: CECProblem) -> None:
    _, x, lin = _linearised(problem)
    xb, ub = lin.nominal.states[:-1], lin.nominal.controls
    # the affine dynamics pass through the nominal
    np.testing.assert_allclose(
        lin.offsets + np.einsum("tij,tj->ti", lin.A, xb) + np.einsum("tij,tj->ti", lin.B, ub),
        step(problem.problem, xb, ub),
        atol=1e-14,
    )
    np.testing.assert_allclose(lin.nominal_next, lin.nominal.states[1:], atol=1e-14)
    # the half-spaces are the shared tangent ones, the map bounds the shared ones
    normals, bounds = cec.obstacle_halfspaces(
        problem.obstacle_centers, problem.inflated_radii, lin.nominal.states[1:, :2]
    )
    np.testing.assert_array_equal(lin.normals, normals)
    np.testing.assert_array_equal(lin.bounds, bounds)
    lower, upper = cec.map_bounds(problem.problem, problem.settings, x)
    np.testing.assert_array_equal(lin.map_lower, lower)
    np.testing.assert_array_equal(lin.map_upper, upper)


def _least_slacks(lin: LinearisedQP) -> np.ndarray:
    states = lin.nominal.states[1:]
    rows = np.einsum("tmi,ti->tm", lin.normals, states[:, :2])
    if lin.heading_coefficients is not None:
        rows = rows + lin.heading_coefficients * states[:, 2, None]
    return np.maximum(0.0, lin.bounds - rows)


def _model_cost(problem: CECProblem, lin: LinearisedQP) -> float:
    """LinearisedQP's documented cost at its own nominal, the slacks at their least."""
    states, controls = lin.nominal.states[1:], lin.nominal.controls
    refs = lin.reference.references
    w = problem.state_weights
    p = states[:, :2] - refs[:, :2]
    position = w * np.einsum("ti,ij,tj->t", p, problem.weights.Q, p)
    heading = w * problem.weights.q * lin.heading_versine**2
    control = problem.discounts * np.einsum("ti,ij,tj->t", controls, problem.weights.R, controls)
    slacks = _least_slacks(lin)
    return float(np.sum(position + heading + control) + problem.slack_weights @ slacks.sum(1))


def test_linearised_cost_at_the_nominal_is_the_exact_objective(problem: CECProblem) -> None:
    t, x, lin = _linearised(problem)
    assert _least_slacks(lin).max() > 0, "the nominal should violate a margin somewhere"
    exact = problem.objective(t, x, lin.nominal.controls)
    assert _model_cost(problem, lin) == pytest.approx(exact, rel=1e-12)


def test_the_defaults_linearised_cost_at_the_nominal_is_the_exact_objective() -> None:
    # the heading-aware margin's rows are exact at the nominal too; x_1's ray half-space
    # (exact_first_stage) is exact along the ray, not in value, so it is off here
    problem = CECProblem(Problem(), cec.resolve_settings(exact_first_stage=False))
    t, x, lin = _linearised(problem)
    assert lin.heading_coefficients is not None
    assert _least_slacks(lin).max() > 0, "the nominal should violate a margin somewhere"
    exact = problem.objective(t, x, lin.nominal.controls)
    assert _model_cost(problem, lin) == pytest.approx(exact, rel=1e-12)


def test_reference_forms_are_the_weighted_window(problem: CECProblem) -> None:
    t = 97  # the window wraps past the end of the period
    terms = problem.reference_terms(t)
    refs = cec.horizon_references(problem.problem, t, problem.horizon)[1:]
    np.testing.assert_array_equal(terms.references, refs)
    np.testing.assert_array_equal(problem.reference_parameters(t), refs.ravel())
    w = problem.state_weights[:, None]
    np.testing.assert_allclose(terms.position_linear, -2.0 * w * refs[:, :2] @ problem.weights.Q)
    L = problem.Q_factor
    np.testing.assert_allclose(L @ L.T, problem.weights.Q)
    np.testing.assert_allclose(terms.weighted_references, np.sqrt(w) * refs[:, :2] @ L)
    assert problem.reference_terms(t + 100) is terms  # cached per phase


def test_symbolic_nlp_pieces_give_the_exact_objective(problem: CECProblem) -> None:
    """The CasADi costs the NLP is built from, evaluated on a rollout with the least
    slacks, equal the numeric objective of mpc_zoo.cec.cost."""
    import casadi as ca

    t, x = NEAR_OBSTACLE
    guess = problem.feasible_guess(t, x)
    refs = problem.reference_terms(t).references
    slacks = problem.constraint_violation(guess.states)
    total = 0.0
    for i in range(problem.horizon):
        total += float(ca.evalf(problem.control_cost_symbolic(i, ca.DM(guess.controls[i]))))
        x_next, s_next = ca.DM(guess.states[i + 1]), ca.DM(slacks[i])
        total += float(
            ca.evalf(problem.stage_state_cost_symbolic(i, x_next, s_next, ca.DM(refs[i])))
        )
        gap = problem.dynamics_gap_symbolic(
            ca.DM(guess.states[i]), ca.DM(guess.controls[i]), x_next
        )
        np.testing.assert_allclose(np.asarray(ca.evalf(gap)).ravel(), 0.0, atol=1e-14)
        rows = problem.obstacle_constraints_symbolic(i, x_next, s_next)
        assert min(float(ca.evalf(row)) for row in rows) >= -1e-12
    terminal = problem.terminal_cost_symbolic(ca.DM(guess.states[-1]), ca.DM(refs[-1]))
    assert terminal is not None  # the tuned preset has a terminal weight
    total += float(ca.evalf(terminal))
    assert total == pytest.approx(problem.objective(t, x, guess.controls), rel=1e-12)


def test_no_terminal_term_without_a_terminal_weight() -> None:
    seed = CECProblem(Problem(), cec.resolve_settings("seed"))
    assert seed.terminal_cost_symbolic(np.zeros(3), np.zeros(3)) is None


def test_feasible_guess_is_the_baseline_law_rolled_out(problem: CECProblem) -> None:
    t, x = 5, np.array([1.0, 0.2, 0.3])
    guess = problem.feasible_guess(t, x)
    assert guess.source == "feasible-guess"
    for i in range(problem.horizon):
        np.testing.assert_array_equal(
            guess.controls[i], proportional_law(problem.problem, t + i, guess.states[i])
        )
    # the speed law's gain is the course's (the baseline controller's too)
    ref = error_state(problem.problem, t, x)
    expected_v = min(SPEED_GAIN * float(np.hypot(ref[0], ref[1])), problem.u_upper[0])
    assert guess.controls[0, 0] == pytest.approx(expected_v)


def test_presets_take_their_weights_from_the_shared_table() -> None:
    for name in ("seed", "tuned"):
        settings = cec.PRESETS[name]
        for field, value in COST_WEIGHTS[name].all_fields().items():
            assert getattr(settings, field) == value
    assert cec.DEFAULT_PRESET == "tuned"


def test_the_problems_numbers_are_the_free_functions(problem: CECProblem) -> None:
    """The map bounds, objective, violation and first guess have one home, the functions
    of mpc_zoo.cec; the problem object hands them its problem and settings."""
    t, x = NEAR_OBSTACLE
    model, settings = problem.problem, problem.settings
    guess = problem.feasible_guess(t, x)
    states, controls = cec.feasible_guess(model, settings, t, x)
    np.testing.assert_array_equal(guess.states, states)
    np.testing.assert_array_equal(guess.controls, controls)
    for mine, theirs in zip(problem.map_bounds(x), cec.map_bounds(model, settings, x), strict=True):
        np.testing.assert_array_equal(mine, theirs)
    assert problem.objective(t, x, controls) == cec.objective(model, settings, t, x, controls)
    np.testing.assert_array_equal(
        problem.constraint_violation(states), cec.constraint_violation(model, settings, states)
    )
