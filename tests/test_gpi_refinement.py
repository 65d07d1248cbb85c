"""``python -m studies.gpi_refinement``: the grids, the paired comparison and a smoke run."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from studies.cli import UsageError
from studies.gpi_refinement import GridSize, main, parse_sizes, refinement_table
from studies.gpi_refinement.builds import BUILD_COLUMNS


def test_sizes_are_parsed_sorted_and_checked() -> None:
    sizes = parse_sizes(["31x31x14,21x21x10", "7x7x6"])
    assert [s.label for s in sizes] == ["7x7x6", "21x21x10", "31x31x14"]
    assert GridSize(21, 21, 10).n_states(100) == 441_000
    for bad, words in (
        ("21x21", "NXxNYxNTHETA"),
        ("1x21x10", "2 to"),
        ("21x21x10,21x21x10", "repeated"),
    ):
        with pytest.raises(UsageError, match=words):
            parse_sizes([bad])


def _runs(method: str, grid: str, errors: list[float], costs: list[float]) -> pd.DataFrame:
    n = len(errors)
    return pd.DataFrame(
        {
            "controller": ["nlp-ipopt" if method == "cec" else "gpi"] * n,
            "method": [method] * n,
            "grid": [grid] * n,
            "n_states": [0 if method == "cec" else 1000] * n,
            "seed": list(range(n)),
            "status": ["ok"] * n,
            "aligned_error_trans": errors,
            "shared_discounted_cost": costs,
            "shared_discounted_cost_avg": costs,
            "discounted_cost": costs,
            "collision_steps": [0] * n,
            "step_time_median": [1e-3] * n,
        }
    )


def test_each_row_is_paired_with_the_reference_on_the_same_seeds() -> None:
    reference = _runs("cec", "-", [10.0, 11.0, 12.0], [5.0, 6.0, 7.0])
    gpi = _runs("grid", "5x5x4", [11.0, 11.5, 14.0], [5.5, 6.0, 8.0])
    builds = pd.DataFrame(
        [
            {
                "method": "grid",
                "grid": "5x5x4",
                "status": "ok",
                "build_s": 1.0,
                "solve_s": 2.0,
                "peak_memory_gib": 0.1,
                "iterations": 3,
                "from_cache": False,
            }
        ]
    )
    table = refinement_table(pd.concat([reference, gpi]), builds).set_index("method")
    differences = np.array([1.0, 0.5, 2.0])
    assert table.loc["grid", "aligned_error_trans_vs_cec"] == pytest.approx(differences.mean())
    assert table.loc["grid", "aligned_error_trans_vs_cec_se"] == pytest.approx(
        differences.std(ddof=1) / math.sqrt(3)
    )
    assert table.loc["grid", "error_ratio_to_cec"] == pytest.approx(12.1666666 / 11.0)
    assert (
        table.loc["grid", "build_s"] == 1.0 and table.loc["cec", "aligned_error_trans_vs_cec"] == 0
    )


def test_a_smoke_run_writes_every_file(tmp_path: Path) -> None:
    code = main(
        [
            "--quick",
            "--sizes",
            "7x7x6",
            "--steps",
            "8",
            "--seeds",
            "0-1",
            "--out",
            str(tmp_path),
            "--jobs",
            "1",
            "--no-plots",
        ]
    )
    assert code == 0
    folder = tmp_path / "gpi_refinement-course-quick"
    builds = pd.read_csv(folder / "builds.csv")
    assert list(builds.columns) == list(BUILD_COLUMNS) and (builds["status"] == "ok").all()
    table = pd.read_csv(folder / "refinement.csv")
    assert set(table["method"]) == {"grid", "grid-lookahead", "continuous", "cec"}
    assert (table["runs"] == 2).all()
    assert np.isfinite(table["shared_discounted_cost_vs_cec"]).all()
    report = (folder / "report.md").read_text()
    assert "The lowest shared cost of a GPI row" in report
    assert (folder / "tables" / "refinement.csv").exists()


def test_a_non_periodic_scenario_is_one_line_and_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["--quick", "--scenario", "ref-samples-spiral", "--out", str(tmp_path)])
    assert exit_info.value.code == 2
    assert "never repeats" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())
