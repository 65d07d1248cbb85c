"""``python -m studies.gpi_refinement``: the command line's steps on the :class:`Study` base."""

from __future__ import annotations

import argparse
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from mpc_zoo.simulate import NOISE_MODES
from studies import catalog, cli
from studies.gpi_refinement.builds import build_all
from studies.gpi_refinement.plan import (
    DEFAULT_SEEDS,
    DEFAULT_SIZES,
    METHOD_LABELS,
    QUICK_SEEDS,
    QUICK_SIZES,
    QUICK_STEPS,
    REFERENCE,
    RefinementPlan,
    plan_from_args,
)
from studies.gpi_refinement.report import BUILDS_FILE, write_outputs
from studies.runner import RUN_OK, StudyResult
from studies.study import Invocation, Study, run_cli

OPTIONS: dict[str, dict[str, Any]] = {
    "--sizes": {
        "nargs": "+",
        "metavar": "NXxNYxNTHETA",
        "help": f"state grids (default {','.join(DEFAULT_SIZES)})",
    },
    "--methods": {
        "nargs": "+",
        "metavar": "NAME",
        "help": f"methods ({', '.join(METHOD_LABELS)}; default all)",
    },
    "--no-reference": {"action": "store_true", "help": f"without the {REFERENCE} reference row"},
    "--seeds": {"help": f"seeds (default {DEFAULT_SEEDS})"},
    "--steps": {"type": int, "help": "episode length (default the scenario's)"},
    "--noise": {"default": "crn", "choices": NOISE_MODES, "help": "noise mode"},
    "--quick": {
        "action": "store_true",
        "help": f"smoke run: the tiny MDPs on {','.join(QUICK_SIZES)}, seeds {QUICK_SEEDS}, "
        f"{QUICK_STEPS} steps (in <name>-quick)",
    },
    "--retry-failed": {"action": "store_true", "help": "with --resume: rerun failed runs too"},
    "--no-plots": {"action": "store_true", "help": "tables and report only"},
}


class RefinementStudy(Study[RefinementPlan, StudyResult]):
    """Each GPI method on each grid size, against the CEC reference on the same seeds."""

    entry = catalog.entry("studies.gpi_refinement")

    def add_arguments(self, parser: argparse.ArgumentParser) -> None:
        for flag, spec in OPTIONS.items():
            parser.add_argument(flag, **spec)
        cli.add_plugin_argument(parser)
        cli.add_scenario_argument(parser)
        cli.add_folder_arguments(parser, default_name="gpi_refinement-<scenario>")
        cli.add_execution_arguments(parser)

    def plan(self, args: argparse.Namespace) -> RefinementPlan:
        if args.retry_failed and not args.resume:
            raise cli.UsageError("--retry-failed only makes sense with --resume")
        try:
            return plan_from_args(args)
        except ValueError as exc:
            raise cli.UsageError(str(exc)) from None

    def schema_tags(self, plan: RefinementPlan) -> Mapping[str, str]:
        return plan.tags

    def run(self, plan: RefinementPlan, call: Invocation) -> StudyResult:
        # The values first, once each, here: the workers then load them from the cache.
        builds = build_all(plan, report=lambda line: print(f"built {line}", flush=True))
        builds.to_csv(call.work / BUILDS_FILE, index=False)
        return super().run(plan, call)

    def write(self, plan: RefinementPlan, result: StudyResult, call: Invocation) -> dict[str, Path]:
        import pandas as pd

        runs = call.store.load_runs() if call.store is not None else result.runs
        builds = pd.read_csv(call.work / BUILDS_FILE, keep_default_na=False, na_values=[""])
        return write_outputs(
            plan,
            runs,
            builds,
            call.work,
            command_line=call.command_line,
            elapsed_s=call.elapsed(),
            make_plots=not call.args.no_plots,
        )

    def finish(
        self,
        plan: RefinementPlan,
        result: StudyResult,
        call: Invocation,
        written: Mapping[str, Path],
    ) -> None:
        import pandas as pd

        table = pd.read_csv(written["table"])
        columns = [
            c
            for c in (
                "method",
                "grid",
                "aligned_error_trans_mean",
                "error_ratio_to_cec",
                "shared_discounted_cost_mean",
                "shared_discounted_cost_vs_cec",
                "shared_discounted_cost_vs_cec_se",
                "build_s",
                "solve_s",
                "peak_memory_gib",
                "step_median_ms",
            )
            if c in table
        ]
        with pd.option_context("display.width", 250, "display.max_columns", 20):
            print(table[columns].to_string(index=False, float_format=lambda v: f"{v:.4g}"))
        runs = result.runs
        failed = int((runs["status"] != RUN_OK).sum())
        print(
            f"{len(runs)} runs ({result.new_runs} new, {failed} failed) in {call.elapsed():.1f} s"
        )
        print(f"study folder {written['folder']}; report {written['report']}")


def main(argv: Sequence[str] | None = None) -> int:
    return run_cli(RefinementStudy(), argv)
