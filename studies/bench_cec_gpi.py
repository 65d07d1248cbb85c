"""Accuracy and time per step of ``cec-gpi`` (the short-horizon CEC NLP closed by GPI's
value) against ``nlp-ipopt``, on common random numbers.

Every row runs the same seeds (0 .. N-1, ``--seeds N``, default 100) in the scenario's
noise mode with common random numbers, so the differences are paired. Per row it prints
the mean aligned error with its standard error and the paired difference from
``nlp-ipopt``'s with the standard error of the differences; the same for the realised
discounted cost under the shared weights (``shared_discounted_cost``, the objective the
CEC rows and GPI minimise); the median / p95 / max of the step time in milliseconds over
every step of every episode, the ratio of the median to ``nlp-ipopt``'s in the same run,
and the collision steps::

    python -m studies.bench_cec_gpi
    python -m studies.bench_cec_gpi --seeds 20 --ablation

``cec-gpi`` is the row's own settings: T = 5 and its MDP with ``collision_cost`` 30
(:mod:`mpc_zoo.controllers.nlp.cec_gpi`, "The value's collision cost").
``--ablation`` adds what the value buys: ``cec-gpi`` at T = 3 and T = 8, ``cec-gpi`` on
the ``tuned`` GPI preset's coarser grid, ``cec-gpi`` on GPI's own collision cost (100)
and on none (0), the plain CEC NLP at T = 5 (its own quadratic terminal cost, no value)
on FATROP and on IPOPT, and ``nlp-fatrop`` at its own horizon (the same solver as
``cec-gpi`` without the short horizon and the value).

The targets (set on the course problem): ``cec-gpi``'s paired difference in aligned error
not positive beyond one standard error, and its median step at most 0.5 x the same-run
``nlp-ipopt``'s. Timings on a shared 2-core machine are noisy and inflated; compare rows
of the same invocation only.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, field
from typing import Any

import numpy as np

import mpc_zoo.controllers as controllers
from mpc_zoo.controllers.provisional import CEC_GPI_SPEC
from mpc_zoo.metrics import percentiles
from mpc_zoo.scenarios import Scenario
from studies.bench_common import (
    bench_parser,
    controllers_or_exit,
    course_note,
    print_lines,
    scenario_or_exit,
    standard_error,
)
from studies.cli import StudyArgumentParser, add_scenario_argument

CEC_GPI = CEC_GPI_SPEC.name
BASELINE = "nlp-ipopt"
RATIO_TARGET = 0.5
"""cec-gpi's median step at most this times the same-run nlp-ipopt's."""
DIFFERENCE_SE = 1.0
"""cec-gpi's paired difference in aligned error at most this many of its standard errors."""


@dataclass(frozen=True)
class Row:
    """One benchmarked configuration: a registered name and the settings it is given."""

    label: str
    name: str
    settings: dict[str, Any] = field(default_factory=dict)


MAIN_ROWS: tuple[Row, ...] = (Row(BASELINE, BASELINE), Row(CEC_GPI, CEC_GPI))
ABLATION_ROWS: tuple[Row, ...] = (
    Row("cec-gpi T=3", CEC_GPI, {"horizon": 3}),
    Row("cec-gpi T=8", CEC_GPI, {"horizon": 8}),
    Row("cec-gpi gpi=tuned", CEC_GPI, {"gpi_preset": "tuned"}),
    # gpi_settings replaces the row's own, so {} is GPI's collision cost of 100
    Row("cec-gpi collision 100", CEC_GPI, {"gpi_settings": {}}),
    Row("cec-gpi collision 0", CEC_GPI, {"gpi_settings": {"collision_cost": 0.0}}),
    Row("nlp-fatrop T=5 no V", "nlp-fatrop", {"horizon": 5}),
    Row("nlp-ipopt T=5 no V", BASELINE, {"horizon": 5}),
    Row("nlp-fatrop", "nlp-fatrop"),
)


@dataclass
class Result:
    """A row's episodes: aligned error and collision steps per seed, every step's time."""

    errors: np.ndarray
    shared_costs: np.ndarray
    collisions: np.ndarray
    step_ms: np.ndarray
    build_s: float


def run_row(row: Row, seeds: range, scen: Scenario) -> Result:
    """Every seed's episode of ``row`` on the scenario (one controller, reset per episode)."""
    controllers.register(CEC_GPI_SPEC, overwrite=True)
    controller = controllers.make(row.name, problem=scen.problem, **row.settings)
    errors, costs, collisions, steps = [], [], [], []
    for seed in seeds:
        rollout = scen.episode(controller, seed)
        metrics = rollout.metrics()
        errors.append(float(metrics["aligned_error_trans"]))
        costs.append(float(metrics["shared_discounted_cost"]))
        collisions.append(float(metrics["collision_steps"]))
        steps.append(rollout.to_frame()["step_time"].to_numpy() * 1e3)
    return Result(
        errors=np.array(errors),
        shared_costs=np.array(costs),
        collisions=np.array(collisions),
        step_ms=np.concatenate(steps),
        build_s=float(controller.setup.setup_time),
    )


def _verdict(met: bool) -> str:
    return "met" if met else "MISSED"


