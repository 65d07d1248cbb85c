"""``heading_room_gradient``: the heading-aware margin linearised in the QPs' obstacle rows.

The row must be the first-order model of the exact constraint ``||p - c|| - r - M(p, th)``
at the nominal, every QP family must write the same row, and standing still must stay
feasible under ``hard_obstacles``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import mpc_zoo.controllers as controllers
from mpc_zoo import cec as cec_module
from mpc_zoo.cec import CECProblem, CECSettings, Nominal, resolve_settings
from mpc_zoo.controllers.base import Status
from mpc_zoo.model import Problem
from mpc_zoo.risk import MarginModel

PROBLEM = Problem()
C2 = np.array(PROBLEM.obstacles[1].center)
RADIUS = PROBLEM.obstacles[1].radius


def _gradient_problem(**changes: object) -> CECProblem:
    return CECProblem(PROBLEM, resolve_settings("tuned-gradient", **changes))


def _towards_c2(cec: CECProblem) -> tuple[np.ndarray, Nominal]:
    """A state inside C2's margin, turning, and a nominal that swings past C2."""
    x = np.array([C2[0] + RADIUS + 0.25, C2[1] + 0.1, math.pi - 0.4])
    controls = np.tile([0.6, 0.5], (cec.horizon, 1))
    return x, Nominal(cec.rollout(x, controls), controls, "test")


def test_the_default_linearises_the_heading_room_and_keeps_the_rest_of_tuned_safe() -> None:
    assert resolve_settings("tuned-gradient") == resolve_settings(
        "tuned-safe", heading_room_gradient=True
    )
    assert resolve_settings().heading_room_gradient


def test_the_setting_is_validated() -> None:
    with pytest.raises(ValueError, match="heading_room_gradient"):
        CECSettings(heading_room_gradient="yes")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="heading_room_gradient needs heading_room"):
        CECSettings(heading_room_gradient=True)


def test_margin_gradients_match_central_differences() -> None:
    model = MarginModel(
        stage_margins=np.linspace(0.2, 0.3, 6), room_margin=0.16, turn_steps=math.pi
    )
    rng = np.random.default_rng(3)
    states = rng.uniform([-1.0, -1.0, -4.0], [1.0, 1.0, 4.0], (6, 3))
    centers = rng.uniform(-2.0, 2.0, (3, 2))
    margins, d_position, d_heading = model.state_margin_gradients(states, centers)
    assert margins == pytest.approx(model.state_margins(states, centers))
    h = 1e-6
    for axis in range(3):
        e = np.zeros(3)
        e[axis] = h
        numeric = (
            model.state_margins(states + e, centers) - model.state_margins(states - e, centers)
        ) / (2 * h)
        analytic = d_heading if axis == 2 else d_position[..., axis]
        assert analytic == pytest.approx(numeric, abs=1e-7)
    # without heading room the margin is a constant of the state
    flat = MarginModel(stage_margins=np.full(6, 0.2))
    _, d_position, d_heading = flat.state_margin_gradients(states, centers)
    assert not d_position.any() and not d_heading.any()


def test_rows_are_the_first_order_model_of_the_exact_constraint() -> None:
    cec = _gradient_problem(exact_first_stage=False)
    x, nominal = _towards_c2(cec)
    lin = cec.linearise(100, x, nominal)
    assert lin.heading_coefficients is not None
    states = nominal.states[1:]
    model, centers, radii = cec.margin_model, cec.obstacle_centers, cec.obstacle_radii

    def exact(s: np.ndarray) -> np.ndarray:
        distance = np.hypot(*(s[:, None, :2] - centers).transpose(2, 0, 1))
        return distance - radii - model.state_margins(s, centers)

    def row(s: np.ndarray) -> np.ndarray:
        return (
            np.einsum("tmi,ti->tm", lin.normals, s[:, :2])
            + lin.heading_coefficients * s[:, 2, None]
            - lin.bounds
        )

    assert row(states) == pytest.approx(exact(states), abs=1e-12)
    direction = np.random.default_rng(0).normal(size=states.shape)
    for eps in (1e-3, 1e-4):
        gap = np.abs(row(states + eps * direction) - exact(states + eps * direction)).max()
        assert gap < 50.0 * eps**2  # second order: the model's gradient is the exact one
    # the heading moves the row where the robot faces C2 (and not where it never does)
    assert np.abs(lin.heading_coefficients[:, 1]).max() > 1e-3


