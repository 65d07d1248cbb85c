"""The shared discounted cost (the objective the default controllers minimise): the
metric against a direct loop, its edges (gamma = 1, a one-step episode), the runner's
row, the summary, the reports, and tables made before the columns existed."""

from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import mpc_zoo.controllers as controllers
from mpc_zoo.metrics import (
    FULL_HORIZON_WEIGHT,
    METRICS,
    discounted_tail_sums,
    full_horizon_steps,
    shared_weights,
    start_averaged_cost,
)
from mpc_zoo.model import Problem, error_state, wrap_angle
from mpc_zoo.presets import COST_WEIGHTS, DEFAULT_PRESET
from mpc_zoo.simulate import simulate
from studies.report import results_page as page
from studies.report.tables import NOT_MEASURED, accuracy_report_table, format_spread
from studies.runner import RunStore, StudyConfig, run_study, study_tasks, summarise
from studies.runner.reuse import carried_runs, check_carried
from studies.runner.schema import RUN_SCHEMA, SHARED_COST_COLUMNS
from studies.runner.tasks import run_one

ROOT = Path(__file__).resolve().parents[1]
SHARED = "shared_discounted_cost"
AVERAGE = "shared_discounted_cost_avg"


def _loop_tails(costs: np.ndarray, gamma: float) -> np.ndarray:
    """sum_{t >= s} gamma^(t-s) c_t for every s, summed term by term."""
    n = len(costs)
    return np.array([sum(gamma ** (t - s) * costs[t] for t in range(s, n)) for s in range(n)])


def _loop_shared_costs(problem: Problem, states: np.ndarray, controls: np.ndarray) -> np.ndarray:
    """The stage costs under the default preset's weights, written out by hand."""
    weights = COST_WEIGHTS[DEFAULT_PRESET]
    Q = np.array(weights.Q if weights.Q is not None else problem.Q)
    R = np.array(weights.R if weights.R is not None else problem.R)
    q = weights.q if weights.q is not None else problem.q
    costs = []
    for t, (x, u) in enumerate(zip(states, controls, strict=True)):
        e = error_state(problem, t, x)  # e_t = (p - r_t, wrapped heading error)
        p = e[:2]
        heading = float(wrap_angle(e[2]))
        costs.append(p @ Q @ p + q * (1.0 - math.cos(heading)) ** 2 + u @ R @ u)
    return np.array(costs)


# -- the metric ----------------------------------------------------------------------------
def test_tail_sums_match_a_direct_loop_on_random_costs() -> None:
    rng = np.random.default_rng(7)
    costs = rng.exponential(2.0, size=137)
    for gamma in (0.95, 0.5, 1.0):
        np.testing.assert_allclose(
            discounted_tail_sums(costs, gamma), _loop_tails(costs, gamma), rtol=1e-12
        )
    horizon = full_horizon_steps(0.95)
    assert horizon == 90 and 0.95**90 <= 1 - FULL_HORIZON_WEIGHT < 0.95**89
    expected = _loop_tails(costs, 0.95)[: 137 - 90 + 1].mean()
    assert start_averaged_cost(costs, 0.95) == pytest.approx(expected, rel=1e-12)


def test_a_random_episode_against_a_direct_loop() -> None:
    rollout = simulate(controllers.make("baseline-p"), seed=3, n_steps=120)
    problem = rollout.problem
    n = rollout.n_steps
    costs = _loop_shared_costs(problem, rollout.states[:n], rollout.controls)
    tails = _loop_tails(costs, problem.gamma)  # the preset leaves gamma to the problem
    metrics = rollout.metrics()
    assert metrics[SHARED] == pytest.approx(sum(0.95**t * c for t, c in enumerate(costs)))
    assert metrics[SHARED] == pytest.approx(tails[0], rel=1e-10)
    assert metrics[AVERAGE] == pytest.approx(tails[: n - 90 + 1].mean(), rel=1e-10)
    # the problem's own weights give another figure: the seed cost, kept as it was
    assert metrics["discounted_cost"] != pytest.approx(metrics[SHARED])


def test_the_shared_weights_are_the_default_presets_with_the_problems_for_the_rest() -> None:
    problem = Problem(gamma=0.9, q=2.0)
    shared = shared_weights(problem)
    tuned = COST_WEIGHTS[DEFAULT_PRESET]
    assert shared.Q == tuned.Q and shared.R == tuned.R and shared.q == tuned.q
    assert tuned.gamma is None and shared.gamma == 0.9  # gamma: the problem's
    assert shared.reference == problem.reference and shared.dt == problem.dt


