"""The solver shootout: every controller side by side on the course problem.

    python -m studies.solver_shootout                  # every available controller, 10 seeds
    python -m studies.solver_shootout --quick          # smoke run: 2 seeds, 40 steps
    python -m studies.solver_shootout --controllers baseline-p nlp-ipopt --seeds 0-4
    python -m studies.solver_shootout --resume         # finish an interrupted study
    python -m studies.solver_shootout --list           # controllers and scenarios
    python -m studies.solver_shootout --plugin my_controllers --controllers mine baseline-p

Each study has its own folder ``<out>/<name>/`` (``--out`` defaults to the git-ignored
``runs/``; ``--name`` to ``solver_shootout-<scenario>``) holding ``manifest.json`` (the
study's config), ``runs.csv`` (one row per run, appended as runs finish),
``steps.parquet`` (one row per step), ``summary.csv``, the figures (PNG and PDF), the
report ``report.md`` and each of its tables as CSV and LaTeX under ``tables/``. The work
happens in ``<name>.partial/``, swapped in only when the study has finished: an
interrupted study leaves the previous results whole, and ``--resume`` continues it. A
folder holding a different study is refused unless ``--force``.

The peer toolkits (registry family ``peer``) run on a preset of their own
(``sigma-margin``: :data:`~mpc_zoo.controllers.peers.common.PEER_DEFAULT_PRESET`), the
project's controllers on theirs, so their rows solve different problems and never share
a table. ``summary.csv``, the main tables and the figures hold the project's controllers;
each peer in the study also brings its project counterpart
(:data:`studies.peers.versus.PAIRS`) built with the peer's preset, run as ``NAME@PRESET``
on the same seeds (unless the study runs that controller on that preset already), and
the report's "Versus the toolkits" section and ``versus_summary.csv`` set the two side by
side (:mod:`studies.peers.counterparts`).

``--plugin MODULE`` imports a module of one's own that registers controllers
(``mpc_zoo.controllers.register``) before anything else, here and in every worker; the
report's command line, which holds it, runs the study again (with the same PYTHONPATH).

Exit codes: 0 done (a line says how many runs failed, if any), 1 every run failed,
2 bad arguments (nothing run), 130 interrupted.
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Mapping, Sequence
from pathlib import Path

import mpc_zoo.controllers as controllers
from mpc_zoo.model import noise_floor
from mpc_zoo.simulate import NOISE_MODES
from studies import catalog, cli, plots
from studies.cli import UsageError
from studies.peers.counterparts import (
    PEER_FAMILY,
    PeerPlan,
    counterpart_run,
    counterparts_of,
    is_peer,
    peer_preset,
    plan_peers,
    ran_here,
    with_counterparts,
    write_versus_summary,
)
from studies.report import (
    BREAKDOWN_FIGURE,
    Versus,
    course_reproduction,
    environment,
    write_report,
)
from studies.runner import (
    SCENARIOS,
    StudyConfig,
    StudyResult,
    default_study_name,
    scenario,
    study_tasks,
)
from studies.study import Invocation, RunPlan, Study, run_cli

__all__ = [
    "PEER_FAMILY",
    "PeerPlan",
    "ShootoutStudy",
    "build_parser",
    "config_from_args",
    "counterpart_run",
    "counterparts_of",
    "is_peer",
    "listing",
    "main",
    "peer_preset",
    "plan_peers",
    "with_counterparts",
    "write_outputs",
]

KIND = "solver_shootout"
QUICK_SEEDS = (0, 1)
QUICK_STEPS = 40
SUMMARY_FILE = "summary.csv"
VERSUS_SUMMARY_FILE = "versus_summary.csv"
REPORT_FILE = "report.md"


class ShootoutStudy(Study[RunPlan, StudyResult]):
    """Every controller on the same seeds of one scenario; the peers beside their
    counterparts."""

    entry = catalog.entry("studies.solver_shootout")
    description = (
        "Run every controller on the same seeds and write tables, figures and a Markdown report."
    )

    def __init__(self) -> None:
        self.registered: list[str] = []
        """The peers' counterpart rows registered for this study, removed at the end."""

    def add_arguments(self, parser: argparse.ArgumentParser) -> None:
        parser.add_argument(
            "--controllers",
            nargs="+",
            metavar="NAME",
            help="controllers to run (space or comma separated; default: every available one)",
        )
        cli.add_plugin_argument(parser)
        parser.add_argument("--seeds", default=None, help="seeds, e.g. 0-9 or 3,5,8 (default 0-9)")
        cli.add_scenario_argument(parser)
        parser.add_argument("--noise", default="crn", choices=NOISE_MODES, help="noise mode")
        parser.add_argument("--steps", type=int, default=None, help="episode length (default 240)")
        cli.add_folder_arguments(parser, default_name="solver_shootout-<scenario>")
        cli.add_execution_arguments(parser)
        parser.add_argument(
            "--quick",
            action="store_true",
            help=f"smoke run: seeds {QUICK_SEEDS[0]}-{QUICK_SEEDS[-1]}, {QUICK_STEPS} steps, "
            "in its own folder (<name>-quick)",
        )
        parser.add_argument(
            "--retry-failed", action="store_true", help="with --resume: rerun failed runs too"
        )
        parser.add_argument("--list", action="store_true", help="list controllers and scenarios")
        parser.add_argument(
            "--set",
            nargs="+",
            default=[],
            metavar="CONTROLLER:KEY=VALUE",
            help="controller settings, e.g. rti-osqp:horizon=10",
        )
        parser.add_argument(
            "--preset",
            default=None,
            help="settings preset (e.g. seed or tuned) for every controller whose family knows it",
        )
        parser.add_argument(
            "--plot-seed", type=int, default=None, help="seed of the trajectory plot"
        )
        parser.add_argument(
            "--gif",
            nargs="?",
            const="",
            default=None,
            metavar="CONTROLLER",
            help="also write a GIF of one rollout (default: the first controller)",
        )
        parser.add_argument("--no-plots", action="store_true", help="tables and report only")

    def answer(self, args: argparse.Namespace) -> str | None:
        if not args.list:
            return None
        cli.load_plugins(args.plugin)  # their controllers belong in the listing
        return listing()

    def plan(self, args: argparse.Namespace) -> RunPlan:
        config = config_from_args(args)
        try:
            config = with_counterparts(config, self.registered)
        except ValueError as exc:
            raise UsageError(str(exc)) from None
        return RunPlan(config, tuple(study_tasks(config)))

    def write(self, plan: RunPlan, result: StudyResult, call: Invocation) -> dict[str, Path]:
        args = call.args
        return write_outputs(
            result,
            call.work,
            make_plots=not args.no_plots,
            plot_seed=args.plot_seed,
            gif=args.gif,
            command_line=call.command_line,
        )

    def finish(
        self, plan: RunPlan, result: StudyResult, call: Invocation, written: Mapping[str, Path]
    ) -> None:
        failed = int((result.runs["status"] == "failed").sum())
        print(
            f"{len(result.runs)} runs ({result.new_runs} new, {failed} failed) in "
            f"{call.elapsed():.1f} s; study folder {written['folder']}; "
            f"report {written['report']}"
        )

    def cleanup(self) -> None:
        for name in self.registered:
            controllers.unregister(name, missing_ok=True)
        self.registered.clear()


