"""A study's tables condensed: one row per controller over the seeds."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd

from studies.runner.schema import RUN_FAILED, RUN_KEY, RUN_OK

SUMMARY_COLUMNS: dict[str, str] = {
    "runs": "int64",
    "failed_runs": "int64",
    "failure_rate": "float64",
    "step_failure_rate": "float64",
    "course_error_trans_mean": "float64",
    "course_error_trans_std": "float64",
    "course_error_rot_mean": "float64",
    "course_error_rot_std": "float64",
    "aligned_error_trans_mean": "float64",
    "aligned_error_trans_std": "float64",
    "aligned_error_rot_mean": "float64",
    "aligned_error_rot_std": "float64",
    "rms_pos_error_mean": "float64",
    "rms_pos_error_std": "float64",
    "discounted_cost_mean": "float64",
    "discounted_cost_std": "float64",
    "collision_steps_total": "int64",
    "max_penetration": "float64",
    "min_clearance": "float64",
    "outside_map_steps_total": "int64",
    # float: NaN where no run recorded it (a run table from before the column existed)
    "impossible_state_steps_total": "float64",
    "step_time_first_median": "float64",
    "step_time_median": "float64",
    "step_time_p95": "float64",
    "step_time_max": "float64",
    "solve_time_median": "float64",
    "solve_time_p95": "float64",
    "solve_time_max": "float64",
    "solver_reported_time_median": "float64",
    "build_time_median": "float64",
    # where a warm step's time goes (pooled medians, see step_breakdown)
    "breakdown_solve_median": "float64",
    "breakdown_build_median": "float64",
    "breakdown_rest_median": "float64",
    "breakdown_negative_rest_steps": "float64",
    "iterations_mean": "float64",
    "iterations_std": "float64",
    "setup_time_mean": "float64",
    "setup_time_std": "float64",
    "peak_memory_mb_max": "float64",
    "wall_time_mean": "float64",
    "wall_time_std": "float64",
}
"""One row per controller (index), over the seeds of a study. Every ``_mean`` column has
its ``_std`` beside it: the sample standard deviation (ddof 1) over the successful runs,
NaN (not measured) with fewer than two."""

MEAN_COLUMNS: tuple[str, ...] = (
    "course_error_trans",
    "course_error_rot",
    "aligned_error_trans",
    "aligned_error_rot",
    "rms_pos_error",
    "discounted_cost",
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
            values = frame[column].astype(float).dropna()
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
