"""``python -m studies.scaling``: the command line's steps on the :class:`Study` base."""

from __future__ import annotations

import argparse
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import pandas as pd

from mpc_zoo.simulate import NOISE_MODES
from mpc_zoo.validation import MAX_HORIZON
from studies import catalog, cli
from studies.cli import UsageError
from studies.runner import RUN_OK, StudyResult
from studies.scaling.fit import fit_table
from studies.scaling.plan import (
    DEFAULT_HORIZONS,
    DEFAULT_OBSTACLE_HORIZON,
    DEFAULT_OBSTACLES,
    DEFAULT_SEEDS,
    DEFAULT_STEPS,
    MAX_OBSTACLES,
    QUICK_CONTROLLERS,
    QUICK_HORIZONS,
    QUICK_OBSTACLES,
    QUICK_SEEDS,
    QUICK_STEPS,
    ScalingPlan,
    plan_from_args,
)
from studies.scaling.report import write_outputs
from studies.study import Invocation, Study, run_cli


def _listed(values: Sequence[int]) -> str:
    return ",".join(map(str, values))


QUICK_HELP = (
    f"smoke run: {', '.join(QUICK_CONTROLLERS)}; horizons {_listed(QUICK_HORIZONS)}; obstacles "
    f"{_listed(QUICK_OBSTACLES)}; seeds {QUICK_SEEDS}; {QUICK_STEPS} steps (in <name>-quick)"
)
OPTIONS: dict[str, dict[str, Any]] = {
    "--controllers": {
        "nargs": "+",
        "metavar": "NAME",
        "help": "controllers to compare (default: the installed ones of the CEC solvers)",
    },
    "--horizons": {
        "nargs": "+",
        "metavar": "T",
        "help": f"horizons of the horizon axis, 1 to {MAX_HORIZON} "
        f"(default {_listed(DEFAULT_HORIZONS)})",
    },
    "--obstacles": {
        "nargs": "+",
        "metavar": "N",
        "help": f"obstacle counts of the obstacle axis, 0 to {MAX_OBSTACLES} "
        f"(default {_listed(DEFAULT_OBSTACLES)})",
    },
    "--obstacle-horizon": {
        "type": int,
        "default": DEFAULT_OBSTACLE_HORIZON,
        "metavar": "T",
        "help": "the horizon of the obstacle axis (default %(default)s)",
    },
    "--seeds": {"help": f"seeds, the repeats of a cell (default {DEFAULT_SEEDS})"},
    "--steps": {"type": int, "help": f"episode length (default {DEFAULT_STEPS})"},
    "--noise": {"default": "crn", "choices": NOISE_MODES, "help": "noise mode"},
    "--quick": {"action": "store_true", "help": QUICK_HELP},
    "--retry-failed": {"action": "store_true", "help": "with --resume: rerun failed runs too"},
    "--no-plots": {"action": "store_true", "help": "tables and report only"},
}
"""The study's own options; those every study shares come from :mod:`studies.cli`."""


class ScalingStudy(Study[ScalingPlan, StudyResult]):
    """Every controller against the horizon and against the obstacle count."""

    entry = catalog.entry("studies.scaling")

    def add_arguments(self, parser: argparse.ArgumentParser) -> None:
        for flag, spec in OPTIONS.items():
            parser.add_argument(flag, **spec)
        cli.add_plugin_argument(parser)
        cli.add_scenario_argument(parser)
        cli.add_folder_arguments(parser, default_name="scaling-<scenario>")
        cli.add_execution_arguments(parser)

    def plan(self, args: argparse.Namespace) -> ScalingPlan:
        if args.retry_failed and not args.resume:
            raise UsageError("--retry-failed only makes sense with --resume")
        try:
            return plan_from_args(args)
        except ValueError as exc:  # a config value refused: one line
            raise UsageError(str(exc)) from None

    def schema_tags(self, plan: ScalingPlan) -> Mapping[str, str]:
        return plan.tags

    def write(self, plan: ScalingPlan, result: StudyResult, call: Invocation) -> dict[str, Path]:
        # the run table as the folder holds it: the files are made from it alone
        runs = call.store.load_runs() if call.store is not None else result.runs
        return write_outputs(
            plan,
            runs,
            call.work,
            command_line=call.command_line,
            elapsed_s=call.elapsed(),
            make_plots=not call.args.no_plots,
        )

    def finish(
        self,
        plan: ScalingPlan,
        result: StudyResult,
        call: Invocation,
        written: Mapping[str, Path],
    ) -> None:
        columns = ["controller", "axis", "fitted_against", "points", "b", "b_se"]
        shown = fit_table(result.runs)[columns]
        runs = result.runs
        counts = f"{len(runs)} runs ({result.new_runs} new, {int((runs['status'] != RUN_OK).sum())}"
        with pd.option_context("display.width", 200):
            table = shown.to_string(index=False, float_format=lambda v: f"{v:.3g}")
        print(f"{table}\n{counts} failed) in {call.elapsed():.1f} s")
        print(f"study folder {written['folder']}; report {written['report']}")


def main(argv: Sequence[str] | None = None) -> int:
    return run_cli(ScalingStudy(), argv)
