"""The report's section on the peer toolkits: each beside its project counterpart built
with the same preset, per preset, in tables of their own (never the main ones)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from studies.report.sections import failed_runs_lines, raised_steps_lines
from studies.report.tables import (
    NOT_MEASURED,
    ReportTable,
    TableExports,
    accuracy_report_table,
    compute_report_table,
    format_number,
    reliability_report_table,
    table_lines,
)

PEERS_DOC = "docs/peers.md"
"""Where the peer toolkits and how each writes the problem are described."""
VERSUS_HEADING = "## Versus the toolkits"


@dataclass(frozen=True)
class PeerPair:
    """A peer toolkit's rows and the project controller's rows it is compared with, both
    solving the problem of one preset."""

    peer: str
    """The peer's row label."""
    preset: str
    """The preset both sides were built with."""
    project: str | None
    """The counterpart's row label (``NAME@PRESET`` when it ran for this comparison only);
    ``None`` where none ran here."""
    note: str = ""
    """Why there is no counterpart (not installed here, none recorded)."""


@dataclass(frozen=True, eq=False)
class Versus:
    """The peer comparison of a study: its pairs and the tables holding their rows (the
    main tables leave these rows out)."""

    pairs: tuple[PeerPair, ...]
    summary: pd.DataFrame
    """The summary rows of every peer and counterpart (a label may sit in the main
    summary too, when the study's own preset is the peers')."""
    runs: pd.DataFrame
    """Their runs."""


def paired_difference(runs: pd.DataFrame, project: str, peer: str) -> tuple[float, float, int]:
    """Mean and standard error of the project's aligned error minus the peer's over the
    seeds both ran successfully (common random numbers: the same noise per seed), and how
    many seeds that is; the standard error is NaN with fewer than two seeds."""
    ok = runs[runs["status"] == "ok"]
    errors = ok.pivot_table(
        index="seed", columns="controller", values="aligned_error_trans", aggfunc="first"
    )
    if project not in errors or peer not in errors:
        return math.nan, math.nan, 0
    diff = (errors[project] - errors[peer]).dropna().to_numpy(dtype=float)
    if diff.size == 0:
        return math.nan, math.nan, 0
    sem = float(np.std(diff, ddof=1) / np.sqrt(diff.size)) if diff.size > 1 else math.nan
    return float(np.mean(diff)), sem, int(diff.size)


def _pair_row(peer: str, project: str, summary: pd.DataFrame, runs: pd.DataFrame) -> list[str]:
    """Peer, counterpart, the ratio of their median warm steps and the paired error."""
    ratio = math.nan
    if peer in summary.index and project in summary.index:
        ratio = float(summary.loc[project, "step_time_median"]) / float(
            summary.loc[peer, "step_time_median"]
        )
    mean, sem, seeds = paired_difference(runs, project, peer)
    difference = NOT_MEASURED
    if np.isfinite(mean):  # as peers.versus writes it: signed, to the accuracy table's 0.01
        spread = f"{sem:.2f}" if np.isfinite(sem) else NOT_MEASURED  # one seed: no spread
        difference = f"{mean:+.2f} ± {spread}"
    return [f"`{peer}`", f"`{project}`", format_number(ratio, 3), difference, str(seeds)]


PAIR_HEADER = (
    "peer",
    "project counterpart",
    "step median, project / peer",
    "aligned trans [m], project - peer",
    "common seeds",
)


def _preset_lines(
    preset: str, pairs: Sequence[PeerPair], versus: Versus, exports: TableExports | None
) -> list[str]:
    """One preset's subsection: the summary tables of its peers and counterparts alone,
    then each pair's time ratio and paired error difference."""
    labels: list[str] = []
    for pair in pairs:
        labels += [pair.peer] + ([pair.project] if pair.project else [])
    labels = [label for label in dict.fromkeys(labels) if label in versus.summary.index]
    summary = versus.summary.loc[labels]
    runs = versus.runs[versus.runs["controller"].isin(labels).to_numpy()]
    stem = f"versus-{preset}"
    lines = [f"### On preset `{preset}`", ""]
    if not summary.empty:
        lines += [
            *table_lines(accuracy_report_table(summary, f"{stem}-accuracy"), exports),
            "",
            *table_lines(compute_report_table(summary, f"{stem}-compute"), exports),
            "",
            *table_lines(reliability_report_table(summary, f"{stem}-reliability"), exports),
            "",
        ]
    rows = [
        _pair_row(p.peer, p.project, versus.summary, versus.runs)
        for p in pairs
        if p.project is not None
    ]
    if rows:
        lines += [
            "Each pair on the same seeds: the time ratio of the median warm step (below 1: "
            "the project is faster) and the aligned error's difference, mean ± standard "
            "error over the seeds both ran (negative: the project tracks better).",
            "",
            *table_lines(ReportTable(f"{stem}-pairs", PAIR_HEADER, rows), exports),
            "",
        ]
    lines += [f"- `{p.peer}`: {p.note}" for p in pairs if p.project is None]
    if any(p.project is None for p in pairs):
        lines.append("")
    lines += failed_runs_lines(runs, exports, f"{stem}-failed_runs")
    return lines + raised_steps_lines(runs, exports, f"{stem}-raised_steps")


def versus_section(versus: Versus | None, exports: TableExports | None = None) -> list[str]:
    """The peer toolkits, each beside the project controller of the same method built
    with the same preset, per preset: their own tables, never the main ones (a peer's
    default preset is not the project's, so its rows solve another problem)."""
    if versus is None or not versus.pairs:
        return []
    presets = list(dict.fromkeys(p.preset for p in versus.pairs))
    lines = [
        VERSUS_HEADING,
        "",
        f"The peer toolkits (family `peer`, {PEERS_DOC}) write no heading-aware margin and "
        "no hard obstacle rows, which the project's default preset has, so each runs on a "
        f"preset of its own (here {', '.join(f'`{p}`' for p in presets)}) and is left out "
        "of the tables above. Here each is set beside its project counterpart (the same "
        "method: `studies.peers.versus.PAIRS`) built with the same preset, "
        "labelled `NAME@PRESET` where it ran for this comparison only; both meet the same "
        "seeds and noise. The columns are those of the tables above.",
        "",
    ]
    for preset in presets:
        pairs = [p for p in versus.pairs if p.preset == preset]
        lines += _preset_lines(preset, pairs, versus, exports)
    return lines
