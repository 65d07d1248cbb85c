"""studies.safety: the summary's counts and bounds, the command line end to end (on the
fast proportional baseline, which does collide), and its one-line errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import mpc_zoo.controllers as controllers
from mpc_zoo.risk import clopper_pearson_upper
from studies.cli import UsageError
from studies.safety import (
    SAFETY_COLUMNS,
    base_of,
    main,
    parse_variant,
    part_title,
    safety_summary,
    variant_of,
)
from studies.safety.report import summary_report_table


def _runs(controller: str, collision_steps: list[int], errors: list[float]) -> pd.DataFrame:
    n = len(collision_steps)
    return pd.DataFrame(
        {
            "controller": controller,
            "status": "ok",
            "seed": np.arange(n),
            "collision_steps": collision_steps,
            "min_clearance": [
                -0.01 if c else 0.05 + 0.01 * i for i, c in enumerate(collision_steps)
            ],
            "expected_collision_steps": [0.5 * c for c in collision_steps],
            "outside_map_steps": 0,
            "aligned_error_trans": errors,
        }
    )


def test_summary_counts_bounds_and_cost_against_the_base() -> None:
    base = _runs("nlp-fatrop", [0, 2, 0, 0, 1], [22.0, 22.0, 22.0, 22.0, 22.0])
    variant = _runs("nlp-fatrop@risk", [0, 0, 0, 0, 0], [22.44] * 5)
    failed = pd.DataFrame({"controller": ["nlp-fatrop@risk"], "status": ["failed"], "seed": [9]})
    table = safety_summary(pd.concat([base, variant, failed]), n_steps=240, near_miss_m=0.02)
    assert list(table.columns) == ["controller", *SAFETY_COLUMNS]
    rows = table.set_index("controller")
    b, v = rows.loc["nlp-fatrop"], rows.loc["nlp-fatrop@risk"]
    assert (b.episodes, b.collision_steps, b.collision_episodes) == (5, 3, 2)
    assert b.episode_probability == pytest.approx(0.4)
    assert b.episode_upper == pytest.approx(clopper_pearson_upper(2, 5))
    assert b.step_upper == pytest.approx(clopper_pearson_upper(3, 5 * 240))
    assert b.expected_collision_steps_per_1000 == pytest.approx(300.0)
    assert b.min_clearance == pytest.approx(-0.01)
    assert b.near_miss_episodes == 2
    assert np.isnan(b.aligned_error_vs_base_pct)
    assert (v.episodes, v.failed_runs, v.collision_episodes) == (5, 1, 0)
    assert v.episode_upper == pytest.approx(1 - 0.05 ** (1 / 5))
    assert v.aligned_error_vs_base_pct == pytest.approx(2.0)
    assert np.isnan(b.shared_cost_mean)  # runs without the shared cost: left empty


def test_summary_and_report_show_the_shared_cost() -> None:
    runs = _runs("nlp-fatrop", [0, 0, 0], [22.0, 22.0, 22.0])
    runs["shared_discounted_cost"] = [10.0, 12.0, 14.0]
    table = safety_summary(runs, n_steps=240)
    row = table.set_index("controller").loc["nlp-fatrop"]
    assert row.shared_cost_mean == pytest.approx(12.0)
    assert row.shared_cost_std == pytest.approx(2.0)
    report = summary_report_table(table, 0.95)
    assert report.header[-1] == "shared cost"
    assert report.rows[0][-1] == "12.00 ± 2"  # as the aligned error's spread reads


def test_variant_names_and_parsing() -> None:
    variant = parse_variant("risk:margin_rule=risk,collision_risk=0.001")
    assert variant.label == "risk"
    assert dict(variant.settings) == {"margin_rule": "risk", "collision_risk": 0.001}
    assert variant.name_for("rti-osqp") == "rti-osqp@risk"
    assert (base_of("rti-osqp@risk"), variant_of("rti-osqp@risk")) == ("rti-osqp", "risk")
    assert (base_of("rti-osqp"), variant_of("rti-osqp")) == ("rti-osqp", "")
    assert part_title("noise-x2-course-noise") == "noise-x2, course noise"
    for bad in ("risk", "risk:", ":a=1", "risk:margin_rule", "r/s:a=1"):
        with pytest.raises(UsageError, match="--variant"):
            parse_variant(bad)


def test_the_study_end_to_end(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    try:
        code = main(
            [
                "--controllers",
                "baseline-p",
                "--episodes",
                "3",
                "--first-seed",
                "10",
                "--noise",
                "course",
                "crn",
                "--variant",
                "slow:k_v=0.3",
                "--jobs",
                "1",
                "--out",
                str(tmp_path),
            ]
        )
    finally:
        controllers.unregister("baseline-p@slow", missing_ok=True)
    assert code == 0
    folder = tmp_path / "safety"
    for name in ("safety.md", "summary.csv", "clearance.png", "manifest.json"):
        assert (folder / name).is_file(), name
    summary = pd.read_csv(folder / "summary.csv")
    assert set(summary["part"]) == {"course-course-noise", "course-crn-noise"}
    for part, rows in summary.groupby("part"):
        runs = pd.read_csv(folder / part / "runs.csv")
        assert len(runs) == 6 and set(runs["seed"]) == {10, 11, 12}
        for row in rows.itertuples():
            own = runs[runs["controller"] == row.controller]
            assert row.collision_steps == own["collision_steps"].sum()
            assert row.collision_episodes == (own["collision_steps"] > 0).sum()
            assert row.episode_upper == pytest.approx(
                clopper_pearson_upper(row.collision_episodes, 3)
            )
    # the baseline collides on these seeds: the report must say so, with its bound
    base = summary[
        (summary["controller"] == "baseline-p") & (summary["part"] == "course-course-noise")
    ]
    assert int(base["collision_steps"].iloc[0]) > 0
    report = (folder / "safety.md").read_text(encoding="utf-8")
    assert "## course, course noise" in report and "`baseline-p@slow`: `k_v=0.3`" in report
    assert "Clopper-Pearson" in report
    assert "Ran on " in report and "numerics platform `" in report and "osqp " in report
    assert "study folder" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("arguments", "message"),
    [
        (["--episodes", "0"], "--episodes must be >= 1"),
        (["--controllers", "nosuch"], "unknown controller"),
        (["--variant", "risk"], "--variant takes LABEL"),
        (["--confidence", "1.5"], "--confidence must be in (0, 1)"),
        (["--controllers", "baseline-p", "--variant", "bad:nonexistent=1"], "nonexistent"),
        (["--controllers", "baseline-p", "--set", "rti-osqp:horizon=3"], "rti-osqp"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], arguments: list[str], message: str
) -> None:
    try:
        with pytest.raises(SystemExit) as exit_info:
            main([*arguments, "--out", str(tmp_path), "--jobs", "1"])
    finally:
        controllers.unregister("baseline-p@bad", missing_ok=True)
    assert exit_info.value.code == 2
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1 and message in error
    assert not (tmp_path / "safety").exists()


def _baseline_study(out: Path, name: str, episodes: int, *extra: str) -> int:
    return main(
        [
            "--controllers",
            "baseline-p",
            "--episodes",
            str(episodes),
            "--first-seed",
            "20",
            "--noise",
            "course",
            "--no-plots",
            "--jobs",
            "1",
            "--out",
            str(out),
            "--name",
            name,
            *extra,
        ]
    )


def _refused_reuse(out: Path, source: Path, capsys: pytest.CaptureFixture[str]) -> str:
    """The one-line error (exit 2) of a 4-episode study refusing ``--reuse source``."""
    with pytest.raises(SystemExit) as exit_info:
        _baseline_study(out, "refused", 4, "--reuse", str(source))
    assert exit_info.value.code == 2
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1
    return error


def test_reuse_carries_an_earlier_studys_runs_and_checks_they_reproduce(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert _baseline_study(tmp_path, "small", 2) == 0
    small = tmp_path / "small"
    part = "course-course-noise"
    assert _baseline_study(tmp_path, "grown", 4, "--reuse", str(small)) == 0
    grown = pd.read_csv(tmp_path / "grown" / part / "runs.csv")
    before = pd.read_csv(small / part / "runs.csv")
    assert list(grown["seed"]) == [20, 21, 22, 23]
    # the carried rows are the stored ones, timings included (they were not run again)
    carried = grown[grown["seed"] < 22].reset_index(drop=True)
    pd.testing.assert_frame_equal(carried, before, check_dtype=False)
    assert "2 of these runs were carried over" in (tmp_path / "grown" / "safety.md").read_text(
        encoding="utf-8"
    )
    # the same study run afresh gives the same outcomes
    assert _baseline_study(tmp_path, "fresh", 4) == 0
    fresh = pd.read_csv(tmp_path / "fresh" / part / "runs.csv")
    for column in ("collision_steps", "min_clearance", "aligned_error_trans"):
        assert list(fresh[column]) == list(grown[column])
    capsys.readouterr()
    # a stored outcome this code does not reproduce is refused, naming the run
    before.loc[before["seed"] == 20, "min_clearance"] += 0.5
    before.to_csv(small / part / "runs.csv", index=False)
    error = _refused_reuse(tmp_path, small, capsys)
    assert "baseline-p seed 20 does not reproduce" in error and "min_clearance" in error
    assert not list((tmp_path / "refused").rglob("*.csv"))  # nothing run, nothing written
    # runs made under other resolved settings (a preset whose meaning changed) are refused
    # even when the one rerun reproduces
    before.loc[before["seed"] == 20, "min_clearance"] -= 0.5
    before["settings_digest"] = before["settings_digest"].astype(object)
    before.loc[before["seed"] == 21, "settings_digest"] = "0123456789abcdef"
    before.to_csv(small / part / "runs.csv", index=False)
    error = _refused_reuse(tmp_path, small, capsys)
    assert "1 carried run(s) of baseline-p (first: seed 21)" in error
    assert "other resolved settings" in error


def test_reuse_refuses_runs_that_predate_settings_digests(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    def study(name: str, episodes: int, *extra: str) -> int:
        head = ["--controllers", "rti-osqp", "--episodes", str(episodes), "--first-seed", "3"]
        where = ["--noise", "crn", "--no-plots", "--jobs", "1", "--out", str(tmp_path)]
        return main([*head, *where, "--name", name, *extra])

    assert study("old", 1) == 0
    runs = tmp_path / "old" / "course-crn-noise" / "runs.csv"
    table = pd.read_csv(runs)
    assert table["settings_digest"].astype(str).str.fullmatch("[0-9a-f]{16}").all()
    # a table written before the digest existed still reads (the rows carry over to
    # --resume), but its runs cannot be shown to use this code's settings
    table.drop(columns="settings_digest").to_csv(runs, index=False)
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_info:
        study("new", 2, "--reuse", str(tmp_path / "old"))
    assert exit_info.value.code == 2
    error = capsys.readouterr().err.strip()
    assert "other resolved settings" in error and "predates settings digests" in error
    assert study("old", 1, "--resume") == 0
    resumed = pd.read_csv(runs)
    assert len(resumed) == 1 and resumed["settings_digest"].isna().all()


def test_reuse_of_a_missing_folder_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exit_info:
        _baseline_study(tmp_path, "x", 2, "--reuse", str(tmp_path / "nosuch"))
    assert exit_info.value.code == 2
    assert "--reuse" in capsys.readouterr().err and not list(tmp_path.rglob("*.csv"))


def test_reuse_of_a_folder_that_is_not_a_safety_study_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from studies import solver_shootout

    tiny = ["--controllers", "baseline-p", "--seeds", "0", "--steps", "5", "--jobs", "1"]
    assert solver_shootout.main([*tiny, "--no-plots", "--out", str(tmp_path)]) == 0
    shootout = tmp_path / "solver_shootout-course"
    capsys.readouterr()
    error = _refused_reuse(tmp_path, shootout, capsys)
    assert f"--reuse {shootout}: not a safety study; it holds a solver_shootout study" in error
    assert "baseline-p" in error
    # a part folder of a safety study (a run table, no manifest) points to its study
    assert _baseline_study(tmp_path, "small", 1) == 0
    capsys.readouterr()
    error = _refused_reuse(tmp_path, tmp_path / "small" / "course-course-noise", capsys)
    assert (
        "a part of a study" in error and f"give the study's folder, {tmp_path / 'small'}" in error
    )
    empty = tmp_path / "empty"
    empty.mkdir()
    assert "it holds nothing (an empty folder)" in _refused_reuse(tmp_path, empty, capsys)
    # a safety study none of whose parts this one has
    assert _baseline_study(tmp_path, "crn", 1, "--noise", "crn") == 0
    capsys.readouterr()
    error = _refused_reuse(tmp_path, tmp_path / "crn", capsys)
    assert "part(s) course-crn-noise, none of this study's (course-course-noise)" in error
    assert not list((tmp_path / "refused").rglob("*.csv"))  # nothing run, nothing written
    # the right study but none of its runs (other seeds): it runs, and says so in a line
    assert (
        _baseline_study(
            tmp_path, "later", 1, "--first-seed", "90", "--reuse", str(tmp_path / "small")
        )
        == 0
    )
    err = capsys.readouterr().err
    assert "no stored run is a run of this study" in err and "nothing carried" in err
