"""The study runner: a study config in, tables out.

A *study* is a frozen :class:`StudyConfig` (controllers, seeds, scenario, noise mode,
episode length, per-controller settings, executor). :func:`run_study` turns it into a
:class:`StudyResult` holding two tables whose schemas are declared here up front and
checked on every write and read:

* the per-run table (:data:`RUN_SCHEMA`): one row per (controller, scenario, seed) with
  the run's status, error message, wall time and every metric of
  :data:`mpc_zoo.metrics.METRIC_COLUMNS`;
* the per-step table (:data:`STEP_SCHEMA`): ``Rollout.to_frame()`` plus the run keys.

Nothing is lost: every run executes inside ``try/except`` in the worker, so a controller
that raises becomes a ``failed`` row carrying the message, and a run that kills its
worker process is retried once, alone, then recorded as failed. Given a
:class:`RunStore`, rows are appended to disk as each run finishes, so an interrupted
study keeps what it had and ``resume=True`` runs only the missing keys.

Executors: ``"serial"`` (in process), ``"process"`` (a spawn-context process pool that is
restarted after a worker crash) and ``"dask"`` (a ``dask.distributed`` client on a
``LocalCluster`` or on an existing scheduler). Tasks are stateless: a worker receives the
controller's registry entry, its settings, the problem and the seed, nothing else.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib.util
import json
import math
import multiprocessing
import os
import re
import time
import traceback
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

import mpc_zoo.controllers as controllers
from mpc_zoo.controllers.base import Status
from mpc_zoo.fileio import replaced_atomically
from mpc_zoo.metrics import METRIC_COLUMNS
from mpc_zoo.model import Problem
from mpc_zoo.simulate import NOISE_MODES, simulate

EXECUTORS: tuple[str, ...] = ("serial", "process", "dask")
DASK_INSTALL_HINT = "pip install mpc_zoo[dask]"
RUN_OK = "ok"
RUN_FAILED = "failed"


# -- schemas -----------------------------------------------------------------------------
class SchemaError(ValueError):
    """A table does not have the declared columns and dtypes."""


def _nullable(dtype: str) -> str:
    # A failed run has no metrics: integer metrics must be able to hold <NA>.
    return "Int64" if dtype == "int64" else dtype


RUN_KEY = ("controller", "scenario", "seed")
"""The columns that identify one run of a study."""

RUN_SCHEMA: dict[str, str] = {
    "controller": "str",
    "scenario": "str",
    "seed": "int64",
    "noise_mode": "str",
    "noise_scale": "float64",
    "n_steps": "int64",
    "status": "str",
    "error": "str",
    "wall_time": "float64",
    "attempts": "int64",
    "settings": "str",
    **{name: _nullable(dtype) for name, dtype in METRIC_COLUMNS.items()},
}
"""Per-run table: keys, run bookkeeping, then every core metric (ints nullable)."""

STATUS_CATEGORIES = [s.value for s in Status]

STEP_SCHEMA: dict[str, str] = {
    "controller": "str",
    "scenario": "str",
    "seed": "int64",
    "t": "int64",
    "x": "float64",
    "y": "float64",
    "theta": "float64",
    "ref_x": "float64",
    "ref_y": "float64",
    "ref_theta": "float64",
    "v": "float64",
    "omega": "float64",
    "next_x": "float64",
    "next_y": "float64",
    "next_theta": "float64",
    "pos_error": "float64",
    "rot_error": "float64",
    "clearance": "float64",
    "status": "category",
    "solve_time": "float64",
    "build_time": "float64",
    "step_time": "float64",
    "iterations": "int64",
    "clipped": "bool",
    "solver_status": "str",
}
"""Per-step table: the run keys and ``Rollout.to_frame()``'s columns."""


def run_schema(extra: Mapping[str, str] | None = None) -> dict[str, str]:
    """The per-run schema with ``extra`` tag columns (a sweep's settings) after the keys."""
    if not extra:
        return dict(RUN_SCHEMA)
    clash = set(extra) & set(RUN_SCHEMA)
    if clash:
        raise ValueError(f"tag columns clash with the run schema: {sorted(clash)}")
    head = {k: RUN_SCHEMA[k] for k in RUN_KEY}
    rest = {k: v for k, v in RUN_SCHEMA.items() if k not in RUN_KEY}
    return {**head, **dict(extra), **rest}


def step_schema(extra: Mapping[str, str] | None = None) -> dict[str, str]:
    if not extra:
        return dict(STEP_SCHEMA)
    head = {k: STEP_SCHEMA[k] for k in RUN_KEY}
    rest = {k: v for k, v in STEP_SCHEMA.items() if k not in RUN_KEY}
    return {**head, **dict(extra), **rest}


def coerce(frame: pd.DataFrame, schema: Mapping[str, str]) -> pd.DataFrame:
    """``frame`` with exactly the schema's columns, in order, cast to the declared dtypes.

    Missing columns are an error (a table from another schema is not silently padded)."""
    missing = [c for c in schema if c not in frame.columns]
    if missing:
        raise SchemaError(f"table is missing columns {missing}")
    out = pd.DataFrame(index=frame.index)
    for name, dtype in schema.items():
        column = frame[name]
        if dtype == "str":
            out[name] = column.astype(object).where(column.notna(), "").astype("str")
        elif dtype == "category":
            out[name] = pd.Categorical(column.astype(str), categories=STATUS_CATEGORIES)
        elif dtype == "bool":
            if column.dtype == object or pd.api.types.is_string_dtype(column):
                column = column.astype(str).str.lower().map({"true": True, "false": False})
            out[name] = column.astype(bool)
        elif dtype == "Int64":
            out[name] = pd.to_numeric(column, errors="coerce").astype("Int64")
        else:
            out[name] = pd.to_numeric(column, errors="raise").astype(dtype)
    return out.reset_index(drop=True)


