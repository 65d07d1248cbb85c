"""A study's tables condensed: one row per controller over the seeds."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd

from mpc_zoo.metrics import METRICS
from studies.runner.schema import (
    RUN_FAILED,
    RUN_KEY,
    RUN_OK,
    SHARED_COST_COLUMNS,
    Column,
    dtypes,
)


def _over_runs(metric: str, how: str) -> str:
    """A summary column's meaning from the per-run metric it condenses."""
    return f"{how} over the successful runs of the per-run {metric}: {METRICS[metric].description}"


def _pooled_time(what: str) -> str:
    return (
        f"{what} pooled over every warm step (t >= 1) of the successful runs (without the "
        "steps table: the per-run figures' median), in seconds (the report shows milliseconds)"
    )


_EVERY_RUN = (
    "; NaN unless every successful run has a value, so that it is never a figure over some "
    "of the seeds only (a run table made before the column has none)"
)


def _spread(metric: str, unit: str | None = None) -> dict[str, Column]:
    unit = unit or METRICS[metric].unit
    return {
        f"{metric}_mean": Column("float64", unit, _over_runs(metric, "mean")),
        f"{metric}_std": Column(
            "float64",
            unit,
            f"sample standard deviation (ddof 1) of {metric} over the successful runs; NaN "
            "with fewer than two",
        ),
    }


SUMMARY_TABLE: dict[str, Column] = {
    "runs": Column("int64", "runs", "runs of the controller in the study"),
    "failed_runs": Column("int64", "runs", "runs with status failed"),
    "failure_rate": Column("float64", "1", "failed_runs / runs"),
    "step_failure_rate": Column(
        "float64",
        "1",
        "fallback and failed steps over all steps of the successful runs (a clipped control "
        "is neither)",
    ),
    **_spread("course_error_trans"),
    **_spread("course_error_rot"),
    **_spread("aligned_error_trans"),
    **_spread("aligned_error_rot"),
    **_spread("rms_pos_error"),
    **_spread("discounted_cost"),
    **{
        name: dataclasses.replace(column, description=column.description + _EVERY_RUN)
        for metric in SHARED_COST_COLUMNS
        for name, column in _spread(metric).items()
    },
    "collision_steps_total": Column("int64", "steps", _over_runs("collision_steps", "sum")),
    "max_penetration": Column("float64", "m", _over_runs("max_penetration", "largest")),
    "min_clearance": Column("float64", "m", _over_runs("min_clearance", "smallest")),
    "outside_map_steps_total": Column("int64", "steps", _over_runs("outside_map_steps", "sum")),
    # float: NaN where no run recorded it (a run table from before the column existed)
    "impossible_state_steps_total": Column(
        "float64", "steps", _over_runs("impossible_state_steps", "sum") + " (NaN: not recorded)"
    ),
    "controls_outside_u_total": Column(
        "float64", "steps", _over_runs("controls_outside_u", "sum") + " (NaN: not recorded)"
    ),
    "exception_steps_total": Column(
        "float64", "steps", _over_runs("exception_steps", "sum") + " (NaN: not recorded)"
    ),
    "step_time_first_median": Column("float64", "s", _over_runs("step_time_first", "median")),
    "step_time_median": Column("float64", "s", _pooled_time("median step time")),
    "step_time_p95": Column("float64", "s", _pooled_time("95th percentile of the step time")),
    "step_time_max": Column("float64", "s", _pooled_time("largest step time")),
    "solve_time_median": Column("float64", "s", _pooled_time("median solve time")),
    "solve_time_p95": Column("float64", "s", _pooled_time("95th percentile of the solve time")),
    "solve_time_max": Column("float64", "s", _pooled_time("largest solve time")),
    "solver_reported_time_median": Column(
        "float64",
        "s",
        _over_runs("solver_reported_time_median", "median") + " (NaN: the solver reports none)",
    ),
    "build_time_median": Column("float64", "s", _over_runs("build_time_median", "median")),
    # where a warm step's time goes (pooled medians, see step_breakdown)
    "breakdown_solve_median": Column(
        "float64", "s", "median solve time over the warm steps (t >= 1) of the successful runs"
    ),
    "breakdown_build_median": Column(
        "float64", "s", "median build (fill/update) time over the same warm steps"
    ),
    "breakdown_rest_median": Column(
        "float64",
        "s",
        "median of step - solve - build over the same warm steps (Python overhead), each "
        "clipped at 0",
    ),
    "breakdown_negative_rest_steps": Column(
        "float64",
        "steps",
        "warm steps whose solve and build exceed the step beyond rounding (a timing bug); NaN "
        "without the steps table",
    ),
    "iterations_mean": Column("float64", "iterations", _over_runs("iterations_mean", "mean")),
    "iterations_std": Column(
        "float64",
        "iterations",
        "sample standard deviation (ddof 1) of iterations_mean over the successful runs",
    ),
    "setup_time_mean": Column("float64", "s", _over_runs("setup_time", "mean")),
    "setup_time_std": Column(
        "float64", "s", "sample standard deviation (ddof 1) of setup_time over the successful runs"
    ),
    "peak_memory_mb_max": Column("float64", "MB", _over_runs("peak_memory_mb", "largest")),
    "wall_time_mean": Column(
        "float64", "s", "mean over the successful runs of the run's wall time (build and episode)"
    ),
    "wall_time_std": Column(
        "float64", "s", "sample standard deviation (ddof 1) of wall_time over the successful runs"
    ),
}
"""One row per controller (index), over the seeds of a study: dtype, unit and meaning.
Every ``_mean`` column has its ``_std`` beside it: the sample standard deviation (ddof 1)
over the successful runs, NaN (not measured) with fewer than two."""

