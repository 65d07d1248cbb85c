"""What a safety study runs: one part per scenario and noise mode, every controller (and
each ``--variant`` of it) on the same fresh seeds, and the runs carried over from earlier
studies (``--reuse``)."""

from __future__ import annotations

import argparse
import dataclasses
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from studies import cli
from studies.cli import UsageError
from studies.runner import (
    CarriedRunsDiffer,
    RunTask,
    StudyConfig,
    carried_runs,
    check_carried,
    scenario,
    study_tasks,
)
from studies.runner.reuse import CarrySourceError, check_source
from studies.variants import Variant, parse_variant, register_variant

STUDY_KIND = "safety"
DEFAULT_CONTROLLERS = ("nlp-ipopt", "nlp-fatrop", "rti-osqp", "ltv-osqp")
"""The controllers a safety study runs unless ``--controllers`` names others."""
DEFAULT_EPISODES = 1000
DEFAULT_FIRST_SEED = 10000
"""Fresh seeds: no setting of the project was chosen on seeds this high."""
DEFAULT_NEAR_MISS_M = 0.02


@dataclasses.dataclass(frozen=True)
class SafetyPlan:
    """The parts of a safety study: one :class:`StudyConfig` per scenario and noise mode
    (each its own folder inside the study's), and the runs carried into each."""

    parts: tuple[StudyConfig, ...]
    variants: tuple[Variant, ...]
    confidence: float
    near_miss_m: float
    carried: dict[str, pd.DataFrame] = dataclasses.field(default_factory=dict)
    """Per part name, the runs of earlier studies taken instead of run (``--reuse``)."""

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

    @property
    def config(self) -> StudyConfig:
        """The study folder's config: the first part's, placed where the parts' folder is."""
        return dataclasses.replace(
            self.first, out_dir=self.first.out_dir.parent, name=self.first.out_dir.name
        )

    @property
    def tasks(self) -> list[RunTask]:
        return [task for part in self.parts for task in study_tasks(part)]


def part_name(scenario_name: str, noise_mode: str) -> str:
    """The folder of one part: ``course-crn-noise``."""
    return f"{scenario_name}-{noise_mode}-noise"


def part_title(label: str) -> str:
    """``course-crn-noise`` as a heading: ``course, crn noise``."""
    scenario_name, _, mode = label.removesuffix("-noise").rpartition("-")
    return f"{scenario_name}, {mode} noise"


def _check_numbers(args: argparse.Namespace) -> None:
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


def _with_variants(
    names: list[str], settings: dict[str, dict[str, Any]], variants: Sequence[Variant]
) -> list[str]:
    """Every controller and each variant of it (registered now), the variants' settings
    added to ``settings``."""
    labels = [v.label for v in variants]
    if len(set(labels)) != len(labels):
        raise UsageError(f"--variant labels must differ, got {', '.join(labels)}")
    all_names = list(names)
    for variant in variants:
        for name in names:
            variant_name = register_variant(name, variant)
            settings[variant_name] = {**settings.get(name, {}), **variant.settings}
            all_names.append(variant_name)
    return all_names


def build_plan(args: argparse.Namespace) -> SafetyPlan:
    """The study the arguments describe, every part checked; a :class:`UsageError` for
    any mistake."""
    plugins = cli.load_plugins(args.plugin)  # first: they register the names checked next
    names = cli.split_names(args.controllers) or list(DEFAULT_CONTROLLERS)
    cli.check_controllers(names)
    _check_numbers(args)
    executor = cli.resolve_executor(args.executor, args.jobs)
    cli.preset_receivers(names, args.preset)
    settings = cli.parse_controller_settings(args.set, allowed=names)
    variants = tuple(parse_variant(text) for text in args.variant)
    all_names = _with_variants(names, settings, variants)
    seeds = tuple(range(args.first_seed, args.first_seed + args.episodes))
    study_name = cli.check_name(args.name or STUDY_KIND)
    parts: dict[str, StudyConfig] = {}
    for scenario_name in args.scenarios:
        fixed_mode = scenario(scenario_name).noise_mode
        for mode in [fixed_mode] if fixed_mode else args.noise:
            label = part_name(scenario_name, mode)
            if label in parts:
                continue
            try:
                parts[label] = StudyConfig(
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
            except ValueError as exc:
                raise UsageError(str(exc)) from None
    return SafetyPlan(tuple(parts.values()), variants, args.confidence, args.near_miss)


def reused_runs(plan: SafetyPlan, folders: Sequence[Path]) -> dict[str, pd.DataFrame]:
    """Per part, the runs of the earlier study folders ``folders`` this study would make,
    each controller's first one rerun and checked (:mod:`studies.runner.reuse`)."""
    names = [part.name for part in plan.parts]
    for folder in folders:
        if not folder.is_dir():
            raise UsageError(f"--reuse {folder}: not a folder")
        try:
            check_source(folder, STUDY_KIND, names)
        except CarrySourceError as exc:
            raise UsageError(str(exc)) from None
    carried: dict[str, pd.DataFrame] = {}
    for part in plan.parts:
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
