"""``python -m studies.safety``: the safety study's command line and its steps, from the
arguments to a published study folder."""

from __future__ import annotations

import argparse
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd

from mpc_zoo.fileio import replaced_atomically
from mpc_zoo.simulate import NOISE_MODES
from studies import catalog, cli
from studies.runner import SCENARIOS, run_study, study_tasks
from studies.safety.plan import (
    DEFAULT_CONTROLLERS,
    DEFAULT_EPISODES,
    DEFAULT_FIRST_SEED,
    DEFAULT_NEAR_MISS_M,
    STUDY_KIND,
    SafetyPlan,
    build_plan,
    reused_runs,
)
from studies.safety.summary import safety_summary
from studies.study import Invocation, Study, run_cli


@dataclass
class SafetyResult:
    """Each part's run table and its safety summary, by part name."""

    tables: dict[str, pd.DataFrame] = field(default_factory=dict)
    summaries: dict[str, pd.DataFrame] = field(default_factory=dict)

    @property
    def runs(self) -> pd.DataFrame:
        return pd.concat(self.tables.values(), ignore_index=True)


class SafetyStudy(Study[SafetyPlan, SafetyResult]):
    """Collision risk over many episodes; one part per scenario and noise mode."""

    entry = catalog.entry("studies.safety")
    description = "Safety study: collision risk over many episodes, with exact confidence bounds."

    def add_arguments(self, parser: argparse.ArgumentParser) -> None:
        parser.add_argument(
            "--controllers",
            nargs="+",
            default=None,
            help=f"controllers (default: {' '.join(DEFAULT_CONTROLLERS)})",
        )
        cli.add_plugin_argument(parser)
        parser.add_argument(
            "--episodes",
            type=int,
            default=DEFAULT_EPISODES,
            help="episodes per controller and part",
        )
        parser.add_argument(
            "--first-seed", type=int, default=DEFAULT_FIRST_SEED, help="seeds start here"
        )
        parser.add_argument(
            "--noise", nargs="+", default=["crn", "course"], choices=[m for m in NOISE_MODES]
        )
        parser.add_argument(
            "--scenarios",
            nargs="+",
            default=["course"],
            metavar="NAME_OR_PATH",
            help=f"built-in scenario names or scenario files (e.g. {', '.join(SCENARIOS)})",
        )
        parser.add_argument(
            "--set", nargs="*", default=[], metavar="CONTROLLER:KEY=VALUE", help="settings"
        )
        parser.add_argument(
            "--preset", default=None, help="a named preset for every family knowing it"
        )
        parser.add_argument(
            "--variant",
            action="append",
            default=[],
            metavar="LABEL:KEY=VALUE[,KEY=VALUE]",
            help="also run every controller as CONTROLLER@LABEL with these settings",
        )
        parser.add_argument("--confidence", type=float, default=0.95, help="of the upper bounds")
        parser.add_argument(
            "--near-miss",
            type=float,
            default=DEFAULT_NEAR_MISS_M,
            help="clearance [m] below which an episode counts as a near miss",
        )
        parser.add_argument("--no-plots", action="store_true", help="skip the clearance figure")
        parser.add_argument(
            "--reuse",
            nargs="+",
            type=Path,
            default=[],
            metavar="FOLDER",
            help="take the matching runs of earlier safety studies' folders instead of "
            "running them again (one per controller is rerun first and must reproduce to "
            "the bit)",
        )
        cli.add_execution_arguments(parser)
        cli.add_folder_arguments(parser, STUDY_KIND)

    def plan(self, args: argparse.Namespace) -> SafetyPlan:
        return build_plan(args)

    def check(self, plan: SafetyPlan, args: argparse.Namespace) -> None:
        """Every part checked, then the runs of ``--reuse`` (each controller's first one
        rerun): all before the first run."""
        for part in plan.parts:
            cli.check_before_running(part, study_tasks(part))
        plan.carried.update(reused_runs(plan, args.reuse))

    def run(self, plan: SafetyPlan, call: Invocation) -> SafetyResult:
        result = SafetyResult()
        for part in plan.parts:
            store = call.open_store(call.work / part.name, write_steps=False)
            runs = run_study(
                part,
                store=store,
                resume=call.resume,
                progress=True,
                carried=plan.carried.get(part.name),
            ).runs
            result.tables[part.name] = runs
            result.summaries[part.name] = safety_summary(
                runs, part.steps(), plan.confidence, plan.near_miss_m
            ).assign(part=part.name)
        return result

    def write(self, plan: SafetyPlan, result: SafetyResult, call: Invocation) -> dict[str, Path]:
        from studies.safety.figure import plot_clearance
        from studies.safety.report import SUMMARY_FILE, write_report

        summary = pd.concat(result.summaries.values(), ignore_index=True)
        with replaced_atomically(call.work / SUMMARY_FILE) as tmp:
            summary.to_csv(tmp, index=False)
        no_plots = call.args.no_plots
        figure = [] if no_plots else plot_clearance(result.tables, call.work, plan.near_miss_m)
        report = write_report(
            plan,
            result.tables,
            result.summaries,
            call.work,
            figure,
            call.elapsed(),
            call.command_line,
            carried={name: len(table) for name, table in plan.carried.items()},
        )
        return {"report": report}

    def finish(
        self, plan: SafetyPlan, result: SafetyResult, call: Invocation, written: Mapping[str, Path]
    ) -> None:
        from studies.safety.report import percent_text

        for label, table in result.summaries.items():
            print(f"{label}:")
            for row in table.itertuples(index=False):
                print(
                    f"  {row.controller}: {row.episodes} episodes, {row.collision_steps} "
                    f"collision steps in {row.collision_episodes} episodes (per-episode risk "
                    f"<= {percent_text(row.episode_upper, 3)} at {100 * plan.confidence:g} "
                    f"%), aligned error {row.aligned_error_mean:.2f}"
                )
        print(f"study folder {written['folder']}; report {written['report']}")


def main(argv: Sequence[str] | None = None) -> int:
    return run_cli(SafetyStudy(), argv)
