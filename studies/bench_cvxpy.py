"""Benchmark of the cvxpy LTV-MPC: compile once, then re-solve from parameters.

One full episode (default seed 10) per registered ``ltv-*`` backend. Printed per backend:

- ``compile``: cvxpy's own compilation time of the first solve (the DPP compile, which
  builds the parameter-to-problem-data map), also as the median over ``--compiles`` fresh
  controllers; ``first step``: the whole first control step (compile, solver setup, solve);
- re-solve, steps 1..N-1: the controller's step time (median / p95 / max), the wall time of
  the solve alone (cvxpy's fast path, or ``problem.solve`` in the ``ltv-osqp
  problem.solve`` row, the same controller with ``fast_path=False``), and that split into
  the solver's own reported time (``solver_reported_time``) and cvxpy's overhead
  (parameter map, data hand-over, unpacking the solution);
- tracking and status, as a check that the fast path still solves the problem.

``--tricks`` repeats the OSQP episode with cvxpy's canonicalisation backends and OSQP
options, to show what each costs or saves::

    python -m studies.bench_cvxpy
    python -m studies.bench_cvxpy --tricks
    python -m studies.bench_cvxpy --backends ltv-osqp --seed 3
    python -m studies.bench_cvxpy --scenario obstacles-none   # or a scenario's TOML file

``--scenario`` (a built-in name or a scenario file; default ``course``) sets the problem
every row (the ``problem.solve`` baseline and the variants too) is built on and the plant
noise (its scale and, where it sets one, its noise mode). The targets are set on the
course problem.

Timings on a shared 2-core machine are noisy; compare rows of one run, not across runs.
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from typing import Any

import numpy as np
import pandas as pd

import mpc_zoo.controllers as controllers
from mpc_zoo.controllers.base import Controller
from mpc_zoo.controllers.setup import LTVSetup
from mpc_zoo.scenarios import Scenario, load_scenario
from studies.bench_common import bench_parser, course_note, print_lines, scenario_or_exit
from studies.cli import StudyArgumentParser, add_scenario_argument

TARGET_COMPILE_MS = 30.0
TARGET_RESOLVE_MEDIAN_MS = 1.2
"""The ltv-osqp step median (ms), through cvxpy's fast path for a compiled DPP problem."""
PLAIN_ROW = "ltv-osqp problem.solve"
"""The same controller with ``fast_path=False`` (``problem.solve`` at every step): the
same-run baseline of the fast path."""

TRICKS: dict[str, dict[str, Any]] = {
    "default": {},
    "cvxpy's OSQP defaults": {
        "solver_options": {
            "eps_abs": 1e-5,
            "eps_rel": 1e-5,
            "polishing": True,
            "adaptive_rho_interval": 0,
        }
    },
    "eps 1e-5": {"solver_options": {"eps_abs": 1e-5, "eps_rel": 1e-5}},
    "polishing": {"solver_options": {"polishing": True}},
    "canon cvxpy default": {"canon_backend": None},
    "canon SCIPY": {"canon_backend": "SCIPY"},
    "canon CPP": {"canon_backend": "CPP"},
}


OWN_BENCHMARK: tuple[str, ...] = ("ltv-cvxpygen",)
"""The LTV rows timed by a benchmark of their own (``studies.bench_cvxpygen``), left out
of this one's default."""


def ltv_backends() -> list[str]:
    """The installed cvxpy LTV rows this benchmark times by default."""
    return [
        name
        for name in controllers.available()
        if name.startswith("ltv-") and name not in OWN_BENCHMARK
    ]


def _ms(values: np.ndarray) -> dict[str, float]:
    return {
        "median": 1e3 * float(np.median(values)),
        "p95": 1e3 * float(np.percentile(values, 95)),
        "max": 1e3 * float(np.max(values)),
    }


def compile_times(
    name: str, settings: dict[str, Any], repeats: int, scenario: Scenario | None = None
) -> list[float]:
    """cvxpy compile time of the first solve of ``repeats`` fresh controllers (s) on
    ``scenario``'s problem (default: the course)."""
    problem = (scenario if scenario is not None else load_scenario("course")).problem
    x0 = problem.x0_array
    times = []
    for _ in range(repeats):
        ctrl = controllers.make(name, problem=problem, **settings)
        ctrl.step(0, x0)
        times.append(ctrl.setup.setup_time)
    return times