def test_gamma_one_is_a_plain_sum_and_has_no_start_average() -> None:
    costs = np.array([1.0, 2.0, 3.0])
    np.testing.assert_allclose(discounted_tail_sums(costs, 1.0), [6.0, 5.0, 3.0])
    assert full_horizon_steps(1.0) is None
    assert math.isnan(start_averaged_cost(costs, 1.0))
    metrics = simulate(controllers.make("baseline-p", problem=Problem(gamma=1.0)), n_steps=5)
    m = metrics.metrics()
    assert np.isfinite(m[SHARED]) and math.isnan(m[AVERAGE])
    for bad in (0.0, -0.5, 1.5, float("nan")):
        with pytest.raises(ValueError, match="gamma"):
            discounted_tail_sums(costs, bad)
        with pytest.raises(ValueError, match="gamma"):
            full_horizon_steps(bad)
    with pytest.raises(ValueError, match="one-dimensional"):
        discounted_tail_sums(np.ones((2, 2)), 0.9)


def test_a_one_step_episode() -> None:
    rollout = simulate(controllers.make("baseline-p"), seed=0, n_steps=1)
    metrics = rollout.metrics()
    [cost] = _loop_shared_costs(rollout.problem, rollout.states[:1], rollout.controls)
    assert metrics[SHARED] == pytest.approx(cost)
    assert math.isnan(metrics[AVERAGE])  # no start with 90 steps ahead
    # with a discount so strong that one step is a full horizon, every start counts
    assert full_horizon_steps(0.001) == 1
    assert start_averaged_cost(np.array([4.0]), 0.001) == pytest.approx(4.0)
    assert discounted_tail_sums(np.array([]), 0.9).size == 0


def test_the_columns_are_declared_and_say_what_they_are() -> None:
    for name in (SHARED, AVERAGE):
        assert METRICS[name].dtype == "float64" and RUN_SCHEMA[name] == "float64"
    assert "Q = 10 I, R = 0.05 I, q = 5" in METRICS[SHARED].description
    assert "no default controller" in METRICS["discounted_cost"].description
    assert "n - 90" in METRICS[AVERAGE].description and "gamma = 1" in METRICS[AVERAGE].description


# -- the runner, the summary and the reports -------------------------------------------------
def test_the_runners_row_holds_both_columns() -> None:
    task = study_tasks(StudyConfig(controllers=("baseline-p",), seeds=(0,), n_steps=100))[0]
    outcome = run_one(task)
    direct = simulate(controllers.make("baseline-p"), seed=0, n_steps=100).metrics()
    for name in SHARED_COST_COLUMNS:
        assert np.isfinite(outcome.row[name]), name
        assert outcome.row[name] == pytest.approx(direct[name], rel=1e-12), name


def _runs(seeds: list[int], n_steps: int = 100) -> pd.DataFrame:
    rows = []
    for seed in seeds:
        rollout = simulate(controllers.make("baseline-p"), seed=seed, n_steps=n_steps)
        rows.append(
            {
                "controller": "baseline-p",
                "seed": seed,
                "status": "ok",
                "n_steps": n_steps,
                "wall_time": 0.1,
                **rollout.metrics(),
            }
        )
    return pd.DataFrame(rows)


def test_the_summary_aggregates_them_and_the_report_shows_them() -> None:
    runs = _runs([0, 1, 2])
    row = summarise(runs).loc["baseline-p"]
    for name in SHARED_COST_COLUMNS:
        assert row[f"{name}_mean"] == pytest.approx(runs[name].mean()), name
        assert row[f"{name}_std"] == pytest.approx(runs[name].std(ddof=1)), name
    table = accuracy_report_table(summarise(runs))
    cells = dict(zip(table.header, table.rows[0], strict=True))
    for header, name in (
        ("shared disc. cost", SHARED),
        ("shared disc. cost, start avg", AVERAGE),
        ("disc. cost, problem weights", "discounted_cost"),
    ):
        assert cells[header] == format_spread(runs[name].mean(), runs[name].std()), header
    assert NOT_MEASURED not in cells["shared disc. cost, start avg"]


def test_a_mean_over_some_of_the_seeds_only_is_not_given() -> None:
    runs = _runs([0, 1])
    runs.loc[1, SHARED] = np.nan  # a row carried over from a table without the column
    row = summarise(runs).loc["baseline-p"]
    assert math.isnan(row[f"{SHARED}_mean"]) and math.isnan(row[f"{SHARED}_std"])
    assert np.isfinite(row[f"{AVERAGE}_mean"])
    short = summarise(_runs([0, 1], n_steps=20)).loc["baseline-p"]  # too short to average
    assert np.isfinite(short[f"{SHARED}_mean"]) and math.isnan(short[f"{AVERAGE}_mean"])