def check_schema(frame: pd.DataFrame, schema: Mapping[str, str]) -> None:
    """Raise :class:`SchemaError` unless ``frame`` has exactly the declared columns/dtypes."""
    problems: list[str] = []
    if list(frame.columns) != list(schema):
        extra = [c for c in frame.columns if c not in schema]
        missing = [c for c in schema if c not in frame.columns]
        problems.append(f"columns differ (missing {missing}, unexpected {extra})")
    for name, dtype in schema.items():
        if name not in frame.columns:
            continue
        actual = frame[name].dtype
        ok = (
            isinstance(actual, pd.CategoricalDtype)
            if dtype == "category"
            else pd.api.types.is_string_dtype(actual)
            and not isinstance(actual, pd.CategoricalDtype)
            if dtype == "str"
            else str(actual) == dtype
        )
        if not ok:
            problems.append(f"{name}: expected {dtype}, got {actual}")
    if "status" in schema and schema["status"] == "str" and "status" in frame.columns:
        bad = set(frame["status"]) - {RUN_OK, RUN_FAILED}
        if bad:
            problems.append(f"status holds {sorted(bad)}; allowed: ok, failed")
    if problems:
        raise SchemaError("; ".join(problems))


def empty_table(schema: Mapping[str, str]) -> pd.DataFrame:
    return coerce(pd.DataFrame({name: [] for name in schema}), schema)


# -- scenarios ---------------------------------------------------------------------------
@dataclass(frozen=True)
class Scenario:
    """A named problem and noise setting a study runs on."""

    name: str
    description: str
    problem: Problem = field(default_factory=Problem)
    noise_scale: float = 1.0
    """Scale of the plant noise; the controllers still see ``problem``'s sigma."""
    noise_mode: str | None = None
    """Overrides the study's noise mode when set (``"off"`` for the noise-free scenario)."""


SCENARIOS: dict[str, Scenario] = {
    "course": Scenario("course", "the course problem of PROBLEM.md"),
    "noise-off": Scenario("noise-off", "the course problem without motion noise", noise_mode="off"),
    "noise-x2": Scenario(
        "noise-x2",
        "plant noise doubled; controllers keep the course sigma (model mismatch)",
        noise_scale=2.0,
    ),
    "noise-x2-known": Scenario(
        "noise-x2-known",
        "noise doubled in the problem itself, so noise-aware controllers know it",
        problem=Problem().with_noise_scale(2.0),
    ),
}


def register_scenario(scenario: Scenario, *, overwrite: bool = False) -> Scenario:
    if scenario.name in SCENARIOS and not overwrite:
        raise ValueError(f"a scenario named {scenario.name!r} is already registered")
    SCENARIOS[scenario.name] = scenario
    return scenario


def scenario(name: str) -> Scenario:
    try:
        return SCENARIOS[name]
    except KeyError:
        raise ValueError(f"unknown scenario {name!r}; scenarios: {', '.join(SCENARIOS)}") from None


# -- config ------------------------------------------------------------------------------
def freeze_settings(settings: Mapping[str, Any]) -> tuple[tuple[str, Any], ...]:
    return tuple(sorted((str(k), v) for k, v in settings.items()))


def settings_json(settings: Mapping[str, Any]) -> str:
    """A stable text form of a settings dict (the ``settings`` column)."""
    return json.dumps(dict(sorted(settings.items())), sort_keys=True, default=repr)


