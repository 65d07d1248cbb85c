"""A user's controller that raises, clips or is called wrongly: what the interface and a
study record of it (runs.csv, the steps table, the summary, the report, the console)."""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest

import mpc_zoo.controllers as controllers
from mpc_zoo.controllers.base import MAX_STEP_INDEX, Status
from mpc_zoo.model import Problem
from mpc_zoo.simulate import simulate
from studies import solver_shootout
from studies.cli import failure_verdict
from studies.report import reliability_section
from studies.runner import RunStore, StudyConfig, run_study
from studies.runner.schema import RUN_SCHEMA, STEP_SCHEMA, check_schema
from studies.runner.summary import raised_steps_line
from tests.helpers_failures import (
    MissingAttributeController,
    OverreachingController,
    SometimesRaisingController,
)

SPECS = [
    controllers.ControllerSpec(
        name=cls.name,
        factory=f"tests.helpers_failures:{cls.__name__}",
        description=cls.__doc__.splitlines()[0] if cls.__doc__ else "",
        family="test",
    )
    for cls in (MissingAttributeController, SometimesRaisingController, OverreachingController)
]


@pytest.fixture
def failing_controllers() -> Iterator[None]:
    for spec in SPECS:
        controllers.register(spec, overwrite=True)
    yield
    for spec in SPECS:  # leave the registry as the other test modules expect it
        controllers.unregister(spec.name, missing_ok=True)


# -- a controller whose every step raises ----------------------------------------------------
def test_a_raising_step_is_a_failed_step_that_keeps_the_exception() -> None:
    result = MissingAttributeController().step(0, Problem().x0)
    assert result.status == Status.FAILED
    assert result.exception.startswith("AttributeError: ")
    assert "gain" in result.exception and "helpers_failures.py:" in result.exception
    np.testing.assert_array_equal(result.control, Problem().safe_control)
    frame = simulate(MissingAttributeController(), n_steps=4).to_frame()
    assert frame["exception"].str.startswith("AttributeError").all()


