from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mpc_zoo import model
from mpc_zoo.model import Obstacle, Problem

finite = st.floats(-3.0, 3.0, allow_nan=False)
angles = st.floats(-math.pi, math.pi, allow_nan=False)
speeds = st.floats(0.0, 1.0, allow_nan=False)
rates = st.floats(-1.0, 1.0, allow_nan=False)


@given(px=finite, py=finite, th=angles, v=speeds, om=rates)
@settings(max_examples=60, deadline=None)
def test_numpy_and_casadi_steps_agree(px: float, py: float, th: float, v: float, om: float):
    p = Problem()
    x, u = np.array([px, py, th]), np.array([v, om])
    f = ca.Function(
        "f", [xs := ca.SX.sym("x", 3), us := ca.SX.sym("u", 2)], [model.step_casadi(p, xs, us)]
    )
    np.testing.assert_allclose(np.array(f(x, u)).ravel(), model.step(p, x, u), atol=1e-12)


@given(px=finite, py=finite, th=angles, v=speeds, om=rates)
@settings(max_examples=60, deadline=None)
def test_jacobians_match_finite_differences(px, py, th, v, om):
    p = Problem()
    x, u = np.array([px, py, th]), np.array([v, om])
    A, B = model.jacobians(p, x, u)
    h = 1e-6
    A_fd = np.column_stack(
        [(model.step(p, x + h * e, u) - model.step(p, x - h * e, u)) / (2 * h) for e in np.eye(3)]
    )
    B_fd = np.column_stack(
        [(model.step(p, x, u + h * e) - model.step(p, x, u - h * e)) / (2 * h) for e in np.eye(2)]
    )
    np.testing.assert_allclose(A, A_fd, atol=1e-7)
    np.testing.assert_allclose(B, B_fd, atol=1e-7)


def test_jacobians_vectorised_match_single(problem):
    rng = np.random.default_rng(0)
    xs, us = rng.normal(size=(7, 3)), rng.uniform(0, 1, size=(7, 2))
    A, B = model.jacobians(problem, xs, us)
    assert A.shape == (7, 3, 3) and B.shape == (7, 3, 2)
    for i in range(7):
        Ai, Bi = model.jacobians(problem, xs[i], us[i])
        np.testing.assert_allclose(A[i], Ai)
        np.testing.assert_allclose(B[i], Bi)


def test_reference_period_and_heading(problem):
    t = np.arange(300)
    ref = model.reference(problem, t)
    np.testing.assert_allclose(ref[:100], ref[100:200], atol=1e-12)
    assert ref.shape == (300, 3)
    # the heading is the direction of motion: compare with a central finite difference
    # of the continuous curve
    ref_fine = problem.reference
    k = np.arange(100) * problem.dt
    h = 1e-6

    def pos(tau):
        return np.stack(
            [
                ref_fine.amplitude_x * np.sin(ref_fine.freq_x * tau + ref_fine.phase_x),
                ref_fine.amplitude_y * np.sin(ref_fine.freq_y * tau),
            ],
            -1,
        )

    d = (pos(k + h) - pos(k - h)) / (2 * h)
    heading = np.arctan2(d[:, 1], d[:, 0])
    np.testing.assert_allclose(model.wrap_angle(heading - ref[:100, 2]), 0.0, atol=1e-6)
    # and it agrees with the discrete motion direction to within a step's curvature
    step_dir = np.arctan2(*np.diff(ref[:101, :2], axis=0)[:, ::-1].T)
    assert np.median(np.abs(model.wrap_angle(step_dir - ref[:100, 2]))) < 0.5


def test_reference_facts_of_problem_md(problem):
    ref = model.reference(problem, np.arange(101))
    speeds = np.linalg.norm(np.diff(ref[:, :2], axis=0), axis=1) / problem.dt
    assert 0.7 < speeds.max() < 0.85
    inside = model.signed_distance(problem, ref[:100]) < 0
    assert inside.sum() == 6


def test_error_step_matches_world_step(problem):
    rng = np.random.default_rng(1)
    for t in range(0, 200, 17):
        x = model.reference(problem, t) + rng.normal(scale=0.3, size=3)
        u = rng.uniform([0, -1], [1, 1])
        w = rng.normal(scale=problem.sigma)
        e_next = model.error_step(problem, t, model.error_state(problem, t, x), u, w)
        direct = model.error_state(problem, t + 1, model.step(problem, x, u, w))
        np.testing.assert_allclose(e_next, direct, atol=1e-12)


def test_stage_cost_and_distance(problem):
    e = np.array([1.0, 2.0, math.pi])
    u = np.array([0.5, -1.0])
    assert model.stage_cost(problem, e, u) == pytest.approx(1 + 4 + 4 + 0.25 + 1)
    assert model.signed_distance(problem, np.array([-2.0, -2.0])) == pytest.approx(-0.5)
    assert model.signed_distance(problem, np.array([1.0, 3.0])) == pytest.approx(0.5)
    assert model.outside_map(problem, np.array([3.5, 0.0]))


def test_problem_hashable_and_serialisable(problem):
    other = Problem.from_dict(problem.to_dict())
    assert other == problem and hash(other) == hash(problem) and other.key() == problem.key()
    assert Problem(q=2.0).key() != problem.key()
    import pickle

    assert pickle.loads(pickle.dumps(problem)) == problem


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"Q": [[1, 0], [0, -1]]}, "Q"),
        ({"R": [[0, 0], [0, 1]]}, "R"),
        ({"Q": [1, 2, 3]}, "Q"),
        ({"dt": 0.0}, "dt"),
        ({"dt": -1.0}, "dt"),
        ({"sigma": (0.1, -0.1, 0.0)}, "sigma"),
        ({"sigma": (0.1, 0.1)}, "sigma"),
        ({"u_min": (2.0, -1.0)}, "u_min"),
        ({"obstacles": (Obstacle((0, 0), 0.5), ((1, 1), 0.0))}, "radius"),
        ({"x0": (0.0, 0.0)}, "x0"),
        ({"q": 0.0}, "q"),
        ({"gamma": 1.5}, "gamma"),
        ({"n_steps": 0}, "n_steps"),
        ({"map_min": (3, 3)}, "map_min"),
    ],
)
def test_validation_names_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        Problem(**kwargs)


def test_importing_the_model_loads_neither_pandas_nor_the_controllers():
    import subprocess
    import sys

    code = (
        "import sys, mpc_zoo.model; "
        "heavy = [m for m in ('pandas', 'mpc_zoo.controllers', 'casadi') if m in sys.modules]; "
        "print(','.join(heavy))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


def test_noise_floor_scales_with_the_episode_length(problem):
    assert model.noise_floor(problem) == pytest.approx(240 * 0.04 * math.sqrt(math.pi / 2))
    assert model.noise_floor(problem, 40) == pytest.approx(model.noise_floor(problem) / 6)
