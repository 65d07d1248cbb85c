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


def test_tracking_runs_on_a_scenario_file(tmp_path, capsys):
    from studies.tracking import main

    path = tmp_path / "triangle.toml"
    path.write_text(
        'name = "user-triangle"\n'
        "[problem]\nn_steps = 12\n"
        "obstacles = [ { center = [0.0, 0.0], radius = 0.3 } ]\n"
        '[problem.reference]\nkind = "waypoints"\n'
        "points = [[-2.0, -1.0], [2.0, -1.0], [0.0, 2.0]]\nspeed = 0.4\nclosed = true\n"
    )
    table = evaluate(["baseline-p"], [0], scenario=str(path))
    assert list(table["scenario"]) == ["user-triangle"] and list(table["n_steps"]) == [12]
    assert main(["baseline-p", "--seeds", "0", "--scenario", str(path)]) == 0
    with pytest.raises(SystemExit) as exit_info:
        main(["baseline-p", "--scenario", str(tmp_path / "missing.toml")])
    assert exit_info.value.code == 2
    assert "missing.toml" in capsys.readouterr().err
