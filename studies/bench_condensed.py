"""Time per control step of RTI on the condensed QP (DAQP, warm-started active set).

Full episodes (240 steps, seed 10, common random numbers; ``--repeats`` of each, default
3, run round-robin over the rows so that the machine's slow spells fall on every row
alike) of ``rti-condensed-daqp`` (the states eliminated, DAQP warm-started from the last
active set shifted by one stage), of ``rti-condensed-daqp-c`` (the same step in one
compiled call; listed unavailable with the reason where it cannot be built), of the numpy
row warm-started from the unshifted active set (``warm=keep``) and cold (``warm=cold``),
and of ``rti-osqp`` and ``rti-daqp`` (DAQP on the sparse QP) as same-run baselines. Per
step it reports the median / p95 / max of the whole step as the controller interface
measured it (``step``), of the build (the fill, the condensing and DAQP's data update:
``build``) and of the solver call (``solve``), in milliseconds, the solver's own reported
time, the rest of the step (Python) and the QP iterations. The tracking error is
compared with ``rti-daqp``'s on seeds 0-19::

    python -m studies.bench_condensed
    python -m studies.bench_condensed --seed 3 --accuracy-seeds 10
    python -m studies.bench_condensed --scenario obstacles-none   # or a TOML file

The targets of each condensed row (set on the course problem): median step <= 0.10 ms
and <= 0.5 x the same-run ``rti-osqp``'s, p95 step <= 0.2 ms, and the mean aligned error
over the accuracy seeds within two standard errors (of ``rti-daqp``'s mean) of
``rti-daqp``'s; the last line names the faster of the two.

Timings on a shared 2-core machine are noisy and inflated; compare controllers run in
the same invocation.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

import numpy as np
import pandas as pd

import mpc_zoo.controllers as controllers
from mpc_zoo.controllers.qp.condensed_step import toolchain_problem
from mpc_zoo.scenarios import Scenario
from studies.bench_common import (
    add_round_robin_arguments,
    bench_parser,
    check_round_robin_arguments,
    controllers_or_exit,
    print_episode_table,
    print_lines,
    round_robin_table,
    scenario_or_exit,
    standard_error,
)
from studies.cli import StudyArgumentParser, add_scenario_argument

CONDENSED = "rti-condensed-daqp"
"""The condensed row (DAQP from numpy)."""
COMPILED = "rti-condensed-daqp-c"
"""The same row with its whole step one compiled call."""
BASELINES: tuple[str, ...] = ("rti-osqp", "rti-daqp")
WARM_VARIANTS: tuple[str, ...] = ("keep", "cold")
"""The warm starts run beside the registered one (the active set shifted by one stage)."""
STEP_TARGETS: dict[str, float] = {"median": 0.10, "p95": 0.2}
"""Whole-step targets of the condensed row, in ms."""
OSQP_RATIO_TARGET = 0.5
"""The condensed row's median step at most this times the same-run rti-osqp's."""
ACCURACY_SE = 2.0
"""The condensed row's mean aligned error within this many standard errors of rti-daqp's."""
Run = tuple[str, str | None]
"""A controller's name and the warm start its backend is set to (None: as registered)."""


def label_of(run: Run) -> str:
    name, warm = run
    return name if warm is None else f"{name} warm={warm}"


def make(run: Run, scen: Scenario) -> controllers.Controller:
    """The controller of ``run`` on the scenario's problem. The warm start is the
    backend's own setting, which the controller does not expose: it is set on its backend."""
    name, warm = run
    controller = controllers.make(name, problem=scen.problem)
    if warm is not None:
        controller._backend.warm_start_mode = warm  # type: ignore[attr-defined]
    return controller


def aligned_errors(name: str, seeds: range, scen: Scenario) -> np.ndarray:
    """The aligned tracking error of one episode per seed."""
    controller = make((name, None), scen)
    return np.array(
        [float(scen.episode(controller, seed).metrics()["aligned_error_trans"]) for seed in seeds]
    )


def _verdict(value: float, limit: float, unit: str = " ms") -> str:
    met = value <= limit
    return f"{value:.3f}{unit} {'<=' if met else '>'} {limit:g}{unit}: " + (
        "met" if met else "MISSED"
    )


