"""``python -m studies.suite``: the command line, from arguments to a published study
folder."""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Mapping, Sequence
from pathlib import Path

import mpc_zoo.controllers as controllers
from mpc_zoo.scenarios import (
    DEFAULT_SUITE,
    QUICK_TAG,
    Scenario,
    ScenarioError,
    load_scenario,
    suite_scenarios,
    suites,
)
from mpc_zoo.simulate import NOISE_MODES
from studies import catalog, cli
from studies.cli import UsageError
from studies.runner import StudyResult
from studies.study import Invocation, Study, run_cli
from studies.suite.plan import SuitePlan, plan_suite
from studies.suite.report import write_outputs

KIND = "suite"
DEFAULT_SEEDS = tuple(range(5))
QUICK_SEEDS = (0,)
QUICK_STEPS = 40
COMMAND = ("python", "-m", "studies.suite")


PEER_FAMILY = "peer"
"""The registry family of the peer toolkits (mpc_zoo.controllers.peers)."""


class SuiteStudy(Study[SuitePlan, StudyResult]):
    """Every controller on every scenario of a suite, scored over the suite."""

    entry = catalog.entry("studies.suite")

    def add_arguments(self, parser: argparse.ArgumentParser) -> None:
        parser.add_argument(
            "--suite", default=DEFAULT_SUITE, help=f"built-in suite (default {DEFAULT_SUITE})"
        )
        parser.add_argument(
            "--scenarios",
            nargs="+",
            metavar="NAME_OR_PATH",
            default=None,
            help="run these scenarios instead of the whole suite (built-in names or TOML files)",
        )
        parser.add_argument(
            "--controllers",
            nargs="+",
            metavar="NAME",
            help="controllers (space or comma separated; default: every available one but the "
            "peer toolkits, see --with-peers)",
        )
        cli.add_plugin_argument(parser)
        parser.add_argument(
            "--with-peers",
            action="store_true",
            help="with the default controllers, also the installed peer toolkits (do-mpc, rockit, "
            "acados)",
        )
        parser.add_argument("--seeds", default=None, help="seeds, e.g. 0-4 or 3,5,8 (default 0-4)")
        parser.add_argument("--noise", default="crn", choices=NOISE_MODES, help="noise mode")
        parser.add_argument(
            "--steps", type=int, default=None, help="episode length (default: each scenario's)"
        )
        parser.add_argument(
            "--quick",
            action="store_true",
            help=f"smoke run: seed {QUICK_SEEDS[0]}, {QUICK_STEPS} steps, the scenarios tagged "
            f"{QUICK_TAG!r} (all when none is), in its own folder (<name>-quick)",
        )
        parser.add_argument(
            "--set",
            nargs="+",
            default=[],
            metavar="CONTROLLER:KEY=VALUE",
            help="controller settings",
        )
        parser.add_argument(
            "--preset", default=None, help="settings preset for every family that knows it"
        )
        parser.add_argument("--no-plots", action="store_true", help="tables and report only")
        parser.add_argument("--list", action="store_true", help="list the suite's scenarios")
        cli.add_folder_arguments(parser, default_name="suite-<suite>")
        cli.add_execution_arguments(parser)

    def answer(self, args: argparse.Namespace) -> str | None:
        if not args.list:
            return None
        try:
            return listing(args.suite)
        except ScenarioError as exc:
            raise UsageError(str(exc)) from None

    def plan(self, args: argparse.Namespace) -> SuitePlan:
        return plan_from_args(args)

    def write(self, plan: SuitePlan, result: StudyResult, call: Invocation) -> dict[str, Path]:
        return write_outputs(
            plan,
            result.runs,
            result.steps,
            call.work,
            call.elapsed(),
            call.command_line,
            make_plots=not call.args.no_plots,
        )

    def finish(
        self, plan: SuitePlan, result: StudyResult, call: Invocation, written: Mapping[str, Path]
    ) -> None:
        print(
            f"{len(result.runs)} runs ({result.new_runs} new) over {len(plan.scenarios)} "
            f"scenarios, {len(plan.skipped)} pairs skipped, in {call.elapsed():.1f} s; "
            f"report {written['report']}"
        )


def build_parser() -> argparse.ArgumentParser:
    return SuiteStudy().parser()


def selected_scenarios(args: argparse.Namespace) -> list[Scenario]:
    try:
        if args.scenarios:
            return [load_scenario(name) for name in args.scenarios]
        scenarios = suite_scenarios(args.suite)
    except ScenarioError as exc:
        raise UsageError(str(exc)) from None
    if args.quick:  # the smoke run: one scenario per varied dimension, where tagged
        tagged = [s for s in scenarios if QUICK_TAG in s.tags]
        return tagged or scenarios
    return scenarios


def default_controllers(with_peers: bool) -> list[str]:
    """Every available controller; the peer toolkits only when asked for: each costs
    seconds of code generation per scenario (do-mpc also about 17 ms a step), which would
    triple the suite's time, and the shootout already sets them beside their counterparts."""
    return [
        name
        for name in controllers.available()
        if with_peers or controllers.spec(name).family != PEER_FAMILY
    ]


def plan_from_args(args: argparse.Namespace) -> SuitePlan:
    if args.suite not in suites():
        raise UsageError(f"--suite {args.suite!r}: suites: {', '.join(suites())}")
    scenarios = selected_scenarios(args)
    plugins = cli.load_plugins(args.plugin)  # first: they register the names checked next
    names = cli.split_names(args.controllers)
    if names is not None:
        cli.check_controllers(names)
    else:
        names = default_controllers(with_peers=args.with_peers)
        if not names:
            raise UsageError("no controller is available here")
    chosen = names
    cli.preset_receivers(chosen, args.preset)
    settings = cli.parse_controller_settings(args.set, allowed=chosen)
    seeds = cli.seeds_from_arg(args.seeds) if args.seeds is not None else None
    if seeds is None:
        seeds = list(QUICK_SEEDS if args.quick else DEFAULT_SEEDS)
    n_steps = args.steps if args.steps is not None else (QUICK_STEPS if args.quick else None)
    name = args.name or f"{KIND}-{args.suite if not args.scenarios else 'custom'}"
    if args.noise != "crn" and args.name is None:
        name += f"-{args.noise}-noise"
    if args.quick and args.name is None:
        name += "-quick"
    config = cli.study_config(
        args,
        controllers=tuple(names),
        seeds=tuple(seeds),
        noise_mode=args.noise,
        n_steps=n_steps,
        settings=settings,
        executor=cli.resolve_executor(args.executor, args.jobs),
        name=cli.check_name(name),
        kind=KIND,
        plugins=plugins,
    )
    plan = plan_suite(config, scenarios, args.suite if not args.scenarios else "custom")
    # every task names the plugins, for the workers to import before building
    tasks = tuple(dataclasses.replace(task, plugins=config.plugins) for task in plan.tasks)
    return dataclasses.replace(plan, tasks=tasks)


def listing(suite: str) -> str:
    lines = [f"suite {suite}:"]
    lines += [f"    {s.name:24s} {s.description}" for s in suite_scenarios(suite)]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    return run_cli(SuiteStudy(), argv)
