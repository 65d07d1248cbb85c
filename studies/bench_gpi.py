"""GPI benchmark: time and memory to build and solve the error-state MDP per preset.

Each preset runs in a fresh process without the cache, so the figures are a cold build
and solve, and the process's peak resident memory belongs to that preset alone::

    python -m studies.bench_gpi                      # seed, tuned and fine presets
    python -m studies.bench_gpi --presets seed --set algorithm=value_iteration
"""

from __future__ import annotations

import argparse
import multiprocessing
import resource
import sys
import time
import tracemalloc
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np

from mpc_zoo import gpi
from mpc_zoo.model import Problem
from studies.cli import parse_settings


def _peak_rss_bytes() -> int:
    # ru_maxrss is in KiB on Linux.
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024


def run_preset(preset: str, overrides: dict[str, Any], progress: bool) -> dict[str, Any]:
    """Build and solve one preset from scratch; meant to run in a fresh process."""
    problem = Problem()
    settings = gpi.resolve_settings(preset, **overrides)
    rss_before = _peak_rss_bytes()
    tracemalloc.start()
    start = time.perf_counter()
    mdp = gpi.load_or_solve(problem, settings, cache=False, progress=progress)
    total = time.perf_counter() - start
    _, traced_peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    s = mdp.settings
    sol = mdp.solution
    return {
        "preset": preset,
        "states": f"{s.n_t}x{s.n_x}x{s.n_y}x{s.n_theta}",
        "controls": f"{s.n_v}x{s.n_omega}",
        "pairs": int(np.prod(mdp.tables.shape)) * s.n_v * s.n_omega,
        "algorithm": s.algorithm,
        "build_s": mdp.build_time,
        "solve_s": mdp.solve_time,
        "total_s": total,
        "iterations": sol.iterations,
        "eval_sweeps": sol.eval_sweeps,
        "residual": sol.residuals[-1],
        "converged": sol.converged,
        "tables_MB": mdp.tables.nbytes / 2**20,
        "traced_peak_MB": traced_peak / 2**20,
        "peak_rss_MB": _peak_rss_bytes() / 2**20,
        "rss_before_MB": rss_before / 2**20,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="+", default=["seed", "tuned", "fine"])
    parser.add_argument("--set", nargs="*", default=[], help="GPI settings key=value")
    parser.add_argument("--progress", action="store_true", help="show progress bars")
    args = parser.parse_args(argv)
    overrides = parse_settings(args.set)
    for preset in args.presets:  # fail early on a bad name, before any long build
        gpi.resolve_settings(preset, **overrides)
    context = multiprocessing.get_context("spawn")
    rows = []
    for preset in args.presets:
        with ProcessPoolExecutor(1, mp_context=context) as pool:
            row = pool.submit(run_preset, preset, overrides, args.progress).result()
        rows.append(row)
        print(
            f"{row['preset']:>6}: {row['states']} states x {row['controls']} controls "
            f"({row['pairs'] / 1e6:.1f} M pairs), {row['algorithm']}: "
            f"build {row['build_s']:.2f} s, solve {row['solve_s']:.2f} s, "
            f"total {row['total_s']:.2f} s, {row['iterations']} iterations "
            f"({row['eval_sweeps']} evaluation sweeps), residual {row['residual']:.1e}, "
            f"tables {row['tables_MB']:.1f} MiB, traced peak {row['traced_peak_MB']:.0f} MiB, "
            f"peak RSS {row['peak_rss_MB']:.0f} MiB",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
