"""The peer comparison: ``python -m studies.peers.versus`` into its folder.

Writes ``versus.txt`` (the script's log), ``timings.csv`` (one row per controller that
ran: step time median / p95, the solver's own median, setup, steps not ok, aligned error
mean and spread) and ``summary.csv`` (one row per pair of
:data:`~studies.peers.versus.PAIRS`: both medians, the time ratio project /
peer against its target, both aligned errors and their paired difference; a pair whose
toolkit is not installed here is a row with ``status`` ``unavailable`` and the reason).
Every row, peer or project, solves the peers' default problem (their preset).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from studies.peers import versus
from studies.publish.capture import Recorder, printed, recording
from studies.publish.manifest import unavailable_reason
from studies.publish.reference import Context, Made, ReferenceStudy, versus_entry
from studies.publish.runs import call_main, own_folder
from studies.report.provenance import command_text

COMMAND = ("python", "-m", "studies.peers.versus")
FULL_ARGS = ("--seed", "10", "--repeats", "2", "--accuracy-seeds", "0-9")
QUICK_ARGS = ("--seed", "10", "--repeats", "1", "--accuracy-seeds", "0-1")
LOG_FILE = "versus.txt"
TIMINGS_FILE = "timings.csv"
SUMMARY_FILE = "summary.csv"


@dataclass(frozen=True)
class Measured:
    """What ``versus`` measured, by row label: step timings and aligned errors."""

    times: dict[str, Any]
    errors: dict[str, Any]

    @classmethod
    def from_recorder(cls, recorder: Recorder) -> Measured:
        def merged(name: str) -> dict[str, Any]:
            return {k: v for result in recorder.results(name) for k, v in result.items()}

        return cls(merged("measure_timing"), merged("measure_accuracy"))


TIMING_COLUMNS = (
    "controller",
    "median_ms",
    "p95_ms",
    "solver_reported_median_ms",
    "setup_s",
    "not_ok_steps",
    "aligned_error_mean",
    "aligned_error_std",
)


def timings_table(measured: Measured) -> pd.DataFrame:
    rows = []
    for label, t in measured.times.items():
        e = np.asarray(measured.errors.get(label, []), dtype=float)
        rows.append(
            {
                "controller": label,
                "median_ms": t.median_ms,
                "p95_ms": t.p95_ms,
                "solver_reported_median_ms": t.solver_reported_median_ms,
                "setup_s": t.setup_s,
                "not_ok_steps": t.not_ok_steps,
                "aligned_error_mean": float(np.mean(e)) if e.size else math.nan,
                "aligned_error_std": float(np.std(e, ddof=1)) if e.size > 1 else math.nan,
            }
        )
    return pd.DataFrame(rows, columns=list(TIMING_COLUMNS))


def pair_row(
    peer: str, project: str, target: float | None, measured: Measured, reasons: dict[str, str]
) -> dict[str, Any]:
    """One pair of ``versus.PAIRS``: both sides' figures, or why it was not compared."""
    times, errors = measured.times, measured.errors
    row: dict[str, Any] = {
        "peer": peer,
        "project": project,
        "preset": versus_entry(peer).settings["preset"],
        "target": target,
    }
    if peer not in times or project not in times:
        # the peer's reason first: a project controller did not run because its peer did not
        why = reasons.get(peer) or reasons.get(project, "not run")
        row.update(status="unavailable", reason=why)
        return row
    ratio = times[project].median_ms / times[peer].median_ms
    mean, sem = versus.paired_difference(errors[project], errors[peer])
    row.update(
        status="compared",
        reason="",
        project_median_ms=times[project].median_ms,
        peer_median_ms=times[peer].median_ms,
        time_ratio=ratio,
        met=None if target is None else bool(ratio <= target),
        project_error=float(np.mean(errors[project])),
        peer_error=float(np.mean(errors[peer])),
        error_difference=mean,
        error_difference_se=sem,
        error_equal_or_lower=versus.equal_or_lower(mean, sem),
        peer_setup_s=times[peer].setup_s,
    )
    return row


def _unavailable(labels: list[str], ran: set[str]) -> dict[str, str]:
    """Why each label that did not run did not: its toolkit's reason, or (a project
    controller) that none of its peers is installed here."""
    reasons: dict[str, str] = {}
    for label in labels:
        if label in ran:
            continue
        entry = versus_entry(label)
        reason = unavailable_reason(entry.controller)
        reasons[label] = (
            f"{label}: {reason}"
            if reason != "not run here"
            else f"{label}: not run (the peer it is compared with is not installed here)"
        )
    return reasons


def make(study: ReferenceStudy, ctx: Context) -> Made:
    argv = list(QUICK_ARGS if ctx.quick else FULL_ARGS)
    command = command_text([*COMMAND, *argv])
    identity = {"kind": "peers-versus", "command": command}
    with own_folder(study, ctx, identity) as folder:
        with recording(versus, "measure_timing", "measure_accuracy") as recorder, printed() as log:
            call_main(versus.main, argv, command)
        (folder / LOG_FILE).write_text(log.getvalue(), encoding="utf-8")
        measured = Measured.from_recorder(recorder)
        timings_table(measured).to_csv(folder / TIMINGS_FILE, index=False)
        reasons = _unavailable([e.label for e in study.entries()], set(measured.times))
        pairs = [pair_row(p, q, t, measured, reasons) for p, q, t in versus.PAIRS]
        pd.DataFrame(pairs).to_csv(folder / SUMMARY_FILE, index=False)
    return Made(study_command=command, unavailable=reasons)
