"""The admissible rule of GPI's lookahead (``lookahead_admissible``).

With the rule on, the lookahead minimises over the speeds whose mean next world position
lies outside the MDP's unsafe set, or where none does, the least deep ones; off (the
default) it is the lookahead it always was.
"""

from __future__ import annotations

import numpy as np
import pytest

from mpc_zoo.controllers.gpi import GPIController, GPILookaheadRule
from mpc_zoo.controllers.provisional import GPI_LOOKAHEAD_51_SPEC
from mpc_zoo.gpi.continuous.admissible import TOLERANCE
from mpc_zoo.model import FloatArray, Problem, error_step, reference, wrap_angle


def _lookahead(problem: Problem, **options: bool) -> GPIController:
    return GPIController(
        problem, preset="tiny", lookahead=True, cache=False, progress=False, **options
    )


def _band_states(problem: Problem, ctrl: GPIController) -> list[tuple[int, FloatArray]]:
    """States in the margin band of each obstacle (half the margin out of it), heading
    at the obstacle's centre, at the step where the reference passes nearest to it."""
    margin = ctrl._unsafe.radii - problem.obstacle_radii
    steps = np.arange(problem.reference_period or 1)
    refs = reference(problem, steps)
    states = []
    for centre, radius, m in zip(
        problem.obstacle_centers, problem.obstacle_radii, margin, strict=True
    ):
        t = int(np.argmin(np.hypot(*(refs[:, :2] - centre).T)))
        for phi in np.linspace(0.0, 2.0 * np.pi, 8, endpoint=False):
            outward = np.array([np.cos(phi), np.sin(phi)])
            p = centre + (radius + 0.5 * m) * outward
            states.append((t, np.array([p[0], p[1], wrap_angle(phi + np.pi)])))
    return states


def _violation(
    problem: Problem, ctrl: GPIController, t: int, x: FloatArray, v: FloatArray
) -> FloatArray:
    """How deep the mean next world position of speeds ``v`` lies in the unsafe set."""
    e = x - reference(problem, t)
    e[2] = wrap_angle(e[2])
    means = error_step(problem, t, e, np.stack([v, np.zeros_like(v)], -1))
    return ctrl.speed_violations(t, means)


def test_in_the_margin_band_the_chosen_mean_is_no_deeper_than_any_candidates(
    problem: Problem,
) -> None:
    ctrl, off = _lookahead(problem, lookahead_admissible=True), _lookahead(problem)
    speeds = np.unique(ctrl._candidates[:, 0])
    deeper_off = 0
    for t, x in _band_states(problem, ctrl):
        every = _violation(problem, ctrl, t, x, speeds)
        assert every.min() > 0.0  # every candidate's mean is in the inflated obstacle
        u = ctrl.compute(t, x).control
        chosen = _violation(problem, ctrl, t, x, u[:1])[0]
        assert chosen <= every.min() + TOLERANCE
        unruled = _violation(problem, ctrl, t, x, off.compute(t, x).control[:1])[0]
        deeper_off += bool(unruled > every.min() + TOLERANCE)
    # Without the rule the saturated charge drives into the obstacle at some of them.
    assert deeper_off > 0


def test_the_violation_is_the_world_position_of_the_error_mean(problem: Problem) -> None:
    # The error is the position minus the reference, unrotated: the mean world position
    # of a step is the plant's own step from the state.
    ctrl = _lookahead(problem, lookahead_admissible=True)
    t, x = _band_states(problem, ctrl)[0]
    v = np.array([0.0, 0.5, 1.0])
    world = x[:2] + problem.dt * v[:, None] * np.array([np.cos(x[2]), np.sin(x[2])])
    expected = ctrl._unsafe.violation(world[:, 0], world[:, 1])
    np.testing.assert_allclose(_violation(problem, ctrl, t, x, v), expected, atol=1e-12)


def test_off_the_lookahead_is_unchanged(problem: Problem) -> None:
    plain, off = _lookahead(problem), _lookahead(problem, lookahead_admissible=False)
    on = _lookahead(problem, lookahead_admissible=True)
    assert plain.lookahead_rule == off.lookahead_rule == GPILookaheadRule(admissible=False)
    band = _band_states(problem, plain)
    rng = np.random.default_rng(3)
    # States near the reference, far from the obstacles at these steps or not.
    free = [
        (int(t), reference(problem, int(t)) + rng.normal(0.0, [0.1, 0.1, 0.3]))
        for t in rng.integers(0, problem.reference_period or 1, 20)
    ]
    for t, x in band + free:
        a, b = plain.compute(t, x), off.compute(t, x)
        np.testing.assert_array_equal(a.control, b.control)
        assert a.info["value"] == b.info["value"]
    # Where every candidate's mean is outside the unsafe set, the rule changes nothing.
    speeds = np.unique(plain._candidates[:, 0])
    clear = [(t, x) for t, x in free if _violation(problem, on, t, x, speeds).max() == 0.0]
    assert clear
    for t, x in clear:
        np.testing.assert_array_equal(on.compute(t, x).control, plain.compute(t, x).control)


def test_the_rule_is_checked(problem: Problem) -> None:
    with pytest.raises(ValueError, match="lookahead_admissible"):
        GPIController(problem, preset="tiny", cache=False, lookahead_admissible="yes")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="lookahead_admissible"):
        GPIController(problem, preset="tiny", cache=False, lookahead_admissible=True)


def test_the_51_row_uses_the_rule() -> None:
    assert GPI_LOOKAHEAD_51_SPEC.settings["lookahead_admissible"] is True
