"""Time per control step of the cvxpy LTV-MPC generated to C by cvxpygen, against cvxpy.

Full episodes (240 steps, seed 10, common random numbers) of ``ltv-cvxpygen`` (the
cvxpy problem of ``ltv-osqp`` generated to C with OSQP at ``ltv-osqp``'s settings,
:mod:`mpc_zoo.controllers.ltv.cvxpygen`) and of the same-run baseline ``ltv-osqp``,
``--repeats`` of each (default 3), run round-robin so that the machine's slow spells hit
both alike::

    python -m studies.bench_cvxpygen
    python -m studies.bench_cvxpygen --repeats 5 --accuracy-seeds 10
    python -m studies.bench_cvxpygen --no-cold          # skip the cold build
    python -m studies.bench_cvxpygen --scenario obstacles-none   # or a TOML file

Per controller, over every step but each episode's first (which compiles cvxpy's
problem, and is printed apart): the median / p95 / max of the whole step as the
controller interface measured it, of its build and of its solve spans, in milliseconds,
the solver's own time (OSQP's ``run_time`` for ``ltv-osqp``, the generated
``cpg_solve`` on the binding's clock for ``ltv-cvxpygen``), the rest of the step (Python)
and the iterations. The generated solver's one-off cost is printed cold (generated and
compiled into an empty cache, in a fresh process) and warm (loaded from that cache, in
another fresh process). The aligned tracking error of both on seeds 0-19 is compared
seed by seed: the paired difference and its standard error.

The target (set on the course problem): ``ltv-cvxpygen``'s median step at most 0.3 x the
same-run ``ltv-osqp``'s. Timings on a shared 2-core machine are noisy and inflated;
compare controllers run in the same invocation.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from typing import Any

import numpy as np
import pandas as pd

import mpc_zoo.controllers as controllers
from mpc_zoo.scenarios import Scenario
from studies.bench_common import (
    add_round_robin_arguments,
    bench_parser,
    check_round_robin_arguments,
    controllers_or_exit,
    course_note,
    outcome_columns,
    print_lines,
    scenario_or_exit,
    standard_error,
    timing_columns,
)
from studies.cli import StudyArgumentParser, add_scenario_argument

LTV_CVXPYGEN = "ltv-cvxpygen"
OSQP = "ltv-osqp"
RATIO_TARGET = 0.3
"""ltv-cvxpygen's median step at most this times the same-run ltv-osqp's."""
AGREEMENT_SE = 2.0
"""The paired difference of the aligned errors is called agreeing within this many of
its standard errors."""
_SETUP_SCRIPT = """
import json, sys
import mpc_zoo.controllers as controllers
from mpc_zoo.scenarios import load_scenario
ctrl = controllers.make("ltv-cvxpygen", problem=load_scenario(sys.argv[1]).problem)
print(json.dumps(ctrl.setup.as_row()))
"""


def make(name: str, scen: Scenario) -> controllers.Controller:
    """The controller ``name`` on the scenario's problem."""
    return controllers.make(name, problem=scen.problem)


def episode(name: str, seed: int, scen: Scenario) -> tuple[pd.DataFrame, dict[str, float]]:
    """One episode of a fresh ``name``: its step table and its outcome."""
    rollout = scen.episode(make(name, scen), seed)
    return rollout.to_frame(), outcome_columns(rollout)


def summarise(name: str, runs: list[tuple[pd.DataFrame, dict[str, float]]]) -> dict[str, Any]:
    """Timings in ms over every step but each episode's first, the first apart."""
    frames = [frame for frame, _ in runs]
    rest = pd.concat([frame.iloc[1:] for frame in frames])
    row: dict[str, Any] = {"controller": name, **timing_columns(rest)}
    row["first_step_median"] = 1e3 * float(np.median([f["step_time"].iloc[0] for f in frames]))
    iterations = rest["iterations"].to_numpy(dtype=float)
    row["iter_median"] = float(np.median(iterations))
    row["iter_max"] = float(np.max(iterations))
    outcome = runs[0][1]
    row["fallbacks"] = float(sum(o["fallbacks"] for _, o in runs))
    row["collisions"] = float(sum(o["collisions"] for _, o in runs))
    row["aligned_err"] = outcome["aligned_err"]
    return row


