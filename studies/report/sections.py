"""The report's sections, one function each: header, settings, accuracy, compute,
reliability, the peer toolkits against their project counterparts, and figures.

Each section that shows a table takes the report's
:class:`~studies.report.tables.TableExports` (``exports``), which also writes the table
as CSV and LaTeX and links those files under it; without one the section is Markdown
only."""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from mpc_zoo.model import Problem
from studies.report.provenance import Provenance
from studies.report.tables import (
    NOT_MEASURED,
    ReportTable,
    TableExports,
    accuracy_report_table,
    compute_report_table,
    format_count,
    format_ms,
    format_number,
    format_percent,
    format_positive,
    reliability_report_table,
    table_lines,
)
from studies.runner.summary import time_breakdown

BREAKDOWN_FIGURE = "Where each step's time goes"
"""The caption of the stacked-bar figure of the time breakdown: a figure under this caption
is shown in the compute section, beside its table, rather than among the figures."""

COURSE_REFERENCE = (144.41, 45.18)
"""docs/problem.md: baseline-p in the course loop with seed 10 (error_trans, error_rot)."""

PROBLEM_DOC = "docs/problem.md"
"""Where the problem statement and its scoring live, in the repository."""

NOISE_MODE_SENTENCES: dict[str, str] = {
    "crn": "common random numbers: each seed's whole noise sequence is drawn up front from "
    "`numpy.random.default_rng(seed)`, so every controller meets the same noise per seed",
    "course": "the public course loop's draws: `np.random.seed(seed)`, then `normal(0, "
    "sigma_xy, 2)` and `normal(0, sigma_theta, 1)` each step (from a private legacy "
    "`RandomState`, the same stream), so every controller meets the same noise per seed, "
    "the noise public write-ups of this problem saw",
    "off": "no motion noise",
}
"""What each noise mode of ``mpc_zoo.simulate`` means, in the report's words."""


def noise_mode_sentence(mode: str) -> str:
    """The settings line for a noise mode: ``noise mode `crn` (common random numbers...)``."""
    try:
        meaning = NOISE_MODE_SENTENCES[mode]
    except KeyError:
        raise ValueError(
            f"unknown noise mode {mode!r}; known: {', '.join(NOISE_MODE_SENTENCES)}"
        ) from None
    return f"noise mode `{mode}`: {meaning}"


# -- sections ------------------------------------------------------------------------------
def header_section(
    title: str,
    env: Mapping[str, Any],
    made_by: Provenance,
    elapsed_s: float | None = None,
    exports: TableExports | None = None,
) -> list[str]:
    """The title and the table of what made the study and where it ran."""
    if made_by.commit is None:
        commit = "not a git checkout"
    else:
        state = {True: "tracked files modified", False: "clean", None: "state unknown"}
        commit = f"`{made_by.commit}` ({state[made_by.dirty]})"
    command = f"`{made_by.command}`" if made_by.command else NOT_MEASURED
    rows = [
        ["mpc_zoo", made_by.version],
        ["Git commit", commit],
        ["Command", command.replace("|", "/")],
        ["Date", env["date"]],
        ["CPU", env["cpu"]],
        ["Numerics platform", env.get("numerics", NOT_MEASURED)],
        ["Cores", f"{env['cores']} ({env['usable_cores']} usable)"],
        ["Platform", env["platform"]],
        ["Python", env["python"]],
        *([name, version] for name, version in env["libraries"].items()),
        ["qpsolvers backends", ", ".join(env["qpsolvers_backends"]) or "none"],
    ]
    if elapsed_s is not None:
        rows.append(["Study wall time", f"{elapsed_s:.1f} s"])
    # the Markdown header is blank (a list of facts); the files name their two columns
    table = ReportTable("provenance", ("", ""), rows, export_header=("item", "value"))
    return [f"# {title}", "", *table_lines(table, exports), ""]


