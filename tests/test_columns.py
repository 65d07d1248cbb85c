"""The column reference: every column a study writes is declared with a unit and a
meaning, and docs/columns.md is what the generator writes from those declarations."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pandas as pd
import pytest

import mpc_zoo.controllers as controllers
from mpc_zoo.metrics import METRICS
from mpc_zoo.simulate import simulate
from studies import columns
from studies.runner import StudyConfig, study_tasks, summarise
from studies.runner.schema import RUN_COLUMNS, RUN_KEY, STEP_COLUMNS, Column
from studies.runner.summary import SUMMARY_TABLE
from studies.runner.tasks import run_one


def test_every_declared_column_has_a_unit_and_a_meaning() -> None:
    for file_name, (about, declared) in columns.tables().items():
        assert about, file_name
        assert columns.undocumented(declared) == [], file_name


def test_the_tables_the_code_writes_have_exactly_the_declared_columns() -> None:
    # a column added to a table without its declaration fails here
    rollout = simulate(controllers.make("baseline-p"), n_steps=3)
    assert set(rollout.metrics()) == set(METRICS)
    assert {*RUN_KEY, *rollout.to_frame().columns} == set(STEP_COLUMNS)
    task = study_tasks(StudyConfig(controllers=("baseline-p",), seeds=(0,), n_steps=3))[0]
    outcome = run_one(task)
    # (the executor adds its own bookkeeping, such as whether the run was cold, later)
    assert set(outcome.row) <= set(RUN_COLUMNS)
    assert outcome.steps is not None and set(outcome.steps.columns) == set(STEP_COLUMNS)
    summary = summarise(pd.DataFrame([outcome.row]))
    assert list(summary.columns) == list(SUMMARY_TABLE)


def test_a_column_without_a_unit_or_meaning_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    bad = {
        "speed": Column("float64", "furlongs", "how fast"),
        "mystery": Column("float64", "m", " "),
        "fine": Column("float64", "m", "a length"),
    }
    assert columns.undocumented(bad) == ["speed", "mystery"]
    broken = dict(STEP_COLUMNS, pos_error=dataclasses.replace(STEP_COLUMNS["pos_error"], unit=""))
    monkeypatch.setattr(columns, "STEP_COLUMNS", broken)
    with pytest.raises(ValueError, match="pos_error"):
        columns.columns_markdown()


def test_the_committed_reference_is_what_the_generator_writes() -> None:
    committed = columns.DOC_PATH.read_text(encoding="utf-8")
    assert committed == columns.columns_markdown(), "run: python -m studies.columns"
    for name in (*RUN_COLUMNS, *SUMMARY_TABLE, *STEP_COLUMNS):
        assert f"| `{name}` |" in committed


def test_the_generator_writes_and_checks(tmp_path: Path) -> None:
    out = tmp_path / "columns.md"
    assert columns.main(["--out", str(out), "--check"]) == 1
    assert columns.main(["--out", str(out)]) == 0
    assert out.read_text(encoding="utf-8") == columns.columns_markdown()
    assert columns.main(["--out", str(out), "--check"]) == 0
