"""The sweep study: grids, tables, resume, the figure and the CLI's errors."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Any

import pandas as pd
import pytest

import mpc_zoo.controllers as controllers
from studies import plots, sweep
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


def test_a_sweep_over_weight_matrices_finishes_and_plots(tmp_path: Path) -> None:
    """The form ``--help`` shows: list-valued settings are text cells in the table, and
    the figure places them by the grid's order."""
    if "rti-osqp" not in controllers.available():
        pytest.skip("rti-osqp is not installed here")
    argv = ["--controllers", "rti-osqp", "--grid", "Q=[[1,0],[0,1]],[[10,0],[0,10]]"]
    argv += ["--seeds", "0", "--steps", "20", "--jobs", "1", "--out", str(tmp_path)]
    assert sweep.main(argv) == 0
    study = tmp_path / "sweep-rti-osqp_Q-course"
    assert not list(tmp_path.glob("*.partial"))  # published
    summary = pd.read_csv(study / "summary.csv")
    assert list(summary["Q"]) == ["[[1, 0], [0, 1]]", "[[10, 0], [0, 10]]"]
    assert summary["aligned_error_trans_mean"].nunique() == 2  # the weights reach the QP
    for suffix in ("png", "pdf"):
        assert (study / f"sweep.{suffix}").stat().st_size > 1000
    assert sweep.main([*argv, "--resume"]) == 0  # plotted again from the table read back


def test_grid_positions_match_cells_as_the_table_holds_them() -> None:
    matrices = [[[1, 0], [0, 1]], [[10, 0], [0, 10]]]
    assert sweep.grid_positions(matrices, ["[[10, 0], [0, 10]]", "[[1, 0], [0, 1]]"]) == [1, 0]
    assert sweep.grid_positions([5, 10], [10.0, 5]) == [1, 0]  # ints read back as floats
    assert sweep.grid_positions([True, False], ["False", "True"]) == [1, 0]
    assert sweep.grid_positions(["seed", "tuned"], ["tuned", "edited"]) == [1, 2]


def test_the_sweep_draws_each_controller_in_its_shootout_colour(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import matplotlib.pyplot as plt
    from matplotlib.colors import to_hex

    figures: list[Any] = []

    def keep(fig: Any, out_dir: Path, stem: str, *_: Any, **__: Any) -> list[Path]:
        figures.append(fig)
        return [out_dir / f"{stem}.png"]

    monkeypatch.setattr(plots, "save", keep)
    names = ["rti-osqp", "baseline-p"]  # not in registry order: the colour must not care
    grid: dict[str, list[Any]] = {"horizon": [5, 10], "preset": ["seed", "tuned"]}
    rows = [
        {
            "controller": name,
            "horizon": horizon,
            "preset": preset,
            "aligned_error_trans_mean": 3.0 + horizon / 10,
            "aligned_error_trans_std": 0.1,
            "step_time_median": 1e-3,
            "solve_time_median": 5e-4,
        }
        for name in names
        for horizon in grid["horizon"]
        for preset in grid["preset"]
    ]
    summary = pd.DataFrame(rows).set_index(["controller", "horizon", "preset"])
    sweep.plot_sweep(summary, grid, tmp_path, "sweep")
    (fig,) = figures
    try:
        expected = {name: plots.controller_style(name).color for name in names}
        seen: dict[str, set[str]] = {}
        for ax in fig.axes:
            for line in ax.get_lines():
                assert to_hex(line.get_color()) in expected.values()
                label = str(line.get_label())
                if not label.startswith("_"):
                    name = label.split(",")[0]
                    assert to_hex(line.get_color()) == expected[name], label
                    seen.setdefault(name, set()).add(str(line.get_marker()))
        assert set(seen) == set(names)
        # one controller's lines for the other setting's values differ in their markers
        assert all(len(markers) == 2 for markers in seen.values())
        assert plots.controller_style("rti-osqp").marker in seen["rti-osqp"]
    finally:
        plt.close(fig)