def bench_one(
    name: str,
    seed: int,
    settings: dict[str, Any],
    repeats: int,
    scenario: Scenario | None = None,
) -> dict[str, Any]:
    """One episode of ``name`` built with ``settings`` on ``scenario`` (default: the
    course), and ``repeats`` fresh compiles."""
    scen = scenario if scenario is not None else load_scenario("course")
    ctrl: Controller = controllers.make(name, problem=scen.problem, **settings)
    rollout = scen.episode(ctrl, seed)
    results = rollout.results
    later = results[1:]
    step = np.array([r.step_time for r in later])
    solve_wall = np.array([r.info["solve_wall"] for r in later])
    # The solver's own clock; solve_time is the wall span of the whole solve call.
    solver = np.array([r.solver_reported_time for r in later])
    overhead = np.array([r.info["cvxpy_overhead"] for r in later])
    param_map = np.array([r.info["cvxpy_compile"] for r in later])
    fill = np.array([r.build_time for r in later])
    iterations = np.array([r.iterations for r in later])
    metrics = rollout.metrics()
    compiles = compile_times(name, settings, repeats, scen) if repeats else []
    setup = rollout.setup
    if not isinstance(setup, LTVSetup):
        raise TypeError(f"{name} is not a cvxpy LTV controller: it reports {type(setup).__name__}")
    return {
        "backend": name,
        "construct_ms": 1e3 * setup.construct_time,
        "compile_ms": 1e3 * setup.setup_time,
        "compile_median_ms": 1e3 * float(np.median(compiles)) if compiles else float("nan"),
        "first_step_ms": 1e3 * results[0].step_time,
        **{f"step_{k}_ms": v for k, v in _ms(step).items()},
        **{f"solve_wall_{k}_ms": v for k, v in _ms(solve_wall).items()},
        "solver_median_ms": 1e3 * float(np.median(solver)),
        "solver_p95_ms": 1e3 * float(np.percentile(solver, 95)),
        "overhead_median_ms": 1e3 * float(np.median(overhead)),
        "overhead_p95_ms": 1e3 * float(np.percentile(overhead, 95)),
        "param_map_median_ms": 1e3 * float(np.median(param_map)),
        "fill_median_ms": 1e3 * float(np.median(fill)),
        "iterations_median": float(np.median(iterations)),
        "statuses": dict(Counter(r.solver_status for r in results)),
        "aligned_error_trans": metrics["aligned_error_trans"],
        "aligned_error_rot": metrics["aligned_error_rot"],
        "collision_steps": metrics["collision_steps"],
        "n_fallback": metrics["n_fallback"],
        "n_failed": metrics["n_failed"],
    }


def print_report(rows: list[dict[str, Any]], label: str) -> None:
    frame = pd.DataFrame(rows).set_index(label)
    pd.set_option("display.width", 200)
    print("\n-- one-off cost (ms): cvxpy compile at the first solve, whole first step")
    print(
        frame[["construct_ms", "compile_ms", "compile_median_ms", "first_step_ms"]].to_string(
            float_format="%.2f"
        )
    )
    print("\n-- re-solve per step, steps 1..N-1 (ms): controller step / solve call wall")
    cols = [f"step_{k}_ms" for k in ("median", "p95", "max")]
    cols += [f"solve_wall_{k}_ms" for k in ("median", "p95", "max")]
    print(frame[cols].to_string(float_format="%.3f"))
    print("\n-- inside the solve call (ms): solver's own time vs cvxpy overhead; our fill")
    cols = [
        "solver_median_ms",
        "solver_p95_ms",
        "overhead_median_ms",
        "overhead_p95_ms",
        "param_map_median_ms",
        "fill_median_ms",
        "iterations_median",
    ]
    print(frame[cols].to_string(float_format="%.3f"))
    print("\n-- tracking check")
    cols = [
        "aligned_error_trans",
        "aligned_error_rot",
        "collision_steps",
        "n_fallback",
        "n_failed",
        "statuses",
    ]
    print(frame[cols].to_string(float_format="%.2f"))


