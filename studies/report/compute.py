"""The report's compute section: step, solve and build times, which runs ran cold, where
each step's time goes (a table and its stacked-bar figure) and each controller's one-off
setup."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import pandas as pd

from studies.report.sections import figure_lines
from studies.report.tables import (
    NOT_MEASURED,
    ReportTable,
    TableExports,
    compute_report_table,
    format_count,
    format_ms,
    format_number,
    format_percent,
    format_positive,
    table_lines,
)
from studies.runner.summary import time_breakdown

BREAKDOWN_FIGURE = "Where each step's time goes"
"""The caption of the stacked-bar figure of the time breakdown: a figure under this caption
is shown in the compute section, beside its table, rather than among the figures."""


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
        setup = dict(info.get("setup") or {})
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
    """What controllers reported about their one-off setup, as reported (non-zero figures
    of :meth:`~mpc_zoo.controllers.setup.Setup.as_row`)."""
    rows = []
    for name, info in controller_info.items():
        setup = {k: v for k, v in dict(info.get("setup") or {}).items() if v}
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
        *table_lines(ReportTable("setup_details", ["controller", "setup"], rows), exports),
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
        lines += figure_lines(BREAKDOWN_FIGURE, figure, report_dir or Path("."), heading)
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
