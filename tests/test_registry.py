from __future__ import annotations

import numpy as np
import pytest

import mpc_zoo.controllers as controllers
from mpc_zoo.controllers.registry import ControllerSpec
from mpc_zoo.model import Problem
from mpc_zoo.simulate import simulate

from .conftest import ALL_CONTROLLERS, make_fast


def test_available_lists_the_baseline():
    assert "baseline-p" in controllers.available()
    assert set(controllers.available()) <= set(controllers.registered())


def test_unknown_name_lists_the_registered_ones():
    with pytest.raises(controllers.UnknownControllerError, match="baseline-p"):
        controllers.make("no-such-controller")


def test_missing_package_gives_install_hint():
    controllers.register(
        ControllerSpec(
            name="needs-missing",
            factory="mpc_zoo.controllers.baseline:ProportionalController",
            description="test",
            family="test",
            requires=("definitely_not_installed_pkg",),
        ),
        overwrite=True,
    )
    assert "needs-missing" not in controllers.available()
    with pytest.raises(controllers.ControllerNotAvailable, match="pip install"):
        controllers.make("needs-missing")


def test_bad_baseline_setting_names_the_field():
    with pytest.raises(ValueError, match="k_v"):
        controllers.make("baseline-p", k_v=-1.0)


@pytest.mark.parametrize("name", ALL_CONTROLLERS)
def test_every_controller_honours_the_interface(name):
    ctrl = make_fast(name)
    x = np.array(Problem().x0)
    result = ctrl.step(0, x)
    assert result.control.shape == (2,)
    assert np.all(np.isfinite(result.control))
    assert np.all(result.control >= ctrl.problem.u_lower - 1e-12)
    assert np.all(result.control <= ctrl.problem.u_upper + 1e-12)
    assert result.step_time > 0 and result.solve_time >= 0 and result.build_time >= 0
    u = ctrl(1, x, None)  # the course loop's signature
    assert np.shape(u) == (2,) and np.all(np.isfinite(u))


@pytest.mark.parametrize("name", ALL_CONTROLLERS)
def test_every_controller_is_deterministic_over_a_short_episode(name):
    a = simulate(make_fast(name), seed=1, n_steps=12)
    b = simulate(make_fast(name), seed=1, n_steps=12)
    np.testing.assert_allclose(a.states, b.states, atol=1e-6)
    assert a.metrics()["n_failed"] == 0


def test_stage_shift_index_moves_every_block_one_stage_and_repeats_the_last():
    from mpc_zoo.controllers.base import stage_shift_index

    # 3 stages of (state pair, control); entry 9 belongs to no block and stays put.
    states = np.array([[0, 1], [3, 4], [6, 7]])
    controls = np.array([2, 5, 8])
    index = stage_shift_index(10, [states, controls])
    vector = np.arange(10) * 10.0
    np.testing.assert_array_equal(vector[index], [30, 40, 50, 60, 70, 80, 60, 70, 80, 90])
