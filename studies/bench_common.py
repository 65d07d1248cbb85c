"""What the benchmark command lines (``studies.bench_*``) share: their parser, the checks
made before the first episode, and the lines they print around their tables.

Each check refuses a bad argument as the study CLIs do, in one line with exit 2
(:class:`studies.cli.StudyArgumentParser`), before anything is timed.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable, Iterable, Sequence
from typing import Any, TypeVar

import numpy as np
import pandas as pd

from mpc_zoo.metrics import percentiles
from mpc_zoo.scenarios import Scenario, load_scenario
from mpc_zoo.simulate import Rollout
from studies.cli import StudyArgumentParser, UsageError, check_controllers

OFF_COURSE_NOTE = "; the targets are set on the course problem"
"""Appended to a benchmark's scenario line when it runs on another scenario than the
course: its targets are figures of the course problem."""


def bench_parser(module: str, doc: str) -> StudyArgumentParser:
    """The parser of ``python -m MODULE``, described by the first line of ``doc`` (the
    module's docstring)."""
    return StudyArgumentParser(prog=f"python -m {module}", description=doc.splitlines()[0])


def scenario_or_exit(parser: StudyArgumentParser, name: str) -> Scenario:
    """The scenario ``--scenario`` names (a built-in name or a TOML file); a one-line
    error and exit 2 where it does not load."""
    try:
        return load_scenario(name)
    except ValueError as exc:
        parser.error(str(exc))


def controllers_or_exit(parser: StudyArgumentParser, names: Sequence[str]) -> None:
    """A one-line error and exit 2 unless every name is a controller installed here."""
    try:
        check_controllers(names)
    except UsageError as exc:
        parser.error(str(exc))


def course_note(scenario: Scenario, note: str = OFF_COURSE_NOTE) -> str:
    """``note`` for a run on another scenario than the course, "" on the course."""
    return "" if scenario.name == "course" else note


def print_lines(lines: Iterable[str], indent: str = "") -> None:
    """Each line (a target and its verdict) on its own, after ``indent``."""
    for line in lines:
        print(f"{indent}{line}")


Run = TypeVar("Run")


def timing_columns(frame: pd.DataFrame) -> dict[str, float]:
    """An episode's per-step times in ms: median, p95 and max of the step, its build and
    its solve spans, the solver's own clock (NaN where it reports none) and the rest of
    the step."""
    row: dict[str, float] = {}
    for column, label in (("step_time", "step"), ("build_time", "build"), ("solve_time", "solve")):
        stats = percentiles(frame[column].to_numpy() * 1e3)
        for key in ("median", "p95", "max"):
            row[f"{label}_{key}"] = stats[key]
    reported = frame["solver_reported_time"].to_numpy() * 1e3
    row["solver_own_median"] = (
        float(np.nanmedian(reported)) if np.isfinite(reported).any() else np.nan
    )
    rest = frame["step_time"] - frame["build_time"] - frame["solve_time"]
    row["rest_median"] = float(np.median(rest.to_numpy() * 1e3))
    return row


def outcome_columns(rollout: Rollout) -> dict[str, float]:
    """What an episode's control did: fallback and failed steps, collision steps, and
    the aligned tracking error."""
    metrics = rollout.metrics()
    return {
        "fallbacks": float(metrics["n_fallback"] + metrics["n_failed"]),
        "collisions": float(metrics["collision_steps"]),
        "aligned_err": float(metrics["aligned_error_trans"]),
    }


def run_table(
    runs: Sequence[Run], bench: Callable[[Run], dict[str, Any]], label: Callable[[Run], str]
) -> pd.DataFrame:
    """One episode per run, in order (progress on stderr): the table, a row per run."""
    rows = []
    for index, run in enumerate(runs, start=1):
        rows.append(bench(run))
        print(f"  [{index}/{len(runs)}] {label(run)}: done", file=sys.stderr, flush=True)
    return pd.DataFrame(rows).set_index("controller")


def add_round_robin_arguments(parser: argparse.ArgumentParser) -> None:
    """``--seed`` and ``--repeats`` of a benchmark that times its rows with
    :func:`round_robin_table` (checked by :func:`check_round_robin_arguments`)."""
    parser.add_argument("--seed", type=int, default=10, help="the timed episodes' seed")
    parser.add_argument(
        "--repeats",
        type=int,
        default=3,
        metavar="R",
        help="timed episodes per row, round-robin over the rows (default 3)",
    )


def check_round_robin_arguments(parser: StudyArgumentParser, args: argparse.Namespace) -> None:
    """A one-line error and exit 2 for a negative ``--seed`` or a ``--repeats`` below 1."""
    if args.seed < 0:
        parser.error(f"--seed must be >= 0, got {args.seed}")
    if args.repeats < 1:
        parser.error(f"--repeats must be >= 1, got {args.repeats}")


def round_robin_table(
    runs: Sequence[Run],
    build: Callable[[Run], Any],
    scenario: Scenario,
    seed: int,
    label: Callable[[Run], str],
    repeats: int,
) -> pd.DataFrame:
    """``repeats`` timed episodes of every run on the scenario's episode ``seed``,
    round-robin: each run's controller built once (``build``), then every round one
    episode of each (the controller reset by the episode), so that the machine's slow
    spells fall on every row alike (progress on stderr). A row per run
    (:func:`step_row`) over the steps of all of its episodes."""
    built = {run: build(run) for run in runs}
    frames: dict[Run, list[pd.DataFrame]] = {run: [] for run in runs}
    last: dict[Run, Rollout] = {}
    for repeat in range(repeats):
        for run in runs:
            rollout = scenario.episode(built[run], seed)
            frames[run].append(rollout.to_frame())
            last[run] = rollout
            print(f"  [{repeat + 1}/{repeats}] {label(run)}: done", file=sys.stderr, flush=True)
    rows = [
        step_row(label(run), pd.concat(frames[run], ignore_index=True), last[run], repeats)
        for run in runs
    ]
    return pd.DataFrame(rows).set_index("controller")


def step_row(
    label: str, frame: pd.DataFrame, rollout: Rollout, repeats: int = 1
) -> dict[str, float | str]:
    """One row of a timing table: the per-step timings of ``frame`` (the steps of
    ``repeats`` episodes, :func:`timing_columns`), its QP iterations' median, mean and
    max, the outcome of ``rollout`` (its last episode; the episodes replay one seed) and
    ``total_s``, the sum of an episode's steps (the mean over the episodes)."""
    row: dict[str, float | str] = {"controller": label, **timing_columns(frame)}
    iterations = frame["iterations"].to_numpy(dtype=float)
    row["qp_iter_median"] = float(np.median(iterations))
    row["qp_iter_mean"] = float(np.mean(iterations))
    row["qp_iter_max"] = float(np.max(iterations))
    row.update(outcome_columns(rollout))
    row["total_s"] = float(frame["step_time"].sum()) / repeats
    return row


def print_episode_table(
    table: pd.DataFrame, scenario: Scenario, seed: int, repeats: int = 1
) -> None:
    """The scenario line, then the table of ``repeats`` timed episodes per row."""
    print(
        f"scenario {scenario.name}: {scenario.problem.n_steps} steps, noise "
        f"{scenario.noise_for('crn')}, plant noise scale {scenario.noise_scale:g}"
        + course_note(scenario)
    )
    if repeats == 1:
        print(f"time per step in ms over one episode (seed {seed}); total_s = sum of steps")
    else:
        print(
            f"time per step in ms over {repeats} episodes per row (seed {seed}), run "
            "round-robin over the rows; total_s = sum of an episode's steps"
        )
    with pd.option_context("display.width", 250, "display.max_columns", 40):
        print(table.to_string(float_format=lambda v: f"{v:.3f}"))


def standard_error(values: np.ndarray) -> float:
    """The standard error of the mean of ``values`` (sample deviation over sqrt(n); 0 for
    fewer than two)."""
    return float(np.std(values, ddof=1) / math.sqrt(values.size)) if values.size > 1 else 0.0
