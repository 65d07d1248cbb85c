"""Tracking check: closed-loop error and safety of controllers over a range of seeds.

The acceptance figure of every controller issue ("mean aligned error over seeds 0-19,
zero steps inside an obstacle") comes from here::

    python -m studies.tracking nlp-ipopt rti-osqp --seeds 0-19
    python -m studies.tracking gpi-lookahead --seeds 0-19 --set preset=fine
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

import pandas as pd

from mpc_zoo.simulate import NOISE_MODES
from studies.cli import parse_seeds, parse_settings
from studies.runner import StudyConfig, run_study

REPORTED = [
    "aligned_error_trans",
    "aligned_error_rot",
    "course_error_trans",
    "course_error_rot",
    "rms_pos_error",
    "collision_steps",
    "min_clearance",
    "n_fallback",
    "n_failed",
    "step_time_median",
]


def evaluate(
    names: list[str],
    seeds: list[int],
    noise: str = "crn",
    settings: dict[str, Any] | None = None,
    jobs: int = 1,
) -> pd.DataFrame:
    """One row per (controller, seed) with every metric of the core: the study runner's
    run table, so a run that fails is a failed row and the others still count."""
    config = StudyConfig(
        controllers=tuple(names),
        seeds=tuple(seeds),
        noise_mode=noise,
        settings={name: dict(settings or {}) for name in names},
        executor="process" if jobs > 1 else "serial",
        jobs=jobs,
        write_steps=False,
    )
    runs = run_study(config).runs
    failed = runs[runs["status"] != "ok"]
    for row in failed.itertuples():
        print(f"failed: {row.controller} seed {row.seed}: {row.error}", file=sys.stderr)
    return runs


def summarise(table: pd.DataFrame) -> pd.DataFrame:
    grouped = table[table["status"] == "ok"].groupby("controller", sort=False)
    summary = grouped[REPORTED].mean()
    summary["collision_steps"] = grouped["collision_steps"].sum()
    summary["min_clearance"] = grouped["min_clearance"].min()
    summary["aligned_error_trans_std"] = grouped["aligned_error_trans"].std()
    return summary


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("controllers", nargs="+")
    parser.add_argument("--seeds", default="0-19")
    parser.add_argument("--noise", default="crn", choices=NOISE_MODES)
    parser.add_argument("--set", nargs="*", default=[], help="controller settings key=value")
    parser.add_argument("--jobs", type=int, default=1)
    args = parser.parse_args(argv)
    table = evaluate(
        args.controllers, parse_seeds(args.seeds), args.noise, parse_settings(args.set), args.jobs
    )
    with pd.option_context("display.width", 200, "display.max_columns", 30):
        print(summarise(table).T.to_string(float_format=lambda v: f"{v:.4g}"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