def row_lines(results: dict[str, Result]) -> list[str]:
    """One aligned line per row (the baseline's first)."""
    base = results[BASELINE]
    base_median = float(np.median(base.step_ms))
    width = max(len(label) for label in results)
    lines = [
        f"{'row':<{width}}  {'aligned error':>16}  {'diff vs ' + BASELINE:>18}  "
        f"{'shared cost':>16}  {'diff vs ' + BASELINE:>18}  "
        f"{'median':>7} {'p95':>7} {'max':>7}  {'ratio':>5}  {'coll':>4}  {'build s':>7}"
    ]
    for label, result in results.items():
        stats = percentiles(result.step_ms)
        mean, se = float(result.errors.mean()), standard_error(result.errors)
        cost, cost_se = float(result.shared_costs.mean()), standard_error(result.shared_costs)
        diff_text = _paired_text(result.errors, base.errors, label)
        cost_diff_text = _paired_text(result.shared_costs, base.shared_costs, label)
        lines.append(
            f"{label:<{width}}  {mean:8.3f} ± {se:5.3f}  {diff_text:>18}  "
            f"{cost:8.3f} ± {cost_se:5.3f}  {cost_diff_text:>18}  "
            f"{stats['median']:7.3f} {stats['p95']:7.3f} {stats['max']:7.3f}  "
            f"{stats['median'] / base_median:5.2f}  {int(result.collisions.sum()):4d}  "
            f"{result.build_s:7.1f}"
        )
    return lines


def _paired_text(values: np.ndarray, base: np.ndarray, label: str) -> str:
    """The paired difference from the baseline's with its standard error ("-" for the
    baseline's own row)."""
    if label == BASELINE:
        return "-"
    diff = values - base
    return f"{diff.mean():+.3f} ± {standard_error(diff):.3f}"


def target_lines(results: dict[str, Result]) -> list[str]:
    """cec-gpi's two targets, each met or MISSED."""
    base, ours = results[BASELINE], results[CEC_GPI]
    diff = ours.errors - base.errors
    mean, se = float(diff.mean()), standard_error(diff)
    accuracy = mean <= DIFFERENCE_SE * se
    ratio = float(np.median(ours.step_ms) / np.median(base.step_ms))
    return [
        f"target {CEC_GPI} aligned error: paired difference vs {BASELINE} {mean:+.3f} "
        f"{'<=' if accuracy else '>'} {DIFFERENCE_SE:g} SE ({DIFFERENCE_SE * se:.3f}): "
        + _verdict(accuracy),
        f"target {CEC_GPI} median step <= {RATIO_TARGET:g} x same-run {BASELINE}: ratio "
        f"{ratio:.3f} {'<=' if ratio <= RATIO_TARGET else '>'} {RATIO_TARGET:g}: "
        + _verdict(ratio <= RATIO_TARGET),
        f"the objective both minimise ({CEC_GPI}, no target): shared discounted cost, "
        f"paired difference vs {BASELINE} "
        + _paired_text(ours.shared_costs, base.shared_costs, CEC_GPI),
        f"collision steps: {CEC_GPI} {int(ours.collisions.sum())}, "
        f"{BASELINE} {int(base.collisions.sum())}",
    ]


def build_parser() -> StudyArgumentParser:
    parser = bench_parser("studies.bench_cec_gpi", __doc__)
    parser.add_argument(
        "--seeds", type=int, default=100, metavar="N", help="seeds 0..N-1 (default 100)"
    )
    parser.add_argument(
        "--ablation",
        action="store_true",
        help="add cec-gpi at T=3 and T=8, on the tuned GPI grid, on collision costs 100 "
        "and 0, and the CEC NLP without V",
    )
    add_scenario_argument(parser)
    return parser


def planned_rows(args: argparse.Namespace, parser: StudyArgumentParser) -> list[Row]:
    """The rows to run; a one-line error and exit 2 for a bad argument first."""
    controllers.register(CEC_GPI_SPEC, overwrite=True)
    rows = list(MAIN_ROWS) + (list(ABLATION_ROWS) if args.ablation else [])
    controllers_or_exit(parser, sorted({row.name for row in rows}))
    if args.seeds < 2:
        parser.error(f"--seeds must be >= 2 (a standard error needs two), got {args.seeds}")
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    rows = planned_rows(args, parser)
    scen = scenario_or_exit(parser, args.scenario)
    if not scen.periodic:
        parser.error(f"{CEC_GPI} needs a periodic reference; scenario {scen.name!r} has none")
    seeds = range(args.seeds)
    results: dict[str, Result] = {}
    for index, row in enumerate(rows, start=1):
        results[row.label] = run_row(row, seeds, scen)
        print(f"  [{index}/{len(rows)}] {row.label}: done", file=sys.stderr, flush=True)
    print(
        f"scenario {scen.name}: {scen.problem.n_steps} steps, noise {scen.noise_for('crn')}, "
        f"seeds 0-{seeds.stop - 1}, common random numbers" + course_note(scen)
    )
    print("aligned error: mean ± SE; diff: paired, mean ± SE; step times in ms over every step")
    print_lines(row_lines(results))
    print_lines(target_lines(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