def run_table(names: list[str], repeats: int, seed: int, scen: Scenario) -> pd.DataFrame:
    """``repeats`` episodes of each controller, round-robin: a row per controller."""
    runs: dict[str, list[tuple[pd.DataFrame, dict[str, float]]]] = {n: [] for n in names}
    for repeat in range(repeats):
        for name in names:
            runs[name].append(episode(name, seed, scen))
            print(f"  [{repeat + 1}/{repeats}] {name}: done", file=sys.stderr, flush=True)
    return pd.DataFrame([summarise(n, r) for n, r in runs.items()]).set_index("controller")


def setup_in_fresh_process(scenario: str, cache: str) -> dict[str, float]:
    """``ltv-cvxpygen``'s set-up figures, built in a new Python process on ``cache``."""
    env = {**os.environ, "MPC_ZOO_CACHE": cache}
    done = subprocess.run(
        [sys.executable, "-c", _SETUP_SCRIPT, scenario],
        capture_output=True,
        text=True,
        env=env,
        check=False,
    )
    if done.returncode != 0:
        tail = (done.stdout + done.stderr).strip().splitlines()[-3:]
        raise RuntimeError(f"the build in a fresh process failed: {' | '.join(tail)}")
    figures: dict[str, float] = json.loads(done.stdout.strip().splitlines()[-1])
    return figures


def setup_lines(scenario: str) -> list[str]:
    """The cold build (an empty cache) and the warm one (the same cache), each in a
    fresh process."""
    with tempfile.TemporaryDirectory(prefix="mpc_zoo_cvxpygen_") as cache:
        cold = setup_in_fresh_process(scenario, cache)
        warm = setup_in_fresh_process(scenario, cache)
    return [
        f"{LTV_CVXPYGEN} cold build (empty cache, fresh process): generate "
        f"{cold['generate_time']:.2f} s, compile {cold['compile_time']:.2f} s, load "
        f"{1e3 * cold['load_time']:.2f} ms; set-up {cold['setup_time']:.2f} s",
        f"{LTV_CVXPYGEN} warm build (that cache, fresh process): generated "
        f"{'yes' if warm['generated'] else 'no'}, load {1e3 * warm['load_time']:.2f} ms; "
        f"set-up (digest, cache look-up, load) {1e3 * warm['setup_time']:.1f} ms",
    ]


def print_table(table: pd.DataFrame, scen: Scenario, seed: int, repeats: int) -> None:
    """The scenario line, the run line and the table, a row per controller."""
    print(
        f"scenario {scen.name}: {scen.problem.n_steps} steps, noise {scen.noise_for('crn')}, "
        f"plant noise scale {scen.noise_scale:g}" + course_note(scen)
    )
    print(
        f"time per step in ms, seed {seed}, {repeats} episodes per controller round-robin, "
        "over steps 1..N-1 of each (its first step apart: first_step_median)"
    )
    with pd.option_context("display.width", 250, "display.max_columns", 40):
        print(table.to_string(float_format=lambda v: f"{v:.3f}"))


def ratio_line(table: pd.DataFrame) -> str:
    """The target: ltv-cvxpygen's median step over the same-run ltv-osqp's."""
    ours, base = table.loc[LTV_CVXPYGEN], table.loc[OSQP]
    ratio = float(ours["step_median"]) / float(base["step_median"])
    p95 = float(ours["step_p95"]) / float(base["step_p95"])
    met = ratio <= RATIO_TARGET
    return (
        f"ratio {LTV_CVXPYGEN} / same-run {OSQP}: median {ratio:.3f}, p95 {p95:.3f}; target "
        f"median ratio {ratio:.3f} {'<=' if met else '>'} {RATIO_TARGET:g}: "
        + ("met" if met else "MISSED")
    )


