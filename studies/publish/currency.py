"""Whether the published folders still describe today's code, without rerunning anything.

A reference folder is current when its manifest was written by a full publication, it
holds a row for every controller today's code puts in the study (or records why one
could not run), and each controller's recorded settings digest, in the manifest and in
every run of its run tables, is the digest of the settings today's code resolves for it
(:mod:`studies.publish.digests`: a changed default horizon, preset or registry entry
changes it). A folder under ``results/`` that is not one of the reference studies is
stale too: the curated set holds the reference studies' folders only. A reference study
with no folder yet is listed by ``--check`` (``require_all``); the currency test passes
over it, since the results page says "not yet published" for it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from studies.publish.catalog import REFERENCE_STUDIES
from studies.publish.digests import Entry, entry_digest
from studies.publish.manifest import (
    CONTROLLERS_KEY,
    PROFILE_KEY,
    Rows,
    read_manifest,
    table_rows,
)
from studies.publish.reference import ReferenceStudy
from studies.runner.folder import OLD_SUFFIX, PARTIAL_SUFFIX


def _today(entries: Sequence[Entry]) -> tuple[dict[str, str], list[str]]:
    """Each entry's digest today; the entries whose settings no longer resolve."""
    digests: dict[str, str] = {}
    broken: list[str] = []
    for entry in entries:
        try:
            digests[entry.label] = entry_digest(entry)
        except Exception as exc:  # an unknown controller, a preset that is gone
            broken.append(f"{entry.label} ({type(exc).__name__}: {exc})")
    return digests, broken


def _digest_problems(
    records: Mapping[str, Any], today: Mapping[str, str], rows: Mapping[str, Rows]
) -> list[str]:
    changed = [
        f"{label} (recorded {records[label].get('digest')!r}, today {digest!r})"
        for label, digest in today.items()
        if label in records and records[label].get("digest") != digest
    ]
    in_runs = [
        f"{label} ({', '.join(sorted(other))})"
        for label, digest in today.items()
        if label in rows and (other := rows[label].digests - {digest})
    ]
    problems = []
    if changed:
        problems.append("settings changed for " + ", ".join(changed))
    if in_runs:
        problems.append("runs recorded other settings digests for " + ", ".join(in_runs))
    return problems


def _row_problems(
    records: Mapping[str, Any], expected: Sequence[str], rows: Mapping[str, Rows]
) -> list[str]:
    missing = [label for label in expected if label not in records]
    gone = [label for label in records if label not in expected]
    empty = [
        label
        for label in expected
        if label in records
        and "unavailable" not in records[label]
        and rows.get(label, Rows()).count == 0
    ]
    problems = []
    if missing:
        problems.append("no rows for " + ", ".join(missing) + " (new to the study)")
    if empty:
        problems.append("no rows in its tables for " + ", ".join(empty))
    if gone:
        problems.append("rows of controllers no longer in the study: " + ", ".join(gone))
    return problems


def folder_problems(folder: Path, study: ReferenceStudy) -> list[str]:
    """What makes ``folder`` (a publication of ``study``) stale; empty when current."""
    manifest = read_manifest(folder)
    if manifest is None:
        return ["no readable manifest.json"]
    records = manifest.get(CONTROLLERS_KEY)
    if not isinstance(records, dict):
        return ["its manifest records no settings digests (it was not made by studies.publish)"]
    problems = []
    if manifest.get(PROFILE_KEY) != "full":
        problems.append(f"made with the {manifest.get(PROFILE_KEY)!r} profile, a smoke run")
    entries = study.entries()
    today, broken = _today(entries)
    if broken:
        problems.append("settings no longer resolve for " + ", ".join(broken))
    rows = table_rows(folder, study.tables)
    problems += _digest_problems(records, today, rows)
    problems += _row_problems(records, [e.label for e in entries], rows)
    return problems


def _is_study_folder(path: Path) -> bool:
    """A folder of results (not a study still being written, nor a hidden one)."""
    hidden = path.name.startswith(".")
    in_progress = path.name.endswith((PARTIAL_SUFFIX, OLD_SUFFIX))
    return path.is_dir() and not hidden and not in_progress


def unpublished(
    results_dir: Path, studies: Sequence[ReferenceStudy] = REFERENCE_STUDIES
) -> list[str]:
    """The reference studies that have no folder under ``results_dir``."""
    return [s.name for s in studies if not (results_dir / s.name).is_dir()]


def stale_folders(
    results_dir: Path,
    studies: Sequence[ReferenceStudy] = REFERENCE_STUDIES,
    require_all: bool = True,
) -> list[str]:
    """One line per stale folder under ``results_dir``: the folder, what is stale (the
    controllers by name) and the command that regenerates it. With ``require_all`` every
    one of ``studies`` must be there (a missing one is a line too); a folder that is none
    of them is stale as well."""
    lines = []
    for study in studies:
        folder = results_dir / study.name
        if not folder.is_dir() and not require_all:
            continue
        problems = folder_problems(folder, study) if folder.is_dir() else ["missing"]
        if problems:
            lines.append(f"{folder}: {'; '.join(problems)}; regenerate with `{study.command}`")
    known = {s.name for s in (*REFERENCE_STUDIES, *studies)}
    if results_dir.is_dir():
        for path in sorted(results_dir.iterdir()):
            if _is_study_folder(path) and path.name not in known:
                lines.append(
                    f"{path}: not one of the reference studies ({', '.join(sorted(known))}); "
                    "remove it (git history keeps it)"
                )
    return lines
