"""GPI benchmark: the cold build and solve of the error-state MDP per preset, and the
lookahead controller's time per step, each against the previous implementation in the
same run.

::

    python -m studies.bench_gpi                          # seed and tuned presets
    python -m studies.bench_gpi --presets seed tuned fine --repeats 1
    python -m studies.bench_gpi --presets seed --set algorithm=value_iteration
    python -m studies.bench_gpi --no-baseline            # the fast code only
    python -m studies.bench_gpi --scenario ref-circle    # or a scenario's TOML file
    python -m studies.bench_gpi --presets tuned --set n_x=51 n_y=51 n_theta=30 \
        algorithm=value_iteration --repeats 1 --no-baseline --heading-first --episodes 0

``--scenario`` (a built-in name or a scenario file; default ``course``) sets the problem
the MDP is built for and the lookahead episodes' plant noise (its scale and, where it sets
one, its noise mode); the previous solver and lookahead run on the same scenario. GPI
needs a periodic reference: an aperiodic scenario is refused before anything runs. The
targets are set on the course problem.

Build and solve: every preset and repeat runs in a fresh process without the cache, so
each figure is a cold build and solve (``gpi.load_or_solve(cache=False)``), and the
process's peak resident memory belongs to that run alone. The baseline is the previous
solver (:func:`mpc_zoo.gpi.reference_solver.solve`) on the same tables, run alternately with
the fast one so that the machine's slow spells hit both alike; the two policies are
compared action by action. Times are wall-clock (the targets' measure); the process's
CPU time is printed beside them, since on a shared machine the wall clock also counts
the time other processes held the cores (BLAS threads make the CPU time the sum over
threads), and so is the machine's load average over the run.

``--heading-first`` adds the heading-first solve (:class:`mpc_zoo.gpi.solver.GPISolveOptions`,
``--workers`` threads; the preset must use value iteration and the "cost" collision rule),
run alternately with the reference solve ("fast") as its baseline: the ratio of their
medians, the largest difference of their values and the share of states where their
policies agree.

Per step: ``gpi-lookahead`` episodes (seed 10, crn noise, every step after the first),
alternating with the same controller running the previous per-candidate lookahead
(:func:`mpc_zoo.gpi.reference_solver.per_candidate_lookahead`); their controls are compared.

Targets (on the project's 2-core machine): build + solve of the seed grid
(100x21x21x10 states, 6x11 controls) <= 2 s cold, with the same policy as the previous
solver; ``gpi-lookahead`` median <= 0.3 ms per step.
"""

from __future__ import annotations

import argparse
import hashlib
import multiprocessing
import os
import resource
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np

from mpc_zoo import gpi
from mpc_zoo.controllers.gpi import GPIController
from mpc_zoo.gpi import reference_solver
from mpc_zoo.gpi.solver import GPISolveOptions
from mpc_zoo.model import FloatArray, Problem
from mpc_zoo.scenarios import Scenario, builtin_names, load_scenario
from studies.bench_common import bench_parser, course_note, print_lines, scenario_or_exit
from studies.cli import StudyArgumentParser, parse_settings

SOLVERS = ("fast", "previous", "heading-first")
"""The reference solve (the catalog's), the previous dense solver, the heading-first solve."""
SEED_GRID = (100, 21, 21, 10, 6, 11)
"""(n_t, n_x, n_y, n_theta, n_v, n_omega) of the seed grid."""
TARGET_SEED_GRID_S = 2.0
TARGET_LOOKAHEAD_MS = 0.3


def _peak_rss_bytes() -> int:
    # ru_maxrss is in KiB on Linux.
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024


def _policy_digest(solution: gpi.Solution) -> str:
    blob = (
        solution.policy_v.astype(np.uint16).tobytes()
        + solution.policy_w.astype(np.uint16).tobytes()
    )
    return hashlib.sha256(blob).hexdigest()[:16]


