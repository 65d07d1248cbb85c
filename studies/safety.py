"""Safety study: collision risk over many episodes, with exact confidence bounds.

Each controller runs N episodes (fresh seeds) in every scenario and noise mode asked
for; the report gives, per controller, the collision steps, the episodes with a
collision, the per-step and per-episode collision probability with exact one-sided
Clopper-Pearson upper bounds, the expected collision steps (the exact per-step
probability summed, a far steadier estimate than the count), the smallest clearance and
its distribution near zero (a figure), the steps outside the map and the tracking error
paid::

    python -m studies.safety                                  # 1000 episodes, crn + course
    python -m studies.safety --controllers nlp-fatrop rti-osqp --episodes 300 \\
        --variant risk:margin_rule=risk --jobs 2              # today's rule vs a variant

``--variant LABEL:KEY=VALUE,...`` runs every controller a second time as
``CONTROLLER@LABEL`` with those settings on top, on the same seeds, so the report can
set each variant's risk and error beside its base.

The study lives in its own folder ``<out>/<name>/`` (default ``runs/safety``): one run
table per scenario and noise mode (``<scenario>-<mode>-noise/runs.csv``), ``summary.csv``,
``safety.md`` and ``clearance.png``. Exit codes: 0 done, 1 every run failed, 2 bad
arguments, 130 interrupted.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

import mpc_zoo.controllers as controllers
from mpc_zoo.fileio import replaced_atomically
from mpc_zoo.risk import clopper_pearson_upper
from mpc_zoo.simulate import NOISE_MODES
from studies.cli import (
    StudyArgumentParser,
    UsageError,
    add_execution_arguments,
    add_folder_arguments,
    add_plugin_argument,
    check_before_running,
    check_controllers,
    check_name,
    configure_logging,
    failure_verdict,
    interrupted,
    load_plugins,
    open_folder,
    parse_controller_settings,
    parse_value,
    preset_receivers,
    resolve_executor,
    split_names,
)
from studies.runner import (
    RUN_OK,
    SCENARIOS,
    CarriedRunsDiffer,
    RunStore,
    StudyConfig,
    carried_runs,
    check_carried,
    run_study,
    scenario,
    study_tasks,
)
from studies.runner.carry import CarrySourceError, check_source

STUDY_KIND = "safety"
DEFAULT_CONTROLLERS = ("nlp-ipopt", "nlp-fatrop", "rti-osqp", "ltv-osqp")
"""The controllers the acceptance of the safety issue names."""
DEFAULT_EPISODES = 1000
DEFAULT_FIRST_SEED = 10000
"""Fresh seeds: no setting of the project was chosen on seeds this high."""
DEFAULT_NEAR_MISS_M = 0.02
VARIANT_SEPARATOR = "@"
REPORT_FILE = "safety.md"
SUMMARY_FILE = "summary.csv"
FIGURE_STEM = "clearance"


# -- variants -------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Variant:
    """Extra settings every controller of the study also runs with, as ``NAME@label``."""

    label: str
    settings: Mapping[str, Any]

    def name_for(self, controller: str) -> str:
        return f"{controller}{VARIANT_SEPARATOR}{self.label}"


def parse_variant(text: str) -> Variant:
    """``"risk:margin_rule=risk,collision_risk=0.001"`` to a :class:`Variant`."""
    label, colon, assignments = text.partition(":")
    if not colon or not label or not assignments:
        raise UsageError(f"--variant takes LABEL:KEY=VALUE[,KEY=VALUE...], got {text!r}")
    if not label.replace("_", "").replace("-", "").isalnum():
        raise UsageError(f"--variant {text!r}: the label may hold letters, digits, '_', '-'")
    settings: dict[str, Any] = {}
    for assignment in assignments.split(","):
        key, equals, value = assignment.partition("=")
        if not equals or not key.strip():
            raise UsageError(f"--variant {text!r}: {assignment!r} is not KEY=VALUE")
        settings[key.strip()] = parse_value(value.strip())
    return Variant(label=label, settings=settings)


def register_variant(controller: str, variant: Variant) -> str:
    """Register ``controller@label``: the controller's own entry under a new name (its
    settings travel in the study config, so the manifest and the run table hold them)."""
    base = controllers.spec(controller)
    name = variant.name_for(controller)
    described = ", ".join(f"{k}={v!r}" for k, v in variant.settings.items())
    controllers.register(
        dataclasses.replace(
            base,
            name=name,
            description=f"{base.description} [variant {variant.label}: {described}]",
        ),
        overwrite=True,
    )
    return name


def variant_of(name: str) -> str:
    """The variant label of a name (``nlp-fatrop@risk`` -> ``risk``; "" for a base)."""
    return name.partition(VARIANT_SEPARATOR)[2]


def base_of(name: str) -> str:
    """The controller a (possibly variant) name runs: ``nlp-fatrop@risk`` -> ``nlp-fatrop``."""
    return name.split(VARIANT_SEPARATOR, 1)[0]


# -- the study ------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class SafetyStudy:
    """The parts of a safety study: one :class:`StudyConfig` per scenario and noise mode."""

    parts: tuple[StudyConfig, ...]
    variants: tuple[Variant, ...]
    confidence: float
    near_miss_m: float

    def identity(self) -> dict[str, Any]:
        return {
            "kind": STUDY_KIND,
            "parts": {part.name: part.identity() for part in self.parts},
            "confidence": self.confidence,
            "near_miss_m": self.near_miss_m,
        }

    @property
    def first(self) -> StudyConfig:
        return self.parts[0]


def part_name(scenario_name: str, noise_mode: str) -> str:
    """The folder of one part: ``course-crn-noise``."""
    return f"{scenario_name}-{noise_mode}-noise"


def part_title(label: str) -> str:
    """``course-crn-noise`` as a heading: ``course, crn noise``."""
    scenario_name, _, mode = label.removesuffix("-noise").rpartition("-")
    return f"{scenario_name}, {mode} noise"


def build_study(args: argparse.Namespace) -> SafetyStudy:
    """The study the arguments describe, every part checked; a :class:`UsageError` for
    any mistake."""
    plugins = load_plugins(args.plugin)  # first: they register the names checked next
    names = split_names(args.controllers) or list(DEFAULT_CONTROLLERS)
    check_controllers(names)
    if args.episodes < 1:
        raise UsageError(f"--episodes must be >= 1, got {args.episodes}")
    if args.first_seed < 0:
        raise UsageError(f"--first-seed must be >= 0, got {args.first_seed}")
    if not 0.0 < args.confidence < 1.0:
        raise UsageError(f"--confidence must be in (0, 1), got {args.confidence}")
    if not np.isfinite(args.near_miss) or args.near_miss <= 0.0:
        raise UsageError(f"--near-miss must be a positive distance in metres, got {args.near_miss}")
    for name in args.scenarios:
        try:
            scenario(name)
        except ValueError as exc:
            raise UsageError(str(exc)) from None
    executor = resolve_executor(args.executor, args.jobs)
    preset_receivers(names, args.preset)
    settings = parse_controller_settings(args.set, allowed=names)
    variants = tuple(parse_variant(text) for text in args.variant)
    labels = [v.label for v in variants]
    if len(set(labels)) != len(labels):
        raise UsageError(f"--variant labels must differ, got {', '.join(labels)}")
    all_names = list(names)
    for variant in variants:
        for name in names:
            variant_name = register_variant(name, variant)
            settings[variant_name] = {**settings.get(name, {}), **variant.settings}
            all_names.append(variant_name)
    seeds = tuple(range(args.first_seed, args.first_seed + args.episodes))
    study_name = check_name(args.name or STUDY_KIND)
    parts: list[StudyConfig] = []
    seen: set[str] = set()
    for scenario_name in args.scenarios:
        fixed_mode = scenario(scenario_name).noise_mode
        for mode in [fixed_mode] if fixed_mode else args.noise:
            label = part_name(scenario_name, mode)
            if label in seen:
                continue
            seen.add(label)
            try:
                parts.append(
                    StudyConfig(
                        controllers=tuple(all_names),
                        seeds=seeds,
                        scenario=scenario_name,
                        noise_mode=mode,
                        settings=settings,
                        preset=args.preset,
                        executor=executor,
                        jobs=args.jobs,
                        out_dir=args.out / study_name,
                        name=label,
                        kind=STUDY_KIND,
                        write_steps=False,
                        run_timeout_s=args.run_timeout,
                        dask_scheduler=args.dask_scheduler,
                        plugins=plugins,
                    )
                )
            except ValueError as exc:
                raise UsageError(str(exc)) from None
    return SafetyStudy(
        parts=tuple(parts),
        variants=variants,
        confidence=args.confidence,
        near_miss_m=args.near_miss,
    )


# -- the numbers ----------------------------------------------------------------------------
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
}
"""The columns of the safety summary and what each one means (the report's legend)."""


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


def reused_runs(study: SafetyStudy, folders: Sequence[Path]) -> dict[str, pd.DataFrame]:
    """Per part, the runs of the earlier study folders ``folders`` this study would make,
    each controller's first one rerun and checked (:mod:`studies.runner.carry`)."""
    names = [part.name for part in study.parts]
    for folder in folders:
        if not folder.is_dir():
            raise UsageError(f"--reuse {folder}: not a folder")
        try:
            check_source(folder, STUDY_KIND, names)
        except CarrySourceError as exc:
            raise UsageError(str(exc)) from None
    carried: dict[str, pd.DataFrame] = {}
    for part in study.parts:
        sources = [f / part.name for f in folders if (f / part.name).is_dir()]
        if not sources:
            continue
        tasks = study_tasks(part)
        try:
            table = carried_runs(sources, tasks)
            check_carried(table, tasks)
        except CarriedRunsDiffer as exc:
            raise UsageError(str(exc)) from None
        if not table.empty:
            carried[part.name] = table
    if folders and not carried:  # a safety study, but none of its runs is one of these
        print(
            f"note: --reuse {', '.join(map(str, folders))}: no stored run is a run of this "
            "study (other controllers, seeds, settings or length); nothing carried",
            file=sys.stderr,
        )
    return carried


def build_parser() -> argparse.ArgumentParser:
    parser = StudyArgumentParser(
        prog="python -m studies.safety",
        description=__doc__.splitlines()[0],
        epilog="Exit codes: 0 done, 1 every run failed, 2 bad arguments, 130 interrupted.",
    )
    parser.add_argument(
        "--controllers",
        nargs="+",
        default=None,
        help=f"controllers (default: {' '.join(DEFAULT_CONTROLLERS)})",
    )
    add_plugin_argument(parser)
    parser.add_argument(
        "--episodes", type=int, default=DEFAULT_EPISODES, help="episodes per controller and part"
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
    parser.add_argument("--preset", default=None, help="a named preset for every family knowing it")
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
        help="take the matching runs of earlier safety studies' folders instead of running "
        "them again (one per controller is rerun first and must reproduce to the bit)",
    )
    add_execution_arguments(parser)
    add_folder_arguments(parser, STUDY_KIND)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    configure_logging()
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        study = build_study(args)
        for part in study.parts:
            check_before_running(part, study_tasks(part))
        carried = reused_runs(study, args.reuse)
        folder = open_folder(
            dataclasses.replace(study.first, out_dir=args.out, name=study.first.out_dir.name),
            resume=args.resume,
            force=args.force,
            extra_identity=study.identity(),
        )
    except UsageError as exc:
        parser.error(str(exc))  # one line, exit 2
    except KeyboardInterrupt:
        return interrupted(None)
    start = time.perf_counter()
    tables: dict[str, pd.DataFrame] = {}
    summaries: dict[str, pd.DataFrame] = {}
    store: RunStore | None = None
    try:
        for part in study.parts:
            store = RunStore(folder.partial / part.name, write_steps=False)
            result = run_study(
                part,
                store=store,
                resume=args.resume,
                progress=True,
                carried=carried.get(part.name),
            )
            tables[part.name] = result.runs
            summaries[part.name] = safety_summary(
                result.runs, part.steps(), study.confidence, study.near_miss_m
            ).assign(part=part.name)
        summary = pd.concat(summaries.values(), ignore_index=True)
        with replaced_atomically(folder.partial / SUMMARY_FILE) as tmp:
            summary.to_csv(tmp, index=False)
        from studies.safety_report import percent_text, plot_clearance, write_report

        figure = [] if args.no_plots else plot_clearance(tables, folder.partial, study.near_miss_m)
        report = write_report(
            study,
            tables,
            summaries,
            folder.partial,
            figure,
            time.perf_counter() - start,
            sys.argv if argv is None else ["python", "-m", "studies.safety", *argv],
            carried={name: len(table) for name, table in carried.items()},
        )
    except KeyboardInterrupt:
        return interrupted(store)
    published = folder.publish()
    for label, table in summaries.items():
        print(f"{label}:")
        for row in table.itertuples(index=False):
            print(
                f"  {row.controller}: {row.episodes} episodes, {row.collision_steps} collision "
                f"steps in {row.collision_episodes} episodes (per-episode risk <= "
                f"{percent_text(row.episode_upper, 3)} at {100 * study.confidence:g} %), "
                f"aligned error {row.aligned_error_mean:.2f}"
            )
    print(f"study folder {published}; report {published / report.name}")
    all_runs = pd.concat(tables.values(), ignore_index=True)
    return failure_verdict(all_runs)


if __name__ == "__main__":
    sys.exit(main())
