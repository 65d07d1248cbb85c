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
    format_number,
    format_positive,
    markdown_table,
    reliability_table,
)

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


def compute_section(
    summary: pd.DataFrame, controller_info: Mapping[str, Mapping[str, Any]]
) -> list[str]:
    """Step, solve and build times, iterations, setup and memory; the one-off setup."""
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
        rel_path = os.path.relpath(figure, report_dir)
        pdf = Path(figure).with_suffix(".pdf")
        extra = f" ([PDF]({os.path.relpath(pdf, report_dir)}))" if pdf.exists() else ""
        lines += [f"### {caption}{extra}", "", f"![{caption}]({rel_path})", ""]
    return lines