def run_preset(
    preset: str,
    overrides: dict[str, Any],
    solver: str,
    progress: bool,
    problem: Problem | None = None,
    workers: int = 2,
) -> dict[str, Any]:
    """Build and solve one preset from scratch with ``solver`` (one of :data:`SOLVERS`;
    "heading-first" on ``workers`` threads) for ``problem`` (default: the course); meant
    to run in a fresh process."""
    problem = problem if problem is not None else Problem()
    settings = gpi.resolve_settings(preset, **overrides)
    rss_before = _peak_rss_bytes()
    load_before = os.getloadavg()[0]
    trace = gpi.MemoryTrace()  # the fast path measures its phases with one of its own
    start = time.perf_counter()
    cpu_start = time.process_time()
    if solver in ("fast", "heading-first"):
        options = GPISolveOptions("heading-first", workers) if solver == "heading-first" else None
        mdp = gpi.load_or_solve(problem, settings, cache=False, progress=progress, options=options)
        tables, solution, bound = mdp.tables, mdp.solution, mdp.settings
        build_s, solve_s, traced_peak = mdp.build_time, mdp.solve_time, mdp.peak_memory
    else:
        cost_problem, bound = gpi.bind(problem, settings)
        tables = gpi.build_tables(cost_problem, bound, progress=progress)
        build_peak = trace.phase_peak()
        solution = reference_solver.solve(tables, bound)
        traced_peak = max(build_peak, trace.phase_peak())
        build_s, solve_s = tables.build_time, solution.solve_time
    total = time.perf_counter() - start
    cpu = time.process_time() - cpu_start
    trace.close()
    s = bound
    return {
        "preset": preset,
        "solver": solver,
        "grid": (s.n_t, s.n_x, s.n_y, s.n_theta, s.n_v, s.n_omega),
        "states": f"{s.n_t}x{s.n_x}x{s.n_y}x{s.n_theta}",
        "controls": f"{s.n_v}x{s.n_omega}",
        "algorithm": s.algorithm,
        "build_s": build_s,
        "solve_s": solve_s,
        "total_s": total,
        "cpu_s": cpu,
        "iterations": solution.iterations,
        "value_sweeps": solution.value_sweeps,
        "eval_sweeps": solution.eval_sweeps,
        "residual": solution.residuals[-1],
        "policy": _policy_digest(solution),
        "tables_MiB": tables.nbytes / 2**20,
        "traced_peak_MiB": traced_peak / 2**20,
        "peak_rss_MiB": _peak_rss_bytes() / 2**20,
        "rss_before_MiB": rss_before / 2**20,
        "load": 0.5 * (load_before + os.getloadavg()[0]),
        "value": solution.value,
        "policy_v": solution.policy_v,
        "policy_w": solution.policy_w,
    }


class PerCandidateLookahead(GPIController):
    """``gpi-lookahead`` with the previous lookahead: the baseline of the per-step rows."""

    def _lookahead(self, t: int, e: FloatArray) -> tuple[FloatArray, float]:
        best, q = reference_solver.per_candidate_lookahead(
            self.mdp, self.problem, self._candidates, self._candidate_cost, t, e
        )
        return self._candidates[best].copy(), q


def lookahead_episode(
    solver: str, seed: int, scenario: Scenario | None = None
) -> tuple[FloatArray, FloatArray]:
    """One ``gpi-lookahead`` episode on ``scenario`` (default: the course): the step
    times after the first (s) and the controls."""
    scen = scenario if scenario is not None else load_scenario("course")
    kind = GPIController if solver == "fast" else PerCandidateLookahead
    ctrl = kind(problem=scen.problem, preset="tuned", lookahead=True, progress=False)
    frame = scen.episode(ctrl, seed).to_frame()
    return frame["step_time"].to_numpy()[1:], frame[["v", "omega"]].to_numpy()


def _stats_ms(times: FloatArray) -> str:
    ms = 1e3 * np.asarray(times)
    return f"{np.median(ms):.3f} / {np.percentile(ms, 95):.3f} / {ms.max():.3f}"


def _verdict(ok: bool) -> str:
    return "met" if ok else "MISSED"


def _describe(preset: str, solver: str, mine: list[dict[str, Any]]) -> str:
    """One line per preset and solver: medians over the repeats, counts of the last run."""
    total = np.array([r["total_s"] for r in mine])
    cpu = np.median([r["cpu_s"] for r in mine])
    build = np.median([r["build_s"] for r in mine])
    solve = np.median([r["solve_s"] for r in mine])
    last = mine[-1]
    return (
        f"  {preset:>6} {solver:>8}: {last['states']} states x {last['controls']} controls, "
        f"{last['algorithm']}: build {build:.2f} s, solve {solve:.2f} s, total "
        f"{np.median(total):.2f} s [{total.min():.2f}, {total.max():.2f}] ({cpu:.2f} s CPU); "
        f"{last['value_sweeps']} value sweeps, {last['iterations']} iterations, "
        f"{last['eval_sweeps']} evaluation sweeps, residual {last['residual']:.1e}; "
        f"tables {last['tables_MiB']:.1f} MiB, traced peak {last['traced_peak_MiB']:.0f} MiB, "
        f"peak RSS {last['peak_rss_MiB']:.0f} MiB; load average {last['load']:.1f}"
    )


