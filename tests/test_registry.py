from __future__ import annotations

import numpy as np
import pytest

import mpc_zoo.controllers as controllers
from mpc_zoo.controllers.registry import ControllerSpec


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
    try:
        assert "needs-missing" not in controllers.available()
        with pytest.raises(controllers.ControllerNotAvailable, match="pip install"):
            controllers.make("needs-missing")
    finally:
        controllers.unregister("needs-missing")


def test_bad_baseline_setting_names_the_field():
    with pytest.raises(ValueError, match="k_v"):
        controllers.make("baseline-p", k_v=-1.0)


def test_unregister_removes_a_registered_controller():
    entry = ControllerSpec(
        name="test-temporary",
        factory="mpc_zoo.controllers.baseline:ProportionalController",
        description="test",
        family="test",
    )
    controllers.register(entry, overwrite=True)
    assert "test-temporary" in controllers.available()
    controllers.unregister("test-temporary")
    assert "test-temporary" not in controllers.registered()
    with pytest.raises(controllers.UnknownControllerError, match="test-temporary"):
        controllers.make("test-temporary")
    with pytest.raises(controllers.UnknownControllerError, match="baseline-p"):
        controllers.unregister("test-temporary")
    controllers.unregister("test-temporary", missing_ok=True)


def test_stage_shift_index_moves_every_block_one_stage_and_repeats_the_last():
    from mpc_zoo.controllers.base import stage_shift_index

    # 3 stages of (state pair, control); entry 9 belongs to no block and stays put.
    states = np.array([[0, 1], [3, 4], [6, 7]])
    controls = np.array([2, 5, 8])
    index = stage_shift_index(10, [states, controls])
    vector = np.arange(10) * 10.0
    np.testing.assert_array_equal(vector[index], [30, 40, 50, 60, 70, 80, 60, 70, 80, 90])
