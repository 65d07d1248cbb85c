"""Per-run metrics: the flags and reported times a step carries, and the noise floor."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mpc_zoo.controllers.base import Controller, StepResult
from mpc_zoo.metrics import METRIC_COLUMNS
from mpc_zoo.model import Problem
from mpc_zoo.simulate import simulate


class _Standstill(Controller):
    name = "standstill"

    def compute(self, t: int, x: np.ndarray) -> StepResult:
        return StepResult(control=np.zeros(2), solver_reported_time=1e-3 * (t + 1))


class _Unreported(_Standstill):
    def compute(self, t: int, x: np.ndarray) -> StepResult:
        return StepResult(control=np.zeros(2))


def test_every_metric_is_declared_with_its_dtype():
    metrics = simulate(_Standstill(), seed=0, n_steps=5).metrics()
    assert set(metrics) == set(METRIC_COLUMNS)
    for name, dtype in METRIC_COLUMNS.items():
        assert isinstance(metrics[name], int if dtype == "int64" else float), name


def test_impossible_states_are_counted_and_flagged_per_step():
    inside_c1 = Problem(x0=(-2.0, -2.0, 0.0))
    rollout = simulate(_Standstill(inside_c1), seed=0, noise="off", n_steps=6)
    assert rollout.metrics()["impossible_state_steps"] == 6
    frame = rollout.to_frame()
    assert list(frame["state_flag"]) == ["in_obstacle"] * 6
    outside = Problem(x0=(3.5, 0.0, 0.0))
    assert set(simulate(_Standstill(outside), noise="off", n_steps=3).to_frame()["state_flag"]) == {
        "outside_map"
    }
    fine = simulate(_Standstill(), seed=0, noise="off", n_steps=6)
    assert fine.metrics()["impossible_state_steps"] == 0
    assert set(fine.to_frame()["state_flag"]) == {""}


def test_solver_reported_time_is_its_own_column():
    rollout = simulate(_Standstill(), seed=0, n_steps=5)
    frame = rollout.to_frame()
    assert frame["solver_reported_time"].dtype == np.float64
    np.testing.assert_allclose(frame["solver_reported_time"], [1e-3, 2e-3, 3e-3, 4e-3, 5e-3])
    assert rollout.metrics()["solver_reported_time_median"] == pytest.approx(3e-3)
    unreported = simulate(_Unreported(), seed=0, n_steps=5)
    assert unreported.to_frame()["solver_reported_time"].isna().all()
    assert math.isnan(unreported.metrics()["solver_reported_time_median"])


def test_noise_floor_matches_the_runs_own_length_and_noise():
    floor_per_step = 0.04 * math.sqrt(math.pi / 2.0)
    short = simulate(_Standstill(), seed=0, n_steps=40).metrics()
    assert short["noise_floor"] == pytest.approx(40 * floor_per_step)  # 2.01, not 12.03
    doubled = simulate(_Standstill(), seed=0, n_steps=40, noise_scale=2.0).metrics()
    assert doubled["noise_floor"] == pytest.approx(80 * floor_per_step)
    assert simulate(_Standstill(), noise="off", n_steps=40).metrics()["noise_floor"] == 0.0
