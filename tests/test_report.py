"""The study report: what made it, the noise-mode sentence, dashes for values not measured,
spreads beside means, GPI's cold setup, the problem statement it cites, and its sections."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest

import mpc_zoo
import mpc_zoo.controllers as controllers
from mpc_zoo.model import Problem, noise_floor
from mpc_zoo.simulate import NOISE_MODES, simulate
from studies import report
from studies.runner.summary import SUMMARY_COLUMNS, summarise

ENV: dict[str, Any] = {
    "date": "2026-01-01 00:00:00 UTC",
    "cpu": "test cpu",
    "cores": 2,
    "usable_cores": 2,
    "platform": "test",
    "python": "3.11",
    "libraries": {"numpy": "2.0"},
    "qpsolvers_backends": [],
}
MADE_BY = report.Provenance(
    version="9.9.9", commit="a" * 40, dirty=False, command="python -m studies.x --quick"
)


def summary_row(**values: Any) -> dict[str, Any]:
    """A summary row with every column measured (1.0), overridden by ``values``."""
    row: dict[str, Any] = {}
    for column, dtype in SUMMARY_COLUMNS.items():
        row[column] = 1 if dtype.lower().startswith("int") else 1.0
    row.update(values)
    return row


def summary_table(rows: dict[str, dict[str, Any]]) -> pd.DataFrame:
    frame = pd.DataFrame.from_dict(rows, orient="index")
    frame.index.name = "controller"
    return frame


def runs_table(names: list[str]) -> pd.DataFrame:
    return pd.DataFrame(
        {"controller": names, "seed": [0] * len(names), "status": ["ok"] * len(names)}
    )


def write(tmp_path: Path, summary: pd.DataFrame, **kwargs: Any) -> str:
    options: dict[str, Any] = {
        "config_lines": ["seeds 0"],
        "controller_info": {},
        "figures": {},
        "problem": Problem(n_steps=40),
        "env": ENV,
        "made_by": MADE_BY,
    }
    options.update(kwargs)
    path = report.write_report(
        tmp_path / "report.md",
        title="test study",
        summary=summary,
        runs=runs_table(list(summary.index)),
        **options,
    )
    return path.read_text(encoding="utf-8")


def table_row(text: str, first_cell: str, header_cell: str) -> dict[str, str]:
    """The row of the table whose header has ``header_cell``, as header -> cell."""
    lines = text.splitlines()
    for index, line in enumerate(lines):
        if line.startswith("| ") and header_cell in line:
            header = [c.strip() for c in line.strip("|").split("|")]
            for row_line in lines[index + 2 :]:
                if not row_line.startswith("|"):
                    break
                cells = [c.strip() for c in row_line.strip("|").split("|")]
                if cells[0] == first_cell:
                    return dict(zip(header, cells, strict=True))
    raise AssertionError(f"no row {first_cell!r} in a table with {header_cell!r}")


# -- what made it --------------------------------------------------------------------------
def test_header_states_version_commit_state_and_command(tmp_path: Path) -> None:
    text = write(tmp_path, summary_table({"baseline-p": summary_row()}))
    assert "| mpc_zoo | 9.9.9 |" in text
    assert f"| Git commit | `{'a' * 40}` (clean) |" in text
    assert "| Command | `python -m studies.x --quick` |" in text
    dirty = report.Provenance(version="1", commit="b" * 40, dirty=True, command=None)
    text = write(tmp_path, summary_table({"baseline-p": summary_row()}), made_by=dirty)
    assert "(tracked files modified)" in text
    assert f"| Command | {report.NOT_MEASURED} |" in text


def test_command_text_writes_a_module_run_back_as_dash_m() -> None:
    argv = ["/repo/studies/solver_shootout.py", "--quick", "--out", "my results"]
    assert report.command_text(argv) == (
        "python -m studies.solver_shootout --quick --out 'my results'"
    )
    assert report.command_text(["tool", "--x"]) == "tool --x"


def test_numerics_platform_names_the_machine_and_its_widest_vector_extension() -> None:
    import platform

    label = report.numerics_platform()
    machine = platform.machine().lower()
    assert label == machine or label.startswith(f"{machine}-")
    assert label.removeprefix(machine).removeprefix("-") in {"", "avx512f", "avx2", "avx"}
    assert report.environment()["numerics"] == label


def test_provenance_of_this_checkout_and_of_a_folder_outside_git(tmp_path: Path) -> None:
    here = report.provenance(["/repo/studies/sweep.py", "--grid", "horizon=5,10"])
    assert here.version == mpc_zoo.__version__
    assert here.command == "python -m studies.sweep --grid horizon=5,10"
    if here.commit is not None:  # the tests may run from an exported tree without .git
        assert re.fullmatch(r"[0-9a-f]{40}", here.commit)
        assert here.dirty in (True, False)
    outside = report.provenance(None, root=tmp_path)
    assert outside.commit is None and outside.dirty is None and outside.command is None
    text = write(tmp_path, summary_table({"baseline-p": summary_row()}), made_by=outside)
    assert "| Git commit | not a git checkout |" in text


# -- the noise-mode sentence ---------------------------------------------------------------
@pytest.mark.parametrize("mode", NOISE_MODES)
def test_noise_mode_sentence_describes_its_own_mode(tmp_path: Path, mode: str) -> None:
    text = write(tmp_path, summary_table({"baseline-p": summary_row()}), noise_mode=mode)
    settings = text.split("## Settings", 1)[1].split("##", 1)[0]
    assert f"- noise mode `{mode}`: " in settings
    others = {"crn": "default_rng", "course": "np.random.seed", "off": "no motion noise"}
    for other, marker in others.items():
        assert (marker in settings) == (other == mode), (mode, other)


def test_unknown_noise_mode_is_refused() -> None:
    with pytest.raises(ValueError, match="unknown noise mode 'loud'"):
        report.noise_mode_sentence("loud")


def test_noise_floor_line_follows_the_episode_length_and_mode(tmp_path: Path) -> None:
    summary = summary_table({"baseline-p": summary_row()})
    short = Problem(n_steps=40)
    text = write(tmp_path, summary, problem=short, noise_mode="crn")
    assert f"noise floor {noise_floor(short):.2f} m** of aligned translational error over 40" in (
        text
    )
    assert f"{noise_floor(short):.2f}" == "2.01"
    text = write(tmp_path, summary, problem=short, noise_mode="off")
    assert "the noise floor is 0" in text


# -- dashes and spreads --------------------------------------------------------------------
def test_values_not_measured_are_dashes(tmp_path: Path) -> None:
    unmeasured = summary_row(
        iterations_mean=0.0,  # what a controller without an iterative solver records
        iterations_std=np.nan,
        peak_memory_mb_max=0.0,
        setup_time_mean=0.0,
        setup_time_std=np.nan,
        solve_time_median=0.0,  # the baseline's: no solver
        build_time_median=np.nan,
        solver_reported_time_median=np.nan,
        aligned_error_trans_std=np.nan,  # a single seed: no spread
        impossible_state_steps_total=np.nan,
    )
    text = write(tmp_path, summary_table({"baseline-p": unmeasured}))
    dash = report.NOT_MEASURED
    compute = table_row(text, "`baseline-p`", "peak memory [MB]")
    for column in (
        "iterations",
        "setup [s]",
        "peak memory [MB]",
        "solve median [ms]",
        "build median [ms]",
        "solver-reported median [ms]",
    ):
        assert compute[column] == dash, column
    accuracy = table_row(text, "`baseline-p`", "aligned trans [m]")
    assert accuracy["aligned trans [m]"] == f"1.00 ± {dash}"
    assert accuracy["impossible-state steps"] == dash
    assert "n/a" not in text and "| 0.0 |" not in text and "| 0.00 |" not in text


def test_measured_zero_counts_stay_zero(tmp_path: Path) -> None:
    row = summary_row(collision_steps_total=0, impossible_state_steps_total=0)
    accuracy = table_row(write(tmp_path, summary_table({"nlp-ipopt": row})), "`nlp-ipopt`", "RMS")
    assert accuracy["collision steps"] == "0"
    assert accuracy["impossible-state steps"] == "0"


def test_every_mean_column_of_the_summary_has_its_spread() -> None:
    means = [c for c in SUMMARY_COLUMNS if c.endswith("_mean")]
    assert len(means) >= 9
    for column in means:
        assert column.removesuffix("_mean") + "_std" in SUMMARY_COLUMNS, column


def test_report_shows_every_mean_with_its_spread(tmp_path: Path) -> None:
    row = summary_row(
        course_error_rot_mean=4.5,
        course_error_rot_std=0.25,
        rms_pos_error_mean=0.125,
        rms_pos_error_std=0.0625,
        iterations_mean=7.0,
        iterations_std=1.5,
        wall_time_mean=2.0,
        wall_time_std=0.5,
    )
    text = write(tmp_path, summary_table({"rti-osqp": row}))
    accuracy = table_row(text, "`rti-osqp`", "aligned trans [m]")
    assert accuracy["course rot [rad]"] == "4.50 ± 0.25"
    assert accuracy["RMS pos [m]"] == "0.125 ± 0.062"
    assert table_row(text, "`rti-osqp`", "iterations")["iterations"] == "7.00 ± 1.50"
    assert table_row(text, "`rti-osqp`", "wall [s]")["wall [s]"] == "2.00 ± 0.50"
    assert "standard deviation (ddof 1)" in text


def _baseline_runs(seeds: list[int], n_steps: int = 10) -> pd.DataFrame:
    rows = []
    for seed in seeds:
        rollout = simulate(controllers.make("baseline-p"), seed=seed, n_steps=n_steps)
        rows.append(
            {
                "controller": "baseline-p",
                "seed": seed,
                "status": "ok",
                "n_steps": n_steps,
                "wall_time": 0.1 * (seed + 1),
                **rollout.metrics(),
            }
        )
    return pd.DataFrame(rows)


def test_summary_spreads_are_sample_std_and_nan_for_one_run() -> None:
    runs = _baseline_runs([0, 1, 2])
    row = summarise(runs).loc["baseline-p"]
    for column in ("course_error_rot", "rms_pos_error", "discounted_cost", "wall_time"):
        assert row[f"{column}_std"] == pytest.approx(runs[column].std(ddof=1)), column
    assert row["impossible_state_steps_total"] == runs["impossible_state_steps"].sum()
    single = summarise(runs.iloc[:1]).loc["baseline-p"]
    assert np.isnan(single["aligned_error_trans_std"]) and np.isnan(single["wall_time_std"])


def test_summary_of_a_table_without_the_newer_columns_says_not_measured() -> None:
    runs = _baseline_runs([0, 1]).drop(
        columns=["impossible_state_steps", "solver_reported_time_median"]
    )
    row = summarise(runs).loc["baseline-p"]
    assert np.isnan(row["impossible_state_steps_total"])
    assert np.isnan(row["solver_reported_time_median"])


# -- GPI's cold setup ----------------------------------------------------------------------
COLD = {
    "cold_build_time": 12.5,
    "cold_solve_time": 30.25,
    "cold_setup_time": 43.0,
    "cold_peak_memory": 512.0 * 2**20,
}


def test_cold_setup_is_the_same_whether_built_or_loaded(tmp_path: Path) -> None:
    built = {
        "setup_time": 43.0,
        "peak_memory": 512.0 * 2**20,
        "tables_cached": 0.0,
        "solution_cached": 0.0,
        **COLD,
    }
    loaded = {
        "setup_time": 0.5,
        "peak_memory": 64.0 * 2**20,
        "tables_cached": 1.0,
        "solution_cached": 1.0,
        **COLD,
    }
    info = {"gpi": {"setup": built}, "gpi-lookahead": {"setup": loaded}}
    summary = summary_table({"gpi": summary_row(), "gpi-lookahead": summary_row()})
    text = write(tmp_path, summary, controller_info=info)
    first = table_row(text, "`gpi`", "cold build [s]")
    second = table_row(text, "`gpi-lookahead`", "cold build [s]")
    assert first["this run"] == "built now" and second["this run"] == "loaded from cache"
    for column in ("cold build [s]", "cold solve [s]", "cold setup [s]", "cold peak memory [MB]"):
        assert first[column] == second[column] != report.NOT_MEASURED, column
    assert second["cold peak memory [MB]"] == "512.0"
    assert second["setup this run [s]"] == "0.500"


def test_cold_setup_keys_missing_are_dashes_and_plain_controllers_get_no_row(
    tmp_path: Path,
) -> None:
    info = {
        "gpi": {"setup": {"cold_build_time": 2.0, "tables_cached": 1.0}},
        "nlp-ipopt": {"setup": {"setup_time": 0.2}},
    }
    summary = summary_table({"gpi": summary_row(), "nlp-ipopt": summary_row()})
    text = write(tmp_path, summary, controller_info=info)
    row = table_row(text, "`gpi`", "cold build [s]")
    assert row["this run"] == "tables loaded, solved now"
    assert row["cold setup [s]"] == row["cold peak memory [MB]"] == report.NOT_MEASURED
    with pytest.raises(AssertionError):
        table_row(text, "`nlp-ipopt`", "cold build [s]")
    only_flag = {"gpi": {"setup": {"cold_setup_time": 3.0, "loaded_from_cache": 1.0}}}
    text = write(tmp_path, summary_table({"gpi": summary_row()}), controller_info=only_flag)
    assert table_row(text, "`gpi`", "cold build [s]")["this run"] == "loaded from cache"


# -- citations and sections ----------------------------------------------------------------
def test_report_cites_docs_problem_never_shared(tmp_path: Path) -> None:
    text = write(
        tmp_path,
        summary_table({"baseline-p": summary_row()}),
        reproduction=report.COURSE_REFERENCE,
        noise_mode="crn",
    )
    assert "docs/problem.md" in text
    assert "PROBLEM.md" not in text and "shared/" not in text
    assert "(reproduced)" in text


def test_report_sections_in_order_and_figures_linked_relative(tmp_path: Path) -> None:
    figure = tmp_path / "figures" / "error.png"
    figure.parent.mkdir()
    figure.write_bytes(b"png")
    figure.with_suffix(".pdf").write_bytes(b"pdf")
    summary = summary_table({"baseline-p": summary_row()})
    text = write(tmp_path, summary, figures={"Error": figure})
    headings = [line for line in text.splitlines() if line.startswith("## ")]
    assert headings == [
        "## Settings",
        "## Accuracy and safety",
        "## Compute",
        "## Reliability",
        "## Figures",
    ]
    assert "![Error](figures/error.png)" in text
    assert "([PDF](figures/error.pdf))" in text


def test_failed_runs_are_listed_with_their_message(tmp_path: Path) -> None:
    summary = summary_table({"rti-osqp": summary_row(failed_runs=1)})
    runs = pd.DataFrame(
        {"controller": ["rti-osqp"], "seed": [3], "status": ["failed"], "error": ["a|b"]}
    )
    path = report.write_report(
        tmp_path / "r.md",
        title="t",
        summary=summary,
        runs=runs,
        config_lines=[],
        controller_info={},
        figures={},
        problem=Problem(),
        env=ENV,
        made_by=MADE_BY,
    )
    text = path.read_text(encoding="utf-8")
    assert "### Failed runs" in text and "| `rti-osqp` | 3 | a/b |" in text