def target_lines(fast: dict[str, Any], plain: dict[str, Any]) -> list[str]:
    """Each target with met or MISSED, and the same-run baseline beside it."""
    compile_ms = fast["compile_median_ms"]
    if not np.isfinite(compile_ms):
        compile_ms = fast["compile_ms"]
    median_ms = fast["step_median_ms"]
    base_ms = plain["step_median_ms"]
    return [
        f"target ltv-osqp compile: {compile_ms:.1f} ms "
        + ("<=" if compile_ms <= TARGET_COMPILE_MS else ">")
        + f" {TARGET_COMPILE_MS:g} ms: "
        + ("met" if compile_ms <= TARGET_COMPILE_MS else "MISSED"),
        f"target ltv-osqp step median: {median_ms:.3f} ms "
        + ("<=" if median_ms <= TARGET_RESOLVE_MEDIAN_MS else ">")
        + f" {TARGET_RESOLVE_MEDIAN_MS:g} ms: "
        + ("met" if median_ms <= TARGET_RESOLVE_MEDIAN_MS else "MISSED")
        + f" (same-run problem.solve row {base_ms:.3f} ms, ratio {median_ms / base_ms:.2f};"
        + f" p95 {fast['step_p95_ms']:.3f} vs {plain['step_p95_ms']:.3f} ms,"
        + f" max {fast['step_max_ms']:.3f} vs {plain['step_max_ms']:.3f} ms)",
    ]


def build_parser() -> StudyArgumentParser:
    parser = bench_parser("studies.bench_cvxpy", __doc__)
    parser.add_argument("--seed", type=int, default=10)
    parser.add_argument("--backends", nargs="*", default=None, help="default: every ltv-*")
    parser.add_argument(
        "--compiles", type=int, default=5, help="fresh controllers timed for the compile median"
    )
    parser.add_argument("--tricks", action="store_true", help="also time cvxpy/OSQP variants")
    add_scenario_argument(parser)
    return parser


def checked_backends(
    args: argparse.Namespace, parser: StudyArgumentParser
) -> tuple[Scenario, list[str]]:
    """The scenario and the backends the arguments ask for; a one-line error and exit 2
    for a bad argument, before any episode runs."""
    scen = scenario_or_exit(parser, args.scenario)
    names = args.backends or ltv_backends()
    unknown = [n for n in names if n not in ltv_backends()]
    if unknown:
        parser.error(f"not an available ltv backend: {unknown}; available: {ltv_backends()}")
    return scen, names


def header_line(seed: int, scen: Scenario) -> str:
    """The first line of the printout: the seed and the scenario the rows run on."""
    return (
        f"cvxpy LTV-MPC benchmark, seed {seed}, {scen.problem.n_steps} steps, "
        f"scenario {scen.name} (noise {scen.noise_for('crn')}, plant noise scale "
        f"{scen.noise_scale:g})" + course_note(scen)
    )


def backend_rows(
    names: list[str], seed: int, compiles: int, scen: Scenario
) -> list[dict[str, Any]]:
    """One row per backend and, with ltv-osqp, its ``problem.solve`` baseline row."""
    rows = [bench_one(name, seed, {}, compiles, scen) for name in names]
    if "ltv-osqp" in names:
        plain = bench_one("ltv-osqp", seed, {"fast_path": False}, 0, scen)
        plain["backend"] = PLAIN_ROW
        rows.append(plain)
    return rows


def variant_rows(seed: int, compiles: int, scen: Scenario) -> list[dict[str, Any]]:
    """One row per entry of :data:`TRICKS`, each an ltv-osqp episode."""
    rows = []
    for label, settings in TRICKS.items():
        row = bench_one("ltv-osqp", seed, settings, compiles, scen)
        row["variant"] = label
        rows.append(row)
    return rows


def print_targets(rows: list[dict[str, Any]]) -> None:
    """The target lines, where the rows hold ltv-osqp (and so its baseline row)."""
    osqp = next((r for r in rows if r["backend"] == "ltv-osqp"), None)
    if osqp is not None:
        print()
        print_lines(target_lines(osqp, next(r for r in rows if r["backend"] == PLAIN_ROW)))


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    scen, names = checked_backends(args, parser)
    # One throw-away solve so that first-use costs of the process (imports, lazily built
    # tables inside cvxpy and the solvers) are not charged to the first backend's compile.
    compile_times(names[0], {}, 1, scen)
    print(header_line(args.seed, scen))
    rows = backend_rows(names, args.seed, args.compiles, scen)
    print_report(rows, "backend")
    if args.tricks:
        variants = variant_rows(args.seed, args.compiles, scen)
        print("\n== ltv-osqp variants")
        print_report(variants, "variant")
    print_targets(rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