SUMMARY_COLUMNS: dict[str, str] = dtypes(SUMMARY_TABLE)
""":data:`SUMMARY_TABLE` as name -> dtype."""

MEAN_COLUMNS: tuple[str, ...] = (
    "course_error_trans",
    "course_error_rot",
    "aligned_error_trans",
    "aligned_error_rot",
    "rms_pos_error",
    "discounted_cost",
    *SHARED_COST_COLUMNS,
)
"""Per-run metrics summarised as mean and standard deviation over seeds."""


def _pooled(steps: pd.DataFrame, column: str, warm_only: bool) -> dict[str, float]:
    values = steps.loc[steps["t"] > 0, column] if warm_only else steps[column]
    values = values.to_numpy(dtype=float)
    if values.size == 0:
        return {"median": math.nan, "p95": math.nan, "max": math.nan}
    return {
        "median": float(np.median(values)),
        "p95": float(np.percentile(values, 95)),
        "max": float(values.max()),
    }


REST_TOLERANCE_S = 1e-9
REST_TOLERANCE_REL = 1e-6
"""A step's rest below ``-(REST_TOLERANCE_S + REST_TOLERANCE_REL * step)`` is counted as
negative. Build and solve are nested spans on the step's clock, so only rounding may make
their sum exceed the step: the step table stores float32 (6e-8 relative), far inside
this; a span that is not nested (a solver's own clock) is off by far more."""

BREAKDOWN_PARTS: tuple[str, ...] = ("solve", "build", "rest")
"""A step's three parts: the solver call, the problem's fill/update, and the rest."""


def rest_time(steps: pd.DataFrame) -> np.ndarray:
    """Each step's rest, ``step - solve - build`` in seconds (Python overhead), unclipped:
    negative only where the spans are not nested, a timing bug."""
    return (
        steps["step_time"].to_numpy(dtype=float)
        - steps["solve_time"].to_numpy(dtype=float)
        - steps["build_time"].to_numpy(dtype=float)
    )