@dataclass(frozen=True)
class StudyConfig:
    """Everything that defines a study; writing files is not part of it."""

    controllers: tuple[str, ...] | None = None
    """Registry names; ``None`` means every controller ``available()`` lists, in order."""
    seeds: tuple[int, ...] = tuple(range(10))
    scenario: str = "course"
    noise_mode: str = "crn"
    n_steps: int | None = None
    """Episode length; ``None`` is the problem's full episode (240 steps)."""
    settings: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    """Per-controller keyword settings passed to ``controllers.make``."""
    preset: str | None = None
    """A named settings preset (``mpc_zoo.cec.PRESETS``) given to every controller whose
    factory takes ``preset``; ``None`` keeps each controller's own default."""
    executor: str = "serial"
    jobs: int = 1
    out_dir: Path = Path("results")
    name: str = "solver_shootout"
    """Prefix of the files a :class:`RunStore` writes."""
    write_steps: bool = True
    run_timeout_s: float | None = None
    """A run taking longer than this is recorded failed (dask executor)."""
    retries: int = 1
    """How often a run whose worker died is tried again before it is recorded failed."""
    dask_scheduler: str | None = None
    """Address of an existing scheduler (``tcp://host:port``); ``None``: a LocalCluster."""

    def __post_init__(self) -> None:
        if self.controllers is not None:
            names = (
                (self.controllers,)
                if isinstance(self.controllers, str)
                else tuple(str(n) for n in self.controllers)
            )
            if not names:
                raise ValueError("controllers must name at least one controller (or be None)")
            object.__setattr__(self, "controllers", names)
        try:
            seeds = tuple(int(s) for s in self.seeds)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"seeds must be integers, got {self.seeds!r}") from exc
        if not seeds:
            raise ValueError("seeds must hold at least one seed")
        if len(set(seeds)) != len(seeds):
            raise ValueError(f"seeds must be distinct, got {seeds}")
        if min(seeds) < 0:
            raise ValueError(f"seeds must be >= 0, got {seeds}")
        object.__setattr__(self, "seeds", seeds)
        scenario(self.scenario)
        if self.noise_mode not in NOISE_MODES:
            raise ValueError(f"noise_mode must be one of {NOISE_MODES}, got {self.noise_mode!r}")
        if self.n_steps is not None and (int(self.n_steps) != self.n_steps or self.n_steps <= 0):
            raise ValueError(f"n_steps must be a positive integer or None, got {self.n_steps!r}")
        if self.executor not in EXECUTORS:
            raise ValueError(f"executor must be one of {EXECUTORS}, got {self.executor!r}")
        if int(self.jobs) != self.jobs or self.jobs < 1:
            raise ValueError(f"jobs must be a positive integer, got {self.jobs!r}")
        if self.run_timeout_s is not None and not self.run_timeout_s > 0:
            raise ValueError(f"run_timeout_s must be > 0 or None, got {self.run_timeout_s!r}")
        if int(self.retries) != self.retries or self.retries < 0:
            raise ValueError(f"retries must be a non-negative integer, got {self.retries!r}")
        if not re.fullmatch(r"[A-Za-z0-9_.-]+", self.name):
            raise ValueError(f"name must be letters, digits, '_', '.', '-', got {self.name!r}")
        object.__setattr__(self, "out_dir", Path(self.out_dir))
        object.__setattr__(
            self, "settings", {str(k): dict(v) for k, v in dict(self.settings).items()}
        )

    def controller_names(self) -> list[str]:
        """The controllers this study runs, checked against the registry."""
        if self.controllers is None:
            return controllers.available()
        known = set(controllers.registered())
        unknown = [n for n in self.controllers if n not in known]
        if unknown:
            raise ValueError(
                f"unknown controller(s) {unknown}; available: {', '.join(controllers.available())}"
            )
        return list(self.controllers)

    def controller_settings(self, name: str) -> dict[str, Any]:
        """The keyword settings ``name`` is built with (preset first, explicit on top)."""
        merged: dict[str, Any] = {}
        if self.preset is not None and accepts_setting(name, "preset"):
            merged["preset"] = self.preset
        merged.update(self.settings.get(name, {}))
        return merged

    def steps(self) -> int:
        return scenario(self.scenario).problem.n_steps if self.n_steps is None else self.n_steps


def accepts_setting(name: str, setting: str) -> bool:
    """Whether the factory of controller ``name`` takes keyword ``setting``."""
    import inspect

    try:
        factory = controllers.spec(name).load()
        params = inspect.signature(factory).parameters
    except Exception:  # not importable here: the run itself will report why
        return False
    return setting in params or any(p.kind is p.VAR_KEYWORD for p in params.values())


# -- tasks and outcomes ------------------------------------------------------------------
@dataclass(frozen=True)
class RunTask:
    """One run, self-contained so that any worker can execute it (all picklable)."""

    spec: controllers.ControllerSpec
    settings: tuple[tuple[str, Any], ...]
    scenario: str
    problem: Problem
    noise_mode: str
    noise_scale: float
    seed: int
    n_steps: int | None
    tags: tuple[tuple[str, Any], ...] = ()
    """Extra key columns of the row (a sweep's variant and settings)."""
    with_steps: bool = True

    @property
    def controller(self) -> str:
        return self.spec.name

    def key(self) -> tuple[Any, ...]:
        return (self.controller, self.scenario, self.seed, *(v for _, v in self.tags))

    def label(self) -> str:
        tags = "".join(f" {k}={v}" for k, v in self.tags)
        return f"{self.controller}/{self.scenario}/seed {self.seed}{tags}"


@dataclass
class RunOutcome:
    """What one run produced: its per-run row and (when asked for) its per-step frame."""

    row: dict[str, Any]
    steps: pd.DataFrame | None = None
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.row["status"] == RUN_OK


def _base_row(task: RunTask) -> dict[str, Any]:
    n_steps = task.problem.n_steps if task.n_steps is None else int(task.n_steps)
    return {
        "controller": task.controller,
        "scenario": task.scenario,
        "seed": int(task.seed),
        **dict(task.tags),
        "noise_mode": task.noise_mode,
        "noise_scale": float(task.noise_scale),
        "n_steps": n_steps,
        "settings": settings_json(dict(task.settings)),
        "attempts": 1,
    }


def failed_outcome(
    task: RunTask, message: str, wall_time: float = float("nan"), attempts: int = 1
) -> RunOutcome:
    """The row of a run that produced nothing usable: metrics missing, message kept."""
    row = _base_row(task)
    row.update(status=RUN_FAILED, error=message, wall_time=wall_time, attempts=attempts)
    row.update(
        {name: (pd.NA if dtype == "int64" else np.nan) for name, dtype in METRIC_COLUMNS.items()}
    )
    return RunOutcome(row=row)


def _controller_settings_record(controller: Any) -> dict[str, Any]:
    # Controllers built on mpc_zoo.cec keep their resolved CECSettings; record them so the
    # report states the settings actually used, whatever the controller calls that field.
    for attribute in ("settings", "cec", "cec_settings"):
        value = getattr(controller, attribute, None)
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            return dataclasses.asdict(value)
    return {}