def _settings_rows(
    controller_info: Mapping[str, Mapping[str, Any]],
) -> tuple[list[list[str]], list[str]]:
    """One row per controller; the resolved settings, long and shared by whole families,
    are named once (S1, S2, ...) and listed below the table."""
    rows = []
    labels: dict[str, str] = {}
    for name, info in controller_info.items():
        passed = {**dict(info.get("registered_settings", {})), **dict(info.get("settings", {}))}
        resolved = info.get("controller_settings") or {}
        label = ""
        if resolved:
            text = json.dumps(resolved, default=repr)
            label = labels.setdefault(text, f"S{len(labels) + 1}")
        rows.append(
            [
                f"`{name}`",
                str(info.get("family", "")),
                str(info.get("description", "")).replace("|", "/"),
                "`" + json.dumps(passed, default=repr) + "`" if passed else "defaults",
                label,
            ]
        )
    legend = [f"- **{label}**: `{text}`" for text, label in labels.items()]
    return rows, legend


def settings_section(
    config_lines: Sequence[str],
    controller_info: Mapping[str, Mapping[str, Any]],
    noise_mode: str | None = None,
    exports: TableExports | None = None,
) -> list[str]:
    """The study's configuration, the noise mode in words and each controller's settings."""
    lines = ["## Settings", ""]
    if noise_mode is not None:
        lines.append(f"- {noise_mode_sentence(noise_mode)}")
    lines += [*(f"- {line}" for line in config_lines), ""]
    rows, legend = _settings_rows(controller_info)
    header = ["controller", "family", "description", "settings passed", "resolved settings"]
    lines += [*table_lines(ReportTable("settings", header, rows), exports), ""]
    if legend:
        lines += ["Resolved settings:", "", *legend, ""]
    return lines


def _noise_floor_lines(problem: Problem, floor: float) -> list[str]:
    if floor <= 0:
        return ["No motion noise in this scenario: the noise floor is 0.", ""]
    return [
        f"**Reference line: noise floor {floor:.2f} m** of aligned translational error over "
        f"{problem.n_steps} steps ({PROBLEM_DOC}: one step of noise alone moves the robot by "
        f"sigma·sqrt(pi/2) = {floor / problem.n_steps:.3f} m on average, so the floor grows "
        "with the episode's length).",
        "",
    ]


def _reproduction_lines(reproduction: tuple[float, float] | None) -> list[str]:
    if reproduction is None:
        return []
    trans, rot = reproduction
    ok = abs(trans - COURSE_REFERENCE[0]) < 0.01 and abs(rot - COURSE_REFERENCE[1]) < 0.01
    return [
        "**Reproduction check** (`baseline-p` in the public course loop, seed 10): "
        f"error_trans = {trans:.2f}, error_rot = {rot:.2f}; {PROBLEM_DOC} gives "
        f"{COURSE_REFERENCE[0]:.2f} / {COURSE_REFERENCE[1]:.2f} "
        f"({'reproduced' if ok else 'NOT reproduced'}).",
        "",
    ]


def accuracy_section(
    summary: pd.DataFrame,
    problem: Problem,
    floor: float,
    reproduction: tuple[float, float] | None = None,
    exports: TableExports | None = None,
) -> list[str]:
    """Tracking error and safety per controller, the noise floor and the course check."""
    return [
        "## Accuracy and safety",
        "",
        "Mean ± sample standard deviation (ddof 1) over the seeds of the successful runs "
        f"({NOT_MEASURED}: not measured, e.g. the spread of a single seed). The *aligned* "
        "error (x_{t+1} against r_{t+1}) is the honest tracking error, the *course* error "
        "(x_{t+1} against r_t) is the figure public write-ups of this problem quote "
        f"({PROBLEM_DOC}). Collision and outside-map steps are totals over all seeds, the "
        "clearance the smallest over all seeds (negative: inside an obstacle). "
        "Impossible-state steps are steps whose current state was already inside an "
        "obstacle or outside the map, flagged by the controller.",
        "",
        *table_lines(accuracy_report_table(summary), exports),
        "",
        *_noise_floor_lines(problem, floor),
        *_reproduction_lines(reproduction),
    ]


def _setup_origin(setup: Mapping[str, Any]) -> str:
    """Whether this run built its cached parts or loaded them (GPI: tables and solution)."""
    tables, solution = setup.get("tables_cached"), setup.get("solution_cached")
    if tables is None and solution is None:
        loaded = setup.get("loaded_from_cache")  # the single flag: everything or not
        if loaded is None:
            return NOT_MEASURED
        return "loaded from cache" if loaded else "built now"
    if tables and solution:
        return "loaded from cache"
    return "tables loaded, solved now" if tables else "built now"