def step_breakdown(steps: pd.DataFrame | None) -> dict[str, float]:
    """Pooled medians over the warm steps (t >= 1) of solve, build and rest time [s], the
    rest clipped at 0, and the number of steps whose rest was negative (counted, not
    hidden: a nonzero count is a timing bug). NaN (not measured) without a step table
    holding the three times, or without a warm step."""
    needed = {"t", "step_time", "solve_time", "build_time"}
    warm = steps[steps["t"] > 0] if steps is not None and needed <= set(steps.columns) else None
    if warm is None or warm.empty:
        return {
            **{f"breakdown_{part}_median": math.nan for part in BREAKDOWN_PARTS},
            "breakdown_negative_rest_steps": math.nan,
        }
    rest = rest_time(warm)
    tolerance = REST_TOLERANCE_S + REST_TOLERANCE_REL * warm["step_time"].to_numpy(dtype=float)
    parts = {
        "solve": warm["solve_time"].to_numpy(dtype=float),
        "build": warm["build_time"].to_numpy(dtype=float),
        "rest": np.clip(rest, 0.0, None),
    }
    return {
        **{f"breakdown_{part}_median": float(np.median(parts[part])) for part in BREAKDOWN_PARTS},
        "breakdown_negative_rest_steps": float(np.count_nonzero(rest < -tolerance)),
    }


def _total_if_recorded(ok: pd.DataFrame, column: str) -> float:
    """The column's sum over the runs that recorded it; NaN (not measured) when none did,
    as in a run table written before the column existed."""
    if column not in ok:
        return math.nan
    values = ok[column].astype(float).dropna()
    return float(values.sum()) if not values.empty else math.nan


def summarise(
    runs: pd.DataFrame, steps: pd.DataFrame | None = None, by: Sequence[str] = ("controller",)
) -> pd.DataFrame:
    """Per controller over seeds: errors, safety, failures and compute.

    Errors are over the successful runs. Step and solve time percentiles are pooled over
    every warm step (t >= 1) of every seed when the per-step table is there (otherwise the
    per-run medians are summarised); the first, cold step is reported apart."""
    by = list(by)
    out: list[dict[str, Any]] = []
    for group_key, group in runs.groupby(by, sort=False):
        group_key = group_key if isinstance(group_key, tuple) else (group_key,)
        ok = group[group["status"] == RUN_OK]
        n_steps_total = float(ok["n_steps"].sum())
        bad_steps = float(ok["n_fallback"].astype(float).sum() + ok["n_failed"].astype(float).sum())
        row: dict[str, Any] = dict(zip(by, group_key, strict=True))
        row.update(
            runs=len(group),
            failed_runs=int((group["status"] == RUN_FAILED).sum()),
            failure_rate=float((group["status"] == RUN_FAILED).mean()),
            step_failure_rate=bad_steps / n_steps_total if n_steps_total else math.nan,
        )

        def stat(column: str, how: str, frame: pd.DataFrame = ok) -> float:
            if column not in frame:  # a table from before the column
                return math.nan
            values = frame[column].astype(float)
            if column in SHARED_COST_COLUMNS and values.isna().any():
                return math.nan  # some runs lack it: a mean over the others would mislead
            values = values.dropna()
            if values.empty:
                return math.nan
            if how == "std":
                # one run has no spread to measure: NaN, which the report shows as a dash
                return float(values.std(ddof=1)) if len(values) > 1 else math.nan
            return float(getattr(values, how)())

        for column in MEAN_COLUMNS:
            row[f"{column}_mean"] = stat(column, "mean")
            row[f"{column}_std"] = stat(column, "std")
        row["collision_steps_total"] = int(ok["collision_steps"].astype(float).sum())
        row["max_penetration"] = stat("max_penetration", "max")
        row["min_clearance"] = stat("min_clearance", "min")
        row["outside_map_steps_total"] = int(ok["outside_map_steps"].astype(float).sum())
        row["impossible_state_steps_total"] = _total_if_recorded(ok, "impossible_state_steps")
        row["controls_outside_u_total"] = _total_if_recorded(ok, "controls_outside_u")
        row["exception_steps_total"] = _total_if_recorded(ok, "exception_steps")
        row["step_time_first_median"] = stat("step_time_first", "median")
        mine = None
        if steps is not None and not steps.empty:
            mask = np.ones(len(steps), dtype=bool)
            for column, value in zip(by, group_key, strict=True):
                mask &= (steps[column] == value).to_numpy()
            okkeys = ok[[c for c in RUN_KEY if c in steps.columns]].drop_duplicates()
            mine = steps[mask].merge(okkeys, on=list(okkeys.columns), how="inner")
        for column in ("step_time", "solve_time"):
            if mine is not None and not mine.empty:
                pooled = _pooled(mine, column, warm_only=True)
            else:
                pooled = {
                    "median": stat(f"{column}_median", "median"),
                    "p95": stat(f"{column}_p95", "median"),
                    "max": stat(f"{column}_max", "max"),
                }
            for name, value in pooled.items():
                row[f"{column}_{name}"] = value
        # the solver's own clock, kept apart from the measured spans (NaN: none reported)
        row["solver_reported_time_median"] = (
            stat("solver_reported_time_median", "median")
            if "solver_reported_time_median" in ok
            else math.nan
        )
        row["build_time_median"] = stat("build_time_median", "median")
        row.update(step_breakdown(mine))
        row["iterations_mean"] = stat("iterations_mean", "mean")
        row["iterations_std"] = stat("iterations_mean", "std")
        row["setup_time_mean"] = stat("setup_time", "mean")
        row["setup_time_std"] = stat("setup_time", "std")
        row["peak_memory_mb_max"] = stat("peak_memory_mb", "max")
        row["wall_time_mean"] = stat("wall_time", "mean")
        row["wall_time_std"] = stat("wall_time", "std")
        out.append(row)
    columns = {**{c: "str" for c in by}, **SUMMARY_COLUMNS}
    if not out:
        return pd.DataFrame({c: [] for c in columns}).set_index(by)
    frame = pd.DataFrame(out)
    for column, dtype in SUMMARY_COLUMNS.items():
        frame[column] = frame[column].astype(dtype)
    return frame.set_index(by)


