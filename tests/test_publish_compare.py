"""``studies.publish.compare``: two publications differ only in their timing columns."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest

from studies.publish.compare import compare_roots, is_timing, main


def _runs(seeds: list[int], error: float = 1.0, wall: float = 0.5) -> pd.DataFrame:
    return pd.DataFrame(
        {
            "controller": ["rti-osqp"] * len(seeds),
            "scenario": ["course"] * len(seeds),
            "seed": seeds,
            "noise_mode": ["crn"] * len(seeds),
            "noise_scale": [1.0] * len(seeds),
            "aligned_error_trans": [error + s for s in seeds],
            "collision_steps": [0] * len(seeds),
            "wall_time": [wall] * len(seeds),
            "step_time_median": [wall / 100] * len(seeds),
            "cold": [s == 0 for s in seeds],
        }
    )


def _write(root: Path, frame: pd.DataFrame) -> Path:
    (root / "suite").mkdir(parents=True)
    frame.to_csv(root / "suite" / "runs.csv", index=False)
    return root


def test_timing_columns_are_recognised() -> None:
    assert is_timing("wall_time") and is_timing("step_time_p95") and is_timing("peak_memory_mb")
    assert is_timing("cold") and is_timing("setup [s]") and is_timing("step median [ms]")
    assert is_timing("step median, project / peer") and is_timing("breakdown_rest_median")
    assert not is_timing("n_steps") and not is_timing("first_exception")
    assert not is_timing("error_ratio") and is_timing("step_median_ratio")
    assert not is_timing("aligned_error_trans") and not is_timing("collision_steps")


def test_a_rerun_that_moves_only_timing_is_the_same(tmp_path: Path) -> None:
    a = _write(tmp_path / "a", _runs([0, 1, 2]))
    b = _write(tmp_path / "b", _runs([2, 0, 1], wall=0.9))  # other order, other clocks
    differences, n = compare_roots(a, b)
    assert n == 1 and differences == []
    assert main([str(a), str(b)]) == 0


def test_a_moved_metric_is_named_with_its_row(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    a = _write(tmp_path / "a", _runs([0, 1, 2]))
    b = _write(tmp_path / "b", _runs([0, 1, 2], error=1.0 + 1e-12))
    assert main([str(a), str(b)]) == 1
    out = capsys.readouterr().out
    assert "aligned_error_trans" in out and "suite/runs.csv" in out and "3 differences" in out


def test_a_subset_rerun_is_compared_on_its_rows(tmp_path: Path) -> None:
    a = _write(tmp_path / "a", _runs([0, 1, 2, 3]))
    b = _write(tmp_path / "b", _runs([1, 3]))
    assert compare_roots(a, b, subset=True)[0] == []
    (difference,) = compare_roots(a, b)[0]
    assert difference.what.startswith("2 rows only in A")


def test_bad_input_is_one_line_and_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main([str(tmp_path / "nowhere"), str(tmp_path)]) == 2
    (tmp_path / "x").mkdir()
    assert main([str(tmp_path / "x"), str(tmp_path / "x")]) == 2
    assert "no CSV table" in capsys.readouterr().err


def test_only_restricts_the_comparison_to_the_named_tables(tmp_path: Path) -> None:
    a = _write(tmp_path / "a", _runs([0, 1, 2]))
    b = _write(tmp_path / "b", _runs([1]))
    pd.DataFrame({"controller": ["rti-osqp"], "aligned_error_mean": [1.0]}).to_csv(
        a / "suite" / "summary.csv", index=False
    )
    pd.DataFrame({"controller": ["rti-osqp"], "aligned_error_mean": [2.0]}).to_csv(
        b / "suite" / "summary.csv", index=False
    )
    assert compare_roots(a, b, subset=True)[1] == 2  # the summary differs: other seeds
    assert compare_roots(a, b, subset=True, only=["runs.csv"]) == ([], 1)