def _cold_setup_rows(controller_info: Mapping[str, Mapping[str, Any]]) -> list[list[str]]:
    """Controllers that cache their one-off build (GPI): this run's setup beside the cold
    build's, so that a run that loaded the cache reports the same cold figures as one that
    built it."""
    rows = []
    for name, info in controller_info.items():
        setup = dict(info.get("setup_info") or {})
        if not any(key.startswith("cold_") for key in setup):
            continue
        origin = _setup_origin(setup)
        memory = setup.get("peak_memory")
        cold_memory = setup.get("cold_peak_memory")
        rows.append(
            [
                f"`{name}`",
                origin,
                format_positive(setup.get("setup_time")),
                format_positive(memory / 2**20 if memory is not None else None, 1),
                format_positive(setup.get("cold_build_time")),
                format_positive(setup.get("cold_solve_time")),
                format_positive(setup.get("cold_setup_time")),
                format_positive(cold_memory / 2**20 if cold_memory is not None else None, 1),
            ]
        )
    return rows


COLD_SETUP_HEADER = (
    "controller",
    "this run",
    "setup this run [s]",
    "peak memory this run [MB]",
    "cold build [s]",
    "cold solve [s]",
    "cold setup [s]",
    "cold peak memory [MB]",
)


def _setup_details(
    controller_info: Mapping[str, Mapping[str, Any]], exports: TableExports | None = None
) -> list[str]:
    """What controllers reported about their one-off setup, as reported (non-zero keys)."""
    rows = []
    for name, info in controller_info.items():
        setup = {k: v for k, v in dict(info.get("setup_info") or {}).items() if v}
        if setup:
            items = ", ".join(
                f"{k} = {v / 2**20:.1f} MB"
                if "memory" in k
                else f"{k} = {format_number(float(v), 3)}"
                for k, v in setup.items()
            )
            rows.append([f"`{name}`", items])
    if not rows:
        return []
    return [
        "### Setup details (first run of each controller, as it reported them; times in s)",
        "",
        *table_lines(ReportTable("setup_details", ["controller", "setup_info"], rows), exports),
        "",
    ]


BREAKDOWN_HEADER = (
    "controller",
    "step median [ms]",
    "solver [ms]",
    "fill/update [ms]",
    "rest [ms]",
    "solver share",
    "fill/update share",
    "rest share",
    "steps with rest < 0",
)


def _part_cells(milliseconds: float, share: float, absent_as_dash: bool) -> tuple[str, str]:
    if absent_as_dash and not milliseconds > 0:  # 0: the controller has no such part
        return NOT_MEASURED, NOT_MEASURED
    return f"{milliseconds:.3g}", format_percent(share, 0)


def breakdown_report_table(summary: pd.DataFrame) -> ReportTable | None:
    """Median solver, fill/update and rest time per warm step and their shares, one row
    per controller with a measured breakdown; None when none has one (a summary without
    the per-step table). A dash: the controller has no solver or no per-step fill."""
    rows = []
    for name, row in time_breakdown(summary).iterrows():
        solve = _part_cells(row["solve_ms"], row["solve_share"], absent_as_dash=True)
        build = _part_cells(row["build_ms"], row["build_share"], absent_as_dash=True)
        rest = _part_cells(row["rest_ms"], row["rest_share"], absent_as_dash=False)
        negative = row["negative_rest_steps"]
        rows.append(
            [
                f"`{name}`",
                format_ms(row["step_ms"] / 1e3),
                solve[0],
                build[0],
                rest[0],
                solve[1],
                build[1],
                rest[1],
                format_count(negative) + (" **(timing bug)**" if negative > 0 else ""),
            ]
        )
    return ReportTable("time_breakdown", BREAKDOWN_HEADER, rows) if rows else None


def breakdown_table(summary: pd.DataFrame) -> str | None:
    """:func:`breakdown_report_table` as Markdown."""
    table = breakdown_report_table(summary)
    return None if table is None else table.markdown()


