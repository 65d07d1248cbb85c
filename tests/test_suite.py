"""The scenario suite study: its scoring, its outputs, its skips, and the proof that every
built-in scenario admits a collision-free tracking path."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

import mpc_zoo.controllers as controllers
from mpc_zoo.scenarios import load_scenario, suite_scenarios
from mpc_zoo.simulate import simulate
from studies import suite
from studies.runner import RUN_FAILED, RUN_OK


def _run(
    controller, scenario, seed, error, collisions=0, failed=0, status=RUN_OK, step=1e-3, cost=None
):
    return {
        "controller": controller,
        "scenario": scenario,
        "seed": seed,
        "status": status,
        "error": "" if status == RUN_OK else "ValueError: broken",
        "aligned_error_trans": error if status == RUN_OK else math.nan,
        "collision_steps": collisions,
        "n_failed": failed,
        "step_time_median": step,
        "step_time_p95": 2 * step,
        # the shared cost, here twice the error unless given
        "shared_discounted_cost": (2 * error if cost is None else cost)
        if status == RUN_OK
        else math.nan,
    }


def test_shifted_geometric_mean():
    assert suite.shifted_geometric_mean([1.0, 4.0], 0.0) == pytest.approx(2.0)
    assert suite.shifted_geometric_mean([1.0, 4.0], 1.0) == pytest.approx(math.sqrt(10) - 1)
    assert suite.shifted_geometric_mean([3.0], 10.0) == pytest.approx(3.0)
    assert math.isnan(suite.shifted_geometric_mean([], 1.0))


def test_scoring_ratios_success_failures_and_skips():
    runs = pd.DataFrame(
        [
            _run("a", "s1", 0, 10.0),
            _run("a", "s1", 1, 14.0, collisions=2),  # collided: not a success
            _run("b", "s1", 0, 24.0, step=4e-3),
            _run("b", "s1", 1, 24.0, step=4e-3),
            _run("a", "s2", 0, 30.0, failed=1),  # a failed step: not a success
            _run("b", "s2", 0, 10.0),
            _run("c", "s1", 0, 0.0, status=RUN_FAILED),
            _run("c", "s2", 0, 20.0),
        ]
    )
    skipped = [suite.Skip("c", "s3", "needs a periodic reference")]
    table = suite.per_scenario_table(runs, skipped).set_index(["controller", "scenario"])
    assert table.loc[("a", "s1"), "aligned_error"] == pytest.approx(12.0)
    assert table.loc[("a", "s1"), "success_rate"] == pytest.approx(0.5)
    assert table.loc[("a", "s1"), "error_ratio"] == pytest.approx(1.0)
    assert table.loc[("b", "s1"), "error_ratio"] == pytest.approx(2.0)
    assert table.loc[("a", "s2"), "error_ratio"] == pytest.approx(3.0)
    assert table.loc[("a", "s2"), "success_rate"] == 0.0
    assert table.loc[("b", "s1"), "step_median_ratio"] == pytest.approx(4.0)
    assert table.loc[("c", "s1"), "run_failures"] == 1
    assert table.loc[("c", "s1"), "first_error"] == "ValueError: broken"
    assert table.loc[("c", "s3"), "skipped"] == "needs a periodic reference"

    agg = suite.aggregate_table(table.reset_index(), order=["a", "b", "c"]).set_index("controller")
    shift = suite.ERROR_SHIFT
    assert agg.loc["a", "error_ratio_sgm"] == pytest.approx(
        math.sqrt((1 + shift) * (3 + shift)) - shift
    )
    assert agg.loc["a", "success_rate"] == pytest.approx(1 / 3)
    assert agg.loc["b", "success_rate"] == pytest.approx(1.0)
    # c failed every run on s1: counted with the worst ratio there (b's 2.0); s3 skipped
    assert agg.loc["c", "error_ratio_sgm"] == pytest.approx(
        math.sqrt((2 + shift) * (2 + shift)) - shift
    )
    assert agg.loc["c", "scenarios"] == 2 and agg.loc["c", "skipped"] == 1
    assert agg.loc["c", "success_rate"] == pytest.approx(0.5)


def test_the_shared_cost_is_scored_beside_the_aligned_error():
    runs = pd.DataFrame(
        [
            _run("a", "s1", 0, 10.0, cost=6.0),
            _run("a", "s1", 1, 10.0, cost=10.0),
            _run("b", "s1", 0, 12.0, cost=4.0),
            _run("b", "s1", 1, 12.0, cost=4.0),
        ]
    )
    table = suite.per_scenario_table(runs).set_index("controller")
    assert table.loc["a", "shared_cost"] == pytest.approx(8.0)
    assert table.loc["a", "shared_cost_ratio"] == pytest.approx(2.0)
    assert table.loc["b", "shared_cost_ratio"] == pytest.approx(1.0)
    assert table.loc["b", "error_ratio"] == pytest.approx(1.2)  # the two can disagree
    agg = suite.aggregate_table(table.reset_index()).set_index("controller")
    assert agg.loc["a", "shared_cost_ratio_sgm"] == pytest.approx(2.0)
    # runs recorded before the shared cost was: the column is there, empty
    old = suite.per_scenario_table(runs.drop(columns="shared_discounted_cost"))
    assert old["shared_cost"].isna().all()
    assert suite.aggregate_table(old)["shared_cost_ratio_sgm"].isna().all()


def test_gpi_is_skipped_on_an_aperiodic_reference_only():
    aperiodic = load_scenario("ref-zigzag-open")
    assert "time-periodic" in suite.skip_reason("gpi", aperiodic)
    assert suite.skip_reason("gpi", load_scenario("ref-square")) == ""
    assert suite.skip_reason("baseline-p", aperiodic) == ""


def test_suite_end_to_end(tmp_path, capsys):
    argv = [
        "--scenarios", "course", "ref-zigzag-open", "obstacles-none",
        "--controllers", "baseline-p", "gpi",
        "--set", "gpi:preset=tiny", "gpi:cache=False", "gpi:progress=False",
        "--steps", "12", "--seeds", "0-1", "--executor", "serial", "--jobs", "1",
        "--out", str(tmp_path), "--name", "mini",
    ]  # fmt: skip
    assert suite.main(argv) == 0
    folder = tmp_path / "mini"
    for name in ("suite.md", "aggregate.csv", "per_scenario.csv", "scenarios.csv",
                 "skipped.csv", "heatmap.png", "thumbnails.png", "runs.csv"):  # fmt: skip
        assert (folder / name).is_file(), name
    runs = pd.read_csv(folder / "runs.csv")
    assert len(runs) == 3 * 2 + 2 * 2  # baseline on 3 scenarios, gpi on the 2 periodic
    assert set(runs["n_steps"]) == {12}
    skipped = pd.read_csv(folder / "skipped.csv")
    assert list(zip(skipped["controller"], skipped["scenario"], strict=True)) == [
        ("gpi", "ref-zigzag-open")
    ]
    aggregate = pd.read_csv(folder / "aggregate.csv").set_index("controller")
    assert list(aggregate.index) == ["baseline-p", "gpi"]
    assert aggregate.loc["gpi", "skipped"] == 1 and aggregate.loc["gpi", "scenarios"] == 2
    report = (folder / "suite.md").read_text()
    assert "shift 1" in report and "shift 10" in report
    assert "Skipped (by design, not failures)" in report and "never repeats" in report
    # the course numbers are the same as a plain simulation of that scenario
    course = runs[(runs["scenario"] == "course") & (runs["controller"] == "baseline-p")]
    direct = simulate(controllers.make("baseline-p"), seed=0, n_steps=12).metrics()
    assert course.loc[course["seed"] == 0, "aligned_error_trans"].iloc[0] == pytest.approx(
        direct["aligned_error_trans"], rel=1e-12
    )
    # resuming the finished study runs nothing new
    assert suite.main([*argv, "--resume"]) == 0
    assert "(0 new)" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--scenarios", "nosuch"], "unknown scenario 'nosuch'"),
        (["--suite", "nosuch"], "--suite 'nosuch'"),
        (["--controllers", "nosuch"], "unknown controller"),
        (["--seeds", "5-2"], "reversed"),
    ],
)
def test_bad_arguments_are_one_line_and_exit_2(argv, message, tmp_path, capsys):
    with pytest.raises(SystemExit) as info:
        suite.main([*argv, "--out", str(tmp_path)])
    assert info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err
    assert not any(tmp_path.iterdir())  # nothing written


def test_quick_takes_the_tagged_scenarios_and_named_ones_stay_as_given():
    parser = suite.build_parser()
    quick = suite.selected_scenarios(parser.parse_args(["--quick"]))
    names = [s.name for s in quick]
    assert "course" in names and 5 <= len(names) < len(suite_scenarios("standard"))
    assert all("quick" in s.tags for s in quick)
    given = suite.selected_scenarios(parser.parse_args(["--quick", "--scenarios", "start-far"]))
    assert [s.name for s in given] == ["start-far"]
    assert len(suite.selected_scenarios(parser.parse_args([]))) == len(suite_scenarios("standard"))


def test_listing_names_every_scenario():
    text = suite.listing("standard")
    assert all(s.name in text for s in suite_scenarios("standard"))


@pytest.mark.slow
@pytest.mark.parametrize("scenario", suite_scenarios("standard"), ids=lambda s: s.name)
def test_every_scenario_admits_a_collision_free_tracking_path(scenario):
    """The NLP without noise tracks every built-in scenario without touching an obstacle:
    each scenario's obstacles leave a way through (the NLP's SX form: no compilation)."""
    controller = controllers.make("nlp-ipopt", problem=scenario.problem, jit=False)
    metrics = simulate(controller, problem=scenario.problem, seed=0, noise="off").metrics()
    assert metrics["collision_steps"] == 0
    assert metrics["n_failed"] == 0
    assert np.isfinite(metrics["aligned_error_trans"])


def test_the_default_controllers_leave_the_peer_toolkits_out_unless_asked() -> None:
    from studies.suite.cli import PEER_FAMILY, default_controllers

    spec = controllers.ControllerSpec(
        name="test-peer-in-suite",
        factory="mpc_zoo.controllers.baseline:ProportionalController",
        description="a stand-in peer",
        family=PEER_FAMILY,
    )
    controllers.register(spec, overwrite=True)
    try:
        assert "test-peer-in-suite" not in default_controllers(with_peers=False)
        assert "test-peer-in-suite" in default_controllers(with_peers=True)
        assert "nlp-ipopt" in default_controllers(with_peers=False)
    finally:
        controllers.unregister("test-peer-in-suite", missing_ok=True)