def run_one(task: RunTask) -> RunOutcome:
    """Execute one run; never raises (a failure is a failed row with its message)."""
    start = time.perf_counter()
    try:
        registered = task.spec.name in controllers.registered()
        if not registered or controllers.spec(task.spec.name) != task.spec:
            # A fresh worker knows only the built-in catalog; the task carries its entry.
            controllers.register(task.spec, overwrite=True)
        controller = controllers.make(task.spec.name, problem=task.problem, **dict(task.settings))
        rollout = simulate(
            controller,
            problem=task.problem,
            seed=task.seed,
            noise=task.noise_mode,
            noise_scale=task.noise_scale,
            n_steps=task.n_steps,
        )
        metrics = rollout.metrics()
        steps = None
        if task.with_steps:
            steps = rollout.to_frame()
            keys = [("controller", task.controller), ("scenario", task.scenario)]
            for position, (name, value) in enumerate([*keys, ("seed", task.seed), *task.tags]):
                steps.insert(position, name, value)
        info = {
            "controller_settings": _controller_settings_record(controller),
            "setup_info": {k: float(v) for k, v in rollout.setup_info.items()},
        }
    except BaseException as exc:
        if isinstance(exc, KeyboardInterrupt):
            raise
        message = f"{type(exc).__name__}: {exc}"
        tb = traceback.extract_tb(exc.__traceback__)
        if tb:
            frame = tb[-1]
            message += f" (at {Path(frame.filename).name}:{frame.lineno})"
        return failed_outcome(task, message, time.perf_counter() - start)
    row = _base_row(task)
    row.update(status=RUN_OK, error="", wall_time=time.perf_counter() - start, **metrics)
    return RunOutcome(row=row, steps=steps, info=info)


# -- executors ---------------------------------------------------------------------------
OutcomeCallback = Callable[[RunOutcome], None]


def _lost_message(task: RunTask, attempts: int, why: str) -> str:
    return f"WorkerLost: {why} running {task.label()} ({attempts} attempt(s))"


def execute_serial(tasks: Sequence[RunTask], on_outcome: OutcomeCallback) -> None:
    for task in tasks:
        on_outcome(run_one(task))


def _process_pool(jobs: int) -> ProcessPoolExecutor:
    # spawn: workers start clean (no forked solver or thread state) and see only what the
    # task carries, the same contract as dask workers.
    return ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn"))


def _run_isolated(task: RunTask, attempts: int, retries: int) -> RunOutcome:
    """Re-run a task whose pool broke, alone in a fresh one-worker pool, up to ``retries``."""
    for attempt in range(attempts + 1, attempts + retries + 1):
        pool = _process_pool(1)
        try:
            outcome = pool.submit(run_one, task).result()
            outcome.row["attempts"] = attempt
            return outcome
        except BrokenProcessPool:
            attempts = attempt
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
    return failed_outcome(
        task,
        _lost_message(task, attempts, "the worker process died (BrokenProcessPool)"),
        attempts=attempts,
    )


def execute_process(
    tasks: Sequence[RunTask], on_outcome: OutcomeCallback, jobs: int, retries: int = 1
) -> None:
    """A process pool with at most ``jobs`` runs in flight.

    Keeping the in-flight set small means that when a worker dies only the runs in flight
    are suspects; each is then re-run alone (so an innocent run is not blamed) and the pool
    restarted for the rest."""
    queue = list(reversed(tasks))
    pool = _process_pool(jobs)
    in_flight: dict[Future[RunOutcome], RunTask] = {}
    try:
        while queue or in_flight:
            while queue and len(in_flight) < jobs:
                task = queue.pop()
                try:
                    in_flight[pool.submit(run_one, task)] = task
                except BrokenProcessPool:
                    queue.append(task)
                    break
            done, _ = wait(list(in_flight), return_when=FIRST_COMPLETED)
            broken: list[RunTask] = []
            for future in done:
                task = in_flight.pop(future)
                try:
                    on_outcome(future.result())
                except BrokenProcessPool:
                    broken.append(task)
            if broken or getattr(pool, "_broken", False):
                broken.extend(in_flight.values())
                in_flight.clear()
                pool.shutdown(wait=True, cancel_futures=True)
                for task in broken:
                    if retries > 0:
                        on_outcome(_run_isolated(task, 1, retries))
                    else:
                        on_outcome(
                            failed_outcome(
                                task,
                                _lost_message(task, 1, "the worker process died"),
                                attempts=1,
                            )
                        )
                pool = _process_pool(jobs)
    finally:
        pool.shutdown(wait=False, cancel_futures=True)


def import_distributed() -> Any:
    """``dask.distributed``, or a clear ImportError naming the extra to install."""
    try:
        import distributed
    except ImportError as exc:
        raise ImportError(
            f"the dask executor needs dask.distributed; install it with `{DASK_INSTALL_HINT}`"
        ) from exc
    return distributed


def dask_available() -> bool:
    try:
        import_distributed()
    except ImportError:
        return False
    return True


@contextlib.contextmanager
def dask_client(scheduler: str | None, jobs: int, connect_timeout_s: float = 60.0) -> Iterator[Any]:
    """A client on ``scheduler``, or on a LocalCluster of ``jobs`` one-thread processes."""
    import dask

    distributed = import_distributed()
    if scheduler is not None:
        client = distributed.Client(scheduler, timeout=connect_timeout_s)
        try:
            yield client
        finally:
            client.close()
        return
    # Our own retry rule applies (retry once, then a failed row): the scheduler must not
    # quietly reschedule a task that killed its worker three times first.
    # worker-saturation 1.0: a worker holds only the runs it is running, so a worker that
    # dies takes no queued innocent runs with it.
    local_config = {
        "distributed.scheduler.allowed-failures": 0,
        "distributed.scheduler.worker-saturation": 1.0,
    }
    with dask.config.set(local_config):
        cluster = distributed.LocalCluster(
            n_workers=jobs,
            threads_per_worker=1,
            processes=True,
            host="127.0.0.1",
            dashboard_address=None,
            silence_logs=40,
        )
        client = distributed.Client(cluster, timeout=connect_timeout_s)
        try:
            yield client
        finally:
            client.close()
            cluster.close()