def step_target_lines(table: pd.DataFrame) -> list[str]:
    """The step-time targets of each condensed row, its ratios to the same-run rows, and
    which condensed row is the fastest (by median step)."""
    rows = [name for name in (COMPILED, CONDENSED) if name in table.index]
    lines = [line for name in rows for line in _row_target_lines(table, name)]
    if len(rows) > 1:
        fastest = min(rows, key=lambda name: float(table.loc[name, "step_median"]))
        lines.append(
            f"fastest condensed row: {fastest} (median step "
            f"{float(table.loc[fastest, 'step_median']):.3f} ms)"
        )
    return lines


def _row_target_lines(table: pd.DataFrame, name: str) -> list[str]:
    row = table.loc[name]
    lines = [
        f"target {name} {key} step: " + _verdict(float(row[f"step_{key}"]), limit)
        for key, limit in STEP_TARGETS.items()
    ]
    for base in BASELINES:
        if base not in table.index:
            continue
        ratios = {
            key: float(row[f"step_{key}"]) / float(table.loc[base, f"step_{key}"])
            for key in ("median", "p95")
        }
        text = f"ratio {name} / same-run {base}: median {ratios['median']:.2f}, "
        text += f"p95 {ratios['p95']:.2f}"
        if base == "rti-osqp":
            text += "; target median ratio " + _verdict(ratios["median"], OSQP_RATIO_TARGET, "")
        lines.append(text)
    return lines


def accuracy_line(
    condensed: np.ndarray, reference: np.ndarray, seeds: range, name: str = CONDENSED
) -> str:
    """The accuracy target: the condensed row ``name``'s mean within ``ACCURACY_SE``
    standard errors of rti-daqp's mean (its standard error: the sample deviation over
    sqrt(seeds))."""
    se = standard_error(reference)
    diff = float(condensed.mean() - reference.mean())
    met = abs(diff) <= ACCURACY_SE * se
    return (
        f"target {name} aligned error, seeds {seeds.start}-{seeds.stop - 1}: mean "
        f"{condensed.mean():.4f} vs rti-daqp {reference.mean():.4f} (its SE {se:.4f}); "
        f"|difference| {abs(diff):.4f} {'<=' if met else '>'} {ACCURACY_SE:g} SE "
        f"{ACCURACY_SE * se:.4f}: " + ("met" if met else "MISSED")
    )


def build_parser() -> StudyArgumentParser:
    parser = bench_parser("studies.bench_condensed", __doc__)
    add_round_robin_arguments(parser)
    parser.add_argument(
        "--accuracy-seeds",
        type=int,
        default=20,
        metavar="N",
        help="seeds 0..N-1 for the tracking-error comparison (0 skips it; default 20)",
    )
    parser.add_argument(
        "--no-warm-variants",
        action="store_true",
        help="skip the warm=keep and warm=cold rows",
    )
    add_scenario_argument(parser)
    return parser


def planned_runs(args: argparse.Namespace, parser: StudyArgumentParser) -> list[Run]:
    """The timed episodes; a one-line error and exit 2 for a bad argument first."""
    controllers_or_exit(parser, [CONDENSED, *BASELINES])
    check_round_robin_arguments(parser, args)
    if args.accuracy_seeds < 0:
        parser.error(f"--accuracy-seeds must be >= 0, got {args.accuracy_seeds}")
    runs: list[Run] = [(CONDENSED, None)]
    if COMPILED in controllers.available(include_benchmark=True):
        runs.append((COMPILED, None))
    else:
        reason = toolchain_problem() or "its module failed to import"
        print(f"{COMPILED}: not available here ({reason}); the numpy row is timed alone")
    if not args.no_warm_variants:
        runs += [(CONDENSED, warm) for warm in WARM_VARIANTS]
    return runs + [(name, None) for name in BASELINES]


def print_report(table: pd.DataFrame, scen: Scenario, args: argparse.Namespace) -> None:
    """The scenario line, the table, the step targets and the accuracy target."""
    print_episode_table(table, scen, args.seed, args.repeats)
    print_lines(step_target_lines(table))
    if args.accuracy_seeds:
        seeds = range(args.accuracy_seeds)
        rows = [name for name in (COMPILED, CONDENSED) if name in table.index]
        errors: dict[str, Any] = {n: aligned_errors(n, seeds, scen) for n in (*rows, "rti-daqp")}
        for name in rows:
            print(accuracy_line(errors[name], errors["rti-daqp"], seeds, name))


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    runs = planned_runs(args, parser)
    scen = scenario_or_exit(parser, args.scenario)
    table = round_robin_table(
        runs, lambda run: make(run, scen), scen, args.seed, label_of, args.repeats
    )
    print_report(table, scen, args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
