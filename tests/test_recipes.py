"""CONTRIBUTING.md's "Add a controller family" and "Add a scenario" as tests (the QP
backend and the study recipes are ``tests/test_recipe_backend.py`` and
``tests/test_recipe_study.py``).

A controller family is one module and one registry entry: here the dense-QP CEC
controller of ``tests/helpers_controllers.py`` (the shared linearisation as one dense
quadprog QP), registered under a name of its own. It is built by name, steps on the
course, solves the same QP as ``rti-quadprog`` (the same linearisation, another
layout), takes a look from its name that moves no other controller's, and runs in a
study. A scenario is one TOML file: loaded by path, run by a study with ``--scenario``.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import mpc_zoo.controllers as controllers
from mpc_zoo import load_scenario, simulate
from mpc_zoo.controllers.family import look_from_name
from studies import plots, solver_shootout

RECIPE = controllers.ControllerSpec(
    name="recipe-dense-qp",
    factory="tests.helpers_controllers:DenseQPController",
    description="the shared CEC linearisation as one dense QP (the recipe's example)",
    family="cec-dense",
    requires=("qpsolvers", "quadprog"),
)
SCENARIO_TOML = """\
# recipe-one-obstacle: the course reference with one obstacle of 0.3 m beside it
name = "recipe-one-obstacle"
description = "the course reference with one obstacle of 0.3 m beside it"

[problem]
obstacles = [{ center = [0.0, 1.6], radius = 0.3 }]
"""


@pytest.fixture
def registered() -> Iterator[controllers.ControllerSpec]:
    pytest.importorskip("quadprog")
    before = {n: plots.controller_style(n) for n in controllers.registered()}
    controllers.register(RECIPE, overwrite=True)
    yield RECIPE
    controllers.unregister(RECIPE.name)
    assert {n: plots.controller_style(n) for n in before} == before


def test_a_new_family_is_built_by_name_and_steps(registered: controllers.ControllerSpec) -> None:
    assert registered.name in controllers.available()
    rollout = simulate(controllers.make(registered.name), seed=0, n_steps=20)
    frame = rollout.to_frame()
    assert len(frame) == 20 and np.isfinite(frame[["v", "omega"]].to_numpy()).all()


def test_it_solves_the_shared_problem_as_the_sparse_rows_do(
    registered: controllers.ControllerSpec,
) -> None:
    """The same linearisation through another layout: the first controls agree with
    ``rti-quadprog``'s to the QP solvers' accuracy."""
    x0 = controllers.make("baseline-p").problem.x0_array
    mine = controllers.make(registered.name).step(0, x0)
    theirs = controllers.make("rti-quadprog").step(0, x0)
    np.testing.assert_allclose(mine.control, theirs.control, atol=1e-6)


def test_its_look_comes_from_its_name_and_moves_no_other(
    registered: controllers.ControllerSpec,
) -> None:
    look = look_from_name(registered.name)
    style = plots.controller_style(registered.name)
    assert (style.color, style.marker, style.filled) == (look.colour, look.marker, look.filled)
    # the fixture checks on teardown that no other controller's style moved


def test_a_study_runs_the_new_family_and_a_scenario_file(
    registered: controllers.ControllerSpec, tmp_path: Path
) -> None:
    scenario_file = tmp_path / "recipe-one-obstacle.toml"
    scenario_file.write_text(SCENARIO_TOML, encoding="utf-8")
    scenario = load_scenario(scenario_file)
    assert scenario.name == "recipe-one-obstacle" and len(scenario.problem.obstacles) == 1
    code = solver_shootout.main(
        [
            *("--controllers", registered.name, "baseline-p"),
            *("--scenario", str(scenario_file), "--seeds", "0", "--steps", "8"),
            *("--out", str(tmp_path / "runs"), "--name", "recipe", "--jobs", "1", "--no-plots"),
        ]
    )
    assert code == 0
    runs = pd.read_csv(tmp_path / "runs" / "recipe" / "runs.csv")
    assert set(runs["controller"]) == {registered.name, "baseline-p"}
    assert set(runs["scenario"]) == {"recipe-one-obstacle"}
    assert (runs["status"] == "ok").all()