def breakdown_line(table: pd.DataFrame) -> str:
    """Where the step goes in both, by median (ms)."""
    parts = []
    for name in (OSQP, LTV_CVXPYGEN):
        row = table.loc[name]
        parts.append(
            f"{name}: build {row['build_median']:.3f}, solve {row['solve_median']:.3f} (solver's "
            f"own {row['solver_own_median']:.3f}), rest {row['rest_median']:.3f}"
        )
    return "median ms per step: " + "; ".join(parts)


def floor_line(table: pd.DataFrame) -> str:
    """What the ratio cannot go below while the same OSQP iterations are run: ltv-osqp's
    solver's own time over its step (what remains with every other cost removed)."""
    base = table.loc[OSQP]
    share = float(base["solver_own_median"]) / float(base["step_median"])
    return (
        f"{OSQP}'s OSQP alone (solver's own median) is {share:.2f} of its median step: with "
        "the same iterations, removing cvxpy's share cannot bring the ratio below that"
    )


def aligned_errors(name: str, seeds: range, scen: Scenario) -> np.ndarray:
    """The aligned tracking error of one episode per seed, one controller for all."""
    controller = make(name, scen)
    return np.array(
        [float(scen.episode(controller, seed).metrics()["aligned_error_trans"]) for seed in seeds]
    )


def accuracy_lines(ours: np.ndarray, base: np.ndarray, seeds: range) -> list[str]:
    """Both means, the paired difference and its standard error."""
    diff = ours - base
    se = standard_error(diff)
    mean = float(diff.mean())
    agree = abs(mean) <= AGREEMENT_SE * se or mean == 0.0
    span = f"seeds {seeds.start}-{seeds.stop - 1}"
    return [
        f"aligned error, {span}: {LTV_CVXPYGEN} mean {ours.mean():.4f} (SE "
        f"{standard_error(ours):.4f}), {OSQP} mean {base.mean():.4f} (SE "
        f"{standard_error(base):.4f})",
        f"paired difference {LTV_CVXPYGEN} - {OSQP}: mean {mean:+.4f}, SE {se:.4f}, largest "
        f"|difference| {float(np.abs(diff).max()):.4f}; "
        + (
            f"agree (|mean| <= {AGREEMENT_SE:g} SE)"
            if agree
            else f"differ (|mean| > {AGREEMENT_SE:g} SE)"
        ),
    ]


def build_parser() -> StudyArgumentParser:
    parser = bench_parser("studies.bench_cvxpygen", __doc__)
    add_round_robin_arguments(parser)
    parser.add_argument(
        "--accuracy-seeds",
        type=int,
        default=20,
        metavar="N",
        help="seeds 0..N-1 for the tracking-error comparison (0 skips it; default 20)",
    )
    parser.add_argument(
        "--no-cold",
        action="store_true",
        help="skip the cold and warm builds in fresh processes (about a minute here)",
    )
    add_scenario_argument(parser)
    return parser


def check_arguments(args: argparse.Namespace, parser: StudyArgumentParser) -> Scenario:
    """The scenario; a one-line error and exit 2 for a bad argument, before any run."""
    controllers_or_exit(parser, [LTV_CVXPYGEN, OSQP])
    check_round_robin_arguments(parser, args)
    if args.accuracy_seeds < 0:
        parser.error(f"--accuracy-seeds must be >= 0, got {args.accuracy_seeds}")
    return scenario_or_exit(parser, args.scenario)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    scen = check_arguments(args, parser)
    # The timed episodes' cache entry is built before the first of them.
    make(LTV_CVXPYGEN, scen)
    table = run_table([LTV_CVXPYGEN, OSQP], args.repeats, args.seed, scen)
    print_table(table, scen, args.seed, args.repeats)
    print_lines([breakdown_line(table), floor_line(table), ratio_line(table)])
    if not args.no_cold:
        print_lines(setup_lines(args.scenario))
    if args.accuracy_seeds:
        seeds = range(args.accuracy_seeds)
        errors = {name: aligned_errors(name, seeds, scen) for name in (LTV_CVXPYGEN, OSQP)}
        print_lines(accuracy_lines(errors[LTV_CVXPYGEN], errors[OSQP], seeds))
    return 0


if __name__ == "__main__":
    sys.exit(main())
