"""Time per control step of RTI on HPIPM (Riccati interior point, CasADi's conic plugin).

Full episodes (240 steps, seed 10, common random numbers; ``--repeats`` of each, default
3, run round-robin over the rows so that the machine's slow spells fall on every row
alike) of ``rti-hpipm`` (the QP in its stage form on HPIPM,
:mod:`mpc_zoo.controllers.qp.backends.hpipm`), of
``rti-hpipm-c`` (the same QPs and settings on HPIPM's own C API, the whole step one
compiled call, :mod:`mpc_zoo.controllers.qp.hpipm_step`; listed unavailable with the
reason where it cannot be built), of ``rti-osqp`` and of ``rti-osqp`` at ``qp_tol=1e-7``
(the accuracy-matched row: OSQP solved as tightly as its SQP mode does) as same-run
baselines, and of ``peer-acados-rti`` where it is available. Per step it reports the
median / p95 / max of the whole step as the controller interface measured it (``step``),
of the build (``build``) and of the solver call (``solve``), in milliseconds, the solver's
own reported time, the rest of the step (Python) and the QP iterations. The tracking
error of each HPIPM row is compared with the accuracy-matched row's on seeds 0-19::

    python -m studies.bench_hpipm
    python -m studies.bench_hpipm --seed 3 --accuracy-seeds 10 --repeats 5
    python -m studies.bench_hpipm --scenario obstacles-none   # or a TOML file
    python -m studies.bench_hpipm --sqp      # full SQP too: sqp-hpipm, sqp-osqp, sqp-clarabel

The targets of each HPIPM row (set on the course problem): median step at most 0.6 x the
same-run ``rti-osqp qp_tol=1e-7``'s, the mean aligned error over the accuracy seeds no
higher than the accuracy-matched row's by more than two of its standard errors, and
(measured only where acados is installed) median step at most 0.3 x the same-run
``peer-acados-rti``'s. Beside that target it prints the row's median step against
acados' own reported time per step (its linearisation, condensing and HPIPM): the rest of
``peer-acados-rti``'s step is the exchange with the worker process acados runs in.

``peer-acados-rti`` solves the problem of the peers' preset (``sigma-margin``, fixed
margins), not the project's default (``tuned``, a heading-aware margin that the
linearisation makes more cautious). So where acados is installed each HPIPM row is also
timed on acados' problem (``preset=sigma-margin``), with its ratio to acados and the same
target, and its aligned error over the accuracy seeds is compared with acados' on the same
seeds: equal or lower when the paired difference is not above two of its standard errors
(the rule of ``studies.peers.versus``).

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
from mpc_zoo.controllers.peers.common import PEER_DEFAULT_PRESET
from mpc_zoo.controllers.qp.hpipm_step import toolchain_problem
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
from studies.peers import versus

HPIPM = "rti-hpipm"
"""The HPIPM row (CasADi's conic plugin)."""
HPIPM_C = "rti-hpipm-c"
"""The same QPs on HPIPM's C API, the whole step one compiled call."""
HPIPM_ROWS: tuple[str, ...] = (HPIPM, HPIPM_C)
"""The rows the targets are printed for, each where it was timed."""
OSQP = "rti-osqp"
MATCHED_TOL = 1e-7
"""The QP tolerance of the accuracy-matched OSQP row."""
ACADOS = "peer-acados-rti"
MATCHED_RATIO_TARGET = 0.6
"""An HPIPM row's median step at most this times the same-run accuracy-matched row's."""
ACADOS_RATIO_TARGET = 0.3
"""An HPIPM row's median step at most this times the same-run peer-acados-rti's."""
ACCURACY_SE = 2.0
"""An HPIPM row's mean aligned error at most this many standard errors above the matched
row's."""
PEER_PRESET = PEER_DEFAULT_PRESET
"""The CEC preset whose problem ``peer-acados-rti`` solves (the peers' default): where
acados is installed each HPIPM row is also timed on it, and its tracking error compared
with acados' on the same problem."""
Run = tuple[str, float | None, str | None]
"""A controller's name, the QP tolerance it is given and its CEC preset (None: its own)."""
MATCHED: Run = (OSQP, MATCHED_TOL, None)
SQP_HPIPM = "sqp-hpipm"
SQP_BASELINES: tuple[str, ...] = ("sqp-osqp", "sqp-clarabel")
"""The same-run rows ``--sqp`` compares sqp-hpipm with (no target: full SQP is no real-time
row)."""


def label_of(run: Run) -> str:
    name, tol, preset = run
    label = name if tol is None else f"{name} qp_tol={tol:g}"
    return label if preset is None else f"{label} preset={preset}"


def make(run: Run, scen: Scenario) -> controllers.Controller:
    """The controller of ``run`` on the scenario's problem."""
    name, tol, preset = run
    settings: dict[str, Any] = {} if tol is None else {"qp_tol": tol}
    if preset is not None:
        settings["preset"] = preset
    return controllers.make(name, problem=scen.problem, **settings)


def aligned_errors(run: Run, seeds: range, scen: Scenario) -> np.ndarray:
    """The aligned tracking error of one episode per seed."""
    controller = make(run, scen)
    return np.array(
        [float(scen.episode(controller, seed).metrics()["aligned_error_trans"]) for seed in seeds]
    )


def _ratio_verdict(ratio: float, limit: float) -> str:
    met = ratio <= limit
    return f"{ratio:.3f} {'<=' if met else '>'} {limit:g}: " + ("met" if met else "MISSED")


def step_target_lines(table: pd.DataFrame, acados: bool) -> list[str]:
    """Each timed HPIPM row's ratios to the same-run rows and the step-time targets, then
    (where acados was timed) each HPIPM row's on acados' problem against acados."""
    lines: list[str] = []
    for name in HPIPM_ROWS:
        if name in table.index:
            lines += _row_target_lines(table, name, acados)
    for name in HPIPM_ROWS:
        label = label_of(on_peer_problem(name))
        if label in table.index and ACADOS in table.index:
            lines += _ratio_lines(table, label, (ACADOS,))
    return lines


def _row_target_lines(table: pd.DataFrame, name: str, acados: bool) -> list[str]:
    """One HPIPM row's ratios to the same-run rows and its step-time targets."""
    lines = _ratio_lines(table, name, (OSQP, label_of(MATCHED), ACADOS))
    if not acados:
        lines.append(
            f"target {name} median step <= {ACADOS_RATIO_TARGET:g} x same-run {ACADOS}: "
            f"not measured ({ACADOS} needs acados, not installed here)"
        )
    return lines


def _ratio_lines(table: pd.DataFrame, name: str, bases: tuple[str, ...]) -> list[str]:
    """Row ``name``'s median and p95 ratios to each of ``bases`` timed in the same run,
    with the target of the matched row and of acados."""
    row = table.loc[name]
    lines = []
    for base in bases:
        if base not in table.index:
            continue
        ratios = {
            key: float(row[f"step_{key}"]) / float(table.loc[base, f"step_{key}"])
            for key in ("median", "p95")
        }
        text = f"ratio {name} / same-run {base}: median {ratios['median']:.2f}, "
        text += f"p95 {ratios['p95']:.2f}"
        if base == label_of(MATCHED):
            text += "; target median ratio " + _ratio_verdict(
                ratios["median"], MATCHED_RATIO_TARGET
            )
        if base == ACADOS:
            text += "; target median ratio " + _ratio_verdict(ratios["median"], ACADOS_RATIO_TARGET)
        lines.append(text)
        if base == ACADOS:
            lines += _acados_own_lines(table, name)
    return lines


def _acados_own_lines(table: pd.DataFrame, name: str) -> list[str]:
    """How the HPIPM row's step compares with acados' own reported time per step (its
    linearisation, condensing and HPIPM, without the exchange with its worker process,
    which the step target includes); none where acados reported no time."""
    own = float(table.loc[ACADOS, "solver_own_median"])
    if not np.isfinite(own) or own <= 0:
        return []
    step = float(table.loc[name, "step_median"])
    rest = float(table.loc[ACADOS, "step_median"]) - own
    return [
        f"{name} median step {step:.3f} ms is {step / own:.2f} x {ACADOS}'s own reported "
        f"time per step ({own:.3f} ms); the other {rest:.3f} ms of {ACADOS}'s median step is "
        "the exchange with its worker process and acados' Python interface"
    ]


def sqp_ratio_lines(table: pd.DataFrame) -> list[str]:
    """sqp-hpipm's step ratios to the same-run full-SQP rows (none without ``--sqp``)."""
    if SQP_HPIPM not in table.index:
        return []
    row = table.loc[SQP_HPIPM]
    lines = []
    for base in SQP_BASELINES:
        ratios = [
            float(row[f"step_{key}"]) / float(table.loc[base, f"step_{key}"])
            for key in ("median", "p95", "max")
        ]
        lines.append(
            f"ratio {SQP_HPIPM} / same-run {base}: median {ratios[0]:.2f}, p95 {ratios[1]:.2f}, "
            f"max {ratios[2]:.2f}"
        )
    return lines


def accuracy_line(hpipm: np.ndarray, reference: np.ndarray, seeds: range, name: str = HPIPM) -> str:
    """The accuracy target: the HPIPM row ``name``'s mean at most ``ACCURACY_SE`` standard
    errors (of the matched row's mean: its sample deviation over sqrt(seeds)) above the
    matched row's."""
    se = standard_error(reference)
    diff = float(hpipm.mean() - reference.mean())
    met = diff <= ACCURACY_SE * se
    return (
        f"target {name} aligned error, seeds {seeds.start}-{seeds.stop - 1}: mean "
        f"{hpipm.mean():.4f} vs {label_of(MATCHED)} {reference.mean():.4f} (its SE {se:.4f}); "
        f"difference {diff:+.4f} {'<=' if met else '>'} {ACCURACY_SE:g} SE "
        f"{ACCURACY_SE * se:.4f}: " + ("met" if met else "MISSED")
    )


def peer_accuracy_line(ours: np.ndarray, peer: np.ndarray, seeds: range, label: str) -> str:
    """The HPIPM row ``label`` (on acados' problem) against ``peer-acados-rti`` on the same
    seeds (common random numbers), by the rule of ``studies.peers.versus``
    (:func:`~studies.peers.versus.equal_or_lower`)."""
    mean, se = versus.paired_difference(ours, peer)
    return (
        f"target {label} aligned error vs {ACADOS} (the same problem), seeds "
        f"{seeds.start}-{seeds.stop - 1}: mean {ours.mean():.4f} vs {peer.mean():.4f}; paired "
        f"difference {mean:+.4f} ± {se:.4f}: "
        + (
            "equal or lower: met"
            if versus.equal_or_lower(mean, se)
            else f"higher beyond {versus.EQUAL_SE:g} SE: MISSED"
        )
    )


def on_peer_problem(name: str) -> Run:
    """The run of ``name`` on the problem ``peer-acados-rti`` solves (:data:`PEER_PRESET`)."""
    return (name, None, PEER_PRESET)


def _own(name: str) -> Run:
    """The run of ``name`` with its own QP tolerance."""
    return (name, None, None)


def build_parser() -> StudyArgumentParser:
    parser = bench_parser("studies.bench_hpipm", __doc__)
    add_round_robin_arguments(parser)
    parser.add_argument(
        "--accuracy-seeds",
        type=int,
        default=20,
        metavar="N",
        help="seeds 0..N-1 for the tracking-error comparison (0 skips it; default 20)",
    )
    add_scenario_argument(parser)
    parser.add_argument(
        "--sqp",
        action="store_true",
        help=f"also time full SQP: {SQP_HPIPM} against {' and '.join(SQP_BASELINES)}",
    )
    return parser


def planned_runs(args: argparse.Namespace, parser: StudyArgumentParser) -> list[Run]:
    """The timed episodes; a one-line error and exit 2 for a bad argument first."""
    controllers_or_exit(parser, [HPIPM, OSQP])
    check_round_robin_arguments(parser, args)
    if args.accuracy_seeds < 0:
        parser.error(f"--accuracy-seeds must be >= 0, got {args.accuracy_seeds}")
    hpipm = [HPIPM]
    if HPIPM_C in controllers.available(include_benchmark=True):
        hpipm.append(HPIPM_C)
    else:
        reason = toolchain_problem() or "its module failed to import"
        print(f"{HPIPM_C}: not available here ({reason}); {HPIPM} is timed without it")
    runs: list[Run] = [*map(_own, hpipm), _own(OSQP), MATCHED]
    if ACADOS in controllers.available():
        runs += [_own(ACADOS), *(on_peer_problem(name) for name in hpipm)]
    if args.sqp:
        controllers_or_exit(parser, [SQP_HPIPM, *SQP_BASELINES])
        runs += [_own(name) for name in (SQP_HPIPM, *SQP_BASELINES)]
    return runs


def print_report(table: pd.DataFrame, scen: Scenario, args: argparse.Namespace) -> None:
    """The scenario line, the table, the step targets and the accuracy target."""
    print_episode_table(table, scen, args.seed, args.repeats)
    print_lines(step_target_lines(table, acados=ACADOS in table.index))
    print_lines(sqp_ratio_lines(table))
    if args.accuracy_seeds:
        seeds = range(args.accuracy_seeds)
        timed = [name for name in HPIPM_ROWS if name in table.index]
        errors = {run: aligned_errors(run, seeds, scen) for run in [*map(_own, timed), MATCHED]}
        for name in timed:
            print(accuracy_line(errors[_own(name)], errors[MATCHED], seeds, name))
        on_peer = [run for run in map(on_peer_problem, timed) if label_of(run) in table.index]
        if on_peer:
            peer = aligned_errors(_own(ACADOS), seeds, scen)
            for run in on_peer:
                ours = aligned_errors(run, seeds, scen)
                print(peer_accuracy_line(ours, peer, seeds, label_of(run)))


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
