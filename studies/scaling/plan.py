"""The scaling study's plan: its grids, the obstacles it places and its runs.

Two axes, each a set of cells, each cell one episode per seed:

* the horizon axis: every horizon T of ``--horizons`` on the scenario as it is (its own
  obstacles);
* the obstacle axis: every count n of ``--obstacles`` at the horizon
  ``--obstacle-horizon``, the scenario's obstacles replaced by n placed ones
  (:func:`placed_obstacles`).

The run table keys each run by three tag columns beside the runner's keys
(:data:`TAG_COLUMNS`): the axis, the horizon and the obstacle count.
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

import mpc_zoo.controllers as controllers
from mpc_zoo.model import Obstacle, Problem, reference
from mpc_zoo.validation import MAX_HORIZON
from studies import cli
from studies.cli import UsageError
from studies.runner import RunTask, Scenario, StudyConfig, cell_task, scenario
from studies.runner.schema import Column
from studies.study import RunPlan

KIND = "scaling"
HORIZON_AXIS = "horizon"
OBSTACLE_AXIS = "obstacles"
AXES: tuple[str, ...] = (HORIZON_AXIS, OBSTACLE_AXIS)

DEFAULT_CONTROLLERS: tuple[str, ...] = (
    *("rti-osqp", "rti-clarabel", "rti-daqp", "sqp-osqp"),
    *("rti-hpipm", "rti-hpipm-c", "rti-condensed-daqp", "rti-condensed-daqp-c"),
    *("nlp-ipopt", "nlp-fatrop", "ltv-osqp", "ltv-clarabel"),
)
"""The methods compared by default (those installed here): sparse QPs inside real-time
iteration and full SQP, the Riccati interior point on the stage structure (HPIPM) and
the condensed dense QP on DAQP, each through Python and as one compiled call, the
multiple-shooting NLP on IPOPT and on FATROP, and the cvxpy LTV-MPC QP. ``ltv-cvxpygen``
is left to ``--controllers``: it generates and compiles C once per problem shape, about a
minute for each of the cells."""
PROVISIONAL_PLUGIN = "mpc_zoo.controllers.provisional_rows"
"""The plugin every scaling study loads, in this process and its workers, so that the
provisional rows (:mod:`mpc_zoo.controllers.provisional`) can be named."""
DEFAULT_HORIZONS: tuple[int, ...] = (5, 10, 15, 20, 30, 45, 60)
DEFAULT_OBSTACLES: tuple[int, ...] = (0, 2, 6, 12)
DEFAULT_OBSTACLE_HORIZON = 15
DEFAULT_SEEDS = "0-2"
DEFAULT_STEPS = 60

QUICK_CONTROLLERS: tuple[str, ...] = ("rti-osqp", "nlp-fatrop", "ltv-osqp")
"""One method of each built-in CEC family: the quick profile's."""
# Small shapes: a quick run's time is mostly the NLP's C compiles, one per shape.
QUICK_HORIZONS: tuple[int, ...] = (5, 10, 15)
QUICK_OBSTACLES: tuple[int, ...] = (0, 2)
QUICK_SEEDS = "0"
QUICK_STEPS = 20

OBSTACLE_RADIUS = 0.2
"""Radius of a placed obstacle [m] (the ``obstacles-dozen`` scenario's)."""
OBSTACLE_OFFSET = 0.35
"""How far a placed obstacle's centre lies beside the reference [m]: its edge is
``OBSTACLE_OFFSET - OBSTACLE_RADIUS`` from the path, so its constraint is near active."""
START_CLEARANCE = 0.3
"""The least distance [m] between a placed obstacle's edge and the start position."""
MAX_OBSTACLES = 100
"""The most obstacles of a cell: each adds a constraint per stage, so that a slip such as
``--obstacles 10000`` would build problems that take minutes to set up."""

TAG_COLUMNS: dict[str, Column] = {
    "axis": Column("str", "label", "the axis of the cell: horizon or obstacles"),
    "horizon": Column("int64", "steps", "the prediction horizon T the controller was given"),
    "n_obstacles": Column("int64", "1", "the obstacles of the run's problem"),
}
"""The run table's tag columns, after the runner's keys."""
TAG_SCHEMA: dict[str, str] = {name: column.dtype for name, column in TAG_COLUMNS.items()}


