"""The solver shootout: every controller side by side on the course problem.

    python -m studies.solver_shootout                  # every available controller, 10 seeds
    python -m studies.solver_shootout --quick          # smoke run: 2 seeds, 40 steps
    python -m studies.solver_shootout --controllers baseline-p nlp-ipopt --seeds 0-4
    python -m studies.solver_shootout --resume         # finish an interrupted study
    python -m studies.solver_shootout --list           # controllers and scenarios

Each study has its own folder ``<out>/<name>/`` (``--out`` defaults to the git-ignored
``runs/``; ``--name`` to ``solver_shootout-<scenario>``) holding ``manifest.json`` (the
study's config), ``runs.csv`` (one row per run, appended as runs finish),
``steps.parquet`` (one row per step), ``summary.csv``, the figures (PNG and PDF) and the
report ``report.md``. The work happens in ``<name>.partial/``, swapped in only when the
study has finished: an interrupted study leaves the previous results whole, and
``--resume`` continues it. A folder holding a different study is refused unless
``--force``.

Exit codes: 0 done (a line says how many runs failed, if any), 1 every run failed,
2 bad arguments (nothing run), 130 interrupted.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import mpc_zoo.controllers as controllers
from mpc_zoo.model import noise_floor
from mpc_zoo.simulate import NOISE_MODES
from studies import plots
from studies.cli import (
    StudyArgumentParser,
    UsageError,
    add_execution_arguments,
    add_folder_arguments,
    add_scenario_argument,
    check_before_running,
    check_controllers,
    check_name,
    check_numbers,
    configure_logging,
    failure_verdict,
    interrupted,
    open_folder,
    parse_controller_settings,
    preset_receivers,
    resolve_executor,
    seeds_from_arg,
    split_names,
)
from studies.report import BREAKDOWN_FIGURE, course_reproduction, environment, write_report
from studies.runner import (
    SCENARIOS,
    RunStore,
    StoreIntegrityError,
    StudyConfig,
    StudyResult,
    default_study_name,
    run_study,
    scenario,
    study_tasks,
)

QUICK_SEEDS = (0, 1)
QUICK_STEPS = 40
COMMAND = ("python", "-m", "studies.solver_shootout")
SUMMARY_FILE = "summary.csv"
REPORT_FILE = "report.md"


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


def build_parser() -> argparse.ArgumentParser:
    parser = StudyArgumentParser(
        prog="python -m studies.solver_shootout",
        description="Run every controller on the same seeds and write tables, figures and a "
        "Markdown report.",
        epilog="Exit codes: 0 done, 1 every run failed, 2 bad arguments, 130 interrupted.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--controllers",
        nargs="+",
        metavar="NAME",
        help="controllers to run (space or comma separated; default: every available one)",
    )
    parser.add_argument("--seeds", default=None, help="seeds, e.g. 0-9 or 3,5,8 (default 0-9)")
    add_scenario_argument(parser)
    parser.add_argument("--noise", default="crn", choices=NOISE_MODES, help="noise mode")
    parser.add_argument("--steps", type=int, default=None, help="episode length (default 240)")
    add_folder_arguments(parser, default_name="solver_shootout-<scenario>")
    add_execution_arguments(parser)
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
    parser.add_argument("--plot-seed", type=int, default=None, help="seed of the trajectory plot")
    parser.add_argument(
        "--gif",
        nargs="?",
        const="",
        default=None,
        metavar="CONTROLLER",
        help="also write a GIF of one rollout (default: the first controller)",
    )
    parser.add_argument("--no-plots", action="store_true", help="tables and report only")
    return parser


def config_from_args(args: argparse.Namespace) -> StudyConfig:
    check_numbers(args)
    names = split_names(args.controllers)
    if names is not None:
        check_controllers(names)
    elif not controllers.available():
        raise UsageError("no controller is available here")
    seeds = seeds_from_arg(args.seeds) if args.seeds is not None else None
    if args.quick:
        seeds = seeds if seeds is not None else list(QUICK_SEEDS)
    n_steps = args.steps if args.steps is not None else (QUICK_STEPS if args.quick else None)
    try:
        scenario(args.scenario)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    executor = resolve_executor(args.executor, args.jobs)
    chosen = names if names is not None else controllers.available()
    preset_receivers(chosen, args.preset)
    settings = parse_controller_settings(args.set, allowed=chosen)
    if args.resume is False and args.retry_failed:
        raise UsageError("--retry-failed only makes sense with --resume")
    name = args.name or default_study_name("solver_shootout", args.scenario, args.noise)
    if args.quick and args.name is None:
        name += "-quick"
    try:
        config = StudyConfig(
            controllers=tuple(names) if names is not None else None,
            seeds=tuple(seeds) if seeds is not None else tuple(range(10)),
            scenario=args.scenario,
            noise_mode=args.noise,
            n_steps=n_steps,
            settings=settings,
            preset=args.preset,
            executor=executor,
            jobs=args.jobs,
            out_dir=args.out,
            name=check_name(name),
            kind="solver_shootout",
            run_timeout_s=args.run_timeout,
            dask_scheduler=args.dask_scheduler,
        )
    except ValueError as exc:
        raise UsageError(str(exc)) from None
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
    return [
        f"scenario `{scen.name}`: {scen.description} (plant noise scale {scen.noise_scale:g})",
        f"seeds {', '.join(str(s) for s in config.seeds)}; {config.steps()} steps per episode "
        f"(dt = {scen.problem.dt:g} s)",
        f"controllers: {', '.join(f'`{n}`' for n in dict.fromkeys(result.runs['controller']))}",
        f"preset: `{config.preset}`" if config.preset else "preset: each controller's default",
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
    """The separate writing step: summary CSV, figures, optional GIF and the report."""
    config = result.config
    scen = scenario(config.scenario)
    problem = dataclasses.replace(scen.problem, n_steps=config.steps())
    noise_off = scen.noise_for(config.noise_mode) == "off"
    summary = result.summary()
    out_dir.mkdir(parents=True, exist_ok=True)
    written: dict[str, Path] = {}
    summary_path = out_dir / SUMMARY_FILE
    summary.to_csv(summary_path)
    written["summary"] = summary_path
    figures: dict[str, Path] = {}
    order = list(summary.index)
    ok_steps = result.steps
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
            result.runs, summary, out_dir, floor=floor, stem="error_vs_time"
        )[0]
        if gif is not None:
            target = gif or order[0]
            if target not in set(ok_steps["controller"]):
                raise UsageError(f"--gif: no steps of controller {target!r} in this study")
            gif_path = out_dir / f"{target}_seed{seed}.gif"
            plots.animate_rollout(ok_steps, problem, gif_path, target, seed)
            figures[f"Animation: {target}, seed {seed}"] = gif_path
    written.update({f"figure:{k}": v for k, v in figures.items()})
    report_path = out_dir / REPORT_FILE
    write_report(
        report_path,
        title="mpc_zoo solver shootout",
        summary=summary,
        runs=result.runs,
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
    )
    written["report"] = report_path
    return written


def main(argv: Sequence[str] | None = None) -> int:
    configure_logging()
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.list:
        print(listing())
        return 0
    store: RunStore | None = None
    try:
        config = config_from_args(args)
        check_before_running(config, study_tasks(config))
        folder = open_folder(config, resume=args.resume, force=args.force)
    except UsageError as exc:
        parser.error(str(exc))  # one line, exit 2
    except KeyboardInterrupt:
        return interrupted(None)
    start = time.perf_counter()
    store = RunStore(folder.partial, write_steps=config.write_steps)
    try:
        result = run_study(
            config, store=store, resume=args.resume, retry_failed=args.retry_failed, progress=True
        )
        written = write_outputs(
            result,
            folder.partial,
            make_plots=not args.no_plots,
            plot_seed=args.plot_seed,
            gif=args.gif,
            command_line=[*COMMAND, *(sys.argv[1:] if argv is None else argv)],
        )
    except KeyboardInterrupt:
        return interrupted(store)
    except StoreIntegrityError as exc:  # never published: the tables would disagree
        print(f"error: {exc}", file=sys.stderr)
        return 1
    published = folder.publish()
    failed = int((result.runs["status"] == "failed").sum())
    print(
        f"{len(result.runs)} runs ({result.new_runs} new, {failed} failed) in "
        f"{time.perf_counter() - start:.1f} s; study folder {published}; "
        f"report {published / written['report'].name}"
    )
    return failure_verdict(result.runs)


if __name__ == "__main__":
    sys.exit(main())