def execute_dask(
    tasks: Sequence[RunTask],
    on_outcome: OutcomeCallback,
    client: Any,
    retries: int = 1,
    run_timeout_s: float | None = None,
    poll_s: float = 0.05,
) -> None:
    """Stream ``tasks`` through a dask client with ``as_completed``.

    In flight are at most as many runs as the cluster has worker threads, so a run's time
    since submission is its running time and ``run_timeout_s`` can be enforced without
    counting queueing (a run past it is cancelled and recorded failed). A run whose worker
    died (any error from the future: ``run_one`` itself never raises) is submitted again,
    alone, up to ``retries`` times, then recorded failed."""
    distributed = import_distributed()
    queue = list(reversed(tasks))
    attempts: dict[int, int] = {}
    submitted_at: dict[Any, float] = {}
    owner: dict[Any, tuple[int, RunTask]] = {}
    slots = max(1, sum(client.nthreads().values()) or 1)
    completed = distributed.as_completed()
    index = 0
    pending_index: list[tuple[int, RunTask]] = []

    def submit(position: int, task: RunTask) -> None:
        attempts[position] = attempts.get(position, 0) + 1
        future = client.submit(run_one, task, pure=False)
        owner[future] = (position, task)
        submitted_at[future] = time.monotonic()
        completed.add(future)

    def lost(position: int, task: RunTask, why: str) -> None:
        if attempts[position] <= retries:
            pending_index.append((position, task))
        else:
            on_outcome(
                failed_outcome(
                    task, _lost_message(task, attempts[position], why), attempts=attempts[position]
                )
            )

    while queue or pending_index or owner:
        if pending_index:
            # A retry runs alone, once everything else has finished: a worker that dies
            # takes every run queued on it, so only alone does a run's fate say whether it
            # was the one that killed it (the process executor's rule too).
            if not owner:
                submit(*pending_index.pop(0))
        else:
            while queue and len(owner) < slots:
                submit(index, queue.pop())
                index += 1
        batch = completed.next_batch(block=False)
        if not batch:
            if run_timeout_s is not None:
                now = time.monotonic()
                for future in [f for f, t0 in submitted_at.items() if now - t0 > run_timeout_s]:
                    position, task = owner.pop(future)
                    submitted_at.pop(future)
                    future.cancel()
                    # a timed-out run is not retried: it would most likely time out again
                    on_outcome(
                        failed_outcome(
                            task,
                            f"Timeout: {task.label()} ran longer than {run_timeout_s:g} s",
                            run_timeout_s,
                            attempts=attempts[position],
                        )
                    )
            time.sleep(poll_s)
            continue
        for future in batch:
            if future not in owner:  # already recorded (timed out and cancelled)
                continue
            position, task = owner.pop(future)
            submitted_at.pop(future)
            try:
                outcome = future.result()
            except Exception as exc:  # KilledWorker, CommClosedError, CancelledError, ...
                lost(position, task, f"{type(exc).__name__}: {exc}")
                continue
            outcome.row["attempts"] = attempts[position]
            on_outcome(outcome)


def execute(
    tasks: Sequence[RunTask],
    on_outcome: OutcomeCallback,
    executor: str = "serial",
    jobs: int = 1,
    retries: int = 1,
    run_timeout_s: float | None = None,
    dask_scheduler: str | None = None,
) -> None:
    """Run ``tasks`` on ``executor``, calling ``on_outcome`` in the parent as each finishes."""
    if executor not in EXECUTORS:
        raise ValueError(f"executor must be one of {EXECUTORS}, got {executor!r}")
    if not tasks:
        return
    if executor == "serial":
        execute_serial(tasks, on_outcome)
    elif executor == "process":
        execute_process(tasks, on_outcome, jobs=jobs, retries=retries)
    else:
        with dask_client(dask_scheduler, jobs) as client:
            execute_dask(tasks, on_outcome, client, retries=retries, run_timeout_s=run_timeout_s)


# -- storage -----------------------------------------------------------------------------
def has_parquet() -> bool:
    return importlib.util.find_spec("pyarrow") is not None


def _safe(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text)


