"""Scenario files: the schema, the built-in suite, round trips and one-line errors."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from mpc_zoo import model
from mpc_zoo.model import Obstacle, Problem
from mpc_zoo.references import Circle, Samples, Waypoints
from mpc_zoo.scenarios import (
    Scenario,
    ScenarioError,
    builtin_names,
    load_scenario,
    scenario_from_dict,
    suite_scenarios,
    suites,
)

ISSUE_EXAMPLE = """
name = "square-3obs"                # required
description = "..."                 # optional
noise_scale = 1.0                   # plant noise relative to problem.sigma (optional)
[problem]                           # any field of mpc_zoo.Problem; omitted = course value
dt = 0.5
n_steps = 240
x0 = [1.5, 0.0, 1.5708]
sigma = [0.04, 0.04, 0.004]
map_min = [-3.0, -3.0]
map_max = [3.0, 3.0]
obstacles = [ { center = [-2.0, -2.0], radius = 0.5 }, { center = [1.0, 2.0], radius = 0.5 } ]
[problem.reference]
kind = "waypoints"                  # lissajous | waypoints | circle | samples | ...
points = [[-2.0, -1.0], [2.0, -1.0], [2.0, 1.0], [-2.0, 1.0]]
speed = 0.4                         # m/s along the path
closed = true                       # a closed path is periodic
"""


def _write(tmp_path: Path, text: str, name: str = "mine.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_the_issue_example_loads(tmp_path):
    scenario = load_scenario(_write(tmp_path, ISSUE_EXAMPLE))
    assert scenario.name == "square-3obs" and scenario.noise_scale == 1.0
    problem = scenario.problem
    assert problem.reference == Waypoints(
        points=((-2.0, -1.0), (2.0, -1.0), (2.0, 1.0), (-2.0, 1.0)), speed=0.4, closed=True
    )
    assert problem.obstacles == (Obstacle((-2.0, -2.0), 0.5), Obstacle((1.0, 2.0), 0.5))
    assert problem.x0 == (1.5, 0.0, 1.5708)
    assert problem.reference_period == 60  # 12 m at 0.4 m/s, 0.5 s steps


def test_omitted_keys_are_the_course_values(tmp_path):
    scenario = load_scenario(_write(tmp_path, 'name = "bare"\n'))
    assert scenario == Scenario("bare")
    assert scenario.problem == Problem() and scenario.noise_mode is None


def test_the_standard_suite():
    scenarios = suite_scenarios("standard")
    assert "standard" in suites()
    assert len(scenarios) >= 30
    names = [s.name for s in scenarios]
    assert len(set(names)) == len(names)
    by_name = {s.name: s for s in scenarios}
    # the course problem is one of them, unchanged
    assert by_name["course"].problem == Problem() and by_name["course"].noise_scale == 1.0
    # what the suite must vary
    kinds = {type(s.problem.reference).__name__ for s in scenarios}
    assert {"Lissajous", "Waypoints", "Circle", "Samples"} <= kinds
    shapes = {s.name for s in scenarios if s.name.startswith("ref-")}
    assert len(shapes) >= 5
    counts = {len(s.problem.obstacles) for s in scenarios}
    assert 0 in counts and 1 in counts and 2 in counts and max(counts) >= 6
    assert {0.25, 0.5} <= {s.problem.dt for s in scenarios}
    assert any(s.problem.map_max[0] - s.problem.map_min[0] > 6.0 for s in scenarios)
    assert any(s.problem.reference_period is None for s in scenarios)
    assert by_name["noise-off"].noise_mode == "off"
    assert by_name["noise-x2"].noise_scale == 2.0 and by_name["noise-x2"].problem == Problem()
    assert by_name["noise-x2-known"].problem == Problem().with_noise_scale(2.0)
    assert by_name["noise-x4-known"].problem.sigma == pytest.approx((0.16, 0.16, 0.016))


def test_every_builtin_starts_in_free_space_and_its_reference_stays_on_the_map():
    for scenario in suite_scenarios("standard"):
        problem = scenario.problem
        assert not model.in_collision(problem, np.array(problem.x0)), scenario.name
        refs = model.reference(problem, np.arange(problem.n_steps + 1))
        assert not model.outside_map(problem, refs).any(), scenario.name


@pytest.mark.parametrize("name", ["course", "noise-off", "noise-x2", "noise-x2-known"])
def test_the_runners_former_scenarios_load_by_name(name):
    assert load_scenario(name).name == name


@pytest.mark.parametrize("scenario", suite_scenarios("standard"), ids=lambda s: s.name)
def test_round_trip_through_toml(scenario, tmp_path):
    text = scenario.to_toml()
    assert scenario_from_dict(tomllib.loads(text)) == scenario
    assert load_scenario(_write(tmp_path, text)) == scenario


def test_round_trip_of_every_reference_kind(tmp_path):
    references = [
        Circle(center=(0.5, 0.0), radius=1.0, speed=0.3, clockwise=True, phase=1.0),
        Samples(points=((0.0, 0.0, 0.5), (0.2, 0.1, 0.6)), periodic=True),
        Waypoints(points=((0.0, 0.0), (1.0, 1.0)), speed=0.2, closed=False),
    ]
    for index, reference in enumerate(references):
        scenario = Scenario(
            f"kind-{index}",
            'a description with "quotes" and a backslash \\',
            Problem(reference=reference, obstacles=(), n_steps=7, Q=((2.0, 0.5), (0.5, 1.0))),
            noise_scale=0.5,
            noise_mode="course",
            tags=("quick", "mine"),
        )
        assert load_scenario(_write(tmp_path, scenario.to_toml())) == scenario


def test_points_file_relative_to_the_scenario(tmp_path):
    (tmp_path / "tables").mkdir()
    (tmp_path / "tables" / "path.csv").write_text("x,y,heading\n0,0,0.1\n0.5,0,0.2\n1,0.5,0.3\n")
    text = (
        'name = "table"\n[problem.reference]\nkind = "samples"\npoints_file = "tables/path.csv"\n'
    )
    scenario = load_scenario(_write(tmp_path, text))
    assert scenario.problem.reference == Samples(
        points=((0.0, 0.0, 0.1), (0.5, 0.0, 0.2), (1.0, 0.5, 0.3))
    )
    assert scenario.problem.reference_period is None


def test_builtin_spiral_reads_its_csv():
    spiral = load_scenario("ref-samples-spiral")
    assert isinstance(spiral.problem.reference, Samples)
    assert len(spiral.problem.reference.points) == 241


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("name = ", "not valid TOML"),
        ('description = "no name"', "key 'name' is required"),
        ('name = "a b"', "name must be letters"),
        ('name = "x"\nnoise_scale = -1.0', "noise_scale must be a finite number >= 0"),
        ('name = "x"\nnoise_scale = "big"', "noise_scale must be a number"),
        ('name = "x"\nnoise_mode = "loud"', "noise_mode must be one of"),
        ('name = "x"\nnoise = 2.0', r"unknown key\(s\) \['noise'\]"),
        ('name = "x"\n[problem]\ndt = -0.5', r"\[problem\] dt must be > 0"),
        ('name = "x"\n[problem]\nhorizon = 5', r"unknown key\(s\) \['horizon'\] in \[problem\]"),
        ('name = "x"\n[problem]\nx0 = [1, 2]', "x0 must have shape"),
        ('name = "x"\n[problem]\nobstacles = [{ center = [0, 0] }]', "obstacles\\[0\\].*missing"),
        (
            'name = "x"\n[problem]\nobstacles = [{ center = [0, 0], radius = 1, r = 2 }]',
            "obstacles\\[0\\].*unknown",
        ),
        ('name = "x"\n[problem]\nobstacles = 3', "problem.obstacles must be a list"),
        ('name = "x"\n[problem.reference]\nkind = "spiral"', "reference.kind must be one of"),
        (
            'name = "x"\n[problem.reference]\nkind = "circle"\nradius = 0',
            "reference.radius must be > 0",
        ),
        (
            'name = "x"\n[problem.reference]\nkind = "samples"\npoints_file = "nope.csv"',
            "points_file cannot be read",
        ),
        ('name = "x"\nproblem = 3', r"\[problem\] must be a table"),
        ('name = "x"\ntags = "quick"', "tags must be a list of words"),
        ('name = "x"\ntags = ["two words"]', "tags must be a list of words"),
    ],
)
def test_a_bad_file_gets_one_line_naming_the_key(tmp_path, text, message):
    path = _write(tmp_path, text)
    with pytest.raises(ScenarioError, match=message) as info:
        load_scenario(path)
    assert "\n" not in str(info.value)
    assert str(path) in str(info.value)


def test_a_bad_csv_row_is_named(tmp_path):
    (tmp_path / "t.csv").write_text("x,y\n0,0\n1,oops\n")
    text = 'name = "x"\n[problem.reference]\nkind = "samples"\npoints_file = "t.csv"\n'
    with pytest.raises(ScenarioError, match=r"t\.csv line 3 is not numbers"):
        load_scenario(_write(tmp_path, text))


def test_unknown_names_and_missing_files():
    with pytest.raises(ScenarioError, match=r"unknown scenario 'nosuch'.*built-in: "):
        load_scenario("nosuch")
    with pytest.raises(ScenarioError, match="cannot read the scenario file"):
        load_scenario("no/such/file.toml")
    assert "course" in builtin_names()


def test_scenario_validates_in_code_too():
    with pytest.raises(ScenarioError, match="noise_scale"):
        Scenario("x", noise_scale=math.nan)
    assert not Scenario("x", problem=Problem(reference=Samples(points=((0, 0), (1, 1))))).periodic


FAMILY_REPRESENTATIVES = ("baseline-p", "nlp-ipopt", "rti-osqp", "sqp-osqp", "ltv-osqp", "gpi")
"""One controller per family (the others of a family share its formulation)."""


@pytest.mark.parametrize("layout", ["no-obstacle", "a-dozen-obstacles", "square-reference"])
@pytest.mark.parametrize("name", FAMILY_REPRESENTATIVES)
def test_every_family_runs_any_number_of_obstacles_and_other_references(name, layout):
    import mpc_zoo.controllers as controllers
    from mpc_zoo.simulate import simulate
    from tests.conftest import make_fast

    if name not in controllers.available():
        pytest.skip(f"{name} is not installed here")
    problem = {
        "no-obstacle": Problem(obstacles=()),
        "a-dozen-obstacles": load_scenario("obstacles-dozen").problem,
        "square-reference": load_scenario("ref-square").problem,  # GPI: periodic, not Lissajous
    }[layout]
    rollout = simulate(make_fast(name, problem), problem=problem, seed=0, n_steps=6)
    assert [str(r.status) for r in rollout.results] == ["ok"] * 6
    assert np.all(rollout.controls >= problem.u_lower) and np.all(
        rollout.controls <= problem.u_upper
    )
    assert rollout.metrics()["collision_steps"] == 0


def test_a_scenario_sets_its_runs_noise_mode_and_scale() -> None:
    from mpc_zoo.controllers.baseline import ProportionalController

    course, off = load_scenario("course"), load_scenario("noise-off")
    assert course.noise_for("course") == "course"
    assert off.noise_for("crn") == "off"
    rollout = off.episode(ProportionalController(off.problem), seed=3, noise="crn")
    assert rollout.noise_mode == "off"
    assert not rollout.noise.any()
    assert rollout.noise_scale == off.noise_scale
