"""The scaling study: the quick profile's folder, the exponent fit, the placed
obstacles, resume and the bad-input exits."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import mpc_zoo.controllers as controllers
from mpc_zoo.model import obstacle_distances, reference
from mpc_zoo.scenarios import load_scenario
from mpc_zoo.validation import MAX_HORIZON
from studies import scaling
from studies.runner import RunStore, check_schema, run_schema
from studies.scaling.plan import (
    MAX_OBSTACLES,
    OBSTACLE_OFFSET,
    OBSTACLE_RADIUS,
    QUICK_CONTROLLERS,
    START_CLEARANCE,
    TAG_SCHEMA,
)
from studies.scaling.report import family_sentences, write_outputs


def _synthetic_runs(times: dict[str, float]) -> pd.DataFrame:
    """A run table of one controller on both axes, three seeds a cell, every run's
    median step time ``times[axis](x)`` exactly."""
    rows = []
    for seed in range(3):
        for horizon in (5, 10, 20, 40):
            rows.append(("horizon", horizon, 2, times["horizon"] * horizon**1.5, seed))
        for count in (0, 2, 6, 12):
            rows.append(("obstacles", 15, count, times["obstacles"] * (1 + count), seed))
    frame = pd.DataFrame(
        rows, columns=["axis", "horizon", "n_obstacles", "step_time_median", "seed"]
    )
    return frame.assign(
        controller="rti-osqp",
        status="ok",
        solve_time_median=frame["step_time_median"] / 2,
    )


def test_the_fit_recovers_a_known_exponent_exactly() -> None:
    horizons = np.array([5, 10, 15, 20, 30, 45, 60], dtype=float)
    fit = scaling.fit_power(np.repeat(horizons, 3), np.repeat(2e-4 * horizons**1.5, 3))
    assert fit.points == 21
    assert fit.b == pytest.approx(1.5, abs=1e-12)
    assert fit.a == pytest.approx(2e-4, rel=1e-12)
    assert fit.b_se == pytest.approx(0.0, abs=1e-12)


def test_the_standard_error_is_the_least_squares_one() -> None:
    rng = np.random.default_rng(3)
    x = np.repeat([5.0, 10.0, 20.0, 40.0], 3)
    y = 1e-3 * x**0.9 * np.exp(rng.normal(0.0, 0.1, x.size))
    fit = scaling.fit_power(x, y)
    coef, cov = np.polyfit(np.log(x), np.log(y), 1, cov=True)
    assert fit.b == pytest.approx(coef[0]) and fit.b_se == pytest.approx(math.sqrt(cov[0, 0]))
    # too few points: no exponent, or no standard error
    assert math.isnan(scaling.fit_power([5.0, 5.0], [1.0, 2.0]).b)
    two = scaling.fit_power([5.0, 10.0], [1.0, 2.0])
    assert two.b == pytest.approx(1.0) and math.isnan(two.b_se)


def test_the_exponent_table_and_its_sentences_come_from_the_run_table() -> None:
    runs = _synthetic_runs({"horizon": 2e-4, "obstacles": 1e-3})
    fits = scaling.fit_table(runs).set_index("axis")
    assert fits.loc["horizon", "b"] == pytest.approx(1.5)
    assert fits.loc["horizon", "solve_b"] == pytest.approx(1.5)
    assert fits.loc["horizon", "points"] == 12 and fits.loc["horizon", "cells"] == 4
    assert fits.loc["obstacles", "b"] == pytest.approx(1.0)  # against 1 + n
    assert fits.loc["obstacles", "fitted_against"] == "1 + n_obstacles"
    [horizon] = family_sentences(fits.reset_index(), "horizon")
    assert horizon == "- **sqp**: `rti-osqp` grows faster than linearly in T (b = 1.50 ± 0.00)."
    [obstacles] = family_sentences(fits.reset_index(), "obstacles")
    assert "grows about linearly in 1 + n (b = 1.00 ± 0.00)" in obstacles
    assert scaling.growth_words(0.79, 0.1, "T").startswith("grows slower than linearly")
    assert scaling.growth_words(0.8, math.nan, "T") == "grows about linearly in T (b = 0.80)"
    assert "too few" in scaling.growth_words(math.nan, math.nan, "T")


def test_obstacles_are_placed_along_the_reference_and_clear_of_the_start() -> None:
    problem = load_scenario("course").problem
    assert scaling.placed_obstacles(problem, 0) == ()
    for count in (2, 6, 12):
        placed = scaling.placed_obstacles(problem, count)
        assert placed == scaling.placed_obstacles(problem, count)  # deterministic
        assert len(placed) == count and all(o.radius == OBSTACLE_RADIUS for o in placed)
        loop = reference(problem, np.arange(problem.reference_period or 1))[:, :2]
        for obstacle in placed:
            nearest = np.min(np.linalg.norm(loop - np.array(obstacle.center), axis=1))
            assert nearest <= OBSTACLE_OFFSET + 1e-9
        moved = dataclasses.replace(problem, obstacles=placed)
        clearance = obstacle_distances(moved, moved.x0_array)
        assert np.min(clearance) >= START_CLEARANCE


@pytest.fixture
def quick_names() -> list[str]:
    installed = set(controllers.available(include_benchmark=True))
    names = [n for n in QUICK_CONTROLLERS if n in installed]
    if not names:
        pytest.skip("none of the quick profile's controllers is installed here")
    return names


def test_the_quick_profile_writes_its_tables_figures_and_report_and_resumes(
    tmp_path: Path, quick_names: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["--quick", "--jobs", "1", "--out", str(tmp_path)]
    assert scaling.main(argv) == 0
    folder = tmp_path / "scaling-course-quick"
    assert not (tmp_path / "scaling-course-quick.partial").exists()  # published
    for name in ("runs.csv", "scaling.csv", "exponents.csv", "report.md", "manifest.json"):
        assert (folder / name).is_file(), name
    for stem in ("scaling-horizon", "scaling-obstacles"):
        for suffix in ("png", "pdf"):
            assert (folder / f"{stem}.{suffix}").stat().st_size > 1000
    for table in ("cells", "exponents"):
        assert (folder / "tables" / f"{table}.tex").is_file()
    store = RunStore(folder, tags=TAG_SCHEMA, write_steps=False)
    runs = store.load_runs()
    check_schema(runs, run_schema(TAG_SCHEMA))
    assert len(runs) == len(quick_names) * (3 + 2)  # horizons 5, 10, 15; obstacles 0, 2
    assert (runs["status"] == "ok").all() and (runs["n_steps"] == 20).all()
    horizon_axis = runs[runs["axis"] == "horizon"]
    assert sorted(set(horizon_axis["horizon"])) == [5, 10, 15]
    assert set(horizon_axis["n_obstacles"]) == {2}  # the course's own
    obstacle_axis = runs[runs["axis"] == "obstacles"]
    assert sorted(set(obstacle_axis["n_obstacles"])) == [0, 2]
    assert set(obstacle_axis["horizon"]) == {15}
    cells = pd.read_csv(folder / "scaling.csv")
    assert len(cells) == len(runs)  # one seed: a run a cell
    assert (cells["step_time_p95"] >= cells["step_time_median"]).all()
    # the report's exponents are those of the exponent table, written from the runs
    fits = pd.read_csv(folder / "exponents.csv")
    report = (folder / "report.md").read_text(encoding="utf-8")
    for row in fits[fits["axis"] == "horizon"].itertuples():
        assert f"`{row.controller}` " + scaling.growth_words(row.b, row.b_se, "T") in report
    assert "![step time against horizon](scaling-horizon.png)" in report

    # a failed run is a row: left out of the fits, named in the report
    study = scaling.ScalingStudy()
    plan = study.plan(study.parser().parse_args(argv))
    damaged = runs.copy()
    damaged.loc[0, ["status", "error"]] = ["failed", "RuntimeError: boom"]
    again = tmp_path / "again"
    again.mkdir()
    written = write_outputs(plan, damaged, again, ["python", "-m", "studies.scaling"], 1.0)
    assert {"cells", "exponents", "report", "figure-horizon"} <= set(written)
    text = written["report"].read_text(encoding="utf-8")
    assert f"1 of {len(runs)} runs failed (left out of the fits)" in text
    assert "RuntimeError: boom" in text
    refit = pd.read_csv(written["exponents"]).set_index(["controller", "axis"])
    first = (damaged.loc[0, "controller"], damaged.loc[0, "axis"])
    assert (
        refit.loc[first, "points"]
        == fits.set_index(["controller", "axis"]).loc[first, "points"] - 1
    )

    stored = (folder / "runs.csv").read_bytes()
    capsys.readouterr()
    assert scaling.main([*argv, "--resume"]) == 0  # nothing missing: nothing rerun
    assert f"{len(runs)} runs (0 new, 0 failed)" in capsys.readouterr().out
    assert (folder / "runs.csv").read_bytes() == stored
    with pytest.raises(SystemExit) as refused:  # another study under the same name
        scaling.main([*argv, "--horizons", "5,15"])
    assert refused.value.code == 2
    assert "holds a different study" in capsys.readouterr().err
    assert (folder / "runs.csv").read_bytes() == stored


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--controllers", "nope"], "unknown controller(s): nope"),
        (["--controllers", "baseline-p"], "horizon"),
        (["--horizons", "0,5"], "--horizons: 0 is out of range"),
        (["--horizons", str(MAX_HORIZON + 1)], f"--horizons: {MAX_HORIZON + 1} is out of range"),
        (["--horizons", "5,x"], "not a whole number"),
        (["--horizons", "5,5"], "repeated"),
        (["--obstacles", "-1"], "--obstacles: -1 is out of range"),
        (["--obstacles", str(MAX_OBSTACLES + 1)], "--obstacles: "),
        (["--obstacle-horizon", "0"], "--obstacle-horizon: 0 is out of range"),
        (["--seeds", "2-1"], "--seeds"),
        (["--retry-failed"], "--retry-failed"),
    ],
)
def test_bad_input_is_one_line_and_exit_2_with_nothing_run(
    argv: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as refused:
        scaling.main([*argv, "--quick", "--jobs", "1", "--out", str(out)])
    assert refused.value.code == 2
    [line] = capsys.readouterr().err.strip().splitlines()
    assert message in line
    assert not out.exists()


def test_the_report_says_why_a_step_grows_otherwise_than_its_structure_predicts() -> None:
    from studies.scaling.report import expectation_sentences

    def fits(name: str, b: float, solve_b: float) -> pd.DataFrame:
        return pd.DataFrame(
            [
                {
                    "controller": name,
                    "axis": "horizon",
                    "b": b,
                    "b_se": 0.01,
                    "solve_b": solve_b,
                    "solve_b_se": 0.01,
                }
            ]
        )

    [riccati] = expectation_sentences(fits("rti-hpipm", 0.74, 1.03))
    assert "should grow about linearly in T" in riccati
    assert "the solver grows as expected, and the step more slowly" in riccati
    [fatrop] = expectation_sentences(fits("nlp-fatrop", 0.9, 0.95))
    assert fatrop.endswith(": as expected.")
    [condensed] = expectation_sentences(fits("rti-condensed-daqp", 1.0, 1.0))
    assert "should grow faster than linearly" in condensed
    assert "not as expected, in the step nor in the solver call" in condensed
    assert expectation_sentences(fits("rti-osqp", 1.0, 1.0)) == []
