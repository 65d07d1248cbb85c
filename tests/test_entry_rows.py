"""``first_stage_entry``: x_1's rows taken where the measured heading's ray enters an
obstacle, for a robot already inside that obstacle's margin.

x_1 can only move along that ray (``p_1 = p_0 + v_0 dt h_0``), and before the entry point
the margin's violation only grows with ``v_0``. The rows must say so, and be exact at the
entry point, where the bound on ``v_0`` stops x_1; a row taken at a nominal x_1 beyond the
entry can say the opposite (the ``ltv-osqp`` collision of seed 11023, docs/safety.md).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from mpc_zoo import cec as cec_module
from mpc_zoo.cec import CECProblem, CECSettings, Nominal, resolve_settings
from mpc_zoo.controllers import make
from mpc_zoo.model import Problem
from mpc_zoo.simulate import simulate

PROBLEM = Problem()
C2 = np.array(PROBLEM.obstacles[1].center)
RADIUS = PROBLEM.obstacles[1].radius


def _facing_c2(entry_rows: bool) -> tuple[CECProblem, np.ndarray, Nominal]:
    """A robot 0.12 m from C2 (inside its margin) heading 30 degrees off its centre, so
    that its ray enters C2, and a nominal whose x_1 lies beyond the ray's nearest point."""
    cec = CECProblem(PROBLEM, resolve_settings("tuned", first_stage_entry=entry_rows))
    bearing = 0.3
    x = np.r_[C2 + (RADIUS + 0.12) * np.array([math.cos(bearing), math.sin(bearing)]), 0.0]
    x[2] = bearing + math.pi - math.radians(30.0)
    heading = np.array([math.cos(x[2]), math.sin(x[2])])
    controls = np.tile([0.5, 0.0], (cec.horizon, 1))
    states = cec.rollout(x, controls)
    states[1, :2] = x[:2] + 0.8 * heading  # past the ray's nearest point, 0.537 m on
    return cec, x, Nominal(states, controls, "test")


def _first_stage_violation(cec: CECProblem, x: np.ndarray, nominal: Nominal, speeds):
    """The slack x_1's rows for C2 ask for at each v_0 (main and base rows)."""
    qp = cec.linearise(0, x, nominal)
    heading = np.array([math.cos(x[2]), math.sin(x[2])])
    theta_1 = nominal.states[1, 2]
    main, base = [], []
    for v in speeds:
        p1 = x[:2] + v * cec.problem.dt * heading
        heading_term = qp.heading_coefficients[0, 1] * theta_1
        main.append(qp.bounds[0, 1] - qp.normals[0, 1] @ p1 - heading_term)
        base.append(qp.base_bounds[0, 1] - qp.base_normals[0, 1] @ p1)
    return qp, np.array(main), np.array(base)


def test_the_default_takes_the_entry_rows_and_the_setting_is_validated() -> None:
    assert resolve_settings() == resolve_settings("tuned-gradient", first_stage_entry=True)
    assert resolve_settings().first_stage_entry
    with pytest.raises(ValueError, match="first_stage_entry"):
        CECSettings(first_stage_entry="yes")  # type: ignore[arg-type]


def test_a_nominal_beyond_the_entry_misleads_the_old_rows() -> None:
    cec, x, nominal = _facing_c2(entry_rows=False)
    limit = cec.first_speed_limit(x)
    assert 0.0 < limit < 1.0
    _, main, base = _first_stage_violation(cec, x, nominal, np.linspace(0.0, limit, 5))
    # the nominal's tangent says that driving on toward C2 reduces the violation
    assert np.all(np.diff(main) < 0.0) and np.all(np.diff(base) < 0.0)


def test_the_entry_rows_grow_with_speed_and_are_exact_at_the_entry_point() -> None:
    cec, x, nominal = _facing_c2(entry_rows=True)
    limit = cec.first_speed_limit(x)
    speeds = np.linspace(0.0, limit, 5)
    qp, main, base = _first_stage_violation(cec, x, nominal, speeds)
    assert np.all(np.diff(main) > 0.0) and np.all(np.diff(base) > 0.0)
    # at the entry point x_1 is on C2's edge: the base row's violation is its whole margin
    base_margin = cec.inflated_radii[0, 1] - RADIUS
    assert base[-1] == pytest.approx(base_margin, abs=1e-12)
    # and the tangent is conservative along the ray (the distance is convex in v_0)
    heading = np.array([math.cos(x[2]), math.sin(x[2])])
    for v, violation in zip(speeds, base, strict=True):
        true = cec.inflated_radii[0, 1] - np.linalg.norm(x[:2] + v * 0.5 * heading - C2)
        assert violation >= true - 1e-12
    # standing still stays feasible under the (shared) slack's cap
    assert max(main[0], base[0]) <= qp.slack_caps[0, 1]


def test_rows_of_an_obstacle_the_ray_misses_or_the_robot_is_outside_of_are_unchanged() -> None:
    on, x, nominal = _facing_c2(entry_rows=True)
    off = CECProblem(PROBLEM, resolve_settings("tuned", first_stage_entry=False))
    turned = x.copy()
    turned[2] += math.pi / 2  # side-on: the ray misses C2
    for state in (turned, np.r_[C2 + np.array([1.5, 0.0]), math.pi]):  # outside the margin
        a, b = on.linearise(0, state, nominal), off.linearise(0, state, nominal)
        np.testing.assert_array_equal(a.normals, b.normals)
        np.testing.assert_array_equal(a.bounds, b.bounds)
        np.testing.assert_array_equal(a.base_bounds, b.base_bounds)
    assert np.isinf(cec_module.ray_entries(turned, C2[None], np.array([RADIUS]))).all()


def test_the_recorded_collision_is_gone() -> None:
    # rti-clarabel drives ltv-osqp's path on crn seed 11023 (docs/safety.md): into C2
    # with the nominal's rows (the previous default), past it with the entry rows
    old = simulate(make("rti-clarabel", preset="tuned-gradient"), seed=11023, noise="crn")
    new = simulate(make("rti-clarabel"), seed=11023, noise="crn")
    assert old.metrics()["collision_steps"] >= 1
    assert new.metrics()["collision_steps"] == 0
    assert new.metrics()["min_clearance"] > 0.0