def build_parser() -> argparse.ArgumentParser:
    return ShootoutStudy().parser()


def listing() -> str:
    lines = ["controllers (default order; * = not installed here, b = benchmark-only):"]
    installed = set(controllers.available(include_benchmark=True))
    for name in controllers.registered():
        entry = controllers.spec(name)
        flag = ("*" if name not in installed else " ") + ("b" if entry.benchmark_only else " ")
        lines.append(f"  {flag} {name:<22} {entry.family:<10} {entry.description}")
        if name not in installed and entry.install_hint:
            lines.append(
                f"  {'':<2} {'':<22} {'':<10} unavailable here; install: {entry.install_hint}"
            )
    lines.append("scenarios:")
    for name, scen in SCENARIOS.items():
        lines.append(f"    {name:<22} {scen.description}")
    return "\n".join(lines)


def config_from_args(args: argparse.Namespace) -> StudyConfig:
    cli.check_numbers(args)
    plugins = cli.load_plugins(args.plugin)  # first: they register the names checked below
    names = cli.split_names(args.controllers)
    if names is not None:
        cli.check_controllers(names)
    elif not controllers.available():
        raise UsageError("no controller is available here")
    seeds = cli.seeds_from_arg(args.seeds) if args.seeds is not None else None
    if args.quick:
        seeds = seeds if seeds is not None else list(QUICK_SEEDS)
    n_steps = args.steps if args.steps is not None else (QUICK_STEPS if args.quick else None)
    try:
        scenario(args.scenario)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    executor = cli.resolve_executor(args.executor, args.jobs)
    chosen = names if names is not None else controllers.available()
    cli.preset_receivers(chosen, args.preset)
    settings = cli.parse_controller_settings(args.set, allowed=chosen)
    if args.resume is False and args.retry_failed:
        raise UsageError("--retry-failed only makes sense with --resume")
    name = args.name or default_study_name("solver_shootout", args.scenario, args.noise)
    if args.quick and args.name is None:
        name += "-quick"
    config = cli.study_config(
        args,
        controllers=tuple(names) if names is not None else None,
        seeds=tuple(seeds) if seeds is not None else tuple(range(10)),
        scenario=args.scenario,
        noise_mode=args.noise,
        n_steps=n_steps,
        settings=settings,
        executor=executor,
        name=cli.check_name(name),
        kind=KIND,
        plugins=plugins,
    )
    if args.plot_seed is not None and args.plot_seed not in config.seeds:
        raise UsageError(
            f"--plot-seed {args.plot_seed} is not one of this study's seeds "
            f"({seeds_label(config.seeds)})"
        )
    if args.gif and args.gif not in config.controller_names():
        raise UsageError(f"--gif {args.gif!r} is not one of this study's controllers")
    return config