def breakdown_lines(
    summary: pd.DataFrame,
    figure: Path | None = None,
    report_dir: Path | None = None,
    exports: TableExports | None = None,
) -> list[str]:
    """The time breakdown's subsection: its table, the steps with a negative rest named,
    and the stacked-bar figure when there is one."""
    table = breakdown_report_table(summary)
    if table is None:
        return []
    lines = [
        "### Where each step's time goes",
        "",
        "Each warm step split into the solver call, the problem's fill/update and the rest "
        "(step - solver - fill: Python overhead such as argument checks, conversions and "
        "the plan's bookkeeping). Medians over every warm step of every successful run, so "
        "the three need not add up to the median step; the shares are of their sum. The "
        "rest is clipped at 0: build and solve are nested spans of the step on one clock, so "
        "a step whose rest is negative is a timing bug, counted in the last column.",
        "",
        *table_lines(table, exports),
        "",
    ]
    rows = time_breakdown(summary)
    negative = rows[rows["negative_rest_steps"] > 0]
    if not negative.empty:
        names = ", ".join(
            f"`{name}` ({int(count)})" for name, count in negative["negative_rest_steps"].items()
        )
        lines += [f"**Timing bug: steps whose solver and fill exceed the step**: {names}.", ""]
    if figure is not None:
        heading = "#### One stacked bar per controller"
        lines += _figure_lines(BREAKDOWN_FIGURE, figure, report_dir or Path("."), heading)
    return lines


COLD_SEEDS_SHOWN = 8
"""How many cold seeds per controller the report names (the run table flags them all)."""


def cold_runs_lines(runs: pd.DataFrame | None) -> list[str]:
    """One line naming the runs that ran cold (the run table's ``cold`` flag), per
    controller; nothing for a table without the flag."""
    if runs is None or "cold" not in runs or runs.empty:
        return []
    cold = runs[runs["cold"].astype(bool).to_numpy()]
    parts = []
    for controller, group in cold.groupby("controller", sort=False):
        seeds = list(dict.fromkeys(int(seed) for seed in group["seed"]))
        shown = ", ".join(str(seed) for seed in seeds[:COLD_SEEDS_SHOWN])
        if len(seeds) > COLD_SEEDS_SHOWN:
            shown += f" and {len(seeds) - COLD_SEEDS_SHOWN} more"
        parts.append(f"`{controller}` seed{'s' if len(seeds) > 1 else ''} {shown}")
    return [
        "Cold runs, the first of their controller in the process that ran them, whose "
        "times hold that process's one-off costs (imports, loading compiled code, a "
        f"solver's first calls): {'; '.join(parts) or 'none'}.",
        "",
    ]


def compute_section(
    summary: pd.DataFrame,
    controller_info: Mapping[str, Mapping[str, Any]],
    breakdown_figure: Path | None = None,
    report_dir: Path | None = None,
    runs: pd.DataFrame | None = None,
    exports: TableExports | None = None,
) -> list[str]:
    """Step, solve and build times, iterations, setup and memory; which ``runs`` ran cold;
    where a step's time goes (with its figure, linked relative to ``report_dir``); the
    one-off setup."""
    lines = [
        "## Compute",
        "",
        "Step time is the wall time of the controller's whole `step` call; solve time the "
        "time inside the numerical solver and build time the per-step problem build or "
        "fill, both measured on the same clock as spans inside the step. *Solver-reported* "
        "is the solver's own figure for its solve, a different clock, shown apart "
        f"({NOT_MEASURED}: the solver reports none). "
        "Percentiles pool every warm step (t >= 1) of every successful run; the first "
        "(cold) step is its median over seeds. Iterations and setup are mean ± std over "
        "seeds; setup is the one-off build (for GPI: building and solving the MDP, or "
        "loading it from the cache) and peak memory its largest over seeds "
        f"({NOT_MEASURED}: the controller does not report it).",
        "",
        *table_lines(compute_report_table(summary), exports),
        "",
        *cold_runs_lines(runs),
        *breakdown_lines(summary, breakdown_figure, report_dir, exports),
    ]
    cold = _cold_setup_rows(controller_info)
    if cold:
        lines += [
            "### One-off setup, cold and this run",
            "",
            "A cached build is timed when it is first made; *cold* is that build, the same "
            "whether this run built it or loaded it.",
            "",
            *table_lines(ReportTable("cold_setup", COLD_SETUP_HEADER, cold), exports),
            "",
        ]
    return lines + _setup_details(controller_info, exports)


