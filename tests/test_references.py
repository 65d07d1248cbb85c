"""Every reference kind: position, heading and period; dict forms and their errors."""

from __future__ import annotations

import math
import pickle

import numpy as np
import pytest

from mpc_zoo import model
from mpc_zoo.model import Problem
from mpc_zoo.references import (
    REFERENCE_KINDS,
    Circle,
    Lissajous,
    Samples,
    Waypoints,
    reference_from_dict,
)

SQUARE = ((0.0, 0.0), (2.0, 0.0), (2.0, 2.0), (0.0, 2.0))


def _unit_headings(ref: np.ndarray) -> np.ndarray:
    return np.column_stack([np.cos(ref[:, 2]), np.sin(ref[:, 2])])


def _motion_directions(ref: np.ndarray) -> np.ndarray:
    deltas = np.diff(ref[:, :2], axis=0)
    return deltas / np.linalg.norm(deltas, axis=1, keepdims=True)


# -- lissajous ---------------------------------------------------------------------------
def test_lissajous_period_follows_dt():
    assert Problem().reference_period == 100
    assert Problem(dt=0.25).reference_period == 200
    assert Problem(dt=1.0).reference_period == 50
    assert Problem(dt=0.3).reference_period is None  # 50 s is not a whole number of steps


def test_lissajous_at_small_dt_is_continuous_where_the_old_period_jumped():
    # With the period hard-wired to 100 steps, dt = 0.25 jumped from (-2.0, 0.19) back
    # to the start (2.0, 0.0) at t = 100; the reference now moves on smoothly.
    problem = Problem(dt=0.25)
    ref = model.reference(problem, np.arange(0, 400))
    jumps = np.linalg.norm(np.diff(ref[:, :2], axis=0), axis=1)
    assert jumps.max() < 0.25  # at most the peak speed of ~0.78 m/s times dt
    np.testing.assert_allclose(ref[:200], ref[200:400], atol=1e-12)
    # the same curve as at dt = 0.5, sampled twice as often
    np.testing.assert_allclose(ref[::2][:100], model.reference(Problem(), np.arange(100)))


def test_aperiodic_lissajous_is_evaluated_in_continuous_time():
    problem = Problem(dt=0.3)
    t = np.array([0, 500])
    ref = model.reference(problem, t)
    lis = Lissajous()
    tau = t * 0.3
    np.testing.assert_allclose(ref[:, 0], 2.0 * np.sin(lis.freq_x * tau + lis.phase_x))
    np.testing.assert_allclose(ref[:, 1], 2.0 * np.sin(lis.freq_y * tau))


def test_lissajous_with_incommensurate_frequencies_never_repeats():
    ref = Lissajous(freq_y=math.sqrt(2.0) * 2.0 * math.pi / 50.0)
    assert ref.period_steps(0.5) is None


def test_lissajous_centre_and_phase_shift_the_curve():
    base = model.reference(Problem(), np.arange(100))
    moved = Problem(reference=Lissajous(center=(0.5, -0.25), phase_y=math.pi))
    shifted = model.reference(moved, np.arange(100))
    np.testing.assert_allclose(shifted[:, 0], base[:, 0] + 0.5, atol=1e-12)
    np.testing.assert_allclose(shifted[:, 1], -base[:, 1] - 0.25, atol=1e-12)


# -- waypoints ---------------------------------------------------------------------------
def test_closed_waypoints_position_heading_and_period():
    ref = Waypoints(points=SQUARE, speed=0.5, closed=True)
    problem = Problem(reference=ref)
    # 8 m of path at 0.5 m/s with dt = 0.5: a lap of 32 steps, 0.25 m each
    assert ref.length == pytest.approx(8.0)
    assert problem.reference_period == 32
    r = model.reference(problem, np.arange(33))
    np.testing.assert_allclose(r[0, :2], (0.0, 0.0))
    np.testing.assert_allclose(r[4, :2], (1.0, 0.0))
    np.testing.assert_allclose(r[8, :2], (2.0, 0.0))
    np.testing.assert_allclose(r[12, :2], (2.0, 1.0))
    np.testing.assert_allclose(r[32], r[0])
    # heading along each side: east, north, west, south
    np.testing.assert_allclose(r[[1, 9, 17, 25], 2], [0.0, math.pi / 2, math.pi, -math.pi / 2])


