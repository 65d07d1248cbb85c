"""``hard_obstacles``: no plan cuts into an obstacle, and standing still stays feasible."""

from __future__ import annotations

import math

import numpy as np
import pytest

import mpc_zoo.controllers as controllers
from mpc_zoo.cec import CECProblem, CECSettings, Nominal, resolve_settings
from mpc_zoo.controllers.base import Status
from mpc_zoo.model import Problem, step
from mpc_zoo.simulate import simulate

PROBLEM = Problem()
C2 = np.array(PROBLEM.obstacles[1].center)
RADIUS = PROBLEM.obstacles[1].radius


def clearance(p: np.ndarray) -> float:
    return min(
        math.hypot(p[0] - o.center[0], p[1] - o.center[1]) - o.radius for o in PROBLEM.obstacles
    )


def hard_problem(**changes: object) -> CECProblem:
    return CECProblem(PROBLEM, resolve_settings("tuned-risk", hard_obstacles=True, **changes))


def test_tuned_safe_is_tuned_risk_with_hard_obstacles() -> None:
    assert resolve_settings("tuned-safe") == resolve_settings("tuned-risk", hard_obstacles=True)
    assert "tuned-safe" in controllers.make("nlp-fatrop").preset_names  # type: ignore[attr-defined]


def test_the_setting_is_validated() -> None:
    with pytest.raises(ValueError, match="hard_obstacles"):
        CECSettings(hard_obstacles="yes")  # type: ignore[arg-type]


def test_core_allowance_is_how_deep_the_robot_already_is() -> None:
    cec = hard_problem()
    outside = np.array([C2[0] + RADIUS + 0.1, C2[1], 0.0])
    inside = np.array([C2[0] + RADIUS - 0.03, C2[1], 0.0])
    assert np.all(cec.core_allowance(outside) == 0.0)
    assert cec.core_allowance(inside)[1] == pytest.approx(0.03)
    assert cec.core_allowance(inside)[0] == 0.0


def test_first_speed_limit_stops_x1_at_the_obstacle_it_faces() -> None:
    cec = hard_problem()
    gap = 0.2
    facing = np.array([C2[0] + RADIUS + gap, C2[1], math.pi])
    assert cec.first_speed_limit(facing) == pytest.approx(gap / PROBLEM.dt)
    away = facing.copy()
    away[2] = 0.0
    assert cec.first_speed_limit(away) == math.inf
    x1 = step(PROBLEM, facing, np.array([cec.first_speed_limit(facing), 0.0]), np.zeros(3))
    assert clearance(x1) == pytest.approx(0.0, abs=1e-12)


def _through_c2(cec: CECProblem, x: np.ndarray) -> Nominal:
    """Full speed straight on from ``x``: through C2 when ``x`` faces it."""
    controls = np.tile([PROBLEM.u_upper[0], 0.0], (cec.horizon, 1))
    return Nominal(cec.rollout(x, controls), controls, "test")


def test_standing_still_meets_every_capped_half_space() -> None:
    cec = hard_problem()
    x = np.array([C2[0] + RADIUS + 0.05, C2[1] + 0.1, math.pi])  # inside the margin
    lin = cec.linearise(100, x, _through_c2(cec, x))
    assert lin.slack_caps is not None
    # standing still: every predicted position is x's, each slack at most its cap
    needed = np.maximum(0.0, lin.bounds - lin.normals @ x[:2])
    assert np.all(needed <= lin.slack_caps + 1e-12)
    assert np.all(lin.slack_caps >= cec.margins[:, None] - 1e-12)


@pytest.mark.parametrize("name", ["rti-osqp", "rti-clarabel", "ltv-osqp"])
def test_a_linearised_step_never_cuts_into_the_obstacle(name: str) -> None:
    # The robot faces C2 from just outside it and the nominal drives straight through:
    # without hard obstacles the QP may take its slack and step inside.
    x = np.array([C2[0] + RADIUS + 0.12, C2[1] + 0.05, math.pi + 0.2])
    first_clearance = {}
    for hard in (False, True):
        ctrl = controllers.make(name, preset="tuned-risk", hard_obstacles=hard)
        ctrl.reset(seed=0)
        nominal = _through_c2(ctrl.cec, x)  # type: ignore[attr-defined]
        result = ctrl.solve_linearised(  # type: ignore[attr-defined]
            100, x, nominal.states, nominal.controls
        )
        assert result.status == Status.OK
        x1 = step(PROBLEM, x, result.control, np.zeros(3))
        first_clearance[hard] = clearance(x1)
    assert first_clearance[True] >= -1e-6
    assert first_clearance[False] < first_clearance[True]


@pytest.mark.parametrize("name", ["nlp-ipopt", "nlp-fatrop"])
def test_the_nlp_no_longer_drives_into_c2_on_the_recorded_episode(name: str) -> None:
    # Course noise seed 10960: under the risk margin the warm-started NLP planned a
    # full-speed step into C2 at t = 111 (nlp-fatrop's one collision in its 2000 tuned-risk
    # episodes of results/safety/fatrop-1000).
    minimum = {}
    for hard in (False, True):
        ctrl = controllers.make(name, preset="tuned-risk", hard_obstacles=hard)
        rollout = simulate(ctrl, seed=10960, noise="course", n_steps=114)
        minimum[hard] = min(clearance(x) for x in rollout.states)
        assert all(np.all(np.isfinite(r.control)) for r in rollout.results)
    assert minimum[False] < 0.0
    assert minimum[True] >= 0.0


def test_a_failed_warm_solve_is_retried_standing_still(monkeypatch: pytest.MonkeyPatch) -> None:
    ctrl = controllers.make("nlp-ipopt", preset="tuned-risk", hard_obstacles=True)
    ctrl.reset(seed=0)
    real = type(ctrl)._solve_once  # type: ignore[attr-defined]
    calls: list[int] = []

    def first_fails(self, call, times):  # type: ignore[no-untyped-def]
        calls.append(1)
        outcome = real(self, call, times)
        return (False, outcome[1], "planted failure") if len(calls) == 1 else outcome

    monkeypatch.setattr(type(ctrl), "_solve_once", first_fails)
    result = ctrl.step(0, PROBLEM.x0_array)
    assert len(calls) == 2
    assert result.status == Status.OK
    assert "retried standing still" in result.solver_status


def test_the_peers_refuse_hard_obstacles() -> None:
    if "peer-rockit-ipopt" not in controllers.available():
        pytest.skip("rockit is not installed (pip install -e '.[peers]')")
    with pytest.raises(controllers.ControllerError, match="hard_obstacles"):
        controllers.make("peer-rockit-ipopt", hard_obstacles=True)