def test_x1_keeps_its_exact_ray_and_still_turns_its_margin() -> None:
    cec = _gradient_problem()
    x, nominal = _towards_c2(cec)
    lin = cec.linearise(100, x, nominal)
    plain = _gradient_problem(heading_room_gradient=False).linearise(100, x, nominal)
    assert lin.heading_coefficients is not None
    # where x is outside an inflated circle, the position part of x_1's row is the ray
    # half-space of the plain linearisation, and its value at the nominal heading too
    inflated = cec.obstacle_radii + cec.margin_model.state_margins(
        nominal.states[1:], cec.obstacle_centers
    )
    _, _, on_ray = cec_module.ray_halfspaces(x, cec.obstacle_centers, inflated[0])
    assert on_ray.any()
    assert lin.normals[0, on_ray] == pytest.approx(plain.normals[0, on_ray])
    theta1 = nominal.states[1, 2]
    at_nominal = lin.heading_coefficients[0] * theta1 - lin.bounds[0]
    assert at_nominal[on_ray] == pytest.approx(-plain.bounds[0, on_ray])


def test_the_base_rows_keep_the_margin_facing_no_obstacle() -> None:
    # the linearised heading room can fall below zero far from the nominal heading; the
    # base rows (sharing the slack) are the plain half-spaces of the base margin
    cec = _gradient_problem(exact_first_stage=False)
    x, nominal = _towards_c2(cec)
    lin = cec.linearise(100, x, nominal)
    assert lin.base_normals is not None and lin.base_bounds is not None
    normals, bounds = cec_module.obstacle_halfspaces(
        cec.obstacle_centers, cec.inflated_radii, nominal.states[1:, :2]
    )
    np.testing.assert_array_equal(lin.base_normals, normals)
    np.testing.assert_array_equal(lin.base_bounds, bounds)
    assert (
        _gradient_problem(heading_room_gradient=False).linearise(100, x, nominal).base_bounds
        is None
    )


def test_standing_still_meets_every_capped_row() -> None:
    cec = _gradient_problem()
    x, nominal = _towards_c2(cec)
    lin = cec.linearise(100, x, nominal)
    assert lin.slack_caps is not None and lin.heading_coefficients is not None
    assert lin.base_normals is not None and lin.base_bounds is not None
    # standing still in the linearised dynamics: positions stay x's, headings the nominal's
    lhs = lin.normals @ x[:2] + lin.heading_coefficients * nominal.states[1:, 2, None]
    needed = np.maximum(lin.bounds - lhs, lin.base_bounds - lin.base_normals @ x[:2])
    assert np.all(np.maximum(0.0, needed) <= lin.slack_caps + 1e-12)
    # the caps are the base margins wherever standing still does not need more: the base
    # rows keep the obstacle itself hard
    assert np.all(lin.slack_caps >= cec.margins[:, None] - 1e-12)


@pytest.mark.parametrize("name", ["rti-osqp", "rti-clarabel", "ltv-osqp", "ltv-clarabel"])
def test_every_qp_family_writes_the_same_rows(name: str) -> None:
    # the same linearised problem through each family: the same first control
    reference = controllers.make("rti-clarabel")
    ctrl = controllers.make(name)
    x, nominal = _towards_c2(ctrl.cec)  # type: ignore[attr-defined]
    results = []
    for c in (reference, ctrl):
        c.reset(seed=0)
        results.append(
            c.solve_linearised(100, x, nominal.states, nominal.controls)  # type: ignore[attr-defined]
        )
    assert all(r.status == Status.OK for r in results)
    # OSQP stops at 1e-4, so its plan agrees to a few cm/s (late turn rates weakly set)
    assert results[1].plan_controls == pytest.approx(results[0].plan_controls, abs=0.1)
    # and the rows matter: without the gradient the QP is another one
    plain = controllers.make("rti-clarabel", heading_room_gradient=False)
    plain.reset(seed=0)
    other = plain.solve_linearised(  # type: ignore[attr-defined]
        100, x, nominal.states, nominal.controls
    )
    assert abs(other.info["qp_objective"] - results[0].info["qp_objective"]) > 1.0


def test_the_nlp_ignores_it() -> None:
    # the NLP's rows are exact: the default, tuned-gradient and tuned-safe differ only in
    # how the linearising controllers write theirs, so they are one problem for it
    from mpc_zoo.simulate import simulate

    controls = [
        np.array(
            simulate(controllers.make("nlp-fatrop", preset=preset), seed=3, noise="course").controls
        )
        for preset in ("tuned", "tuned-gradient", "tuned-safe")
    ]
    np.testing.assert_array_equal(controls[0], controls[1])
    np.testing.assert_array_equal(controls[0], controls[2])


@pytest.mark.parametrize("name", ["rti-osqp", "ltv-osqp"])
def test_without_position_noise_there_is_no_heading_room_to_linearise(name: str) -> None:
    # a user's noise-free problem: the default's gradient rows have nothing to carry
    problem = Problem(sigma=(0.0, 0.0, 0.0))
    ctrl = controllers.make(name, problem=problem)
    assert not ctrl.cec.linearised_heading_room  # type: ignore[attr-defined]
    result = ctrl.step(0, problem.x0_array)
    assert result.status == Status.OK