def _compare_heading_first(preset: str, rows: list[dict[str, Any]]) -> str | None:
    """The heading-first solve against the reference one on ``preset``: the ratio of their
    median totals, the largest value difference, the policies' agreement (last runs)."""
    mine = [r for r in rows if r["preset"] == preset and r["solver"] == "heading-first"]
    base = [r for r in rows if r["preset"] == preset and r["solver"] == "fast"]
    if not mine or not base:
        return None
    ratio = np.median([r["total_s"] for r in base]) / np.median([r["total_s"] for r in mine])
    cpu = np.median([r["cpu_s"] for r in base]) / np.median([r["cpu_s"] for r in mine])
    a, b = mine[-1], base[-1]
    gap = float(np.max(np.abs(a["value"] - b["value"])))
    same = float(np.mean((a["policy_v"] == b["policy_v"]) & (a["policy_w"] == b["policy_w"])))
    return (
        f"  {preset:>6}: heading-first against the reference solve: speed-up {ratio:.2f}x "
        f"({cpu:.2f}x in CPU time); values within {gap:.1e}, policies agree on "
        f"{100 * same:.2f} % of the states"
    )


def report_builds(rows: list[dict[str, Any]], presets: list[str], repeats: int) -> list[str]:
    """Print the build + solve rows and the baseline ratio; return the target lines."""
    print(f"\nBuild + solve, cold (no cache); median over {repeats} run(s), [min, max]:")
    targets = []
    for preset in presets:
        medians: dict[str, float] = {}
        for solver in SOLVERS:
            mine = [r for r in rows if r["preset"] == preset and r["solver"] == solver]
            if mine:
                medians[solver] = float(np.median([r["total_s"] for r in mine]))
                print(_describe(preset, solver, mine), flush=True)
        # The previous solver's policy is the reference one's to the last action; the
        # heading-first one agrees to the tolerance (compared on its own line).
        same = (
            len(
                {
                    r["policy"]
                    for r in rows
                    if r["preset"] == preset and r["solver"] in ("fast", "previous")
                }
            )
            == 1
        )
        comparison = _compare_heading_first(preset, rows)
        if comparison is not None:
            print(comparison)
        if "previous" in medians:
            ratio = medians["previous"] / medians["fast"]
            print(
                f"  {preset:>6}: fast is {ratio:.1f}x faster than the previous solver; "
                f"same policy in every run: {'yes' if same else 'NO'}"
            )
        grid = next(r["grid"] for r in rows if r["preset"] == preset)
        if grid != SEED_GRID or "fast" not in medians:
            continue
        total = medians["fast"]
        targets.append(
            f"seed grid build + solve <= {TARGET_SEED_GRID_S:.0f} s cold ({preset}): "
            f"{total:.2f} s, {_verdict(total <= TARGET_SEED_GRID_S)}"
        )
        if "previous" in medians:
            targets.append(
                f"seed grid policy the previous solver's to the last action ({preset}): "
                f"{_verdict(same)}"
            )
    return targets


def report_lookahead(
    solvers: tuple[str, ...], episodes: int, seed: int, scenario: Scenario | None = None
) -> list[str]:
    """Run the lookahead episodes round-robin on ``scenario`` (default: the course), print
    their step times; the target line."""
    print(f"\ngpi-lookahead per step, seed {seed}, {episodes} episode(s) each, in ms:")
    times: dict[str, list[FloatArray]] = {s: [] for s in solvers}
    controls: dict[str, list[FloatArray]] = {s: [] for s in solvers}
    for episode in range(episodes):
        for solver in solvers:
            step_times, used = lookahead_episode(solver, seed, scenario)
            times[solver].append(step_times)
            controls[solver].append(used)
        print(f"  episode {episode + 1}/{episodes} done", flush=True)
    pooled = {s: np.concatenate(times[s]) for s in solvers}
    print(f"  {'':>24}  median / p95 / max")
    for solver in solvers:
        label = "separable" if solver == "fast" else "per-candidate (previous)"
        print(f"  {label:>24}: {_stats_ms(pooled[solver])}")
    median_ms = 1e3 * float(np.median(pooled["fast"]))
    if "previous" in pooled:
        pairs = zip(controls["fast"], controls["previous"], strict=True)
        same = all(np.array_equal(a, b) for a, b in pairs)
        ratio = np.median(pooled["previous"]) / np.median(pooled["fast"])
        print(
            f"  separable is {ratio:.1f}x faster than the per-candidate lookahead; "
            f"same controls: {'yes' if same else 'NO'}"
        )
    return [
        f"gpi-lookahead median <= {TARGET_LOOKAHEAD_MS} ms: {median_ms:.3f} ms, "
        f"{_verdict(median_ms <= TARGET_LOOKAHEAD_MS)}"
    ]


