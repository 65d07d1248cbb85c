"""A study run end to end: tasks through an executor into a store, tables out.

:func:`run_study` turns a :class:`StudyConfig` into a :class:`StudyResult` holding the
run and step tables. Given a :class:`RunStore`, rows are appended to disk as each run
finishes, so an interrupted study keeps what it had and ``resume=True`` runs only the
missing keys.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import pandas as pd

import mpc_zoo.controllers as controllers
from studies.runner.config import StudyConfig, settings_json
from studies.runner.executors import execute
from studies.runner.schema import RUN_KEY, RUN_OK, coerce, empty_table, run_schema, step_schema
from studies.runner.store import RunStore
from studies.runner.summary import summarise
from studies.runner.tasks import RunOutcome, RunTask, study_tasks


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


def comparable_runs(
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
    carried: pd.DataFrame | None = None,
) -> tuple[pd.DataFrame, pd.DataFrame, dict[str, dict[str, Any]], int]:
    """Run ``tasks`` (skipping those already stored when resuming, and those in
    ``carried``, runs of an earlier study: :mod:`studies.runner.reuse`); return the
    tables."""
    tags = dict(schema_tags or {})
    schema = run_schema(tags)
    key = [*RUN_KEY, *tags]
    kept = empty_table(schema)
    if store is not None:
        if resume:
            kept = comparable_runs(store.load_for_resume(), tasks, key)
            if retry_failed:
                kept = kept[kept["status"] == RUN_OK]
            kept = coerce(kept, schema)
            store.rewrite_runs(kept)
        else:
            store.reset()
    if carried is not None and not carried.empty:
        if config.write_steps:
            raise ValueError("carried runs have no steps: only a study without steps takes them")
        have = set(kept[key].itertuples(index=False, name=None))
        extra = comparable_runs(carried, tasks, key)
        extra = extra[[k not in have for k in extra[key].itertuples(index=False, name=None)]]
        kept = coerce(pd.concat([kept, extra], ignore_index=True), schema)
        if store is not None:
            store.rewrite_runs(kept)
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
        # Executors mark each run cold or not; a row from elsewhere never ran here.
        outcome.row.setdefault("cold", False)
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
    carried: pd.DataFrame | None = None,
    tasks: Sequence[RunTask] | None = None,
    schema_tags: Mapping[str, str] | None = None,
) -> StudyResult:
    """Run the study ``config`` describes and return its tables.

    Without ``store`` nothing touches the disk. With one, rows are appended as runs
    finish, and ``resume=True`` keeps the stored runs whose key, settings, length and
    noise mode match and runs only the others (``retry_failed`` reruns failed ones too);
    the runs of ``carried`` that match are taken as they are. ``tasks`` are the runs
    when they are not the config's own (:func:`study_tasks`), ``schema_tags`` their extra
    key columns (a sweep's swept settings)."""
    start = time.perf_counter()
    tasks = study_tasks(config) if tasks is None else list(tasks)
    runs, steps, info, n_new = run_tasks(
        tasks,
        config,
        store=store,
        resume=resume,
        retry_failed=retry_failed,
        progress=progress,
        schema_tags=schema_tags,
        carried=carried,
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