def time_breakdown(summary: pd.DataFrame, order: Sequence[str] | None = None) -> pd.DataFrame:
    """The breakdown of :func:`summarise`'s table, one row per controller with one measured
    (in ``order``, default the summary's): the three parts and their sum in ms, each
    part's share of the sum, the median step in ms and the negative-rest count.

    The parts are medians over the pooled warm steps, so their sum is close to, but not
    the same as, the median step (``step_ms``); the shares are of the sum, so that they
    add up to 1."""
    names = [n for n in (order if order is not None else summary.index) if n in summary.index]
    rows = []
    for name in names:
        row = summary.loc[name]
        parts = {
            key: float(row.get(f"breakdown_{key}_median", math.nan)) * 1e3
            for key in BREAKDOWN_PARTS
        }
        if not all(math.isfinite(v) for v in parts.values()):
            continue
        total = sum(parts.values())
        shares = {
            f"{key}_share": parts[key] / total if total > 0 else math.nan for key in BREAKDOWN_PARTS
        }
        rows.append(
            {
                "controller": str(name),
                **{f"{key}_ms": value for key, value in parts.items()},
                "total_ms": total,
                **shares,
                "step_ms": float(row.get("step_time_median", math.nan)) * 1e3,
                "negative_rest_steps": float(row.get("breakdown_negative_rest_steps", math.nan)),
            }
        )
    columns = [
        "controller",
        *(f"{key}_ms" for key in BREAKDOWN_PARTS),
        "total_ms",
        *(f"{key}_share" for key in BREAKDOWN_PARTS),
        "step_ms",
        "negative_rest_steps",
    ]
    return pd.DataFrame(rows, columns=columns).set_index("controller")


def raised_steps_line(runs: pd.DataFrame) -> str:
    """One console line on the successful runs in which some steps raised inside the
    controller (how many steps, the first message), or "" when none did. Failed runs
    have their own line, with their error."""
    if "exception_steps" not in runs or "first_exception" not in runs:
        return ""  # a run table from before the counts were recorded
    counts = pd.to_numeric(runs["exception_steps"], errors="coerce").fillna(0)
    raised = runs[(counts > 0).to_numpy() & (runs["status"] == RUN_OK).to_numpy()]
    if raised.empty:
        return ""
    first = raised.iloc[0]
    total = int(counts[raised.index].sum())
    return (
        f"{total} step(s) raised inside the controller in {len(raised)} successful run(s), "
        f"first: {first['controller']} seed {first['seed']}: {first['first_exception']}"
    )
