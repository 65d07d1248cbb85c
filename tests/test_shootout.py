"""The study runner and the shootout CLI, on tiny configs (baseline-p, 20 steps)."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import mpc_zoo.controllers as controllers
from mpc_zoo.metrics import METRIC_COLUMNS
from studies import solver_shootout
from studies.runner import (
    RUN_SCHEMA,
    STEP_SCHEMA,
    RunStore,
    SchemaError,
    StudyConfig,
    check_schema,
    coerce,
    run_study,
    summarise,
)

TEST_SPECS = [
    controllers.ControllerSpec(
        name="test-broken",
        factory="tests.helpers_controllers:BrokenController",
        description="raises mid-episode",
        family="test",
    ),
    controllers.ControllerSpec(
        name="test-unbuildable",
        factory="tests.helpers_controllers:UnbuildableController",
        description="raises while building",
        family="test",
    ),
    controllers.ControllerSpec(
        name="test-killer",
        factory="tests.helpers_controllers:WorkerKillerController",
        description="kills its worker process on one seed",
        family="test",
    ),
]

TINY = {"controllers": ("baseline-p",), "seeds": (0, 1), "n_steps": 20}


@pytest.fixture
def test_controllers() -> Iterator[list[str]]:
    for spec in TEST_SPECS:
        controllers.register(spec, overwrite=True)
    yield [s.name for s in TEST_SPECS]
    for spec in TEST_SPECS:  # leave the registry as the other test modules expect it
        controllers.unregister(spec.name, missing_ok=True)


def test_tables_follow_the_declared_schema(tmp_path: Path) -> None:
    result = run_study(StudyConfig(**TINY))
    check_schema(result.runs, RUN_SCHEMA)
    check_schema(result.steps, STEP_SCHEMA)
    assert len(result.runs) == 2 and len(result.steps) == 40
    assert list(result.runs.columns[:3]) == ["controller", "scenario", "seed"]
    assert set(METRIC_COLUMNS) <= set(result.runs.columns)
    assert result.runs["seed"].dtype == np.int64
    assert str(result.runs["collision_steps"].dtype) == "Int64"
    assert result.runs["aligned_error_trans"].dtype == np.float64
    assert isinstance(result.steps["status"].dtype, pd.CategoricalDtype)
    assert result.steps["iterations"].dtype == np.int64
    assert (result.runs["status"] == "ok").all()
    # the per-run metrics agree with the per-step table they summarise
    for seed, group in result.steps.groupby("seed"):
        row = result.runs[result.runs["seed"] == seed].iloc[0]
        assert row["aligned_error_trans"] == pytest.approx(group["pos_error"].sum())
        assert row["collision_steps"] == int((group["clearance"] < 0).sum())

    # and both tables survive the disk in the same schema
    store = RunStore(tmp_path / "schema")
    result = run_study(StudyConfig(**TINY), store=store)
    assert store.runs_path.exists() and store.steps_path.exists()
    assert not store.parts_dir.exists()
    pd.testing.assert_frame_equal(store.load_runs(), result.runs)
    pd.testing.assert_frame_equal(store.load_steps(), result.steps)


def test_schema_check_rejects_wrong_tables() -> None:
    runs = run_study(StudyConfig(**TINY)).runs
    with pytest.raises(SchemaError, match="seed"):
        check_schema(runs.astype({"seed": "float64"}), RUN_SCHEMA)
    with pytest.raises(SchemaError, match="missing"):
        check_schema(runs.drop(columns="min_clearance"), RUN_SCHEMA)
    with pytest.raises(SchemaError, match="status"):
        check_schema(runs.assign(status="maybe"), RUN_SCHEMA)
    with pytest.raises(SchemaError, match="missing columns"):
        coerce(runs.drop(columns="wall_time"), RUN_SCHEMA)


def test_failing_controllers_become_failed_rows(test_controllers: list[str]) -> None:
    config = StudyConfig(
        controllers=("test-broken", "baseline-p", "test-unbuildable"), seeds=(0, 1), n_steps=20
    )
    runs = run_study(config).runs
    check_schema(runs, RUN_SCHEMA)
    assert (
        list(runs["controller"])
        == ["test-broken"] * 2 + ["baseline-p"] * 2 + ["test-unbuildable"] * 2
    )
    failed = runs[runs["controller"] != "baseline-p"]
    assert (failed["status"] == "failed").all()
    assert failed["error"].str.contains("deliberate failure").all()
    assert failed["error"].str.contains("ControllerError").any()
    assert failed["aligned_error_trans"].isna().all()
    assert failed["collision_steps"].isna().all()
    ok = runs[runs["controller"] == "baseline-p"]
    assert (ok["status"] == "ok").all() and (ok["error"] == "").all()
    assert ok["aligned_error_trans"].notna().all()

    summary = summarise(runs)
    assert summary.loc["test-broken", "failure_rate"] == 1.0
    assert summary.loc["baseline-p", "failure_rate"] == 0.0
    assert summary.loc["baseline-p", "runs"] == 2


def test_summary_aggregates_over_seeds() -> None:
    result = run_study(StudyConfig(controllers=("baseline-p",), seeds=(0, 1, 2), n_steps=60))
    row = result.summary().loc["baseline-p"]
    runs = result.runs
    assert row["aligned_error_trans_mean"] == pytest.approx(runs["aligned_error_trans"].mean())
    assert row["aligned_error_trans_std"] == pytest.approx(runs["aligned_error_trans"].std())
    assert row["collision_steps_total"] == runs["collision_steps"].sum()
    assert row["min_clearance"] == pytest.approx(runs["min_clearance"].min())
    warm = result.steps.loc[result.steps["t"] > 0, "step_time"]
    assert row["step_time_median"] == pytest.approx(warm.median())
    assert row["step_time_max"] == pytest.approx(warm.max())


def test_process_pool_matches_serial_and_survives_a_killed_worker(
    test_controllers: list[str], tmp_path: Path
) -> None:
    base = {"seeds": (0, 1, 2), "n_steps": 20}
    serial = run_study(StudyConfig(controllers=("baseline-p",), **base)).runs
    config = StudyConfig(
        controllers=("baseline-p", "test-killer"), executor="process", jobs=2, **base
    )
    runs = run_study(config, store=RunStore(tmp_path / "crash")).runs
    assert len(runs) == 6  # nothing lost
    # attempts, cold and the times say how a run went on its machine, not what it computed
    deterministic = [c for c in RUN_SCHEMA if "time" not in c and c not in ("attempts", "cold")]
    pd.testing.assert_frame_equal(
        runs[runs["controller"] == "baseline-p"][deterministic].reset_index(drop=True),
        serial[deterministic],
    )
    killer = runs[runs["controller"] == "test-killer"].set_index("seed")
    assert killer.loc[1, "status"] == "failed"
    assert "BrokenProcessPool" in killer.loc[1, "error"]
    assert killer.loc[1, "attempts"] == 2  # tried once more, alone, before giving up
    assert (killer.loc[[0, 2], "status"] == "ok").all()  # innocent neighbours were rerun


def _interrupt_after(monkeypatch: pytest.MonkeyPatch, n_rows: int) -> None:
    original = RunStore.append
    calls = {"n": 0}

    def append(self: RunStore, outcome: object) -> None:
        if calls["n"] == n_rows:
            raise KeyboardInterrupt
        calls["n"] += 1
        original(self, outcome)  # type: ignore[arg-type]

    monkeypatch.setattr(RunStore, "append", append)


def test_resume_after_interrupt_runs_only_the_missing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    config = StudyConfig(controllers=("baseline-p",), seeds=(0, 1, 2, 3), n_steps=20)
    store = RunStore(tmp_path / "resume")
    with monkeypatch.context() as patch:
        _interrupt_after(patch, 2)
        with pytest.raises(KeyboardInterrupt):
            run_study(config, store=store)
    kept = store.load_runs()
    assert list(kept["seed"]) == [0, 1]  # written as they finished
    assert len(list(store.parts_dir.iterdir())) == 2
    # a step part a killed worker left half-written, under its temporary name
    (store.parts_dir / "baseline-p__course__7.parquet.tmp").write_bytes(
        b"PAR1\x15\x00\xff\xfe\x00 torn"
    )
    with open(store.runs_path, "a", encoding="utf-8") as handle:
        handle.write("baseline-p,course,2,crn,1.0,2")  # a torn last line, cut mid-write

    result = run_study(config, store=store, resume=True)
    assert result.new_runs == 2
    assert list(result.runs["seed"]) == [0, 1, 2, 3]
    # the kept rows were not recomputed: their wall times are the ones first recorded
    pd.testing.assert_series_equal(
        result.runs["wall_time"].iloc[:2], kept["wall_time"], check_names=False
    )
    assert sorted(result.steps["seed"].unique()) == [0, 1, 2, 3]
    assert len(result.steps) == 80
    pd.testing.assert_frame_equal(store.load_runs(), result.runs)

    again = run_study(config, store=store, resume=True)
    assert again.new_runs == 0 and len(again.runs) == 4
    # different settings make the stored runs stale: they are redone, not reused
    changed = StudyConfig(
        controllers=("baseline-p",),
        seeds=(0, 1, 2, 3),
        n_steps=20,
        settings={"baseline-p": {"k_v": 0.6}},
    )
    assert run_study(changed, store=store, resume=True).new_runs == 4


def test_cli_writes_tables_report_and_plots(tmp_path: Path) -> None:
    code = solver_shootout.main(
        [
            "--controllers",
            "baseline-p",
            "--seeds",
            "0-1",
            "--steps",
            "20",
            "--out",
            str(tmp_path),
            "--jobs",
            "1",
            "--gif",
        ]
    )
    assert code == 0
    study = tmp_path / "solver_shootout-course"  # the study's own folder, named by default
    assert sorted(p.name for p in tmp_path.iterdir()) == ["solver_shootout-course"]
    report = (study / "report.md").read_text()
    for expected in ("Python", "casadi", "osqp", "clarabel", "noise floor", "144.41", "baseline-p"):
        assert expected in report
    for stem in ("trajectories", "position_error", "step_times", "error_vs_time"):
        for suffix in ("png", "pdf"):
            path = study / f"{stem}.{suffix}"
            assert path.stat().st_size > 1000
        assert f"{stem}.png" in report
    assert (study / "baseline-p_seed0.gif").stat().st_size > 1000
    runs = RunStore(study).load_runs()
    assert len(runs) == 2
    manifest = json.loads((study / "manifest.json").read_text())
    assert manifest["study"]["controllers"] == ["baseline-p"]
    assert manifest["study"]["seeds"] == "0-1" and manifest["study"]["n_steps"] == 20


def test_cli_resume_completes_an_interrupted_study(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["--controllers", "baseline-p", "--seeds", "0-2", "--steps", "20"]
    argv += ["--out", str(tmp_path), "--jobs", "1", "--no-plots"]
    with monkeypatch.context() as patch:
        _interrupt_after(patch, 1)
        assert solver_shootout.main(argv) == 130
    assert "interrupted: 1 run(s) kept" in capsys.readouterr().err
    study = tmp_path / "solver_shootout-course"
    assert not study.exists()  # nothing is published before the study has finished
    assert len(RunStore(tmp_path / "solver_shootout-course.partial").load_runs()) == 1
    assert solver_shootout.main([*argv, "--resume"]) == 0
    assert "2 run(s) computed now, 1 kept" in (study / "report.md").read_text()
    assert not (tmp_path / "solver_shootout-course.partial").exists()


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--controllers", "no-such-controller"], "unknown controller(s): no-such-controller"),
        (["--scenario", "moon"], "unknown scenario 'moon'"),
        (["--seeds", "a-b"], "--seeds"),
        (["--jobs", "0"], "--jobs must be >= 1"),
        (["--set", "baseline-p:k_v"], "CONTROLLER:KEY=VALUE"),
        (["--set", "other:x=1", "--controllers", "baseline-p"], "not in this study"),
        (["--retry-failed"], "--resume"),
        (["--executor", "threads"], "invalid choice"),
    ],
)
def test_bad_arguments_exit_2_with_a_message(
    argv: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as excinfo:
        solver_shootout.main(argv)
    assert excinfo.value.code == 2
    assert message in capsys.readouterr().err


def test_module_entry_point_lists_and_rejects() -> None:
    listed = subprocess.run(
        [sys.executable, "-m", "studies.solver_shootout", "--list"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert listed.returncode == 0
    assert "baseline-p" in listed.stdout and "noise-x2" in listed.stdout
    bad = subprocess.run(
        [sys.executable, "-m", "studies.solver_shootout", "--controllers", "nope"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert bad.returncode == 2
    assert "unknown controller(s): nope" in bad.stderr


def test_config_validation_names_the_field() -> None:
    with pytest.raises(ValueError, match="seeds"):
        StudyConfig(seeds=())
    with pytest.raises(ValueError, match="scenario"):
        StudyConfig(scenario="nowhere")
    with pytest.raises(ValueError, match="executor"):
        StudyConfig(executor="gpu")
    with pytest.raises(ValueError, match="n_steps"):
        StudyConfig(n_steps=0)
    with pytest.raises(ValueError, match="unknown controller"):
        StudyConfig(controllers=("nope",)).controller_names()


def test_scenarios_change_the_noise() -> None:
    off = run_study(StudyConfig(**TINY, scenario="noise-off")).runs
    course = run_study(StudyConfig(**TINY)).runs
    doubled = run_study(StudyConfig(**TINY, scenario="noise-x2")).runs
    assert (off["noise_mode"] == "off").all() and (off["noise_floor"] == 0).all()
    assert off["aligned_error_trans"].iloc[0] == pytest.approx(off["aligned_error_trans"].iloc[1])
    assert (doubled["noise_scale"] == 2.0).all()
    assert doubled["noise_floor"].iloc[0] == pytest.approx(2 * course["noise_floor"].iloc[0])


def test_steps_fall_back_to_compressed_csv_without_pyarrow(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr("studies.runner.store.has_parquet", lambda: False)
    store = RunStore(tmp_path / "nopyarrow")
    assert store.steps_path.name == "steps.csv.gz"
    result = run_study(StudyConfig(**TINY), store=store)
    assert store.steps_path.exists()
    steps = store.load_steps()
    check_schema(steps, STEP_SCHEMA)
    pd.testing.assert_frame_equal(steps, result.steps)
    assert len(steps) == 40


def test_the_listing_gives_an_unavailable_controller_its_install_hint() -> None:
    from studies.solver_shootout import listing

    spec = controllers.ControllerSpec(
        name="test-missing-toolkit",
        factory="no_such_toolkit_module:Controller",
        description="a toolkit that is not installed",
        family="peer",
        requires=("no_such_toolkit_module",),
        install_hint='pip install -e ".[peers]"',
    )
    controllers.register(spec, overwrite=True)
    try:
        lines = listing().splitlines()
        at = next(i for i, line in enumerate(lines) if "test-missing-toolkit" in line)
        assert lines[at].lstrip().startswith("*")
        assert 'install: pip install -e ".[peers]"' in lines[at + 1]
    finally:
        controllers.unregister("test-missing-toolkit", missing_ok=True)


def test_a_users_scenario_file_runs_through_the_shootout_unchanged(tmp_path: Path) -> None:
    """A layout none of the built-ins has: a pentagon at 0.35 m/s past three obstacles of
    different sizes, on a 7 m map, started facing away from the path."""
    path = tmp_path / "pentagon.toml"
    path.write_text(
        'name = "user-pentagon-3obs"\n'
        'description = "a user\'s pentagon past three obstacles"\n'
        "noise_scale = 1.5\n"
        "[problem]\nn_steps = 12\nx0 = [0.0, -2.5, 3.14]\n"
        "map_min = [-3.5, -3.5]\nmap_max = [3.5, 3.5]\n"
        "obstacles = [ { center = [0.0, 0.0], radius = 0.6 },"
        " { center = [1.8, 1.2], radius = 0.3 }, { center = [-1.9, 0.9], radius = 0.4 } ]\n"
        '[problem.reference]\nkind = "waypoints"\n'
        "points = [[0.0, -2.5], [2.4, -0.8], [1.5, 2.1], [-1.5, 2.1], [-2.4, -0.8]]\n"
        "speed = 0.35\nclosed = true\n"
    )
    arguments = ["--controllers", "baseline-p", "rti-osqp", "nlp-fatrop", "--seeds", "0"]
    arguments += ["--scenario", str(path), "--out", str(tmp_path / "out"), "--jobs", "1"]
    code = solver_shootout.main([*arguments, "--no-plots"])
    assert code == 0
    runs = pd.read_csv(tmp_path / "out" / "solver_shootout-user-pentagon-3obs" / "runs.csv")
    assert set(runs["status"]) == {"ok"} and set(runs["scenario"]) == {"user-pentagon-3obs"}
    assert set(runs["noise_scale"]) == {1.5} and set(runs["n_steps"]) == {12}