def build_parser() -> StudyArgumentParser:
    parser = bench_parser("studies.bench_gpi", __doc__)
    parser.add_argument("--presets", nargs="+", default=["seed", "tuned"])
    parser.add_argument("--set", nargs="*", default=[], help="GPI settings key=value")
    parser.add_argument("--repeats", type=int, default=3, help="cold runs per preset and solver")
    parser.add_argument("--episodes", type=int, default=3, help="lookahead episodes per solver")
    parser.add_argument("--seed", type=int, default=10, help="seed of the lookahead episodes")
    parser.add_argument("--no-baseline", action="store_true", help="skip the previous code")
    parser.add_argument(
        "--heading-first",
        action="store_true",
        help="also the heading-first solve, against the reference solve",
    )
    parser.add_argument(
        "--workers", type=int, default=2, help="threads of the heading-first solve (default 2)"
    )
    parser.add_argument("--progress", action="store_true", help="show progress bars")
    parser.add_argument(
        "--scenario",
        default="course",
        metavar="NAME_OR_PATH",
        help="a built-in scenario name or a TOML file with a periodic reference (default "
        "%(default)s); built-in: " + ", ".join(builtin_names()),
    )
    return parser


def checked_settings(
    args: argparse.Namespace, parser: StudyArgumentParser
) -> tuple[Scenario, dict[str, Any]]:
    """The scenario (with a periodic reference) and the ``--set`` overrides, checked on
    every preset; a one-line error and exit 2 for a bad argument, before any build."""
    if args.repeats < 1 or args.episodes < 0:
        parser.error("--repeats must be >= 1 and --episodes >= 0")
    # checked whether or not the heading-first solve runs: a bad value is never ignored
    try:
        GPISolveOptions("heading-first", args.workers)
    except ValueError as exc:
        parser.error(f"--workers: {exc}")
    scen = scenario_or_exit(parser, args.scenario)
    if not scen.periodic:
        parser.error(
            f"scenario {scen.name!r}: GPI needs a periodic reference (its MDP is "
            "time-periodic), and this scenario's reference never repeats"
        )
    try:
        overrides = parse_settings(args.set)
        for preset in args.presets:  # fail early on a bad name, before any long build
            settings = gpi.resolve_settings(preset, **overrides)
            gpi.bind(scen.problem, settings)
            if args.heading_first:
                GPISolveOptions("heading-first").check(settings)
    except (TypeError, ValueError) as exc:
        parser.error(" ".join(str(exc).split()))
    return scen, overrides


def cold_builds(
    args: argparse.Namespace,
    overrides: dict[str, Any],
    solvers: tuple[str, ...],
    problem: Problem,
) -> list[dict[str, Any]]:
    """Every preset's cold build and solve, ``--repeats`` times per solver, each in a
    fresh process (progress on stdout): the rows of :func:`run_preset`."""
    context = multiprocessing.get_context("spawn")
    # Alternating fast and previous runs, so that slow spells of the machine hit both.
    runs = [(p, s) for p in args.presets for _ in range(args.repeats) for s in solvers]
    rows: list[dict[str, Any]] = []
    for i, (preset, solver) in enumerate(runs, start=1):
        print(f"[{i}/{len(runs)}] {preset}, {solver} solver ...", end=" ", flush=True)
        with ProcessPoolExecutor(1, mp_context=context) as pool:
            row = pool.submit(
                run_preset, preset, overrides, solver, args.progress, problem, args.workers
            ).result()
        print(f"{row['total_s']:.2f} s", flush=True)
        rows.append(row)
    return rows


def scenario_line(scen: Scenario) -> str:
    """The header line naming the scenario the MDP is built for."""
    return (
        f"scenario {scen.name}: reference period {scen.problem.reference_period} steps, "
        f"lookahead noise {scen.noise_for('crn')}, plant noise scale {scen.noise_scale:g}"
        + course_note(scen)
    )


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    scen, overrides = checked_settings(args, parser)
    print(scenario_line(scen), flush=True)
    solvers = SOLVERS[:1] if args.no_baseline else SOLVERS[:2]
    build_solvers = solvers + (("heading-first",) if args.heading_first else ())
    rows = cold_builds(args, overrides, build_solvers, scen.problem)
    targets = report_builds(rows, args.presets, args.repeats)
    if args.episodes:
        targets += report_lookahead(solvers, args.episodes, args.seed, scen)
    print("\nTargets:")
    print_lines(targets, indent="  ")
    return 0


if __name__ == "__main__":
    sys.exit(main())
