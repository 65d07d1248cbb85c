"""The scaling study's numbers, from its run table alone: one row per cell, and the
exponent of each method's growth along each axis.

The fit is ordinary least squares of ``log y = log a + b log x`` over the successful
runs of a controller on one axis, every seed's run one point (the seeds pooled): ``y``
the run's median step time, ``x`` the horizon T on the horizon axis and ``1 + n`` on the
obstacle axis (n obstacles: ``1 +`` keeps the cell without obstacles on the log axis).
The exponent's standard error is the fit's: ``sqrt(s^2 / Sxx)``, ``s^2`` the residual
variance over ``points - 2`` degrees of freedom and ``Sxx`` the spread of ``log x``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from studies import plots
from studies.runner import RUN_OK, summarise
from studies.scaling.plan import AXES, HORIZON_AXIS, OBSTACLE_AXIS

CELL_KEYS: tuple[str, ...] = ("controller", "axis", "horizon", "n_obstacles")
CELL_COLUMNS: tuple[str, ...] = (
    "runs",
    "failed_runs",
    "step_time_median",
    "step_time_p95",
    "solve_time_median",
    "solver_reported_time_median",
    "iterations_mean",
)
"""The cell table's columns (the runner's summary columns, over a cell's seeds: the
median over its runs of each run's median or 95th percentile)."""

FITTED_AGAINST: dict[str, str] = {HORIZON_AXIS: "T", OBSTACLE_AXIS: "1 + n_obstacles"}
"""What each axis's exponent is fitted against."""
FIT_COLUMNS: tuple[str, ...] = (
    "controller",
    "family",
    "axis",
    "fitted_against",
    "cells",
    "points",
    "b",
    "b_se",
    "a",
    "solve_b",
    "solve_b_se",
)
"""The exponent table: per controller and axis, ``step_time ~ a * x^b`` (``a`` in
seconds) and the same fit of the median solve time (``solve_b``; NaN where the solver's
span is not measured)."""

LINEAR_BAND: tuple[float, float] = (0.8, 1.2)
"""An exponent in this band is "about linear"."""


@dataclass(frozen=True)
class PowerFit:
    """``y ~ a * x^b`` fitted in log-log: the exponent, its standard error (NaN with
    fewer than three points), the factor and the number of points."""

    a: float
    b: float
    b_se: float
    points: int


NO_FIT = PowerFit(math.nan, math.nan, math.nan, 0)


def fit_power(x: Sequence[float] | np.ndarray, y: Sequence[float] | np.ndarray) -> PowerFit:
    """Least squares of ``log y`` on ``log x`` over the points where both are positive
    and finite; NaN (not measured) with fewer than two distinct ``x``."""
    xs = np.asarray(x, dtype=float)
    ys = np.asarray(y, dtype=float)
    keep = np.isfinite(xs) & np.isfinite(ys) & (xs > 0) & (ys > 0)
    lx, ly = np.log(xs[keep]), np.log(ys[keep])
    points = int(keep.sum())
    if points < 2 or np.ptp(lx) == 0.0:
        return PowerFit(math.nan, math.nan, math.nan, points)
    sxx = float(np.sum((lx - lx.mean()) ** 2))
    b = float(np.sum((lx - lx.mean()) * (ly - ly.mean())) / sxx)
    intercept = float(ly.mean() - b * lx.mean())
    if points > 2:
        residuals = ly - (intercept + b * lx)
        b_se = math.sqrt(float(np.sum(residuals**2)) / (points - 2) / sxx)
    else:
        b_se = math.nan
    return PowerFit(math.exp(intercept), b, b_se, points)


def axis_x(runs: pd.DataFrame, axis: str) -> np.ndarray:
    """The fitted abscissa of each run of ``axis``: T, or 1 + n_obstacles."""
    if axis == HORIZON_AXIS:
        return runs["horizon"].to_numpy(dtype=float)
    return 1.0 + runs["n_obstacles"].to_numpy(dtype=float)


def cell_table(runs: pd.DataFrame) -> pd.DataFrame:
    """One row per (controller, axis, horizon, obstacle count), in the run table's
    order: :data:`CELL_COLUMNS` over the cell's seeds."""
    if runs.empty:
        return pd.DataFrame(columns=[*CELL_KEYS, *CELL_COLUMNS]).set_index(list(CELL_KEYS))
    summary = summarise(runs, by=CELL_KEYS)
    return summary[list(CELL_COLUMNS)]


def fit_table(runs: pd.DataFrame) -> pd.DataFrame:
    """One row per controller and axis (:data:`FIT_COLUMNS`), controllers in the run
    table's order."""
    rows = []
    ok = runs[runs["status"] == RUN_OK]
    for name in dict.fromkeys(runs["controller"]):
        for axis in AXES:
            mine = runs[(runs["controller"] == name) & (runs["axis"] == axis)]
            if mine.empty:
                continue
            good = ok[(ok["controller"] == name) & (ok["axis"] == axis)]
            step = fit_power(axis_x(good, axis), good["step_time_median"].to_numpy(dtype=float))
            solve_times = good["solve_time_median"].to_numpy(dtype=float)
            measured = solve_times > plots.TIME_FLOOR_S
            solve = (
                fit_power(axis_x(good, axis)[measured], solve_times[measured])
                if measured.all() and measured.any()
                else NO_FIT
            )
            rows.append(
                {
                    "controller": str(name),
                    "family": plots.family_of(str(name)),
                    "axis": axis,
                    "fitted_against": FITTED_AGAINST[axis],
                    "cells": int(mine[["horizon", "n_obstacles"]].drop_duplicates().shape[0]),
                    "points": step.points,
                    "b": step.b,
                    "b_se": step.b_se,
                    "a": step.a,
                    "solve_b": solve.b,
                    "solve_b_se": solve.b_se,
                }
            )
    return pd.DataFrame(rows, columns=list(FIT_COLUMNS))


GROWTH_WORDS: dict[str, str] = {
    "linear": "about linearly",
    "faster": "faster than linearly",
    "slower": "slower than linearly",
}
"""How each class of :func:`growth_class` reads in a sentence."""


def growth_class(b: float) -> str:
    """ "faster", "slower" or "linear": where ``b`` lies against :data:`LINEAR_BAND`
    ("" for an exponent that was not fitted)."""
    if not math.isfinite(b):
        return ""
    low, high = LINEAR_BAND
    return "faster" if b > high else "slower" if b < low else "linear"


def growth_words(b: float, b_se: float, variable: str) -> str:
    """How a fitted exponent reads: "grows about linearly in T (b = 1.02 ± 0.05)",
    "faster than linearly", "slower than linearly" (:data:`LINEAR_BAND`), or that it
    was not fitted."""
    if not math.isfinite(b):
        return f"has too few measured cells to fit its growth in {variable}"
    how = GROWTH_WORDS[growth_class(b)]
    spread = f" ± {b_se:.2f}" if math.isfinite(b_se) else ""
    return f"grows {how} in {variable} (b = {b:.2f}{spread})"
