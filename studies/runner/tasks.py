"""One run of a study: the task a worker receives, the outcome it returns.

Tasks are stateless and picklable: a worker receives the controller's registry entry,
its settings, the problem and the seed, nothing else. :func:`run_one` never raises: a
controller that raises becomes a ``failed`` row carrying the message.

A run is ``failed`` when it produced nothing of the controller's own:

* an exception outside a step (building the controller, a
  :class:`~mpc_zoo.controllers.base.ControllerError`, a dead worker) ends the run, and
  its row has the message in ``error`` and no metrics;
* a run whose every step failed (each raised inside the controller, or returned a
  non-finite or malformed control, and got the safe control) ran its episode: its row
  keeps the metrics of that episode, ``error`` says so with the first step's message,
  and its steps are left out of the steps table, which holds successful runs only.

A run in which only some steps raised is ``ok``; its row counts them
(``exception_steps``) and keeps the first one's message (``first_exception``), and its
steps table has each step's in ``exception``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

import mpc_zoo.controllers as controllers
from mpc_zoo.controllers.base import Status, describe_exception
from mpc_zoo.metrics import METRIC_COLUMNS
from mpc_zoo.model import Problem
from mpc_zoo.scenarios import Scenario
from mpc_zoo.simulate import Rollout, simulate
from studies.runner.config import StudyConfig, freeze_settings, scenario, settings_json
from studies.runner.schema import RUN_FAILED, RUN_OK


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
    plugins: tuple[str, ...] = ()
    """The study's plugin modules (``StudyConfig.plugins``): a fresh worker imports them
    before it builds the controller, so whatever they set up on import is there too."""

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
        return bool(self.row["status"] == RUN_OK)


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
        "settings_digest": "",
        "attempts": 1,
    }


def failed_outcome(
    task: RunTask, message: str, wall_time: float = float("nan"), attempts: int = 1
) -> RunOutcome:
    """The row of a run that produced nothing usable: metrics missing, message kept."""
    row = _base_row(task)
    row.update(
        status=RUN_FAILED,
        error=message,
        first_exception="",
        wall_time=wall_time,
        attempts=attempts,
    )
    row.update(
        {name: (pd.NA if dtype == "int64" else np.nan) for name, dtype in METRIC_COLUMNS.items()}
    )
    return RunOutcome(row=row)


def _controller_settings_record(controller: Any) -> dict[str, Any]:
    # Controllers keep their resolved settings dataclass as ``settings`` (CECSettings,
    # GPISettings); record it so the report states the settings actually used.
    value = getattr(controller, "settings", None)
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return dataclasses.asdict(value)
    return {}


def settings_digest(resolved: dict[str, Any]) -> str:
    """A short fingerprint of a controller's resolved settings ("" for none)."""
    if not resolved:
        return ""
    return hashlib.sha256(settings_json(resolved).encode()).hexdigest()[:16]


def first_exception(rollout: Rollout) -> str:
    """``"step t: Type: message (at file:line)"`` of the first step that raised, or ""."""
    for t, result in enumerate(rollout.results):
        text = getattr(result, "exception", "")
        if text:
            return f"step {t}: {text}"
    return ""


def every_step_failed(rollout: Rollout) -> str:
    """The run's error when every step failed (see the module's docstring), else ""."""
    results = rollout.results
    if not results or any(r.status != Status.FAILED for r in results):
        return ""
    first = first_exception(rollout) or f"step 0: {results[0].message}"
    return f"every step failed ({len(results)} of {len(results)}); first, {first}"


def run_one(task: RunTask) -> RunOutcome:
    """Execute one run; never raises (a failure is a failed row with its message)."""
    start = time.perf_counter()
    try:
        for module in task.plugins:  # a no-op where the module is imported already
            controllers.load_plugin(module)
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
            "setup": rollout.setup.as_row(),
        }
    except BaseException as exc:
        if isinstance(exc, KeyboardInterrupt):
            raise
        return failed_outcome(task, describe_exception(exc), time.perf_counter() - start)
    error = every_step_failed(rollout)
    row = _base_row(task)
    row.update(
        status=RUN_FAILED if error else RUN_OK,
        error=error,
        first_exception=first_exception(rollout),
        wall_time=time.perf_counter() - start,
        **metrics,
    )
    row["settings_digest"] = settings_digest(info["controller_settings"])
    return RunOutcome(row=row, steps=None if error else steps, info=info)


def cell_task(
    config: StudyConfig,
    scen: Scenario,
    name: str,
    settings: Mapping[str, Any],
    seed: int,
    problem: Problem,
    tags: tuple[tuple[str, Any], ...],
) -> RunTask:
    """One run of a study whose cells vary the problem or the settings (the scaling and
    GPI refinement studies): ``name`` with ``settings`` on ``problem`` (the scenario's
    own, or one made from it), noise as the scenario and ``config`` set it, the cell's
    ``tags`` as extra key columns, and no per-step table."""
    return RunTask(
        spec=controllers.spec(name),
        settings=freeze_settings(dict(settings)),
        scenario=scen.name,
        problem=problem,
        noise_mode=scen.noise_for(config.noise_mode),
        noise_scale=scen.noise_scale,
        seed=seed,
        n_steps=config.n_steps,
        tags=tags,
        with_steps=False,
        plugins=config.plugins,
    )


def study_tasks(config: StudyConfig) -> list[RunTask]:
    """Every run of ``config``, controllers outermost (registration order), then seeds."""
    scen = scenario(config.scenario)
    noise_mode = scen.noise_for(config.noise_mode)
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
            plugins=config.plugins,
        )
        for name in config.controller_names()
        for seed in config.seeds
    ]