def test_closed_waypoints_round_the_lap_to_whole_steps():
    ref = Waypoints(points=SQUARE, speed=0.49, closed=True)
    lap = ref.period_steps(0.5)
    assert lap == round(8.0 / (0.49 * 0.5))
    r = model.reference(Problem(reference=ref), np.arange(lap + 1))
    np.testing.assert_allclose(r[lap], r[0], atol=1e-12)
    steps = np.linalg.norm(np.diff(r[:, :2], axis=0), axis=1)
    assert steps.max() == pytest.approx(8.0 / lap)  # a uniform speed, adjusted


def test_open_waypoints_stop_at_the_last_point():
    ref = Waypoints(points=((0.0, 0.0), (1.0, 0.0), (1.0, 1.0)), speed=0.4, closed=False)
    problem = Problem(reference=ref)
    assert problem.reference_period is None
    r = model.reference(problem, np.arange(30))
    np.testing.assert_allclose(r[5, :2], (1.0, 0.0))  # 5 steps of 0.2 m
    np.testing.assert_allclose(r[-1, :2], (1.0, 1.0))
    assert r[-1, 2] == pytest.approx(math.pi / 2)  # the last segment's heading is kept


# -- circle ------------------------------------------------------------------------------
@pytest.mark.parametrize("clockwise", [False, True])
def test_circle_position_heading_and_period(clockwise):
    ref = Circle(center=(0.5, -0.5), radius=1.5, speed=0.5, clockwise=clockwise, phase=0.3)
    lap = ref.period_steps(0.5)
    assert lap == round(2 * math.pi * 1.5 / 0.25)
    r = model.reference(Problem(reference=ref), np.arange(lap + 1))
    np.testing.assert_allclose(np.linalg.norm(r[:, :2] - (0.5, -0.5), axis=1), 1.5)
    np.testing.assert_allclose(r[0, :2], (0.5 + 1.5 * math.cos(0.3), -0.5 + 1.5 * math.sin(0.3)))
    np.testing.assert_allclose(r[lap], r[0], atol=1e-12)
    # the heading points along the motion (the chord direction, up to half a step's turn)
    cosines = np.sum(_unit_headings(r)[:-1] * _motion_directions(r), axis=1)
    assert cosines.min() > math.cos(math.pi / lap) - 1e-9
    motion, radial = r[1, :2] - r[0, :2], r[0, :2] - np.array((0.5, -0.5))
    crossing = motion[0] * radial[1] - motion[1] * radial[0]
    assert (crossing < 0) == (not clockwise)  # counter-clockwise unless asked


# -- samples -----------------------------------------------------------------------------
def test_samples_without_heading_use_the_direction_to_the_next_sample():
    rows = ((0.0, 0.0), (1.0, 0.0), (1.0, 0.0), (1.0, 1.0))
    problem = Problem(reference=Samples(points=rows))
    assert problem.reference_period is None
    r = model.reference(problem, np.arange(6))
    np.testing.assert_allclose(r[:4, :2], rows)
    np.testing.assert_allclose(r[4:, :2], [rows[-1]] * 2)  # held at the end
    # 0 -> 1 east; the standing sample keeps east; then north; the last keeps north
    np.testing.assert_allclose(
        r[:, 2], [0.0, 0.0, math.pi / 2, math.pi / 2, math.pi / 2, math.pi / 2]
    )


def test_samples_with_heading_and_periodic():
    rows = ((0.0, 0.0, 0.1), (1.0, 0.0, 0.2), (1.0, 1.0, 0.3))
    problem = Problem(reference=Samples(points=rows, periodic=True))
    assert problem.reference_period == 3
    r = model.reference(problem, np.arange(7))
    np.testing.assert_allclose(r[:3], rows)
    np.testing.assert_allclose(r[3:6], rows)
    np.testing.assert_allclose(r[6], rows[0])


def test_samples_periodic_heading_wraps_to_the_first_sample():
    rows = ((0.0, 0.0), (1.0, 0.0), (1.0, 1.0))
    r = model.reference(Problem(reference=Samples(points=rows, periodic=True)), np.arange(3))
    assert r[2, 2] == pytest.approx(math.atan2(-1.0, -1.0))