def seeds_label(seeds: Sequence[int]) -> str:
    contiguous = list(seeds) == list(range(seeds[0], seeds[0] + len(seeds)))
    if contiguous and len(seeds) > 2:
        return f"{seeds[0]}-{seeds[-1]}"
    return ", ".join(str(s) for s in seeds)


def config_lines(config: StudyConfig, result: StudyResult) -> list[str]:
    scen = scenario(config.scenario)
    plan = plan_peers(config)
    peers = (
        [
            f"peer toolkits {', '.join(f'`{n}`' for n in plan.peers)}, each on its own preset "
            "with its project counterpart: in their own section, not in the main tables"
        ]
        if plan.pairs
        else []
    )
    return [
        f"scenario `{scen.name}`: {scen.description} (plant noise scale {scen.noise_scale:g})",
        f"seeds {', '.join(str(s) for s in config.seeds)}; {config.steps()} steps per episode "
        f"(dt = {scen.problem.dt:g} s)",
        f"controllers: {', '.join(f'`{n}`' for n in dict.fromkeys(result.runs['controller']))}",
        f"preset: `{config.preset}`" if config.preset else "preset: each controller's default",
        *peers,
        *(
            [f"plugin module(s): {', '.join(f'`{m}`' for m in config.plugins)}"]
            if config.plugins
            else []
        ),
        f"executor `{config.executor}` with {config.jobs} job(s); {result.new_runs} run(s) "
        f"computed now, {len(result.runs) - result.new_runs} kept from an earlier run (--resume)",
        "timings are wall-clock on a shared machine: compare ratios, not absolute values",
    ]