class RunStore:
    """The on-disk tables of one study: ``<name>_runs.csv`` and ``<name>_steps.parquet``.

    Rows are appended to the CSV (one flushed write a row) as runs finish; each run's steps
    go to their own part file, merged into one table by :meth:`finalize`. Parquet needs
    pyarrow; without it the steps are gzip-compressed CSV. Step floats are stored in
    single precision."""

    def __init__(
        self,
        out_dir: Path | str,
        name: str,
        tags: Mapping[str, str] | None = None,
        write_steps: bool = True,
    ) -> None:
        self.out_dir = Path(out_dir)
        self.name = name
        self.tags = dict(tags or {})
        self.write_steps = write_steps
        self.run_schema = run_schema(self.tags)
        self.step_schema = step_schema(self.tags)
        self.key = (*RUN_KEY, *self.tags)
        suffix = ".parquet" if has_parquet() else ".csv.gz"
        self.runs_path = self.out_dir / f"{name}_runs.csv"
        self.steps_path = self.out_dir / f"{name}_steps{suffix}"
        self.parts_dir = self.out_dir / f"{name}_steps.parts"
        self._suffix = suffix

    # reading
    def load_runs(self) -> pd.DataFrame:
        if not self.runs_path.exists() or self.runs_path.stat().st_size == 0:
            return empty_table(self.run_schema)
        # An interrupted write can leave a torn last line: skip it, the run is redone.
        raw = pd.read_csv(self.runs_path, dtype=str, keep_default_na=False, on_bad_lines="skip")
        if list(raw.columns) != list(self.run_schema):
            raise SchemaError(
                f"{self.runs_path} has columns {list(raw.columns)}, not this study's schema; "
                "move it away or run without --resume"
            )
        raw = raw.replace("", np.nan)
        numeric_keys = [k for k in self.key if self.run_schema[k] != "str"]
        raw = raw.dropna(subset=[*numeric_keys, "status"])
        raw = raw[raw["status"].isin([RUN_OK, RUN_FAILED])]
        table = coerce(raw, self.run_schema)
        return table.drop_duplicates(subset=list(self.key), keep="last").reset_index(drop=True)

    def _read_steps_file(self, path: Path) -> pd.DataFrame:
        frame = pd.read_parquet(path) if path.suffix == ".parquet" else pd.read_csv(path)
        return coerce(frame, self.step_schema)

    def load_steps(self) -> pd.DataFrame:
        frames = []
        if self.steps_path.exists():
            frames.append(self._read_steps_file(self.steps_path))
        if self.parts_dir.exists():
            # Only finished parts: a file still being written (or left by a killed worker)
            # has a temporary name with another suffix.
            parts = sorted(p for p in self.parts_dir.iterdir() if p.name.endswith(self._suffix))
            frames.extend(self._read_steps_file(p) for p in parts)
        if not frames:
            return empty_table(self.step_schema)
        steps = pd.concat(frames, ignore_index=True)
        return steps.drop_duplicates(subset=[*self.key, "t"], keep="last").reset_index(drop=True)

    # writing
    def reset(self) -> None:
        """Start afresh: remove this study's tables (not other files in ``out_dir``)."""
        for path in (self.runs_path, self.steps_path):
            path.unlink(missing_ok=True)
        if self.parts_dir.exists():
            for part in self.parts_dir.iterdir():
                part.unlink()
            self.parts_dir.rmdir()

    def rewrite_runs(self, table: pd.DataFrame) -> None:
        """Replace the run table atomically (temporary file, then rename)."""
        check_schema(table, self.run_schema)
        with replaced_atomically(self.runs_path) as tmp:
            table.to_csv(tmp, index=False)

    def append(self, outcome: RunOutcome) -> None:
        self.out_dir.mkdir(parents=True, exist_ok=True)
        row = coerce(pd.DataFrame([outcome.row]), self.run_schema)
        new_file = not self.runs_path.exists() or self.runs_path.stat().st_size == 0
        text = row.to_csv(index=False, header=new_file)
        with open(self.runs_path, "a", encoding="utf-8") as handle:
            handle.write(text)
            handle.flush()
            os.fsync(handle.fileno())
        if self.write_steps and outcome.steps is not None:
            steps = coerce(outcome.steps, self.step_schema)
            stem = _safe("__".join(str(v) for v in (row.iloc[0][k] for k in self.key)))
            with replaced_atomically(self.parts_dir / f"{stem}{self._suffix}") as tmp:
                self._write_steps_file(steps, tmp)

    def _write_steps_file(self, steps: pd.DataFrame, path: Path) -> None:
        # Stored as float32 (7 significant digits: 0.1 um in position, 0.1 us in time)
        # to halve the committed table; read back as the schema's float64. Metrics are
        # computed in float64 from the rollout, never from this file.
        compact = steps.astype(
            {c: "float32" for c, d in self.step_schema.items() if d == "float64"}
        )
        if self._suffix == ".parquet":
            compact.to_parquet(path, index=False, compression="zstd", compression_level=15)
        else:
            compact.to_csv(path, index=False, compression="gzip", float_format="%.7g")

    def finalize(self, keep_keys: pd.DataFrame | None = None) -> pd.DataFrame:
        """Merge the step parts into one table (only runs in ``keep_keys``), drop the parts."""
        if not self.write_steps:
            return empty_table(self.step_schema)
        steps = self.load_steps()
        if keep_keys is not None:
            keys = keep_keys[list(self.key)].drop_duplicates()
            steps = steps.merge(keys, on=list(self.key), how="inner")
            steps = coerce(steps, self.step_schema)
        with replaced_atomically(self.steps_path) as tmp:
            self._write_steps_file(steps, tmp)
        if self.parts_dir.exists():
            for part in self.parts_dir.iterdir():
                part.unlink()
            self.parts_dir.rmdir()
        return steps


# -- the study ---------------------------------------------------------------------------
@dataclass
class StudyResult:
    """The tables of a study and what is needed to report it."""

    config: StudyConfig
    runs: pd.DataFrame
    steps: pd.DataFrame
    controller_info: dict[str, dict[str, Any]] = field(default_factory=dict)
    """Per controller: description, family, settings passed, resolved settings, setup."""
    elapsed_s: float = 0.0
    new_runs: int = 0

    def summary(self) -> pd.DataFrame:
        return summarise(self.runs, self.steps)


def study_tasks(config: StudyConfig) -> list[RunTask]:
    """Every run of ``config``, controllers outermost (registration order), then seeds."""
    scen = scenario(config.scenario)
    noise_mode = scen.noise_mode or config.noise_mode
    return [
        RunTask(
            spec=controllers.spec(name),
            settings=freeze_settings(config.controller_settings(name)),
            scenario=scen.name,
            problem=scen.problem,
            noise_mode=noise_mode,
            noise_scale=scen.noise_scale,
            seed=seed,
            n_steps=config.n_steps,
            with_steps=config.write_steps,
        )
        for name in config.controller_names()
        for seed in config.seeds
    ]


