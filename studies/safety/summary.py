"""The safety study's numbers: one row per controller of a part's run table, with exact
one-sided Clopper-Pearson upper bounds on the collision risk."""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd

from mpc_zoo.risk import clopper_pearson_upper
from studies.runner import RUN_OK
from studies.variants import base_of

SAFETY_COLUMNS: dict[str, str] = {
    "episodes": "episodes that ran to the end",
    "failed_runs": "runs that failed (not counted as episodes)",
    "collision_steps": "steps that ended inside an obstacle",
    "collision_episodes": "episodes with at least one collision step",
    "step_probability": "collision steps / (episodes x steps)",
    "step_upper": "its exact one-sided upper bound (steps treated as independent trials)",
    "episode_probability": "collision episodes / episodes",
    "episode_upper": "its exact one-sided upper bound (episodes are independent)",
    "expected_collision_steps_per_1000": "the exact per-step collision probability given "
    "the visited states, summed and scaled to 1000 episodes",
    "min_clearance": "smallest clearance over all episodes [m]",
    "near_miss_episodes": "episodes whose smallest clearance is below the near-miss distance",
    "outside_map_steps": "steps that ended outside the map",
    "aligned_error_mean": "aligned position error per episode, mean",
    "aligned_error_std": "aligned position error per episode, standard deviation",
    "aligned_error_vs_base_pct": "a variant's mean aligned error against its base's, in %",
    "shared_cost_mean": "the shared cost per episode (the discounted cost under the weights "
    "the default controllers minimise, mpc_zoo.metrics), mean; empty for runs recorded "
    "before it was",
    "shared_cost_std": "the shared cost per episode, standard deviation",
}
"""The columns of the safety summary and what each one means (the report's legend)."""


SHARED_COST = "shared_discounted_cost"
"""The runs' column of the shared cost."""


def safety_summary(
    runs: pd.DataFrame, n_steps: int, confidence: float = 0.95, near_miss_m: float = 0.02
) -> pd.DataFrame:
    """One row per controller of a run table: the columns of :data:`SAFETY_COLUMNS`."""
    rows: list[dict[str, Any]] = []
    for name, group in runs.groupby("controller", sort=False):
        ok = group[group["status"] == RUN_OK]
        episodes = len(ok)
        row: dict[str, Any] = {
            "controller": name,
            "episodes": episodes,
            "failed_runs": len(group) - episodes,
        }
        if episodes:
            collision_steps = int(ok["collision_steps"].sum())
            collision_episodes = int((ok["collision_steps"] > 0).sum())
            step_trials = episodes * n_steps
            expected = ok["expected_collision_steps"].astype(float)
            row.update(
                collision_steps=collision_steps,
                collision_episodes=collision_episodes,
                step_probability=collision_steps / step_trials,
                step_upper=clopper_pearson_upper(collision_steps, step_trials, confidence),
                episode_probability=collision_episodes / episodes,
                episode_upper=clopper_pearson_upper(collision_episodes, episodes, confidence),
                expected_collision_steps_per_1000=float(expected.mean() * 1000)
                if expected.notna().all()
                else np.nan,
                min_clearance=float(ok["min_clearance"].min()),
                near_miss_episodes=int((ok["min_clearance"] < near_miss_m).sum()),
                outside_map_steps=int(ok["outside_map_steps"].sum()),
                aligned_error_mean=float(ok["aligned_error_trans"].mean()),
                aligned_error_std=float(ok["aligned_error_trans"].std(ddof=1))
                if episodes > 1
                else np.nan,
            )
            if SHARED_COST in ok:
                shared = ok[SHARED_COST].astype(float)
                row.update(
                    shared_cost_mean=float(shared.mean()),
                    shared_cost_std=float(shared.std(ddof=1)) if episodes > 1 else np.nan,
                )
        rows.append(row)
    table = pd.DataFrame(rows, columns=["controller", *SAFETY_COLUMNS])
    means = dict(zip(table["controller"], table["aligned_error_mean"], strict=True))
    table["aligned_error_vs_base_pct"] = [
        100.0 * (means[n] / means[base_of(n)] - 1.0)
        if base_of(n) != n and base_of(n) in means
        else np.nan
        for n in table["controller"]
    ]
    return table
