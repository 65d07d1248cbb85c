"""The golden closed-loop record: every registered controller on the course problem.

The record pins behaviour across refactors: for each registered controller, noise mode
(``crn`` and ``course``) and seed, the aligned and course errors and the collision,
fallback and failure counts of one full episode. It uses only the public API
(``controllers.make``, ``simulate``, ``Rollout.metrics``), so it survives any change of
the code behind it.

The last bits of floating-point results depend on the CPU: numpy picks its float64
transcendental kernels (SVML on AVX-512) and OpenBLAS its kernels by the instruction
set, and the closed loops of the iterative solvers (OSQP's ADMM, SCS) carry such a
difference of 1e-16 to 1e-4 relative (``ltv-osqp`` to 1.4 %). So there is one record per
numerics platform (:func:`studies.report.provenance.numerics_platform`):
``closed_loop.csv``, the first one, written on the 2-core Intel Xeon machines of the
first sessions (AVX-512), and ``closed_loop-<platform>.csv`` for each platform added
since. A replay must equal one of them entirely.

Regenerate (only when a change of behaviour is intended, and say so in the commit)::

    python -m tests.golden.closed_loop

It writes the record of the platform at hand; an intended change of behaviour makes
the other platforms' records stale, so delete them in the same commit.
"""

from __future__ import annotations

import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import pandas as pd

from studies.report.provenance import numerics_platform

GOLDEN_FILE = Path(__file__).with_name("closed_loop.csv")
"""The first record (an AVX-512 Intel Xeon); :func:`golden_files` lists every record."""
NOISE_MODES = ("crn", "course")
SEEDS = tuple(range(10))
BENCHMARK_ONLY_SEEDS = (0, 1)
"""Benchmark-only entries are slow (a rebuild every step, a fine GPI grid): two seeds."""
FLOAT_COLUMNS = (
    "aligned_error_trans",
    "aligned_error_rot",
    "course_error_trans",
    "course_error_rot",
)
COUNT_COLUMNS = ("collision_steps", "n_fallback", "n_failed")
KEY = ("controller", "noise_mode", "seed")
PEER_FAMILY = "peer"
"""Not pinned here: the peer toolkits' closed loops follow their own versions (rockit,
do-mpc, acados), not this project's code; tests/test_peers.py checks that they solve the
shared problem."""


def platform_file(label: str) -> Path:
    return GOLDEN_FILE.with_name(f"closed_loop-{label}.csv")


def golden_files() -> list[Path]:
    """Every numerics platform's record, the first one first."""
    return [GOLDEN_FILE, *sorted(GOLDEN_FILE.parent.glob("closed_loop-*.csv"))]


def golden_cases() -> list[tuple[str, str, int]]:
    import mpc_zoo.controllers as controllers

    cases = []
    for name in controllers.available(include_benchmark=True):
        spec = controllers.spec(name)
        if spec.family == PEER_FAMILY:
            continue
        seeds = BENCHMARK_ONLY_SEEDS if spec.benchmark_only else SEEDS
        cases += [(name, mode, seed) for mode in NOISE_MODES for seed in seeds]
    return cases


def run_case(case: tuple[str, str, int]) -> dict[str, object]:
    import mpc_zoo.controllers as controllers
    from mpc_zoo import simulate

    name, mode, seed = case
    rollout = simulate(controllers.make(name), seed=seed, noise=mode)
    metrics = rollout.metrics()
    return {
        "controller": name,
        "noise_mode": mode,
        "seed": seed,
        **{c: float(metrics[c]) for c in FLOAT_COLUMNS},
        **{c: int(metrics[c]) for c in COUNT_COLUMNS},
    }


def run_cases(cases: list[tuple[str, str, int]], jobs: int = 2) -> pd.DataFrame:
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        rows = list(pool.map(run_case, cases, chunksize=4))
    return pd.DataFrame(rows, columns=[*KEY, *FLOAT_COLUMNS, *COUNT_COLUMNS])


def main() -> int:
    label = numerics_platform()
    target = platform_file(label)
    table = run_cases(golden_cases())
    table.to_csv(target, index=False, float_format="%.17g")
    print(f"wrote {len(table)} rows to {target} (numerics platform {label})")
    stale = [f.name for f in golden_files() if f != target]
    if stale:
        print(f"if this change of behaviour is intended, delete the other records: {stale}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