def test_a_table_made_before_the_columns_still_summarises_and_renders(tmp_path: Path) -> None:
    old = _runs([0, 1]).drop(columns=list(SHARED_COST_COLUMNS))
    summary = summarise(old)
    assert summary[[f"{c}_mean" for c in SHARED_COST_COLUMNS]].isna().all().all()
    assert summary.loc["baseline-p", "aligned_error_trans_mean"] == pytest.approx(
        old["aligned_error_trans"].mean()
    )
    table = accuracy_report_table(summary)
    cells = dict(zip(table.header, table.rows[0], strict=True))
    assert cells["shared disc. cost"] == cells["shared disc. cost, start avg"] == NOT_MEASURED
    # a summary file of that age (no such columns at all) renders too
    legacy = summary.drop(columns=[c for c in summary.columns if c.startswith("shared_")])
    table = accuracy_report_table(legacy)
    assert dict(zip(table.header, table.rows[0], strict=True))["shared disc. cost"] == NOT_MEASURED


def test_a_run_table_made_before_the_columns_loads_and_summarises(tmp_path: Path) -> None:
    """The committed shootout's run table without the shared-cost columns, as every table
    made before them is: it loads with NaN there and summarises as before."""
    committed = RunStore(ROOT / "results" / "shootout-course", write_steps=False).load_runs()
    older = committed.drop(columns=[c for c in SHARED_COST_COLUMNS if c in committed])
    older.to_csv(tmp_path / "runs.csv", index=False)
    runs = RunStore(tmp_path, write_steps=False).load_runs()
    assert len(runs) == len(committed) and (runs["status"] == "ok").any()
    assert runs[list(SHARED_COST_COLUMNS)].isna().all().all()
    summary = summarise(runs)
    pd.testing.assert_series_equal(
        summary["aligned_error_trans_mean"], summarise(committed)["aligned_error_trans_mean"]
    )
    assert summary[f"{SHARED}_mean"].isna().all()


def test_the_headline_shows_the_shared_cost_only_where_the_file_has_it(tmp_path: Path) -> None:
    folder = tmp_path / "results" / page.SHOOTOUT.name
    folder.mkdir(parents=True)
    frame = pd.DataFrame(
        {
            "controller": ["nlp-ipopt"],
            "runs": [10],
            "aligned_error_trans_mean": [22.4],
            "aligned_error_trans_std": [0.71],
        }
    )
    frame.to_csv(folder / page.SHOOTOUT.table, index=False)
    before = page.render_headline(tmp_path / "results")
    assert "shared" not in before and page.HEADLINE_NOTE in before
    frame.assign(
        shared_discounted_cost_mean=[151.25],
        shared_discounted_cost_std=[3.5],
        shared_discounted_cost_avg_mean=[float("nan")],
    ).to_csv(folder / page.SHOOTOUT.table, index=False)
    after = page.render_headline(tmp_path / "results")
    assert "| aligned error | shared disc. cost | shared disc. cost, start avg |" in after
    assert f"| `nlp-ipopt` | 10 | 22.40 ± 0.71 | 151.25 ± 3.50 | {NOT_MEASURED} |" in after
    assert page.SHARED_COST_NOTE in after


# -- carrying runs over (--reuse) ------------------------------------------------------------
def test_runs_from_a_table_without_the_columns_are_run_again(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    config = StudyConfig(controllers=("baseline-p",), seeds=(0, 1), n_steps=20)
    store = RunStore(tmp_path / "part", write_steps=False)
    run_study(config, store=store)
    tasks = study_tasks(config)
    assert len(carried_runs([store.directory], tasks)) == 2
    table = pd.read_csv(store.runs_path)
    # one row of a resumed table whose first runs predate the columns
    table.loc[table["seed"] == 1, SHARED] = np.nan
    table.to_csv(store.runs_path, index=False)
    with caplog.at_level(logging.WARNING, logger="studies.runner"):
        carried = carried_runs([store.directory], tasks)
    assert list(carried["seed"]) == [0]
    assert any("1 run(s) predate" in r.getMessage() for r in caplog.records)
    assert check_carried(carried, tasks) == 1  # the rerun reproduces the new columns too
    # a whole table from before the columns: nothing is carried, every run is made again
    table.drop(columns=list(SHARED_COST_COLUMNS)).to_csv(store.runs_path, index=False)
    assert carried_runs([store.directory], tasks).empty