# -- the Problem and the dict form -------------------------------------------------------
REFERENCES = [
    Lissajous(),
    Lissajous(amplitude_x=1.5, freq_y=2 * 2 * math.pi / 50, center=(0.2, 0.1)),
    Waypoints(points=SQUARE, speed=0.5, closed=True),
    Waypoints(points=SQUARE[:3], speed=0.3, closed=False),
    Circle(radius=1.2, speed=0.4, clockwise=True),
    Samples(points=((0.0, 0.0), (0.3, 0.1), (0.6, 0.3))),
    Samples(points=((0.0, 0.0, 1.0), (0.3, 0.1, 1.1)), periodic=True),
]


@pytest.mark.parametrize("ref", REFERENCES, ids=lambda r: r.kind)
def test_problem_with_any_reference_round_trips_and_hashes(ref):
    problem = Problem(reference=ref)
    data = problem.to_dict()
    assert data["reference"]["kind"] == ref.kind
    again = Problem.from_dict(data)
    assert again == problem and hash(again) == hash(problem) and again.key() == problem.key()
    assert pickle.loads(pickle.dumps(problem)) == problem
    t = np.arange(50)
    np.testing.assert_array_equal(model.reference(again, t), model.reference(problem, t))
    np.testing.assert_array_equal(
        model.reference_window(problem, 7, 5), model.reference(problem, t[7:12])
    )
    assert model.reference(problem, 3).shape == (3,)


def test_every_kind_is_covered():
    assert {r.kind for r in REFERENCES} == set(REFERENCE_KINDS)


def test_keys_differ_between_references():
    keys = {Problem(reference=r).key() for r in REFERENCES}
    assert len(keys) == len(REFERENCES)


def test_old_dict_form_without_kind_still_loads():
    data = Problem().to_dict()
    reference = dict(data["reference"])
    del reference["kind"]
    reference["period"] = 100  # stored by studies before the period was derived
    assert Problem.from_dict({**data, "reference": reference}) == Problem()
    reference["period"] = 50
    with pytest.raises(ValueError, match=r"reference\.period is derived"):
        Problem.from_dict({**data, "reference": reference})


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"kind": "spiral"}, "reference.kind must be one of"),
        ({"kind": "circle", "radius": -1.0}, "reference.radius must be > 0"),
        ({"kind": "circle", "speed": "fast"}, "reference.speed must be a number"),
        (
            {"kind": "circle", "radius": 1.0, "sped": 0.3},
            r"unknown reference field\(s\) \['sped'\]",
        ),
        ({"kind": "circle", "clockwise": "yes"}, "reference.clockwise must be true or false"),
        ({"kind": "waypoints", "points": [[0, 0]]}, "at least 2 points"),
        ({"kind": "waypoints", "points": [[0, 0], [0, 0], [1, 1]]}, "zero-length segment"),
        (
            {"kind": "waypoints", "points": [[0, 0, 0], [1, 1, 1]]},
            "reference.points must be rows of 2",
        ),
        (
            {"kind": "waypoints", "points": [[0, 0], [1, 1]], "speed": 0},
            "reference.speed must be > 0",
        ),
        (
            {"kind": "samples", "points": [[0, 0], [1, float("nan")]]},
            "reference.points must be finite",
        ),
        ({"kind": "samples", "points": [[0, 0]]}, "at least 2 samples"),
        ({"kind": "lissajous", "freq_x": float("inf")}, "reference.freq_x must be finite"),
        ({"kind": "lissajous", "center": [1, 2, 3]}, "reference.center must be two"),
    ],
)
def test_bad_reference_data_names_the_field(data, message):
    with pytest.raises(ValueError, match=message):
        reference_from_dict(data)


def test_problem_rejects_a_non_reference():
    with pytest.raises(ValueError, match="reference must be one of"):
        Problem(reference=42)  # type: ignore[arg-type]


def test_non_integer_steps_are_rejected():
    with pytest.raises(ValueError, match="steps must be integers"):
        model.reference(Problem(), 0.5)
    np.testing.assert_array_equal(model.reference(Problem(), 2.0), model.reference(Problem(), 2))


def test_reference_phase():
    assert model.reference_phase(Problem(), 250) == 50
    assert model.reference_phase(Problem(reference=REFERENCES[3]), 250) == 250
