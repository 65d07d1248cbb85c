"""The contract every registered controller keeps, tested on each of them.

Besides every built-in controller, the list holds ``test-dense-cec``: a CEC controller on
a solver the package does not ship (:class:`tests.helpers_controllers.DenseQPController`,
the shared linearisation as one dense QP through quadprog), registered here with one
``ControllerSpec``. That it passes the same tests shows that a new CEC solver needs one
module and one catalog entry.
"""

from __future__ import annotations

import inspect
from collections.abc import Iterator

import numpy as np
import pytest

import mpc_zoo.controllers as controllers
from mpc_zoo.controllers.registry import ControllerSpec
from mpc_zoo.model import Problem, in_collision, outside_map
from mpc_zoo.presets import DEFAULT_PRESET
from mpc_zoo.simulate import simulate

from .conftest import ALL_CONTROLLERS, make_fast

DENSE_CEC = ControllerSpec(
    name="test-dense-cec",
    factory="tests.helpers_controllers:DenseQPController",
    description="the shared CEC linearisation as one dense QP, quadprog (test only)",
    family="cec-dense",
    requires=("qpsolvers", "quadprog"),
)
CONTRACT_CONTROLLERS = [*ALL_CONTROLLERS, DENSE_CEC.name]


@pytest.fixture(scope="module", autouse=True)
def dense_cec_registered() -> Iterator[None]:
    controllers.register(DENSE_CEC, overwrite=True)
    yield
    controllers.unregister(DENSE_CEC.name)


def test_the_dense_controller_is_available() -> None:
    assert DENSE_CEC.name in controllers.available()


@pytest.mark.parametrize("name", CONTRACT_CONTROLLERS)
def test_every_controller_honours_the_interface(name: str) -> None:
    ctrl = make_fast(name)
    x = np.array(Problem().x0)
    result = ctrl.step(0, x)
    assert result.control.shape == (2,)
    assert np.all(np.isfinite(result.control))
    assert np.all(result.control >= ctrl.problem.u_lower - 1e-12)
    assert np.all(result.control <= ctrl.problem.u_upper + 1e-12)
    assert result.step_time > 0 and result.solve_time >= 0 and result.build_time >= 0
    assert result.state_flag == ""
    u = ctrl(1, x, None)  # the course loop's signature
    assert np.shape(u) == (2,) and np.all(np.isfinite(u))


@pytest.mark.parametrize("name", CONTRACT_CONTROLLERS)
def test_every_controller_is_deterministic_over_a_short_episode(name: str) -> None:
    a = simulate(make_fast(name), seed=1, n_steps=12)
    b = simulate(make_fast(name), seed=1, n_steps=12)
    np.testing.assert_allclose(a.states, b.states, atol=1e-6)
    assert a.metrics()["n_failed"] == 0


@pytest.mark.parametrize("name", CONTRACT_CONTROLLERS)
def test_build_and_solve_are_spans_inside_the_step(name: str) -> None:
    """One clock, nested spans: the solve (and build plus solve) never exceeds the step,
    whatever the solver reports of its own time."""
    rollout = simulate(make_fast(name), seed=2, n_steps=5)
    for result in rollout.results:
        assert 0.0 <= result.solve_time <= result.step_time
        assert result.build_time >= 0.0
        assert result.build_time + result.solve_time <= result.step_time
        reported = result.solver_reported_time
        assert np.isnan(reported) or reported >= 0.0


IMPOSSIBLE_STATES = {
    # The centre of obstacle C1, where nlp-ipopt once drove at full speed with status ok.
    "in_obstacle": np.array([-2.0, -2.0, 0.0]),
    # 0.4 m past the map's right edge, facing out.
    "outside_map": np.array([3.4, 0.0, 0.0]),
}


@pytest.mark.parametrize("flag", sorted(IMPOSSIBLE_STATES))
@pytest.mark.parametrize("name", CONTRACT_CONTROLLERS)
def test_an_impossible_state_is_flagged_and_still_gets_a_safe_control(name: str, flag: str) -> None:
    x = IMPOSSIBLE_STATES[flag]
    problem = Problem()
    assert bool(in_collision(problem, x)) == (flag == "in_obstacle")
    assert bool(outside_map(problem, x)) == (flag == "outside_map")
    ctrl = make_fast(name)
    result = ctrl.step(10, x)
    assert result.state_flag == flag
    assert np.all(np.isfinite(result.control))
    assert np.all(result.control >= problem.u_lower - 1e-12)
    assert np.all(result.control <= problem.u_upper + 1e-12)
    # The next, possible state is not flagged: the flag describes the state, not the run.
    assert ctrl.step(11, problem.x0_array).state_flag == ""


def _factory(name: str) -> type:
    factory = controllers.spec(name).load()
    assert isinstance(factory, type)
    return factory


@pytest.mark.parametrize("name", CONTRACT_CONTROLLERS)
def test_preset_rule_holds_for_every_controller_that_takes_presets(name: str) -> None:
    """A controller class that accepts ``preset=`` lists its family's presets in
    ``preset_names``, and its default preset is "tuned" (the peers': "tuned-sigma", whose
    rows they write; mpc_zoo.presets)."""
    from mpc_zoo.controllers.peers.common import PEER_DEFAULT_PRESET

    factory = _factory(name)
    default = PEER_DEFAULT_PRESET if controllers.spec(name).family == "peer" else DEFAULT_PRESET
    parameter = inspect.signature(factory).parameters.get("preset")
    if parameter is None:
        assert not hasattr(factory, "preset_names") or not factory.preset_names
        return
    names = getattr(factory, "preset_names", None)
    assert isinstance(names, tuple) and all(isinstance(n, str) for n in names)
    assert parameter.default == default
    assert default in names
    registered_preset = controllers.spec(name).settings.get("preset", default)
    assert registered_preset in names
