"""The suite's scores, in the manner of qpbenchmark: per (controller, scenario) the success
rate, mean aligned error, mean shared cost (the discounted cost under the weights the
default controllers minimise, :mod:`mpc_zoo.metrics`) and step times; per controller the
shifted geometric means over scenarios of its ratios to the best controller on each
scenario."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd

import mpc_zoo.controllers as controllers
from mpc_zoo.scenarios import Scenario
from studies.runner import RUN_OK
from studies.suite.plan import Skip

ERROR_SHIFT = 1.0
"""Shift of the shifted geometric mean of aligned-error and shared-cost ratios (ratios
are >= 1)."""
SHARED_COST = "shared_discounted_cost"
"""The runs' column of the shared cost (absent from runs recorded before it was)."""
TIME_SHIFT = 10.0
"""Shift of the shifted geometric mean of step-time ratios (qpbenchmark's value)."""


def shifted_geometric_mean(values: Sequence[float] | np.ndarray, shift: float) -> float:
    """``prod(v + shift)^(1/n) - shift``; NaN for no values."""
    arr = np.asarray(values, dtype=float)
    if arr.size == 0:
        return math.nan
    return float(np.exp(np.mean(np.log(arr + shift))) - shift)


def per_scenario_table(runs: pd.DataFrame, skipped: Sequence[Skip] = ()) -> pd.DataFrame:
    """One row per (scenario, controller): runs, successes, mean aligned error, mean
    shared cost, safety, median and p95 step time (ms, the median over the seeds), the
    ratios to the best controller on the scenario, and for skipped pairs the reason."""
    rows: list[dict[str, Any]] = []
    for (scen, name), group in runs.groupby(["scenario", "controller"], sort=False):
        ok = group[group["status"] == RUN_OK]
        shared = ok[SHARED_COST].astype(float) if SHARED_COST in ok else pd.Series(dtype=float)
        collisions = ok["collision_steps"].astype(float)
        failed_steps = ok["n_failed"].astype(float)
        success = (collisions == 0) & (failed_steps == 0)
        rows.append(
            {
                "scenario": scen,
                "controller": name,
                "runs": len(group),
                "run_failures": int((group["status"] != RUN_OK).sum()),
                "successes": int(success.sum()),
                "success_rate": float(success.sum()) / len(group),
                "aligned_error": float(ok["aligned_error_trans"].mean()) if len(ok) else math.nan,
                "aligned_error_std": float(ok["aligned_error_trans"].std(ddof=1))
                if len(ok) > 1
                else math.nan,
                "shared_cost": float(shared.mean()) if len(shared) else math.nan,
                "shared_cost_std": float(shared.std(ddof=1)) if len(shared) > 1 else math.nan,
                "collision_steps": int(collisions.sum()),
                "failed_steps": int(failed_steps.sum()),
                "step_median_ms": 1e3 * float(ok["step_time_median"].median())
                if len(ok)
                else math.nan,
                "step_p95_ms": 1e3 * float(ok["step_time_p95"].median()) if len(ok) else math.nan,
                "first_error": str(group.loc[group["status"] != RUN_OK, "error"].iloc[0])
                if (group["status"] != RUN_OK).any()
                else "",
                "skipped": "",
            }
        )
    rows += [
        {"scenario": s.scenario, "controller": s.controller, "runs": 0, "skipped": s.reason}
        for s in skipped
    ]
    table = pd.DataFrame(rows)
    if table.empty:
        return table
    for column, ratio in (
        ("aligned_error", "error_ratio"),
        ("shared_cost", "shared_cost_ratio"),
        ("step_median_ms", "step_median_ratio"),
        ("step_p95_ms", "step_p95_ratio"),
    ):
        best = table.groupby("scenario")[column].transform("min")
        table[ratio] = table[column] / best
    return table


RATIO_SHIFTS: dict[str, float] = {
    "error_ratio": ERROR_SHIFT,
    "shared_cost_ratio": ERROR_SHIFT,
    "step_median_ratio": TIME_SHIFT,
    "step_p95_ratio": TIME_SHIFT,
}
"""Each per-scenario ratio the aggregate combines, with its shift."""


def aggregate_table(per_scenario: pd.DataFrame, order: Sequence[str] | None = None) -> pd.DataFrame:
    """Per controller: success rate over its episodes and the shifted geometric means of
    its ratios to the best over scenarios (a scenario with no successful run counts with
    the worst ratio seen there; skipped scenarios do not count)."""
    rows = []
    scored = per_scenario[per_scenario["skipped"] == ""]
    ratios = [c for c in RATIO_SHIFTS if c in scored]
    worst = {column: scored.groupby("scenario")[column].max() for column in ratios}
    names = list(order) if order is not None else list(dict.fromkeys(per_scenario["controller"]))
    for name in names:
        mine = scored[scored["controller"] == name]
        skipped = per_scenario[
            (per_scenario["controller"] == name) & (per_scenario["skipped"] != "")
        ]
        runs = int(mine["runs"].sum())
        row: dict[str, Any] = {
            "controller": name,
            "family": controllers.spec(name).family if name in controllers.registered() else "",
            "scenarios": len(mine),
            "skipped": len(skipped),
            "runs": runs,
            "success_rate": float(mine["successes"].sum()) / runs if runs else math.nan,
        }
        for column in ratios:
            shift = RATIO_SHIFTS[column]
            values = mine.set_index("scenario")[column]
            filled = values.fillna(worst[column].reindex(values.index))
            row[f"{column}_sgm"] = shifted_geometric_mean(filled.dropna().to_numpy(), shift)
        rows.append(row)
    return pd.DataFrame(rows)


def scenario_table(scenarios: Sequence[Scenario], n_steps: int | None) -> pd.DataFrame:
    """One row per scenario: what it is."""
    return pd.DataFrame(
        [
            {
                "scenario": s.name,
                "reference": s.problem.reference.kind,
                "period_steps": s.problem.reference_period,
                "obstacles": len(s.problem.obstacles),
                "dt": s.problem.dt,
                "n_steps": s.problem.n_steps if n_steps is None else n_steps,
                "noise_scale": s.noise_scale,
                "sigma_xy": s.problem.sigma[0],
                "noise_mode": s.noise_mode or "",
                "description": s.description,
            }
            for s in scenarios
        ]
    )
