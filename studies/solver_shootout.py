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
(``tuned-sigma``: :data:`~mpc_zoo.controllers.peers.common.PEER_DEFAULT_PRESET`), the
project's controllers on theirs, so their rows solve different problems and never share
a table. ``summary.csv``, the main tables and the figures hold the project's controllers;
each peer in the study also brings its project counterpart
(:data:`mpc_zoo.controllers.peers.versus.PAIRS`) built with the peer's preset, run as
``NAME@PRESET`` on the same seeds (unless the study runs that controller on that preset
already), and the report's "Versus the toolkits" section and ``versus_summary.csv`` set
the two side by side.

``--plugin MODULE`` imports a module of one's own that registers controllers
(``mpc_zoo.controllers.register``) before anything else, here and in every worker; the
report's command line, which holds it, runs the study again (with the same PYTHONPATH).

Exit codes: 0 done (a line says how many runs failed, if any), 1 every run failed,
2 bad arguments (nothing run), 130 interrupted.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

import mpc_zoo.controllers as controllers
from mpc_zoo.controllers.peers.common import PEER_DEFAULT_PRESET
from mpc_zoo.model import noise_floor
from mpc_zoo.simulate import NOISE_MODES
from studies import plots
from studies.cli import (
    StudyArgumentParser,
    UsageError,
    add_execution_arguments,
    add_folder_arguments,
    add_plugin_argument,
    add_scenario_argument,
    check_before_running,
    check_controllers,
    check_name,
    check_numbers,
    configure_logging,
    failure_verdict,
    interrupted,
    load_plugins,
    open_folder,
    parse_controller_settings,
    parse_value,
    preset_receivers,
    resolve_executor,
    seeds_from_arg,
    split_names,
)
from studies.report import (
    BREAKDOWN_FIGURE,
    PeerPair,
    Versus,
    course_reproduction,
    environment,
    write_report,
)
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
from studies.safety import VARIANT_SEPARATOR, Variant, register_variant

QUICK_SEEDS = (0, 1)
QUICK_STEPS = 40
COMMAND = ("python", "-m", "studies.solver_shootout")
SUMMARY_FILE = "summary.csv"
VERSUS_SUMMARY_FILE = "versus_summary.csv"
REPORT_FILE = "report.md"
PEER_FAMILY = "peer"
"""The registry family of the peer toolkits (mpc_zoo.controllers.peers)."""


# -- the peer toolkits, each beside its project counterpart on its own preset ---------------
def is_peer(name: str) -> bool:
    """Whether ``name`` is a peer toolkit's (a name no longer registered is not)."""
    try:
        return controllers.spec(name).family == PEER_FAMILY
    except controllers.UnknownControllerError:
        return False


def counterparts_of(peer: str) -> list[str]:
    """The project rows ``peers.versus`` compares ``peer`` with, as its labels: a
    registered name, then ``key=value`` settings (``"rti-osqp qp_tol=1e-7"``)."""
    from mpc_zoo.controllers.peers import versus  # the table only: no toolkit is imported

    return list(dict.fromkeys(project for name, project, _ in versus.PAIRS if name == peer))


def counterpart_run(label: str, preset: str) -> tuple[str, str, dict[str, Any]]:
    """A counterpart label built with ``preset``: its row label (``nlp-ipopt@tuned-sigma``,
    ``rti-osqp@tuned-sigma+qp_tol=1e-7``), the registered controller and its settings."""
    name, *assignments = label.split()
    settings: dict[str, Any] = {"preset": preset}
    for assignment in assignments:
        key, _, text = assignment.partition("=")
        settings[key] = parse_value(text)
    row = f"{name}{VARIANT_SEPARATOR}{preset}" + "".join(f"+{a}" for a in assignments)
    return row, name, settings


def peer_preset(config: StudyConfig, peer: str) -> str:
    """The preset ``peer`` is built with in ``config``: the study's (``--preset``,
    ``--set``), else its registry entry's, else its factory's default."""
    given = config.controller_settings(peer).get("preset")
    given = given if given is not None else controllers.spec(peer).settings.get("preset")
    if given is None:
        try:
            default = inspect.signature(controllers.spec(peer).load()).parameters["preset"]
            given = default.default
        except Exception:  # not importable here, or no preset: the peers' own default
            given = PEER_DEFAULT_PRESET
    return str(given if isinstance(given, str) else PEER_DEFAULT_PRESET)


@dataclass(frozen=True)
class PeerPlan:
    """The peers of a study, each with its counterparts, and the counterpart rows that
    run for the comparison only."""

    pairs: tuple[PeerPair, ...] = ()
    extra: Mapping[str, tuple[str, dict[str, Any]]] = field(default_factory=dict)
    """Row label -> (registered controller, settings) of each counterpart that runs
    under a label of its own (``NAME@PRESET``)."""

    @property
    def peers(self) -> list[str]:
        return list(dict.fromkeys(p.peer for p in self.pairs))

    def labels(self) -> list[str]:
        """Every row of the comparison, peers and counterparts, in the pairs' order."""
        rows = [label for p in self.pairs for label in (p.peer, p.project) if label]
        return list(dict.fromkeys(rows))


