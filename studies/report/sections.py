"""The report's sections, one function each: header, settings, accuracy, compute,
reliability and figures."""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import pandas as pd

from mpc_zoo.model import Problem
from studies.report.provenance import Provenance
from studies.report.tables import (
    NOT_MEASURED,
    accuracy_table,
    compute_table,
    format_count,
    format_ms,
    format_number,
    format_percent,
    format_positive,
    markdown_table,
    reliability_table,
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
) -> list[str]:
    """The title and the table of what made the study and where it ran."""
    if made_by.commit is None:
        commit = "not a git checkout"
    else:
        state = {True: "tracked files modified", False: "clean", None: "state unknown"}
        commit = f"`{made_by.commit}` ({state[made_by.dirty]})"
    command = f"`{made_by.command}`" if made_by.command else NOT_MEASURED
    lines = [
        f"# {title}",
        "",
        "| | |",
        "| --- | --- |",
        f"| mpc_zoo | {made_by.version} |",
        f"| Git commit | {commit} |",
        f"| Command | {command.replace('|', '/')} |",
        f"| Date | {env['date']} |",
        f"| CPU | {env['cpu']} |",
        f"| Numerics platform | {env.get('numerics', NOT_MEASURED)} |",
        f"| Cores | {env['cores']} ({env['usable_cores']} usable) |",
        f"| Platform | {env['platform']} |",
        f"| Python | {env['python']} |",
        *(f"| {name} | {version} |" for name, version in env["libraries"].items()),
        f"| qpsolvers backends | {', '.join(env['qpsolvers_backends']) or 'none'} |",
    ]
    if elapsed_s is not None:
        lines.append(f"| Study wall time | {elapsed_s:.1f} s |")
    return [*lines, ""]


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
) -> list[str]:
    """The study's configuration, the noise mode in words and each controller's settings."""
    lines = ["## Settings", ""]
    if noise_mode is not None:
        lines.append(f"- {noise_mode_sentence(noise_mode)}")
    lines += [*(f"- {line}" for line in config_lines), ""]
    rows, legend = _settings_rows(controller_info)
    lines += [
        markdown_table(
            ["controller", "family", "description", "settings passed", "resolved settings"],
            rows,
        ),
        "",
    ]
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
        accuracy_table(summary),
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


def _setup_details(controller_info: Mapping[str, Mapping[str, Any]]) -> list[str]:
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
        markdown_table(["controller", "setup_info"], rows),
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


def breakdown_table(summary: pd.DataFrame) -> str | None:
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
    return markdown_table(BREAKDOWN_HEADER, rows) if rows else None


def breakdown_lines(
    summary: pd.DataFrame, figure: Path | None = None, report_dir: Path | None = None
) -> list[str]:
    """The time breakdown's subsection: its table, the steps with a negative rest named,
    and the stacked-bar figure when there is one."""
    table = breakdown_table(summary)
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
        table,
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


def compute_section(
    summary: pd.DataFrame,
    controller_info: Mapping[str, Mapping[str, Any]],
    breakdown_figure: Path | None = None,
    report_dir: Path | None = None,
) -> list[str]:
    """Step, solve and build times, iterations, setup and memory; where a step's time goes
    (with its figure, linked relative to ``report_dir``); the one-off setup."""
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
        compute_table(summary),
        "",
        *breakdown_lines(summary, breakdown_figure, report_dir),
    ]
    cold = _cold_setup_rows(controller_info)
    if cold:
        lines += [
            "### One-off setup, cold and this run",
            "",
            "A cached build is timed when it is first made; *cold* is that build, the same "
            "whether this run built it or loaded it.",
            "",
            markdown_table(COLD_SETUP_HEADER, cold),
            "",
        ]
    return lines + _setup_details(controller_info)


def reliability_section(summary: pd.DataFrame, runs: pd.DataFrame) -> list[str]:
    """Failed runs and fallback steps per controller, and every failed run's message."""
    lines = ["## Reliability", "", reliability_table(summary), ""]
    failed = runs[runs["status"] == "failed"]
    if not failed.empty:
        rows = [
            [f"`{r.controller}`", str(r.seed), str(r.error).replace("|", "/")[:300]]
            for r in failed.itertuples()
        ]
        lines += ["### Failed runs", "", markdown_table(["controller", "seed", "error"], rows), ""]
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
