from __future__ import annotations

import pytest

from studies.cli import parse_seeds, parse_settings
from studies.tracking import evaluate, summarise


def test_tracking_evaluates_on_the_study_runner():
    table = evaluate(["baseline-p"], [10, 11], noise="course")
    assert list(table["seed"]) == [10, 11]
    row = table.set_index("seed").loc[10]
    assert round(row["course_error_trans"], 2) == 144.41
    summary = summarise(table)
    assert summary.loc["baseline-p", "collision_steps"] == table["collision_steps"].sum()


def test_a_bad_setting_is_a_failed_row_not_a_crash():
    table = evaluate(["baseline-p"], [0], settings={"k_v": -1.0})
    assert list(table["status"]) == ["failed"] and "k_v" in table["error"].iloc[0]


def test_parsers():
    assert parse_seeds("0-2,7") == [0, 1, 2, 7]
    assert parse_settings(["horizon=10", "preset=seed"]) == {"horizon": 10, "preset": "seed"}
    with pytest.raises(ValueError, match="key=value"):
        parse_settings(["horizon"])
