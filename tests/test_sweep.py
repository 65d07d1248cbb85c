"""The sweep study: grids, tables, resume, the figure and the CLI's errors."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

from studies import sweep
from studies.runner import RunStore, check_schema, run_schema


def test_grid_parsing_keeps_bracketed_values_together() -> None:
    grid = sweep.parse_grid(
        ["horizon=5,10", "Q=[[1,0],[0,1]],[[10,0],[0,10]]", "preset=seed,tuned"]
    )
    assert grid == {
        "horizon": [5, 10],
        "Q": [[[1, 0], [0, 1]], [[10, 0], [0, 10]]],
        "preset": ["seed", "tuned"],
    }
    assert sweep.column_dtype([5, 10]) == "int64"
    assert sweep.column_dtype([0, 0.5]) == "float64"
    assert sweep.column_dtype(["seed", "tuned"]) == "str"


@pytest.mark.parametrize(
    ("grid", "message"),
    [
        (["horizon"], "KEY=V1,V2"),
        (["horizon=5", "horizon=6"], "given twice"),
        (["horizon=5,5"], "repeats"),
        (["noise_scale=-1"], ">= 0"),
        (["seed=1,2"], "clashes"),
        (["horizon="], "no values"),
    ],
)
def test_bad_grids_are_rejected(grid: list[str], message: str) -> None:
    with pytest.raises(sweep.UsageError, match=message):
        sweep.parse_grid(grid)


def test_sweep_writes_its_table_summary_and_figure(tmp_path: Path) -> None:
    argv = ["--controllers", "baseline-p", "--grid", "k_v=0.3,0.55", "--grid", "noise_scale=0,1"]
    argv += ["--seeds", "0-1", "--steps", "20", "--jobs", "1", "--out", str(tmp_path)]
    assert sweep.main(argv) == 0
    study = tmp_path / "sweep-baseline-p_k_v-noise_scale-course"
    store = RunStore(study, tags={"variant": "str", "k_v": "float64"}, write_steps=False)
    runs = store.load_runs()
    check_schema(runs, run_schema({"variant": "str", "k_v": "float64"}))
    assert len(runs) == 2 * 2 * 2
    assert (runs["status"] == "ok").all()
    assert sorted(runs["k_v"].unique()) == [0.3, 0.55]
    assert sorted(runs["noise_scale"].unique()) == [0.0, 1.0]
    # the swept settings really reach the controller and the noise
    noiseless = runs[runs["noise_scale"] == 0.0]
    assert noiseless.groupby("k_v")["aligned_error_trans"].nunique().eq(1).all()  # seed-free
    assert noiseless["aligned_error_trans"].nunique() == 2  # but gain-dependent
    summary = pd.read_csv(study / "summary.csv")
    assert len(summary) == 4 and (summary["runs"] == 2).all()
    for suffix in ("png", "pdf"):
        assert (study / f"sweep.{suffix}").stat().st_size > 1000

    assert sweep.main([*argv, "--resume"]) == 0  # nothing missing: nothing rerun
    again = store.load_runs()
    pd.testing.assert_series_equal(again["wall_time"], runs["wall_time"])


def test_a_setting_the_controller_lacks_stops_the_sweep_before_any_run(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["--controllers", "baseline-p", "--grid", "horizon=5,10", "--seeds", "0"]
    argv += ["--steps", "10", "--jobs", "1", "--out", str(tmp_path), "--no-plots"]
    with pytest.raises(SystemExit) as excinfo:
        sweep.main(argv)
    assert excinfo.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "no setting named 'horizon'" in err and "k_omega, k_v" in err
    assert list(tmp_path.iterdir()) == []  # nothing run, nothing written


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--controllers", "nope", "--grid", "horizon=5"], "unknown controller(s): nope"),
        (["--controllers", "baseline-p"], "at least one --grid"),
        (["--controllers", "baseline-p", "--grid", "k_v=1", "--seeds", "x"], "--seeds"),
        (["--controllers", "baseline-p", "--grid", "k_v=1", "--scenario", "moon"], "scenario"),
    ],
)
def test_bad_arguments_exit_2(
    argv: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as excinfo:
        sweep.main(argv)
    assert excinfo.value.code == 2
    assert message in capsys.readouterr().err


def test_help_documents_the_grid() -> None:
    done = subprocess.run(
        [sys.executable, "-m", "studies.sweep", "--help"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert done.returncode == 0
    assert "--grid" in done.stdout and "noise_scale" in done.stdout and "dask" in done.stdout