def placed_obstacles(problem: Problem, count: int) -> tuple[Obstacle, ...]:
    """``count`` obstacles along one loop of ``problem``'s reference, the same for a
    given problem and count.

    Obstacle k (from 0) sits at the reference point of step ``round(P (k + 1) / (count +
    1))``, P the reference period (the episode's length for a reference that does not
    repeat), so that none is at the reference's start; its centre is
    :data:`OBSTACLE_OFFSET` beside the path along the normal of the reference heading,
    on the left for even k and the right for odd k, radius :data:`OBSTACLE_RADIUS`. One
    whose edge would come within :data:`START_CLEARANCE` of the start position goes to
    the other side; where neither side leaves that room, a :class:`UsageError`."""
    if count == 0:
        return ()
    period = problem.reference_period or problem.n_steps
    index = np.arange(count)
    steps = np.rint(period * (index + 1) / (count + 1)).astype(int)
    points = reference(problem, steps)
    normals = np.stack([-np.sin(points[:, 2]), np.cos(points[:, 2])], axis=1)
    start = np.asarray(problem.x0[:2], dtype=float)
    placed: list[Obstacle] = []
    for k in range(count):
        side = 1.0 if k % 2 == 0 else -1.0
        for sign in (side, -side):
            centre = points[k, :2] + sign * OBSTACLE_OFFSET * normals[k]
            if np.linalg.norm(centre - start) - OBSTACLE_RADIUS >= START_CLEARANCE:
                break
        else:
            raise UsageError(
                f"--obstacles {count}: obstacle {k} (at reference step {steps[k]}) would lie "
                f"within {START_CLEARANCE:g} m of the start on either side of the reference"
            )
        placed.append(Obstacle((float(centre[0]), float(centre[1])), OBSTACLE_RADIUS))
    return tuple(placed)


def parse_counts(
    values: Sequence[str] | None, option: str, low: int, high: int | None
) -> list[int]:
    """``--horizons 5,10 15`` to ``[5, 10, 15]``: whole numbers in ``[low, high]``,
    distinct; a :class:`UsageError` naming the option otherwise."""
    texts = [t.strip() for value in values or () for t in value.split(",") if t.strip()]
    if not texts:
        raise UsageError(f"{option}: empty list")
    numbers: list[int] = []
    for text in texts:
        try:
            number = int(text)
        except ValueError:
            raise UsageError(f"{option}: {text!r} is not a whole number") from None
        if number < low or (high is not None and number > high):
            bound = f"from {low} to {high}" if high is not None else f">= {low}"
            raise UsageError(f"{option}: {number} is out of range (take whole numbers {bound})")
        numbers.append(number)
    if len(set(numbers)) != len(numbers):
        raise UsageError(f"{option}: a value is repeated in {','.join(texts)}")
    return numbers


def check_horizon(value: int, option: str) -> int:
    return parse_counts([str(value)], option, 1, MAX_HORIZON)[0]


def default_controllers(quick: bool) -> list[str]:
    """The installed ones of :data:`DEFAULT_CONTROLLERS` (:data:`QUICK_CONTROLLERS` for
    the quick profile)."""
    installed = set(controllers.available(include_benchmark=True))
    wanted = QUICK_CONTROLLERS if quick else DEFAULT_CONTROLLERS
    names = [n for n in wanted if n in installed]
    if not names:
        raise UsageError(f"none of {', '.join(wanted)} is installed here (see --controllers)")
    return names


@dataclass(frozen=True)
class ScalingPlan(RunPlan):
    """The study's runs and its grids."""

    horizons: tuple[int, ...] = ()
    obstacle_counts: tuple[int, ...] = ()
    obstacle_horizon: int = DEFAULT_OBSTACLE_HORIZON
    scenario_obstacles: int = 0
    """The obstacles of the scenario itself (the horizon axis's problem)."""
    problems: dict[int, Problem] = field(default_factory=dict)
    """The obstacle axis's problem of each count."""


