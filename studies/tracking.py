"""Tracking check: closed-loop error and safety of controllers over a range of seeds.

The acceptance figure of every controller issue ("mean aligned error over seeds 0-19,
zero steps inside an obstacle") comes from here::

    python -m studies.tracking nlp-ipopt rti-osqp --seeds 0-19
    python -m studies.tracking gpi-lookahead --seeds 0-19 --set preset=fine
    python -m studies.tracking rti-osqp --scenario my_scenario.toml
    python -m studies.tracking my-controller --plugin my_controllers   # one of your own

It prints a table and keeps none: nothing is written, so there is nothing to resume.
Exit codes: 0 done, 1 every run failed, 2 bad arguments, 130 interrupted.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import pandas as pd

from mpc_zoo.scenarios import ScenarioError
from mpc_zoo.simulate import NOISE_MODES
from studies import catalog, cli
from studies.cli import UsageError
from studies.runner import StudyConfig, StudyResult, run_study, study_tasks
from studies.study import Invocation, RunPlan, Study, run_cli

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
    progress: bool = False,
    scenario: str = "course",
) -> pd.DataFrame:
    """One row per (controller, seed) with every metric of the core: the study runner's
    run table, so a run that fails is a failed row and the others still count."""
    config = tracking_config(names, seeds, noise, settings, jobs, scenario)
    runs = run_study(config, progress=progress).runs
    failed = runs[runs["status"] != "ok"]
    for row in failed.itertuples():
        print(f"failed: {row.controller} seed {row.seed}: {row.error}", file=sys.stderr)
    return runs


def tracking_config(
    names: list[str],
    seeds: list[int],
    noise: str = "crn",
    settings: dict[str, Any] | None = None,
    jobs: int = 1,
    scenario: str = "course",
    plugins: tuple[str, ...] = (),
) -> StudyConfig:
    """The study a tracking check runs: every controller with the same ``settings``; it
    keeps no tables (``write_steps`` off, and no store). ``plugins``: modules that
    register controllers (``--plugin``), imported here and by every worker."""
    return StudyConfig(
        controllers=tuple(names),
        seeds=tuple(seeds),
        scenario=scenario,
        noise_mode=noise,
        settings={name: dict(settings or {}) for name in names},
        executor="process" if jobs > 1 else "serial",
        jobs=jobs,
        name="tracking",
        kind="tracking",
        write_steps=False,
        plugins=plugins,
    )


def summarise(table: pd.DataFrame) -> pd.DataFrame:
    """Per controller: the means of :data:`REPORTED` over the successful runs (times in
    milliseconds, the column names say so), collisions summed, clearance the minimum."""
    grouped = table[table["status"] == "ok"].groupby("controller", sort=False)
    summary = grouped[REPORTED].mean()
    summary["collision_steps"] = grouped["collision_steps"].sum()
    summary["min_clearance"] = grouped["min_clearance"].min()
    summary["aligned_error_trans_std"] = grouped["aligned_error_trans"].std()
    summary["step_time_median"] *= 1e3
    return summary.rename(columns={"step_time_median": "step_time_median [ms]"})


class TrackingStudy(Study[RunPlan, StudyResult]):
    """The closed loops of a few controllers over a range of seeds, as a printed table."""

    entry = catalog.entry("studies.tracking")
    description = (
        "Tracking check: closed-loop error and safety of controllers over a range of seeds."
    )
    writes = False

    def add_arguments(self, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("controllers", nargs="+")
        cli.add_plugin_argument(parser)
        parser.add_argument("--seeds", default="0-19")
        parser.add_argument("--noise", default="crn", choices=NOISE_MODES)
        cli.add_scenario_argument(parser)
        parser.add_argument(
            "--set", nargs="*", default=[], help="settings key=value, given to every controller"
        )
        parser.add_argument("--jobs", type=int, default=1)

    def plan(self, args: argparse.Namespace) -> RunPlan:
        plugins = cli.load_plugins(args.plugin)  # first: they register the names checked next
        names = cli.split_names(args.controllers, option="controllers") or []
        cli.check_controllers(names)
        seeds = cli.seeds_from_arg(args.seeds)
        try:
            settings = cli.parse_settings(args.set)
        except ValueError as exc:
            raise UsageError(str(exc)) from None
        cli.resolve_executor("auto", args.jobs)
        try:
            config = tracking_config(
                names, seeds, args.noise, settings, args.jobs, args.scenario, plugins
            )
        except (ScenarioError, ValueError) as exc:
            raise UsageError(str(exc)) from None
        return RunPlan(config, tuple(study_tasks(config)))

    def finish(
        self, plan: RunPlan, result: StudyResult, call: Invocation, written: Mapping[str, Path]
    ) -> None:
        runs = result.runs
        with pd.option_context("display.width", 200, "display.max_columns", 30):
            print(summarise(runs).T.to_string(float_format=lambda v: f"{v:.4g}"))
        for row in runs[runs["status"] != "ok"].itertuples():
            print(f"failed: {row.controller} seed {row.seed}: {row.error}", file=sys.stderr)


def main(argv: Sequence[str] | None = None) -> int:
    return run_cli(TrackingStudy(), argv)


if __name__ == "__main__":
    sys.exit(main())
