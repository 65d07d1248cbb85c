"""The report's tables from a study's summary, and how a number is written in them: a
dash where a value was not measured, never 0."""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence
from typing import Any

import pandas as pd

NOT_MEASURED = "–"
"""What a table shows where a value was not measured."""


# -- formatting ----------------------------------------------------------------------------
def is_finite(value: Any) -> bool:
    """A real number, neither NaN nor infinite."""
    # numbers.Real: numpy scalars, which a table row holds, are registered as Real too
    return isinstance(value, numbers.Real) and math.isfinite(value)


def format_number(value: Any, digits: int = 3) -> str:
    """A number for a table: a dash where it was not measured (None, NaN)."""
    if value is None or value is pd.NA:
        return NOT_MEASURED
    if isinstance(value, float):
        if not math.isfinite(value):
            return NOT_MEASURED
        if value != 0 and (abs(value) >= 1e4 or abs(value) < 1e-3):
            return f"{value:.{digits}g}"
        return f"{value:.{digits}f}" if abs(value) < 10 else f"{value:.{max(digits - 1, 1)}f}"
    return str(value)


def format_positive(value: Any, digits: int = 3) -> str:
    """A quantity that cannot be 0 when measured (peak memory, setup time): 0, as the run
    table records a controller that did not report it, is shown as not measured."""
    return format_number(value, digits) if is_finite(value) and value > 0 else NOT_MEASURED


def format_spread(mean: Any, std: Any, digits: int = 2) -> str:
    """``mean ± std``; the spread a dash where it was not measured (a single seed)."""
    if not is_finite(mean):
        return NOT_MEASURED
    return f"{format_number(mean, digits)} ± {format_number(std, digits)}"


def format_count(value: Any) -> str:
    """A count; a dash where it was not recorded (NA, or a table from before the column)."""
    if value is None or pd.isna(value):
        return NOT_MEASURED
    return str(int(value))


def format_ms(value: Any) -> str:
    """Seconds as milliseconds. A measured span is never exactly 0: 0 is what the step
    table holds for a controller without that part (the baseline has no solver)."""
    return f"{value * 1e3:.3g}" if is_finite(value) and value > 0 else NOT_MEASURED


def format_percent(value: Any, digits: int) -> str:
    return f"{100 * value:.{digits}f} %" if is_finite(value) else NOT_MEASURED


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(" --- " for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


# -- the three summary tables --------------------------------------------------------------
ACCURACY_HEADER = (
    "controller",
    "aligned trans [m]",
    "aligned rot [rad]",
    "course trans [m]",
    "course rot [rad]",
    "RMS pos [m]",
    "disc. cost",
    "collision steps",
    "min clearance [m]",
    "outside map",
    "impossible-state steps",
)
COMPUTE_HEADER = (
    "controller",
    "step median [ms]",
    "step p95 [ms]",
    "step max [ms]",
    "first step [ms]",
    "solve median [ms]",
    "solve p95 [ms]",
    "solver-reported median [ms]",
    "build median [ms]",
    "iterations",
    "setup [s]",
    "peak memory [MB]",
)
RELIABILITY_HEADER = (
    "controller",
    "runs",
    "failed runs",
    "failure rate",
    "fallback/failed steps",
    "wall [s]",
)


def _accuracy_row(name: str, row: Any) -> list[str]:
    return [
        f"`{name}`",
        format_spread(row.aligned_error_trans_mean, row.aligned_error_trans_std),
        format_spread(row.aligned_error_rot_mean, row.aligned_error_rot_std),
        format_spread(row.course_error_trans_mean, row.course_error_trans_std),
        format_spread(row.course_error_rot_mean, row.course_error_rot_std),
        format_spread(row.rms_pos_error_mean, row.rms_pos_error_std, 3),
        format_spread(row.discounted_cost_mean, row.discounted_cost_std),
        str(int(row.collision_steps_total)),
        format_number(row.min_clearance, 3),
        str(int(row.outside_map_steps_total)),
        format_count(getattr(row, "impossible_state_steps_total", None)),
    ]


def _compute_row(name: str, row: Any) -> list[str]:
    setup = (
        format_spread(row.setup_time_mean, row.setup_time_std, 3)
        if is_finite(row.setup_time_mean) and row.setup_time_mean > 0
        else NOT_MEASURED
    )
    return [
        f"`{name}`",
        format_ms(row.step_time_median),
        format_ms(row.step_time_p95),
        format_ms(row.step_time_max),
        format_ms(row.step_time_first_median),
        format_ms(row.solve_time_median),
        format_ms(row.solve_time_p95),
        format_ms(getattr(row, "solver_reported_time_median", None)),
        format_ms(row.build_time_median),
        # a controller without an iterative solver (baseline, GPI) records 0 iterations
        format_spread(row.iterations_mean, row.iterations_std)
        if is_finite(row.iterations_mean) and row.iterations_mean > 0
        else NOT_MEASURED,
        setup,
        format_positive(row.peak_memory_mb_max, 1),
    ]


def _reliability_row(name: str, row: Any) -> list[str]:
    return [
        f"`{name}`",
        str(int(row.runs)),
        str(int(row.failed_runs)),
        format_percent(row.failure_rate, 1),
        format_percent(row.step_failure_rate, 2),
        format_spread(row.wall_time_mean, row.wall_time_std),
    ]


def accuracy_table(summary: pd.DataFrame) -> str:
    rows = [_accuracy_row(str(name), row) for name, row in summary.iterrows()]
    return markdown_table(ACCURACY_HEADER, rows)


def compute_table(summary: pd.DataFrame) -> str:
    rows = [_compute_row(str(name), row) for name, row in summary.iterrows()]
    return markdown_table(COMPUTE_HEADER, rows)


def reliability_table(summary: pd.DataFrame) -> str:
    rows = [_reliability_row(str(name), row) for name, row in summary.iterrows()]
    return markdown_table(RELIABILITY_HEADER, rows)
