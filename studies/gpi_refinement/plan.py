"""The GPI refinement study's plan: the grid sizes, the methods, the builds and the runs.

Each method is one GPI controller built on each grid size (the state grid's ``n_x x n_y
x n_theta``; time keeps the reference's period), and a CEC reference row on the same
seeds: what a finer grid buys each way of solving the MDP, against the controller that
plans as if there were no noise.
"""

from __future__ import annotations

import argparse
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from mpc_zoo.model import Problem
from studies import cli
from studies.cli import UsageError
from studies.runner import RunTask, cell_task, freeze_settings, scenario
from studies.runner.schema import Column
from studies.study import RunPlan

KIND = "gpi_refinement"
PROVISIONAL_PLUGIN = "mpc_zoo.controllers.provisional_rows"
"""The plugin that registers the continuous-value row (a provisional one), in this process
and in every worker."""


@dataclass(frozen=True)
class Method:
    """One way of turning a grid into a controller: the registered row and what it is."""

    label: str
    controller: str
    what: str


METHODS: tuple[Method, ...] = (
    Method(
        "grid",
        "gpi",
        "the seed's MDP (transitions truncated to the neighbouring grid points) solved by "
        "policy iteration; the policy's control at the nearest grid point",
    ),
    Method(
        "grid-lookahead",
        "gpi-lookahead",
        "the same MDP; a one-step lookahead on its interpolated value over 11 x 21 controls",
    ),
    Method(
        "continuous",
        "gpi-continuous",
        "value iteration on the interpolated value with a Gauss-Hermite expectation at the "
        "predicted next state; a local search over the continuous control box",
    ),
)
METHOD_LABELS: tuple[str, ...] = tuple(m.label for m in METHODS)
REFERENCE = "nlp-ipopt"
"""The CEC row every GPI row is compared with, on the same seeds."""
REFERENCE_METHOD = "cec"
NO_GRID = "-"
"""The grid label of the reference row, which has none."""

DEFAULT_SIZES: tuple[str, ...] = ("21x21x10", "31x31x14", "41x41x20", "41x41x24", "51x51x30")
QUICK_SIZES: tuple[str, ...] = ("7x7x6", "9x9x8")
QUICK_SETTINGS: dict[str, dict[str, Any]] = {
    # The tests' tiny MDPs, grown to each size: seconds to build.
    "gpi": {"preset": "tiny"},
    "gpi-lookahead": {"preset": "tiny"},
    "gpi-continuous": {"preset": "tiny"},
}
DEFAULT_SEEDS = "0-19"
QUICK_SEEDS = "0-1"
QUICK_STEPS = 40
MAX_AXIS_POINTS = 201
"""Most grid points per axis of a size: the grids' own bound on the states holds too."""

TAG_COLUMNS: dict[str, Column] = {
    "method": Column("str", "label", "how the grid becomes a controller (or cec: the reference)"),
    "grid": Column("str", "label", "the state grid n_x x n_y x n_theta ('-' for the reference)"),
    "n_states": Column("int64", "1", "states of the grid, time included (0 for the reference)"),
}
TAG_SCHEMA: dict[str, str] = {name: column.dtype for name, column in TAG_COLUMNS.items()}


@dataclass(frozen=True)
class GridSize:
    """A state grid's points per axis."""

    n_x: int
    n_y: int
    n_theta: int

    @property
    def label(self) -> str:
        return f"{self.n_x}x{self.n_y}x{self.n_theta}"

    def settings(self) -> dict[str, int]:
        return {"n_x": self.n_x, "n_y": self.n_y, "n_theta": self.n_theta}

    def n_states(self, n_t: int) -> int:
        return n_t * self.n_x * self.n_y * self.n_theta


def parse_sizes(values: Sequence[str] | None) -> list[GridSize]:
    """``--sizes 21x21x10,31x31x14`` to grid sizes: three whole numbers >= 2 each (at most
    :data:`MAX_AXIS_POINTS`), distinct; a :class:`UsageError` naming the option otherwise."""
    texts = [t.strip() for value in values or () for t in value.split(",") if t.strip()]
    if not texts:
        raise UsageError("--sizes: empty list")
    sizes: list[GridSize] = []
    for text in texts:
        match = re.fullmatch(r"(\d+)x(\d+)x(\d+)", text)
        if match is None:
            raise UsageError(f"--sizes: {text!r} is not NXxNYxNTHETA (e.g. 21x21x10)")
        points = [int(g) for g in match.groups()]
        if any(p < 2 or p > MAX_AXIS_POINTS for p in points):
            raise UsageError(f"--sizes: {text}: each axis takes 2 to {MAX_AXIS_POINTS} grid points")
        sizes.append(GridSize(*points))
    labels = [s.label for s in sizes]
    if len(set(labels)) != len(labels):
        raise UsageError(f"--sizes: a size is repeated in {','.join(labels)}")
    return sorted(sizes, key=lambda s: (s.n_x * s.n_y * s.n_theta, s.label))