def _comparable(
    existing: pd.DataFrame, tasks: Iterable[RunTask], key: Sequence[str]
) -> pd.DataFrame:
    """Rows of ``existing`` that are runs of ``tasks`` with the same settings and length."""
    wanted = pd.DataFrame(
        [
            {
                **dict(zip(key, t.key(), strict=True)),
                "_settings": settings_json(dict(t.settings)),
                "_n_steps": t.problem.n_steps if t.n_steps is None else int(t.n_steps),
                "_noise_mode": t.noise_mode,
            }
            for t in tasks
        ]
    )
    if existing.empty or wanted.empty:
        return existing.iloc[0:0]
    merged = existing.merge(wanted, on=list(key), how="inner")
    same = (
        (merged["settings"] == merged["_settings"])
        & (merged["n_steps"] == merged["_n_steps"])
        & (merged["noise_mode"] == merged["_noise_mode"])
    )
    return merged.loc[same.to_numpy(), list(existing.columns)]


def run_tasks(
    tasks: Sequence[RunTask],
    config: StudyConfig,
    store: RunStore | None = None,
    resume: bool = False,
    retry_failed: bool = False,
    progress: bool = False,
    schema_tags: Mapping[str, str] | None = None,
) -> tuple[pd.DataFrame, pd.DataFrame, dict[str, dict[str, Any]], int]:
    """Run ``tasks`` (skipping those already stored when resuming); return the tables."""
    tags = dict(schema_tags or {})
    schema = run_schema(tags)
    key = [*RUN_KEY, *tags]
    kept = empty_table(schema)
    if store is not None:
        if resume:
            kept = _comparable(store.load_runs(), tasks, key)
            if retry_failed:
                kept = kept[kept["status"] == RUN_OK]
            kept = coerce(kept, schema)
            store.rewrite_runs(kept)
        else:
            store.reset()
    done = set(kept[key].itertuples(index=False, name=None))
    todo = [t for t in tasks if t.key() not in done]

    rows: list[dict[str, Any]] = []
    step_frames: list[pd.DataFrame] = []
    info: dict[str, dict[str, Any]] = {}
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(todo), desc=config.name, unit="run", dynamic_ncols=True)

    def on_outcome(outcome: RunOutcome) -> None:
        rows.append(outcome.row)
        if outcome.steps is not None and config.write_steps:
            step_frames.append(outcome.steps)
        if outcome.info and outcome.row["controller"] not in info:
            info[outcome.row["controller"]] = outcome.info
        if store is not None:
            store.append(outcome)
        if bar is not None:
            status = outcome.row["status"]
            bar.set_postfix_str(f"{outcome.row['controller']} seed {outcome.row['seed']}: {status}")
            bar.update(1)

    try:
        execute(
            todo,
            on_outcome,
            executor=config.executor,
            jobs=config.jobs,
            retries=config.retries,
            run_timeout_s=config.run_timeout_s,
            dask_scheduler=config.dask_scheduler,
        )
    finally:
        if bar is not None:
            bar.close()

    new = coerce(pd.DataFrame(rows), schema) if rows else empty_table(schema)
    runs = pd.concat([kept, new], ignore_index=True) if not kept.empty else new
    runs = coerce(runs, schema)
    order = {t.key(): i for i, t in enumerate(tasks)}
    runs = (
        runs.assign(
            _order=[order.get(k, math.inf) for k in runs[key].itertuples(index=False, name=None)]
        )
        .sort_values("_order", kind="stable")
        .drop(columns="_order")
        .reset_index(drop=True)
    )
    sschema = step_schema(tags)
    if store is not None and config.write_steps:
        steps = store.finalize(keep_keys=runs)
    elif step_frames:
        steps = coerce(pd.concat(step_frames, ignore_index=True), sschema)
    else:
        steps = empty_table(sschema)
    if not steps.empty:
        position = [order.get(k, math.inf) for k in steps[key].itertuples(index=False, name=None)]
        steps = coerce(
            steps.assign(_order=position).sort_values(["_order", "t"], kind="stable"), sschema
        )
    if store is not None:
        store.rewrite_runs(runs)  # same rows, now in study order
    return runs, steps, info, len(todo)


def run_study(
    config: StudyConfig,
    store: RunStore | None = None,
    resume: bool = False,
    retry_failed: bool = False,
    progress: bool = False,
) -> StudyResult:
    """Run the study ``config`` describes and return its tables.

    Without ``store`` nothing touches the disk. With one, rows are appended as runs
    finish, and ``resume=True`` keeps the stored runs whose key, settings, length and
    noise mode match and runs only the others (``retry_failed`` reruns failed ones too)."""
    start = time.perf_counter()
    tasks = study_tasks(config)
    runs, steps, info, n_new = run_tasks(
        tasks, config, store=store, resume=resume, retry_failed=retry_failed, progress=progress
    )
    controller_info: dict[str, dict[str, Any]] = {}
    for name in config.controller_names():
        entry = controllers.spec(name)
        controller_info[name] = {
            "description": entry.description,
            "family": entry.family,
            "registered_settings": dict(entry.settings),
            "settings": config.controller_settings(name),
            **info.get(name, {}),
        }
    return StudyResult(
        config=config,
        runs=runs,
        steps=steps,
        controller_info=controller_info,
        elapsed_s=time.perf_counter() - start,
        new_runs=n_new,
    )


