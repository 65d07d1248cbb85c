from __future__ import annotations

import numpy as np
import pytest

import mpc_zoo.controllers as controllers
from mpc_zoo.controllers.base import Controller, Status, StepResult
from mpc_zoo.model import Problem
from mpc_zoo.simulate import course_loop, noise_sequence, simulate


def test_course_baseline_reproduces_published_errors():
    rollout = simulate(controllers.make("baseline-p"), seed=10, noise="course")
    m = rollout.metrics()
    assert round(m["course_error_trans"], 2) == 144.41
    assert round(m["course_error_rot"], 2) == 45.18


def test_course_loop_verbatim_agrees():
    trans, rot = course_loop(controllers.make("baseline-p"), seed=10)
    assert round(trans, 2) == 144.41 and round(rot, 2) == 45.18


def test_same_seed_gives_identical_rollouts():
    a = simulate(controllers.make("baseline-p"), seed=3, n_steps=50)
    b = simulate(controllers.make("baseline-p"), seed=3, n_steps=50)
    np.testing.assert_array_equal(a.states, b.states)
    c = simulate(controllers.make("baseline-p"), seed=4, n_steps=50)
    assert not np.array_equal(a.states, c.states)


class _Standstill(Controller):
    name = "standstill"

    def compute(self, t, x):
        return StepResult(control=np.zeros(2))


def test_common_random_numbers_give_both_controllers_the_same_noise():
    a = simulate(controllers.make("baseline-p"), seed=5, n_steps=40)
    b = simulate(_Standstill(), seed=5, n_steps=40)
    np.testing.assert_array_equal(a.noise, b.noise)
    np.testing.assert_allclose(b.states[1:] - b.states[:-1], b.noise)


def test_noise_modes_and_scale(problem):
    off = noise_sequence(problem, 1, 10, "off")
    assert not off.any()
    one = noise_sequence(problem, 1, 10, "crn", 1.0)
    two = noise_sequence(problem, 1, 10, "crn", 2.0)
    np.testing.assert_allclose(two, 2 * one)
    with pytest.raises(ValueError, match="noise mode"):
        noise_sequence(problem, 1, 10, "bogus")
    big = noise_sequence(problem, 0, 20000, "crn")
    np.testing.assert_allclose(big.std(axis=0), problem.sigma, rtol=0.05)


class _NaN(Controller):
    name = "nan"

    def compute(self, t, x):
        return StepResult(control=np.array([np.nan, 0.0]))


class _Wild(Controller):
    name = "wild"

    def compute(self, t, x):
        return StepResult(control=np.array([3.0, -7.0]))


class _Crash(Controller):
    name = "crash"

    def compute(self, t, x):
        raise RuntimeError("solver exploded")


def test_nan_control_is_replaced_and_flagged():
    r = _NaN().step(0, Problem().x0)
    assert r.status == Status.FAILED and r.clipped
    np.testing.assert_array_equal(r.control, Problem().safe_control)


def test_out_of_bounds_control_is_clipped_and_flagged():
    r = _Wild().step(0, Problem().x0)
    np.testing.assert_array_equal(r.control, [1.0, -1.0])
    # clipping is counted apart: the solver's control, clipped, is no fallback
    assert r.clipped and r.status == Status.OK
    rollout = simulate(_Wild(), n_steps=5)
    metrics = rollout.metrics()
    assert metrics["controls_outside_u"] == 5
    assert metrics["n_ok"] == 5 and metrics["n_fallback"] == 0


def test_crashing_step_becomes_failed_not_exception():
    r = _Crash().step(0, Problem().x0)
    assert r.status == Status.FAILED and "solver exploded" in r.message
    assert np.all(np.isfinite(r.control))


def test_bad_state_shape_is_rejected():
    with pytest.raises(ValueError, match="state"):
        _Standstill().step(0, [1.0, 2.0])


def test_rollout_frame_and_metrics():
    rollout = simulate(controllers.make("baseline-p"), seed=0, n_steps=30)
    frame = rollout.to_frame()
    assert len(frame) == 30 and {"x", "v", "status", "solve_time"} <= set(frame.columns)
    m = rollout.metrics()
    assert m["aligned_error_trans"] == pytest.approx(frame["pos_error"].sum())
    assert m["n_ok"] == 30
