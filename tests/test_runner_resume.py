"""``--resume`` survives damaged files (issue 12, point 5): each damage is found at the
start, reported in one warning line naming the file, and its runs are redone; the
steps table never lacks a run the runs table lists."""

from __future__ import annotations

import logging
from pathlib import Path

import pandas as pd
import pytest

from studies import solver_shootout
from studies.runner import RunStore, StudyConfig, run_study
from studies.runner.store import DAMAGED_SUFFIX

CONFIG = StudyConfig(controllers=("baseline-p",), seeds=(0, 1, 2), n_steps=20)


@pytest.fixture
def finished(tmp_path: Path) -> RunStore:
    """A finished three-run study on disk."""
    store = RunStore(tmp_path / "study")
    run_study(CONFIG, store=store)
    return store


def _resume(store: RunStore, caplog: pytest.LogCaptureFixture) -> tuple[int, list[str]]:
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="studies.runner"):
        result = run_study(CONFIG, store=store, resume=True)
    warnings = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    _assert_consistent(store, result.runs, result.steps)
    return result.new_runs, warnings


def _assert_consistent(store: RunStore, runs: pd.DataFrame, steps: pd.DataFrame) -> None:
    """Every run listed, every listed run with all its steps, on disk as in memory."""
    assert list(runs["seed"]) == [0, 1, 2] and (runs["status"] == "ok").all()
    assert steps.groupby("seed")["t"].nunique().to_dict() == {0: 20, 1: 20, 2: 20}
    pd.testing.assert_frame_equal(store.load_runs(), runs)
    pd.testing.assert_frame_equal(store.load_steps(), steps)


def test_a_torn_last_line_is_redone(finished: RunStore, caplog: pytest.LogCaptureFixture) -> None:
    text = finished.runs_path.read_text()
    finished.runs_path.write_text(text[: len(text) - 40])  # the last row cut mid-write
    new, warnings = _resume(finished, caplog)
    assert new == 1
    assert len(warnings) == 1
    assert str(finished.runs_path) in warnings[0] and "torn" in warnings[0]


def test_a_row_with_a_non_numeric_value_is_redone(
    finished: RunStore, caplog: pytest.LogCaptureFixture
) -> None:
    table = pd.read_csv(finished.runs_path, dtype=str, keep_default_na=False)
    table.loc[1, "aligned_error_trans"] = "abc"
    table.to_csv(finished.runs_path, index=False)
    new, warnings = _resume(finished, caplog)
    assert new == 1
    assert len(warnings) == 1
    assert str(finished.runs_path) in warnings[0]
    assert "aligned_error_trans='abc'" in warnings[0] and "line 3" in warnings[0]


def test_a_truncated_steps_table_redoes_its_runs(
    finished: RunStore, caplog: pytest.LogCaptureFixture
) -> None:
    data = finished.steps_path.read_bytes()
    finished.steps_path.write_bytes(data[: len(data) // 2])
    new, warnings = _resume(finished, caplog)
    assert new == 3  # every run's steps were in that file
    assert len(warnings) == 1
    assert str(finished.steps_path) in warnings[0] and "unreadable" in warnings[0]
    # set aside for inspection, never read again
    assert finished.steps_path.with_name(finished.steps_path.name + DAMAGED_SUFFIX).exists()


def _interrupted_after_two_runs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> RunStore:
    """A study stopped by Ctrl-C while storing its third run: two runs stored, one not."""
    store = RunStore(tmp_path / "study")
    original = RunStore.append
    appended = {"n": 0}

    def append(self: RunStore, outcome: object) -> None:
        if appended["n"] == 2:
            raise KeyboardInterrupt
        appended["n"] += 1
        original(self, outcome)  # type: ignore[arg-type]

    with monkeypatch.context() as patch:
        patch.setattr(RunStore, "append", append)
        with pytest.raises(KeyboardInterrupt):
            run_study(CONFIG, store=store)
    return store


def test_a_garbage_steps_part_redoes_only_its_run(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    store = _interrupted_after_two_runs(tmp_path, monkeypatch)
    parts = sorted(store.parts_dir.iterdir())
    assert len(parts) == 2
    parts[1].write_bytes(b"PAR1 this is not a parquet file")
    new, warnings = _resume(store, caplog)
    assert new == 2  # seed 2 never ran; seed 1's steps were garbage
    assert len(warnings) == 1 and str(parts[1]) in warnings[0]


def test_steps_missing_without_a_damaged_file_are_found_too(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    store = _interrupted_after_two_runs(tmp_path, monkeypatch)
    sorted(store.parts_dir.iterdir())[0].unlink()  # seed 0's steps are gone
    new, warnings = _resume(store, caplog)
    assert new == 2
    assert len(warnings) == 1
    assert "lack complete steps" in warnings[0] and "baseline-p/course/0" in warnings[0]


def test_the_cli_reports_the_damage_in_one_warning_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["--controllers", "baseline-p", "--seeds", "0-2", "--steps", "20", "--jobs", "1"]
    argv += ["--no-plots", "--out", str(tmp_path)]
    assert solver_shootout.main(argv) == 0
    runs_csv = tmp_path / "solver_shootout-course" / "runs.csv"
    text = runs_csv.read_text()
    runs_csv.write_text(text[: len(text) - 40])
    capsys.readouterr()
    assert solver_shootout.main([*argv, "--resume"]) == 0
    captured = capsys.readouterr()
    warnings = [line for line in captured.err.splitlines() if line.startswith("warning:")]
    assert len(warnings) == 1
    # the damage is found in the working copy; the published file is replaced only at the end
    assert "solver_shootout-course.partial/runs.csv" in warnings[0] and "torn" in warnings[0]
    assert "3 runs (1 new, 0 failed)" in captured.out
    assert len(RunStore(runs_csv.parent).load_runs()) == 3