MESSAGE_CHARS = 300
"""How much of an error message a report table shows (the run table keeps all of it)."""


def _message_cell(text: Any) -> str:
    return str(text).replace("|", "/").replace("\n", " ")[:MESSAGE_CHARS]


def raised_steps_lines(
    runs: pd.DataFrame, exports: TableExports | None = None, name: str = "raised_steps"
) -> list[str]:
    """The successful runs in which some steps raised inside the controller: how many,
    and the first one's message (failed runs are listed with theirs apart)."""
    if "exception_steps" not in runs or "first_exception" not in runs:
        return []  # a run table from before the counts were recorded
    counts = pd.to_numeric(runs["exception_steps"], errors="coerce").fillna(0)
    raised = runs[(counts > 0).to_numpy() & (runs["status"] != "failed").to_numpy()]
    if raised.empty:
        return []
    rows = [
        [
            f"`{r.controller}`",
            str(r.seed),
            f"{int(r.exception_steps)} of {int(r.n_steps)}",
            _message_cell(r.first_exception),
        ]
        for r in raised.itertuples()
    ]
    return [
        "### Runs with steps that raised",
        "",
        "Each such step is a failed step that applied the safe control; the run went on.",
        "",
        *table_lines(
            ReportTable(name, ["controller", "seed", "steps that raised", "first exception"], rows),
            exports,
        ),
        "",
    ]


def failed_runs_lines(
    runs: pd.DataFrame, exports: TableExports | None = None, name: str = "failed_runs"
) -> list[str]:
    """Every failed run with its message."""
    failed = runs[runs["status"] == "failed"]
    if failed.empty:
        return []
    rows = [[f"`{r.controller}`", str(r.seed), _message_cell(r.error)] for r in failed.itertuples()]
    table = ReportTable(name, ["controller", "seed", "error"], rows)
    return ["### Failed runs", "", *table_lines(table, exports), ""]


def reliability_section(
    summary: pd.DataFrame, runs: pd.DataFrame, exports: TableExports | None = None
) -> list[str]:
    """Failed runs, fallback, raising and clipped steps per controller; every failed run's
    message, and the first exception of each run in which some steps raised."""
    lines = [
        "## Reliability",
        "",
        "Fallback/failed steps are the share of the successful runs' steps whose solver "
        "failed (the previous plan applied) or that failed outright (the safe control "
        "applied: the step raised, or returned a non-finite control). Steps that raised and "
        "clipped steps are totals over the successful runs; a clipped step applied the "
        "solver's control clipped into U and is neither a fallback nor a failure. A run is "
        "failed when it ended with an exception outside a step, or when every step failed.",
        "",
        *table_lines(reliability_report_table(summary), exports),
        "",
    ]
    return lines + failed_runs_lines(runs, exports) + raised_steps_lines(runs, exports)


# -- the peer toolkits, each beside its project counterpart ----------------------------------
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
        "method: `mpc_zoo.controllers.peers.versus.PAIRS`) built with the same preset, "
        "labelled `NAME@PRESET` where it ran for this comparison only; both meet the same "
        "seeds and noise. The columns are those of the tables above.",
        "",
    ]
    for preset in presets:
        pairs = [p for p in versus.pairs if p.preset == preset]
        lines += _preset_lines(preset, pairs, versus, exports)
    return lines


def figures_section(figures: Mapping[str, Path], report_dir: Path) -> list[str]:
    """Every figure, linked relative to the report's folder, with its PDF where written."""
    if not figures:
        return []
    lines = ["## Figures", ""]
    for caption, figure in figures.items():
        lines += _figure_lines(caption, figure, report_dir)
    return lines


def _figure_lines(
    caption: str, figure: Path, report_dir: Path, heading: str | None = None
) -> list[str]:
    """A figure's heading (default ``### caption``; with its PDF where written) and image,
    linked relative to the report."""
    rel_path = os.path.relpath(figure, report_dir)
    pdf = Path(figure).with_suffix(".pdf")
    extra = f" ([PDF]({os.path.relpath(pdf, report_dir)}))" if pdf.exists() else ""
    return [f"{heading or '### ' + caption}{extra}", "", f"![{caption}]({rel_path})", ""]
