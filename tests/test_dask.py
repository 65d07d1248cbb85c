"""The dask executor on a small LocalCluster (2 worker processes, loopback only)."""

from __future__ import annotations

import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pandas as pd
import pytest

import mpc_zoo.controllers as controllers
from mpc_zoo.controllers.base import StepResult
from mpc_zoo.controllers.baseline import ProportionalController
from mpc_zoo.model import FloatArray, Problem
from studies import runner, solver_shootout
from studies.runner import RUN_SCHEMA, RunStore, StudyConfig, check_schema, run_study

distributed = pytest.importorskip("distributed")
dask = pytest.importorskip("dask")

BASE = {"seeds": (0, 1, 2), "n_steps": 20}
# attempts, cold and the times say how a run went on its machine, not what it computed
DETERMINISTIC = [c for c in RUN_SCHEMA if "time" not in c and c not in ("attempts", "cold")]


@pytest.fixture(scope="module")
def scheduler() -> Iterator[str]:
    # The shootout's own rule applies (retry once, then a failed row), so the scheduler
    # must not reschedule a task that killed its worker by itself.
    config = {
        "distributed.scheduler.allowed-failures": 0,
        "distributed.scheduler.worker-saturation": 1.0,
    }
    with dask.config.set(config):
        cluster = distributed.LocalCluster(
            n_workers=2,
            threads_per_worker=1,
            processes=True,
            host="127.0.0.1",
            dashboard_address=None,
            silence_logs=50,
        )
    try:
        yield cluster.scheduler_address
    finally:
        cluster.close()


@pytest.fixture
def killers(tmp_path: Path) -> Iterator[None]:
    specs = [
        controllers.ControllerSpec(
            name="test-killer",
            factory="tests.helpers_controllers:WorkerKillerController",
            description="kills its worker on seed 1, every time",
            family="test",
        ),
        controllers.ControllerSpec(
            name="test-killer-once",
            factory="tests.helpers_controllers:WorkerKillerController",
            description="kills its worker on seed 1, the first time only",
            family="test",
            settings={"marker_dir": str(tmp_path)},
        ),
    ]
    for spec in specs:
        controllers.register(spec, overwrite=True)
    yield
    for spec in specs:
        controllers.unregister(spec.name, missing_ok=True)


def _deterministic(runs: pd.DataFrame) -> pd.DataFrame:
    return runs[DETERMINISTIC].reset_index(drop=True)


def test_serial_process_and_dask_give_the_same_table(scheduler: str) -> None:
    tables = {}
    for executor in ("serial", "process", "dask"):
        config = StudyConfig(
            controllers=("baseline-p",),
            executor=executor,
            jobs=2,
            dask_scheduler=scheduler,
            run_timeout_s=120,
            **BASE,
        )
        result = run_study(config)
        check_schema(result.runs, RUN_SCHEMA)
        assert (result.runs["status"] == "ok").all()
        tables[executor] = result
    for executor in ("process", "dask"):
        pd.testing.assert_frame_equal(
            _deterministic(tables[executor].runs), _deterministic(tables["serial"].runs)
        )
        steps = tables[executor].steps.drop(columns=["solve_time", "build_time", "step_time"])
        serial = tables["serial"].steps.drop(columns=["solve_time", "build_time", "step_time"])
        pd.testing.assert_frame_equal(steps, serial)


def test_a_killed_worker_gives_a_retried_or_failed_row(
    scheduler: str, killers: None, tmp_path: Path
) -> None:
    config = StudyConfig(
        controllers=("baseline-p", "test-killer", "test-killer-once"),
        executor="dask",
        dask_scheduler=scheduler,
        run_timeout_s=120,
        **BASE,
    )
    store = RunStore(tmp_path / "out" / "killed")
    runs = run_study(config, store=store).runs
    assert len(runs) == 9  # no run lost
    assert len(store.load_runs()) == 9  # and every row reached the disk
    rows = runs.set_index(["controller", "seed"])
    always = rows.loc[("test-killer", 1)]
    assert always["status"] == "failed"
    assert "KilledWorker" in always["error"] or "WorkerLost" in always["error"]
    assert always["attempts"] == 2
    once = rows.loc[("test-killer-once", 1)]
    assert once["status"] == "ok" and once["attempts"] == 2
    others = runs[runs["seed"] != 1]
    assert (others["status"] == "ok").all()


def test_without_dask_the_option_says_what_to_install(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setitem(sys.modules, "distributed", None)  # import now raises ImportError
    with pytest.raises(ImportError, match=r"pip install mpc_zoo\[dask\]"):
        runner.import_distributed()
    with pytest.raises(SystemExit) as excinfo:
        solver_shootout.main(["--controllers", "baseline-p", "--executor", "dask"])
    assert excinfo.value.code == 2
    assert "pip install mpc_zoo[dask]" in capsys.readouterr().err


def test_cli_runs_on_dask(scheduler: str, tmp_path: Path) -> None:
    argv: list[Any] = ["--controllers", "baseline-p", "--seeds", "0-1", "--steps", "20"]
    argv += ["--executor", "dask", "--dask-scheduler", scheduler, "--out", str(tmp_path)]
    argv += ["--no-plots"]
    assert solver_shootout.main(argv) == 0
    runs = RunStore(tmp_path / "solver_shootout-course").load_runs()
    assert list(runs["seed"]) == [0, 1] and (runs["status"] == "ok").all()


def test_a_run_past_its_timeout_is_a_failed_row_not_a_hang(scheduler: str, tmp_path: Path) -> None:
    # last in the module: the cancelled run keeps its worker until it is released.
    # Deterministic: the blocked run never finishes by itself, and the timeout is far
    # beyond what the other run needs, so no machine is too slow or too fast for it.
    release = tmp_path / "release"
    spec = controllers.ControllerSpec(
        name="test-blocked",
        factory="tests.test_dask:BlockedController",
        description="blocks in its first step until released",
        family="test",
        settings={"release_file": str(release)},
    )
    controllers.register(spec, overwrite=True)
    config = StudyConfig(
        controllers=("test-blocked", "baseline-p"),
        seeds=(0,),
        n_steps=15,
        executor="dask",
        dask_scheduler=scheduler,
        run_timeout_s=BLOCKED_RUN_TIMEOUT_S,
    )
    try:
        runs = run_study(config).runs.set_index("controller")
    finally:
        release.touch()  # frees the worker still running the cancelled task
        controllers.unregister(spec.name, missing_ok=True)
    assert runs.loc["test-blocked", "status"] == "failed"
    assert runs.loc["test-blocked", "error"].startswith("Timeout")
    assert runs.loc["baseline-p", "status"] == "ok"


BLOCKED_RUN_TIMEOUT_S = 15.0
"""Far beyond a 15-step baseline run, even on a loaded machine (a few milliseconds)."""


class BlockedController(ProportionalController):
    """The baseline, but its first step waits until ``release_file`` exists (or an hour:
    a safety net, never reached by the test, which releases it itself)."""

    name = "test-blocked"

    def __init__(self, problem: Problem | None = None, release_file: str = "") -> None:
        super().__init__(problem)
        self.release_file = Path(release_file)

    def compute(self, t: int, x: FloatArray) -> StepResult:
        if t == 0:
            give_up = time.monotonic() + 3600.0
            while not self.release_file.exists() and time.monotonic() < give_up:
                time.sleep(0.05)
        return super().compute(t, x)