def _task(
    config: StudyConfig,
    scen: Scenario,
    name: str,
    problem: Problem,
    axis: str,
    horizon: int,
    seed: int,
) -> RunTask:
    settings = {**config.controller_settings(name), "horizon": horizon}
    tags = (("axis", axis), ("horizon", horizon), ("n_obstacles", len(problem.obstacles)))
    return cell_task(config, scen, name, settings, seed, problem, tags)


def scaling_tasks(
    config: StudyConfig,
    horizons: Sequence[int],
    problems: dict[int, Problem],
    obstacle_horizon: int,
) -> list[RunTask]:
    """Every (controller, cell, seed) run: controllers outermost, then the horizon
    axis's cells, then the obstacle axis's, then the seeds. The tasks of a cell share
    one problem object (the settings check builds each controller once per cell)."""
    scen = scenario(config.scenario)
    tasks: list[RunTask] = []
    for name in config.controller_names():
        cells = [(scen.problem, HORIZON_AXIS, t) for t in horizons]
        cells += [(p, OBSTACLE_AXIS, obstacle_horizon) for p in problems.values()]
        for problem, axis, horizon in cells:
            tasks += [_task(config, scen, name, problem, axis, horizon, s) for s in config.seeds]
    return tasks


def _controllers(args: argparse.Namespace) -> list[str]:
    """The controllers ``--controllers`` names (checked), else the profile's."""
    names = cli.split_names(args.controllers)
    if names is None:
        return default_controllers(args.quick)
    cli.check_controllers(names)
    return names


@dataclass(frozen=True)
class Profile:
    """The grids and episodes a profile runs unless an option says otherwise."""

    horizons: tuple[int, ...]
    obstacles: tuple[int, ...]
    seeds: str
    steps: int

    def listed(self, option: str) -> list[str]:
        values: tuple[int, ...] = getattr(self, option)
        return [",".join(map(str, values))]


FULL = Profile(DEFAULT_HORIZONS, DEFAULT_OBSTACLES, DEFAULT_SEEDS, DEFAULT_STEPS)
QUICK = Profile(QUICK_HORIZONS, QUICK_OBSTACLES, QUICK_SEEDS, QUICK_STEPS)


def plan_from_args(args: argparse.Namespace) -> ScalingPlan:
    """The study the arguments describe, checked before anything runs."""
    cli.check_numbers(args)
    # first: they register the names checked next
    plugins = cli.load_plugins([PROVISIONAL_PLUGIN, *(args.plugin or ())])
    names = _controllers(args)
    profile = QUICK if args.quick else FULL
    horizons = parse_counts(
        args.horizons or profile.listed("horizons"), "--horizons", 1, MAX_HORIZON
    )
    counts = parse_counts(
        args.obstacles or profile.listed("obstacles"), "--obstacles", 0, MAX_OBSTACLES
    )
    obstacle_horizon = check_horizon(args.obstacle_horizon, "--obstacle-horizon")
    try:
        scen = scenario(args.scenario)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    problems = {
        n: dataclasses.replace(scen.problem, obstacles=placed_obstacles(scen.problem, n))
        for n in counts
    }
    folder = args.name or f"{KIND}-{scen.name}" + ("-quick" if args.quick else "")
    config = cli.study_config(
        args,
        name=cli.check_name(folder),
        kind=KIND,
        controllers=tuple(names),
        seeds=tuple(cli.seeds_from_arg(args.seeds or profile.seeds)),
        n_steps=profile.steps if args.steps is None else args.steps,
        scenario=args.scenario,
        noise_mode=args.noise,
        executor=cli.resolve_executor(args.executor, args.jobs),
        write_steps=False,
        plugins=plugins,
    )
    extra: dict[str, Any] = {
        "horizons": horizons,
        "obstacles": counts,
        "obstacle_horizon": obstacle_horizon,
        "placed_obstacles": {
            str(n): [[*o.center, o.radius] for o in p.obstacles] for n, p in problems.items()
        },
    }
    tasks = scaling_tasks(config, horizons, problems, obstacle_horizon)
    return ScalingPlan(
        config,
        tuple(tasks),
        TAG_SCHEMA,
        extra,
        horizons=tuple(horizons),
        obstacle_counts=tuple(counts),
        obstacle_horizon=obstacle_horizon,
        scenario_obstacles=len(scen.problem.obstacles),
        problems=problems,
    )
