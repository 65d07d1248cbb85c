"""The golden closed-loop record: every registered controller on the course problem.

The record pins behaviour across refactors: for each registered controller, noise mode
(``crn`` and ``course``) and seed, the aligned and course errors and the collision,
fallback and failure counts of one full episode. It uses only the public API
(``controllers.make``, ``simulate``, ``Rollout.metrics``), so it survives any change of
the code behind it.

Regenerate (only when a change of behaviour is intended, and say so in the commit)::

    python -m tests.golden.closed_loop
"""

from __future__ import annotations

import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import pandas as pd

GOLDEN_FILE = Path(__file__).with_name("closed_loop.csv")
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
    table = run_cases(golden_cases())
    table.to_csv(GOLDEN_FILE, index=False, float_format="%.17g")
    print(f"wrote {len(table)} rows to {GOLDEN_FILE}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
