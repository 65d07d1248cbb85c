"""Runs carried over from an earlier study instead of being run again (``--reuse``).

A safety study of 2000 episodes is a 1000-episode study and 1000 more: the runs of the
first, stored in its folder, are the same runs (same controller, scenario, seed,
settings, length and noise) the larger one would make, and a run is deterministic. So
:func:`carried_runs` reads the successful runs of another study's part folder that are
runs of this study's tasks, and :func:`check_carried` reruns one of them per controller
and compares its outcome with the stored one to the bit: if the code has changed what a
run does since, the carried rows are refused (:class:`CarriedRunsDiffer`) rather than
mixed with new ones. Only for studies that write no step tables (a carried row has no
steps).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Sequence
from pathlib import Path

import pandas as pd

from studies.runner.folder import StudyFolder
from studies.runner.schema import (
    RUN_KEY,
    RUN_OK,
    SHARED_COST_COLUMNS,
    coerce,
    empty_table,
    run_schema,
)
from studies.runner.store import RUNS_FILE, RunStore
from studies.runner.study import comparable_runs
from studies.runner.tasks import RunTask, run_one

REPRODUCED_COLUMNS: tuple[str, ...] = (
    "collision_steps",
    "min_clearance",
    "outside_map_steps",
    "aligned_error_trans",
    "aligned_error_rot",
    "course_error_trans",
    "discounted_cost",
    *SHARED_COST_COLUMNS,
    "n_fallback",
    "n_failed",
)
"""The outcome columns a rerun must reproduce exactly (timings never do)."""

log = logging.getLogger(__name__)


class CarriedRunsDiffer(ValueError):
    """A carried run does not reproduce with this code (a user's mistake: one line)."""


class CarrySourceError(ValueError):
    """A folder to carry runs from that holds no study of the kind asked for, or none of
    its parts (a user's mistake: one line naming the folder and what it holds)."""


def _held(folder: Path) -> str:
    """What a folder without a study manifest holds, in words."""
    if (folder / RUNS_FILE).is_file():
        return (
            "a run table but no manifest.json: a part of a study, not a study "
            f"(give the study's folder, {folder.parent})"
        )
    if not any(folder.iterdir()):
        return "nothing (an empty folder)"
    return "files that are not a study (no readable manifest.json)"


def check_source(folder: Path, kind: str, parts: Sequence[str], option: str = "--reuse") -> None:
    """A :class:`CarrySourceError` unless ``folder`` holds a study of ``kind`` with at
    least one of the part folders ``parts``: without this, a folder holding something
    else would carry nothing and say nothing."""
    study = StudyFolder.read_manifest(folder)
    if study is None:
        raise CarrySourceError(f"{option} {folder}: not a {kind} study; it holds {_held(folder)}")
    held_kind = study.get("kind", "unknown")
    if held_kind != kind:
        names = study.get("controllers")
        what = f"controllers {', '.join(map(str, names))}" if isinstance(names, list) else ""
        raise CarrySourceError(
            f"{option} {folder}: not a {kind} study; it holds a {held_kind} study"
            + (f" ({what})" if what else "")
        )
    held_parts = sorted(dict(study.get("parts") or {}))
    if not set(held_parts) & set(parts):
        raise CarrySourceError(
            f"{option} {folder}: its {kind} study has part(s) "
            f"{', '.join(held_parts) or 'none'}, none of this study's ({', '.join(parts)})"
        )


def carried_runs(sources: Sequence[Path | str], tasks: Sequence[RunTask]) -> pd.DataFrame:
    """The successful runs stored in the part folders ``sources`` that are runs of
    ``tasks`` (same key, settings, length and noise mode); the first folder holding a
    key wins. A folder without a run table is an error naming it. Rows whose table
    predates the shared-cost columns (:data:`~studies.runner.schema.SHARED_COST_COLUMNS`)
    are left out, with a warning, so that their runs are made again."""
    schema = run_schema()
    key = list(RUN_KEY)
    frames: list[pd.DataFrame] = []
    seen: set[tuple[object, ...]] = set()
    for source in sources:
        store = RunStore(source, write_steps=False)
        if not store.runs_path.is_file():
            raise CarriedRunsDiffer(f"--reuse {source}: no run table ({store.runs_path.name})")
        table = store.load_runs()
        table = comparable_runs(table[table["status"] == RUN_OK], tasks, key)
        # A successful run always records the shared cost, so NaN there means a table
        # made before the column: carried, such a run would show a cost never measured
        # beside measured ones, so it is run again.
        predating = table["shared_discounted_cost"].isna()
        if predating.any():
            log.warning(
                "--reuse %s: %d run(s) predate the columns %s; they are run afresh",
                source,
                int(predating.sum()),
                ", ".join(SHARED_COST_COLUMNS),
            )
            table = table[~predating]
        if table.empty:  # none of this study's runs here; table[[]] would drop the columns
            continue
        fresh = [k not in seen for k in table[key].itertuples(index=False, name=None)]
        table = table[fresh]
        seen.update(table[key].itertuples(index=False, name=None))
        frames.append(table)
    if not frames:
        return empty_table(schema)
    return coerce(pd.concat(frames, ignore_index=True), schema)


def _same(stored: object, rerun: object) -> bool:
    a, b = float(stored), float(rerun)  # type: ignore[arg-type]
    return a == b or (math.isnan(a) and math.isnan(b))


def check_carried(carried: pd.DataFrame, tasks: Sequence[RunTask]) -> int:
    """Rerun each controller's first carried run and compare :data:`REPRODUCED_COLUMNS`
    to the bit, and every carried run's ``settings_digest`` with the rerun's (one run
    that reproduces proves nothing about runs made under another meaning of the same
    preset); raises :class:`CarriedRunsDiffer` naming the run and what differs. Returns
    the number of runs checked."""
    by_key = {t.key(): t for t in tasks}
    checked = 0
    for controller, rows in carried.groupby("controller", sort=False):
        row = rows.sort_values("seed").iloc[0]
        task = by_key[tuple(row[k] for k in RUN_KEY)]
        outcome = run_one(dataclasses.replace(task, with_steps=False))
        checked += 1
        digest = str(outcome.row.get("settings_digest", ""))
        other = rows[rows["settings_digest"].astype(str) != digest]
        if len(other):
            unrecorded = (other["settings_digest"].astype(str) == "").all()
            raise CarriedRunsDiffer(
                f"{len(other)} carried run(s) of {controller} (first: seed "
                f"{int(other['seed'].min())}) were made with other resolved settings than "
                f"this code's"
                + (" (their table predates settings digests)" if unrecorded else "")
                + "; run them afresh instead of --reuse"
            )
        for column in REPRODUCED_COLUMNS:
            if not _same(row[column], outcome.row.get(column, math.nan)):
                raise CarriedRunsDiffer(
                    f"carried run {row['controller']} seed {row['seed']} does not reproduce "
                    f"with this code ({column}: stored {row[column]!r}, rerun "
                    f"{outcome.row.get(column)!r}); run it afresh instead of --reuse"
                )
    return checked
