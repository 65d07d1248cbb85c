"""A scenario's slips are refused in one line naming the file and the key: a path kind
without its points, a start inside an obstacle, a reference that cannot say where to go;
a scenario's problem weights that a preset replaces are said to be ignored."""

from __future__ import annotations

import warnings
from pathlib import Path

import pytest

import mpc_zoo.controllers as controllers
from mpc_zoo.model import Obstacle, Problem
from mpc_zoo.presets import IgnoredWeightsWarning
from mpc_zoo.references import Samples, Waypoints, reference_from_dict
from mpc_zoo.scenarios import (
    Scenario,
    ScenarioError,
    builtin_names,
    load_scenario,
    read_scenario_file,
)


def _write(tmp_path: Path, text: str, name: str = "mine.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _refusal(tmp_path: Path, text: str) -> str:
    path = _write(tmp_path, text)
    with pytest.raises(ScenarioError) as info:
        read_scenario_file(path)
    message = str(info.value)
    assert "\n" not in message and message.startswith(str(path)), message
    return message


# -- references -----------------------------------------------------------------------------
def test_waypoints_without_points_are_refused_naming_the_key(tmp_path: Path) -> None:
    text = 'name = "x"\n[problem.reference]\nkind = "waypoints"\nspeed = 0.4\n'
    message = _refusal(tmp_path, text)
    assert "reference.points is required for kind 'waypoints'" in message


def test_samples_without_points_are_refused_naming_the_key(tmp_path: Path) -> None:
    message = _refusal(tmp_path, 'name = "x"\n[problem.reference]\nkind = "samples"\n')
    assert "reference.points is required for kind 'samples'" in message


@pytest.mark.parametrize(
    ("points", "message"),
    [
        ("[[0.0, 0.0]]", "reference.points must hold at least 2 samples, got 1"),
        ("[[1.0, 1.0], [1.0, 1.0], [1.0, 1.0]]", "reference.points are all one point"),
        ("[1.0, 2.0]", "reference.points must be rows of 2 or 3 numbers"),
    ],
)
def test_a_reference_that_cannot_say_where_to_go_is_refused(
    tmp_path: Path, points: str, message: str
) -> None:
    text = f'name = "x"\n[problem.reference]\nkind = "samples"\npoints = {points}\n'
    assert message in _refusal(tmp_path, text)


def test_one_waypoint_is_refused(tmp_path: Path) -> None:
    text = 'name = "x"\n[problem.reference]\nkind = "waypoints"\npoints = [[0.0, 0.0]]\n'
    assert "reference.points must hold at least 2 points, got 1" in _refusal(tmp_path, text)


def test_a_samples_table_in_one_place_with_headings_is_accepted() -> None:
    table = Samples(points=((1.0, 1.0, 0.5), (1.0, 1.0, 0.5)))
    assert table.points[0] == (1.0, 1.0, 0.5)


def test_the_python_forms_have_no_default_path() -> None:
    with pytest.raises(TypeError, match="points"):
        Waypoints()  # type: ignore[call-arg]
    with pytest.raises(TypeError, match="points"):
        Samples()  # type: ignore[call-arg]
    with pytest.raises(ValueError, match=r"^reference.points is required for kind 'waypoints'"):
        reference_from_dict({"kind": "waypoints"})
    with pytest.raises(ValueError, match=r"reference\.points is required"):
        Problem(reference={"kind": "waypoints", "speed": 0.4})  # type: ignore[arg-type]


def test_a_boolean_is_not_a_reference_number(tmp_path: Path) -> None:
    text = 'name = "x"\n[problem.reference]\nkind = "circle"\nradius = true\n'
    assert "reference.radius must be a number, got bool True" in _refusal(tmp_path, text)


# -- the start ------------------------------------------------------------------------------
def test_an_obstacle_covering_the_start_is_refused_naming_it(tmp_path: Path) -> None:
    text = (
        'name = "x"\n[problem]\nx0 = [1.5, 0.0, 1.5708]\n'
        "obstacles = [ { center = [-2.0, -2.0], radius = 0.5 },"
        " { center = [1.4, 0.1], radius = 0.3 } ]\n"
    )
    message = _refusal(tmp_path, text)
    assert "problem.x0 (1.5, 0.0) lies inside problem.obstacles[1]" in message
    assert "center (1.4, 0.1), radius 0.3" in message


def test_a_start_on_an_obstacle_boundary_is_free() -> None:
    # the model's collision test (signed distance < 0) counts the boundary as free
    problem = Problem(x0=(1.5, 0.0, 0.0), obstacles=(Obstacle((1.0, 0.0), 0.5),))
    assert problem.obstacles_at_start() == ()
    assert Scenario("edge", problem=problem).problem == problem


def test_a_scenario_made_in_code_is_checked_too() -> None:
    inside = Problem(x0=(-2.0, -2.0, 0.0))
    assert inside.obstacles_at_start() == (0,)
    with pytest.raises(ScenarioError, match=r"problem.x0 \(-2.0, -2.0\) lies inside"):
        Scenario("inside", problem=inside)


def test_every_builtin_scenario_passes_the_checks() -> None:
    for name in builtin_names():
        assert load_scenario(name).problem.obstacles_at_start() == ()


# -- weights --------------------------------------------------------------------------------
@pytest.mark.skipif(
    "rti-osqp" not in controllers.available(include_benchmark=True),
    reason="osqp is not installed",
)
def test_a_scenarios_problem_weights_that_the_preset_replaces_are_named(tmp_path: Path) -> None:
    text = 'name = "weighted"\n[problem]\nq = 3.0\nQ = [[4.0, 0.0], [0.0, 4.0]]\n'
    scenario = read_scenario_file(_write(tmp_path, text))
    with pytest.warns(IgnoredWeightsWarning, match="ignores the problem's Q, q"):
        controllers.make("rti-osqp", problem=scenario.problem)
    with warnings.catch_warnings():
        warnings.simplefilter("error", IgnoredWeightsWarning)
        ctrl = controllers.make("rti-osqp", problem=scenario.problem, Q=None, q=None)
    assert ctrl.cec.weights.q == 3.0  # type: ignore[attr-defined]