def write_outputs(
    result: StudyResult,
    out_dir: Path,
    make_plots: bool = True,
    plot_seed: int | None = None,
    gif: str | None = None,
    command_line: Sequence[str] | None = None,
) -> dict[str, Path]:
    """The separate writing step: summary CSV, figures, optional GIF and the report.

    The summary, the main tables and the figures hold the project's controllers; the
    peers and their counterparts go to ``versus_summary.csv`` and the report's section
    of their own."""
    config = result.config
    scen = scenario(config.scenario)
    problem = dataclasses.replace(scen.problem, n_steps=config.steps())
    noise_off = scen.noise_for(config.noise_mode) == "off"
    full = result.summary()
    plan = plan_peers(config)
    aside = set(plan.peers) | set(plan.extra)  # rows that solve the peers' problems
    summary = full[[label not in aside for label in full.index]]
    runs = result.runs[~result.runs["controller"].isin(aside).to_numpy()]
    out_dir.mkdir(parents=True, exist_ok=True)
    written: dict[str, Path] = {}
    summary_path = out_dir / SUMMARY_FILE
    summary.to_csv(summary_path)
    written["summary"] = summary_path
    versus = None
    if plan.pairs:
        versus = Versus(
            pairs=ran_here(plan, full.index),
            summary=full.loc[[label for label in plan.labels() if label in full.index]],
            runs=result.runs[result.runs["controller"].isin(plan.labels()).to_numpy()],
        )
        written["versus_summary"] = write_versus_summary(versus, out_dir / VERSUS_SUMMARY_FILE)
    figures: dict[str, Path] = {}
    order = list(summary.index)
    steps = result.steps
    ok_steps = steps[~steps["controller"].isin(aside).to_numpy()] if not steps.empty else steps
    if make_plots and not ok_steps.empty:
        seed = plot_seed if plot_seed is not None else int(config.seeds[0])
        if seed not in set(ok_steps["seed"]):
            seed = int(sorted(ok_steps["seed"].unique())[0])
        figures[f"Trajectories, seed {seed}"] = plots.plot_trajectories(
            ok_steps, problem, out_dir, seed=seed, order=order, stem="trajectories"
        )[0]
        figures["Position error over time"] = plots.plot_position_error(
            ok_steps,
            problem,
            out_dir,
            order=order,
            noise_scale=0.0 if noise_off else scen.noise_scale,
            stem="position_error",
        )[0]
        figures["Step and solve time distributions"] = plots.plot_time_distributions(
            ok_steps, out_dir, order=order, stem="step_times"
        )[0]
        figures[BREAKDOWN_FIGURE] = plots.plot_time_breakdown(summary, out_dir, order=order)[0]
        floor = 0.0 if noise_off else noise_floor(problem) * scen.noise_scale
        figures["Aligned error against median step time"] = plots.plot_error_vs_time(
            runs, summary, out_dir, floor=floor, stem="error_vs_time"
        )[0]
        if gif is not None:
            target = gif or (order[0] if order else str(steps["controller"].iloc[0]))
            if target not in set(steps["controller"]):  # a peer may be animated too
                raise UsageError(f"--gif: no steps of controller {target!r} in this study")
            gif_path = out_dir / f"{target}_seed{seed}.gif"
            plots.animate_rollout(steps, problem, gif_path, target, seed)
            figures[f"Animation: {target}, seed {seed}"] = gif_path
    written.update({f"figure:{k}": v for k, v in figures.items()})
    report_path = out_dir / REPORT_FILE
    write_report(
        report_path,
        title="mpc_zoo solver shootout",
        summary=summary,
        runs=runs,
        config_lines=config_lines(config, result),
        controller_info=result.controller_info,
        figures=figures,
        problem=problem,
        noise_scale=scen.noise_scale,
        noise_off=noise_off,
        env=environment(),
        reproduction=course_reproduction(),
        elapsed_s=result.elapsed_s,
        command_line=command_line,
        noise_mode=scen.noise_for(config.noise_mode),
        versus=versus,
    )
    written["report"] = report_path
    return written


def main(argv: Sequence[str] | None = None) -> int:
    return run_cli(ShootoutStudy(), argv)


if __name__ == "__main__":
    raise SystemExit(main())