def parse_methods(values: Sequence[str] | None) -> list[Method]:
    names = cli.split_names(values, "--methods")
    if names is None:
        return list(METHODS)
    unknown = [n for n in names if n not in METHOD_LABELS]
    if unknown:
        raise UsageError(
            f"--methods: unknown {', '.join(unknown)} (known: {', '.join(METHOD_LABELS)})"
        )
    return [m for m in METHODS if m.label in names]


@dataclass(frozen=True)
class Build:
    """One (method, size) pair to build before the runs."""

    method: Method
    size: GridSize
    settings: tuple[tuple[str, Any], ...]


@dataclass(frozen=True)
class RefinementPlan(RunPlan):
    """The study's runs, its grids and the builds it makes first."""

    sizes: tuple[GridSize, ...] = ()
    methods: tuple[Method, ...] = ()
    builds: tuple[Build, ...] = ()
    problem: Problem = field(default_factory=Problem)
    n_t: int = 0


def plan_from_args(args: argparse.Namespace) -> RefinementPlan:
    """The study the arguments describe, checked before anything runs."""
    cli.check_numbers(args)
    plugins = cli.load_plugins([PROVISIONAL_PLUGIN, *(args.plugin or ())])
    methods = parse_methods(args.methods)
    sizes = parse_sizes(args.sizes or [",".join(QUICK_SIZES if args.quick else DEFAULT_SIZES)])
    try:
        scen = scenario(args.scenario)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    problem = scen.problem
    if problem.reference_period is None:
        raise UsageError(
            f"scenario {scen.name!r}: its reference never repeats, and GPI's MDP is "
            "time-periodic (pick a scenario with a periodic reference)"
        )
    names = [m.controller for m in methods] + ([] if args.no_reference else [REFERENCE])
    cli.check_controllers(names)
    folder = args.name or f"{KIND}-{scen.name}" + ("-quick" if args.quick else "")
    config = cli.study_config(
        args,
        name=cli.check_name(folder),
        kind=KIND,
        controllers=tuple(names),
        seeds=tuple(
            cli.seeds_from_arg(args.seeds or (QUICK_SEEDS if args.quick else DEFAULT_SEEDS))
        ),
        n_steps=QUICK_STEPS if args.quick and args.steps is None else args.steps,
        scenario=args.scenario,
        noise_mode=args.noise,
        executor=cli.resolve_executor(args.executor, args.jobs),
        write_steps=False,
        plugins=plugins,
    )
    n_t = int(problem.reference_period)
    builds: list[Build] = []
    tasks: list[RunTask] = []
    for method in methods:
        base = {**(QUICK_SETTINGS.get(method.controller, {}) if args.quick else {})}
        base.update(config.controller_settings(method.controller))
        for size in sizes:
            settings = {**base, **size.settings()}
            builds.append(Build(method, size, freeze_settings(settings)))
            tags = (
                ("method", method.label),
                ("grid", size.label),
                ("n_states", size.n_states(n_t)),
            )
            tasks += [
                cell_task(config, scen, method.controller, settings, s, problem, tags)
                for s in config.seeds
            ]
    if not args.no_reference:
        tags = (("method", REFERENCE_METHOD), ("grid", NO_GRID), ("n_states", 0))
        settings = config.controller_settings(REFERENCE)
        tasks += [
            cell_task(config, scen, REFERENCE, settings, s, problem, tags) for s in config.seeds
        ]
    extra = {
        "sizes": [s.label for s in sizes],
        "methods": [m.label for m in methods],
        "reference": None if args.no_reference else REFERENCE,
    }
    return RefinementPlan(
        config,
        tuple(tasks),
        TAG_SCHEMA,
        extra,
        sizes=tuple(sizes),
        methods=tuple(methods),
        builds=tuple(builds),
        problem=problem,
        n_t=n_t,
    )