def test_shootout_of_a_raising_controller_is_a_failed_run_with_its_message(
    failing_controllers: None, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["--controllers", "test-attribute-error", "--seeds", "0", "--steps", "6"]
    argv += ["--out", str(tmp_path), "--jobs", "1", "--no-plots"]
    code = solver_shootout.main(argv)
    assert code == 1  # every run failed
    study = tmp_path / "solver_shootout-course"
    runs = pd.read_csv(study / "runs.csv", keep_default_na=False)
    row = runs.iloc[0]
    assert row["status"] == "failed"
    assert row["error"].startswith("every step failed (6 of 6); first, step 0: AttributeError")
    assert row["first_exception"].startswith("step 0: AttributeError")
    assert int(row["exception_steps"]) == 6 and int(row["n_failed"]) == 6
    # the steps table holds successful runs only
    assert RunStore(study).load_steps().empty
    report = (study / "report.md").read_text(encoding="utf-8")
    assert "### Failed runs" in report and "AttributeError" in report
    err = capsys.readouterr().err
    assert "all 1 runs failed" in err and "AttributeError" in err


# -- a controller some of whose steps raise ---------------------------------------------------
def test_a_run_with_some_raising_steps_stays_ok_and_counts_them(
    failing_controllers: None, capsys: pytest.CaptureFixture[str]
) -> None:
    config = StudyConfig(
        controllers=("test-sometimes-raises", "baseline-p"), seeds=(0, 1), n_steps=12
    )
    result = run_study(config)
    check_schema(result.runs, RUN_SCHEMA)
    check_schema(result.steps, STEP_SCHEMA)
    runs = result.runs.set_index(["controller", "seed"])
    mine = runs.loc["test-sometimes-raises"]
    assert (mine["status"] == "ok").all() and (mine["error"] == "").all()
    assert (mine["exception_steps"] == 2).all() and (mine["n_failed"] == 2).all()
    assert mine["first_exception"].str.startswith("step 2: ValueError: deliberate slip").all()
    assert (runs.loc["baseline-p", "first_exception"] == "").all()
    assert (runs.loc["baseline-p", "exception_steps"] == 0).all()

    steps = result.steps[result.steps["controller"] == "test-sometimes-raises"]
    raised = steps[steps["exception"] != ""]
    assert sorted(set(raised["t"])) == [2, 5] and len(raised) == 4
    assert (raised["status"] == "failed").all()
    assert raised["exception"].str.contains("deliberate slip at step").all()

    summary = result.summary()
    assert summary.loc["test-sometimes-raises", "exception_steps_total"] == 4
    assert summary.loc["baseline-p", "exception_steps_total"] == 0
    text = "\n".join(reliability_section(summary, result.runs))
    assert "### Runs with steps that raised" in text
    assert "| `test-sometimes-raises` | 0 | 2 of 12 | step 2: ValueError" in text
    line = raised_steps_line(result.runs)
    assert line.startswith("4 step(s) raised inside the controller in 2 successful run(s)")
    assert "test-sometimes-raises seed 0: step 2: ValueError: deliberate slip" in line
    assert raised_steps_line(result.runs[result.runs["controller"] == "baseline-p"]) == ""
    # the study's console verdict prints the same line; exit 0, the runs succeeded
    assert failure_verdict(result.runs) == 0
    assert line in capsys.readouterr().err


def test_raised_steps_survive_the_disk_and_older_tables_read_without_them(
    failing_controllers: None, tmp_path: Path
) -> None:
    store = RunStore(tmp_path / "study")
    config = StudyConfig(controllers=("test-sometimes-raises",), seeds=(0,), n_steps=8)
    result = run_study(config, store=store)
    pd.testing.assert_frame_equal(store.load_runs(), result.runs)
    pd.testing.assert_frame_equal(store.load_steps(), result.steps)
    # a run table written before the counts existed reads back as "not recorded"
    old = pd.read_csv(store.runs_path).drop(columns=["first_exception", "exception_steps"])
    old.to_csv(store.runs_path, index=False)
    runs = store.load_runs()
    assert len(runs) == 1 and runs.loc[0, "first_exception"] == ""
    assert runs["exception_steps"].isna().all()


# -- clipping ------------------------------------------------------------------------------
def test_clipping_is_counted_apart_not_a_fallback(failing_controllers: None) -> None:
    result = OverreachingController().step(0, Problem().x0)
    assert result.status == Status.OK and result.clipped
    assert "clipped" in result.message
    config = StudyConfig(controllers=("test-overreaching",), seeds=(0,), n_steps=10)
    study = run_study(config)
    row = study.runs.iloc[0]
    assert row["status"] == "ok"
    assert row["n_ok"] == 10 and row["n_fallback"] == 0 and row["n_failed"] == 0
    assert row["controls_outside_u"] == 10
    assert study.steps["clipped"].all() and (study.steps["status"] == "ok").all()
    summary = study.summary().loc["test-overreaching"]
    assert summary["step_failure_rate"] == 0.0
    assert summary["controls_outside_u_total"] == 10


# -- the arguments of step(t, x) ------------------------------------------------------------
@pytest.mark.parametrize(
    "t",
    [-1, 1.5, math.nan, 2.0, np.float64(3.0), True, np.bool_(False), "3", None, 10**9],
    ids=repr,
)
def test_a_step_index_that_is_not_a_non_negative_integer_is_refused(t: Any) -> None:
    with pytest.raises(ValueError, match=r"^t must be"):
        controllers.make("baseline-p").step(t, Problem().x0)


@pytest.mark.parametrize("t", [0, 7, np.int64(12), np.uint8(3), MAX_STEP_INDEX])
def test_integer_step_indices_are_taken(t: Any) -> None:
    assert controllers.make("baseline-p").step(t, Problem().x0).status == Status.OK


@pytest.mark.parametrize(
    "state",
    [
        np.zeros((3, 1)),
        np.zeros((1, 3)),
        [[0.0, 0.0, 0.0]],
        [0.0, 0.0],
        np.zeros(4),
        0.0,
        ["a", "b", "c"],
        [0.0, math.inf, 0.0],
        np.array([True, False, True]),
    ],
    ids=repr,
)
def test_a_state_not_of_shape_3_is_refused_naming_the_state(state: Any) -> None:
    with pytest.raises(ValueError, match=r"^state must"):
        controllers.make("baseline-p").step(0, state)


def test_the_course_signature_checks_the_reference() -> None:
    ctrl = controllers.make("baseline-p")
    x0 = Problem().x0_array
    for bad in ([0.5], np.zeros((3, 1)), [0.0, math.nan, 0.0]):
        with pytest.raises(ValueError, match=r"^cur_ref must"):
            ctrl(0, x0, bad)
    expected = ctrl.step(0, x0).control
    np.testing.assert_array_equal(ctrl(0, x0, None), expected)
    np.testing.assert_array_equal(ctrl(0, x0, np.zeros(3)), expected)