# -- summary -----------------------------------------------------------------------------
SUMMARY_COLUMNS: dict[str, str] = {
    "runs": "int64",
    "failed_runs": "int64",
    "failure_rate": "float64",
    "step_failure_rate": "float64",
    "course_error_trans_mean": "float64",
    "course_error_trans_std": "float64",
    "course_error_rot_mean": "float64",
    "aligned_error_trans_mean": "float64",
    "aligned_error_trans_std": "float64",
    "aligned_error_rot_mean": "float64",
    "aligned_error_rot_std": "float64",
    "rms_pos_error_mean": "float64",
    "discounted_cost_mean": "float64",
    "collision_steps_total": "int64",
    "max_penetration": "float64",
    "min_clearance": "float64",
    "outside_map_steps_total": "int64",
    "step_time_first_median": "float64",
    "step_time_median": "float64",
    "step_time_p95": "float64",
    "step_time_max": "float64",
    "solve_time_median": "float64",
    "solve_time_p95": "float64",
    "solve_time_max": "float64",
    "build_time_median": "float64",
    "iterations_mean": "float64",
    "setup_time_mean": "float64",
    "peak_memory_mb_max": "float64",
    "wall_time_mean": "float64",
}
"""One row per controller (index), over the seeds of a study."""


def _pooled(steps: pd.DataFrame, column: str, warm_only: bool) -> dict[str, float]:
    values = steps.loc[steps["t"] > 0, column] if warm_only else steps[column]
    values = values.to_numpy(dtype=float)
    if values.size == 0:
        return {"median": math.nan, "p95": math.nan, "max": math.nan}
    return {
        "median": float(np.median(values)),
        "p95": float(np.percentile(values, 95)),
        "max": float(values.max()),
    }


def summarise(
    runs: pd.DataFrame, steps: pd.DataFrame | None = None, by: Sequence[str] = ("controller",)
) -> pd.DataFrame:
    """Per controller over seeds: errors, safety, failures and compute.

    Errors are over the successful runs. Step and solve time percentiles are pooled over
    every warm step (t >= 1) of every seed when the per-step table is there (otherwise the
    per-run medians are summarised); the first, cold step is reported apart."""
    by = list(by)
    out: list[dict[str, Any]] = []
    for group_key, group in runs.groupby(by, sort=False):
        group_key = group_key if isinstance(group_key, tuple) else (group_key,)
        ok = group[group["status"] == RUN_OK]
        n_steps_total = float(ok["n_steps"].sum())
        bad_steps = float(ok["n_fallback"].astype(float).sum() + ok["n_failed"].astype(float).sum())
        row: dict[str, Any] = dict(zip(by, group_key, strict=True))
        row.update(
            runs=len(group),
            failed_runs=int((group["status"] == RUN_FAILED).sum()),
            failure_rate=float((group["status"] == RUN_FAILED).mean()),
            step_failure_rate=bad_steps / n_steps_total if n_steps_total else math.nan,
        )

        def stat(column: str, how: str, frame: pd.DataFrame = ok) -> float:
            values = frame[column].astype(float).dropna()
            if values.empty:
                return math.nan
            if how == "std":
                return float(values.std(ddof=1)) if len(values) > 1 else 0.0
            return float(getattr(values, how)())

        for column in ("course_error_trans", "aligned_error_trans", "aligned_error_rot"):
            row[f"{column}_mean"] = stat(column, "mean")
            row[f"{column}_std"] = stat(column, "std")
        row["course_error_rot_mean"] = stat("course_error_rot", "mean")
        row["rms_pos_error_mean"] = stat("rms_pos_error", "mean")
        row["discounted_cost_mean"] = stat("discounted_cost", "mean")
        row["collision_steps_total"] = int(ok["collision_steps"].astype(float).sum())
        row["max_penetration"] = stat("max_penetration", "max")
        row["min_clearance"] = stat("min_clearance", "min")
        row["outside_map_steps_total"] = int(ok["outside_map_steps"].astype(float).sum())
        row["step_time_first_median"] = stat("step_time_first", "median")
        mine = None
        if steps is not None and not steps.empty:
            mask = np.ones(len(steps), dtype=bool)
            for column, value in zip(by, group_key, strict=True):
                mask &= (steps[column] == value).to_numpy()
            okkeys = ok[[c for c in RUN_KEY if c in steps.columns]].drop_duplicates()
            mine = steps[mask].merge(okkeys, on=list(okkeys.columns), how="inner")
        for column in ("step_time", "solve_time"):
            if mine is not None and not mine.empty:
                pooled = _pooled(mine, column, warm_only=True)
            else:
                pooled = {
                    "median": stat(f"{column}_median", "median"),
                    "p95": stat(f"{column}_p95", "median"),
                    "max": stat(f"{column}_max", "max"),
                }
            for name, value in pooled.items():
                row[f"{column}_{name}"] = value
        row["build_time_median"] = stat("build_time_median", "median")
        row["iterations_mean"] = stat("iterations_mean", "mean")
        row["setup_time_mean"] = stat("setup_time", "mean")
        row["peak_memory_mb_max"] = stat("peak_memory_mb", "max")
        row["wall_time_mean"] = stat("wall_time", "mean")
        out.append(row)
    columns = {**{c: "str" for c in by}, **SUMMARY_COLUMNS}
    if not out:
        return pd.DataFrame({c: [] for c in columns}).set_index(by)
    frame = pd.DataFrame(out)
    for column, dtype in SUMMARY_COLUMNS.items():
        frame[column] = frame[column].astype(dtype)
    return frame.set_index(by)
