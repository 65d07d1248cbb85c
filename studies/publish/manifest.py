"""What a published folder's manifest adds to the study's own: how it was made and, per
controller row, the digest of its resolved settings.

The runner writes ``manifest.json`` with the study (its config; seeds as ranges) and how
it executed. Publishing adds:

* ``profile``: ``full`` or ``quick`` (a smoke run, never a reference);
* ``provenance``: the commit and whether the tree was dirty, the publish command line
  and the study's own, the numerics platform, Python's, mpc_zoo's and every solver
  library's version (:func:`studies.report.provenance.manifest_record`);
* ``controllers``: per row label of the profile
  (:meth:`~studies.publish.reference.ReferenceStudy.profile_entries`), the registered
  controller, the settings the study gives it, the digest of its resolved settings, how
  many rows the folder's tables hold, and ``unavailable`` (why) for a row that could not
  run on the publishing machine.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

import mpc_zoo.controllers as controllers
from mpc_zoo.fileio import replaced_atomically
from studies.publish.digests import Entry, entry_digest
from studies.publish.reference import Context, Made, PublishError, ReferenceStudy, RowTable
from studies.report.provenance import manifest_record
from studies.runner.folder import MANIFEST_FILE, normalised

PROFILE_KEY = "profile"
PROVENANCE_KEY = "provenance"
CONTROLLERS_KEY = "controllers"
NOT_RECORDED = "none recorded"
"""The digest of a run table made before the runs recorded one."""


@dataclass
class Rows:
    """A label's rows in a folder's tables and the settings digests they recorded."""

    count: int = 0
    digests: set[str] = field(default_factory=set)


def table_rows(folder: Path, tables: Sequence[RowTable]) -> dict[str, Rows]:
    """Per label, the rows of the folder's tables (read with only the columns needed, so
    that a check over every folder stays fast)."""
    rows: dict[str, Rows] = {}
    for table in tables:
        for path in sorted(folder.glob(table.pattern)):
            columns = [table.label, *table.qualifiers] + ([table.digest] if table.digest else [])
            frame = pd.read_csv(path, usecols=lambda c, wanted=columns: c in wanted, dtype=str)
            if table.label not in frame:
                continue
            for label, group in frame.groupby(_labels(frame, table), sort=False):
                held = rows.setdefault(str(label), Rows())
                held.count += len(group)
                if table.digest:
                    held.digests |= _digests(group, table.digest)
    return rows


def _labels(frame: pd.DataFrame, table: RowTable) -> pd.Series:
    """Each row's label: its label column, with the table's qualifiers
    (:func:`~studies.publish.reference.qualified`; a missing one reads as empty)."""
    labels = frame[table.label].fillna("")
    for column in table.qualifiers:
        values = frame[column].fillna("") if column in frame else ""
        labels = labels + f" {column}=" + values
    return labels


def _digests(group: pd.DataFrame, column: str) -> set[str]:
    """The settings digests a table's rows recorded: a failed run, which never built its
    controller, records none; a table without the column gets :data:`NOT_RECORDED`."""
    if column not in group:
        return {NOT_RECORDED}
    return {d for d in group[column].fillna("") if d}


def unavailable_reason(name: str) -> str:
    """Why controller ``name`` cannot run here, in one line."""
    entry = controllers.spec(name)
    if name in controllers.available(include_benchmark=True):
        return "not run here"
    try:  # not available: refused before anything is built, with the reason and a hint
        controllers.make(name)
    except controllers.ControllerNotAvailable as exc:
        return str(exc)
    except Exception as exc:  # any other failure to build is the reason too
        return f"{type(exc).__name__}: {exc}"
    return f"not run (install hint: {entry.install_hint})" if entry.install_hint else "not run"


def controller_records(
    entries: Sequence[Entry], rows: Mapping[str, Rows], made: Made, check_runs: bool
) -> dict[str, dict[str, Any]]:
    """The ``controllers`` block. With ``check_runs``, a digest the runs recorded that is
    not the one resolved here is a :class:`PublishError`: the currency check would then
    compare the wrong figure."""
    records: dict[str, dict[str, Any]] = {}
    installed = set(controllers.available(include_benchmark=True))
    for entry in entries:
        digest = entry_digest(entry)
        held = rows.get(entry.label, Rows())
        recorded = held.digests - {digest}
        if check_runs and recorded:
            raise PublishError(
                f"{entry.label}: its runs recorded settings digest(s) {', '.join(sorted(recorded))}"
                f", but its settings resolve to {digest} without building it "
                "(studies.publish.digests does not know how this controller resolves them)"
            )
        record: dict[str, Any] = {
            "controller": entry.controller,
            "settings": normalised(dict(entry.settings)),
            "digest": digest,
            "rows": held.count,
        }
        if entry.label in made.unavailable:
            record["unavailable"] = made.unavailable[entry.label]
        elif held.count == 0 and entry.controller not in installed:
            record["unavailable"] = unavailable_reason(entry.controller)
        records[entry.label] = record
    return records


def read_manifest(folder: Path) -> dict[str, Any] | None:
    """The whole manifest of a folder (not only its study); ``None`` if unreadable."""
    try:
        data = json.loads((folder / MANIFEST_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def write_manifest(folder: Path, manifest: Mapping[str, Any]) -> None:
    with replaced_atomically(folder / MANIFEST_FILE) as tmp:
        tmp.write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n", encoding="utf-8")


def publication_record(study: ReferenceStudy, ctx: Context, made: Made, folder: Path) -> dict:
    """The fields publishing adds to ``folder``'s manifest (see the module's docstring)."""
    rows = table_rows(folder, study.tables)
    check_runs = any(t.digest for t in study.tables)
    provenance = manifest_record(ctx.command, ctx.dirty)
    provenance["study_command"] = made.study_command
    return {
        PROFILE_KEY: ctx.profile,
        PROVENANCE_KEY: provenance,
        CONTROLLERS_KEY: controller_records(
            study.profile_entries(ctx.quick), rows, made, check_runs
        ),
    }


def annotate(folder: Path, study: ReferenceStudy, ctx: Context, made: Made) -> None:
    """Add the publication's fields to the manifest the study wrote into ``folder``."""
    manifest = read_manifest(folder)
    if manifest is None:
        raise PublishError(f"{folder}: the study left no readable {MANIFEST_FILE}")
    manifest.update(publication_record(study, ctx, made, folder))
    write_manifest(folder, manifest)