def plan_peers(config: StudyConfig) -> PeerPlan:
    """Each peer of ``config`` with its counterparts on the peer's preset. A counterpart
    that the study runs with exactly those settings already is that row; another runs as
    ``NAME@PRESET``; one not installed here is named with its install hint."""
    names = config.controller_names()
    installed = set(controllers.available(include_benchmark=True))
    pairs: list[PeerPair] = []
    extra: dict[str, tuple[str, dict[str, Any]]] = {}
    for peer in (n for n in names if is_peer(n)):
        preset = peer_preset(config, peer)
        labels = counterparts_of(peer)
        if not labels:
            note = "no project counterpart is recorded for it (`peers.versus.PAIRS`)"
            pairs.append(PeerPair(peer, preset, None, note))
        for label in labels:
            row, name, settings = counterpart_run(label, preset)
            if name not in installed:
                known = name in controllers.registered()
                hint = controllers.spec(name).install_hint if known else "not registered here"
                hint = hint or "a package it needs is missing"
                note = f"its counterpart `{name}` is not installed here ({hint})"
                pairs.append(PeerPair(peer, preset, None, note))
            elif name in names and config.controller_settings(name) == settings:
                pairs.append(PeerPair(peer, preset, name))
            else:
                pairs.append(PeerPair(peer, preset, row))
                extra[row] = (name, settings)
    return PeerPlan(tuple(pairs), extra)


def with_counterparts(config: StudyConfig, registered: list[str] | None = None) -> StudyConfig:
    """``config`` with the counterpart rows its peers need (:func:`plan_peers`), each
    registered as a variant of its controller (the study's settings record its preset).
    The names registered now are appended to ``registered``, for the caller to remove
    once the study is written (so that a later study in the process never lists them)."""
    names = config.controller_names()
    plan = plan_peers(config)
    rows = [row for row in plan.extra if row not in names]
    if not rows:
        return config
    for row in rows:
        name, settings = plan.extra[row]
        known = row in controllers.registered()
        register_variant(name, Variant(row.partition(VARIANT_SEPARATOR)[2], settings))
        if registered is not None and not known:
            registered.append(row)
    settings = {**config.settings, **{row: plan.extra[row][1] for row in rows}}
    return dataclasses.replace(config, controllers=(*names, *rows), settings=settings)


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
    add_plugin_argument(parser)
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
    plugins = load_plugins(args.plugin)  # first: they register the names checked below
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
            plugins=plugins,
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
            pairs=_ran_here(plan, full.index),
            summary=full.loc[[label for label in plan.labels() if label in full.index]],
            runs=result.runs[result.runs["controller"].isin(plan.labels()).to_numpy()],
        )
        written["versus_summary"] = _write_versus_summary(versus, out_dir / VERSUS_SUMMARY_FILE)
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


def _ran_here(plan: PeerPlan, rows: Sequence[str] | pd.Index) -> tuple[PeerPair, ...]:
    """The plan's pairs, a counterpart without rows in this study's tables (a study
    configured without :func:`with_counterparts`) named as such."""
    held = set(rows)
    return tuple(
        dataclasses.replace(
            pair, project=None, note=f"its counterpart `{pair.project}` did not run in this study"
        )
        if pair.project is not None and pair.project not in held
        else pair
        for pair in plan.pairs
    )


def _write_versus_summary(versus: Versus, path: Path) -> Path:
    """The summary's columns for the peers and their counterparts, with the preset each
    was built with and the peer each is compared with (one row per pair side)."""
    rows = []
    for pair in versus.pairs:
        for label, role in ((pair.peer, "peer"), (pair.project, "project")):
            if label is None or label not in versus.summary.index:
                continue
            rows.append(
                {"controller": label, "role": role, "preset": pair.preset, "peer": pair.peer}
                | versus.summary.loc[label].to_dict()
            )
    columns = ["controller", "role", "preset", "peer", *versus.summary.columns]
    table = pd.DataFrame(rows, columns=columns).drop_duplicates(["controller", "peer"])
    table.to_csv(path, index=False)
    return path


def main(argv: Sequence[str] | None = None) -> int:
    configure_logging()
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.list:
        try:
            load_plugins(args.plugin)  # their controllers belong in the listing
        except UsageError as exc:
            parser.error(str(exc))
        print(listing())
        return 0
    registered_now: list[str] = []  # the peers' counterpart rows, removed once written
    try:
        return _run(parser, args, argv, registered_now)
    finally:
        for name in registered_now:
            controllers.unregister(name, missing_ok=True)


def _run(
    parser: argparse.ArgumentParser,
    args: argparse.Namespace,
    argv: Sequence[str] | None,
    registered_now: list[str],
) -> int:
    store: RunStore | None = None
    try:
        config = config_from_args(args)
        try:
            config = with_counterparts(config, registered_now)
        except ValueError as exc:
            raise UsageError(str(exc)) from None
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
