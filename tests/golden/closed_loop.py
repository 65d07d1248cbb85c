"""The golden closed-loop records: every registered controller on the course problem.

For each registered controller, noise mode (``crn`` and ``course``) and seed, a record
holds the aligned and course errors and the collision, fallback and failure counts of
one full episode. It uses only the public API (``controllers.make``, ``simulate``,
``Rollout.metrics``), so it survives any change of the code behind it.

The last bits of floating-point results depend on the CPU: numpy picks its float64
kernels (SVML on AVX-512) and OpenBLAS its kernels by the instruction set, and the closed
loops of the iterative solvers carry a difference of one last bit along 240 steps, up to
a few per cent of an episode's error (a different active set or ADMM stopping iteration
on one step changes the rest of the episode). So the records are evidence of that
spread as much as of the behaviour: :data:`RECORDS` holds the same unchanged code's
replay on each machine kind measured, and :func:`machine_spread` derives from them, per
controller, how far a replay may fall from the reference record (``tests/test_golden.py``
states the rule). The formulation itself is pinned tightly by the open-loop record
(``tests/golden/open_loop.py``), which does not carry differences along a loop.

Write this machine's replay (to add a machine kind as evidence, only where the code is
known unchanged; to re-record every kind after an intended change of behaviour)::

    python -m tests.golden.closed_loop [LABEL]
"""

from __future__ import annotations

import math
import sys
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from studies.report.provenance import numerics_platform

GOLDEN_DIR = Path(__file__).parent
RECORDS: dict[str, Path] = {
    "intel-xeon-avx512": GOLDEN_DIR / "closed_loop-intel-xeon-avx512.csv",
    "amd-epyc-avx2": GOLDEN_DIR / "closed_loop-amd-epyc-avx2.csv",
    "amd-epyc-avx512": GOLDEN_DIR / "closed_loop-amd-epyc-avx512.csv",
}
"""Unchanged code's replay on each machine kind: a 2-core Intel Xeon with AVX-512 (the
reference), a 2-core AMD EPYC with AVX2 and one with AVX-512."""
REFERENCE_RECORD = "intel-xeon-avx512"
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
    from mpc_zoo.controllers.provisional import PROVISIONAL

    cases = []
    for name in controllers.available(include_benchmark=True):
        spec = controllers.spec(name)
        # A provisional row has no record on the other machine kinds yet (open_loop.py).
        if spec.family == PEER_FAMILY or name in PROVISIONAL:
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


def main(argv: list[str]) -> int:
    label = argv[0] if argv else numerics_platform()
    target = RECORDS.get(label, GOLDEN_DIR / f"closed_loop-{label}.csv")
    table = run_cases(golden_cases())
    table.to_csv(target, index=False, float_format="%.17g")
    print(f"wrote {len(table)} rows to {target} (numerics platform {numerics_platform()})")
    print("a new machine kind joins RECORDS; after an intended change, re-record every kind")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))


def load_records() -> dict[str, pd.DataFrame]:
    """Every machine kind's record, indexed by :data:`KEY`."""
    return {
        label: pd.read_csv(path).set_index(list(KEY)).sort_index()
        for label, path in RECORDS.items()
    }


SPREAD_FACTOR = 3.0
"""A replay may differ from the reference record by this many times the largest
difference measured between two machine kinds: three kinds are three pairs, a small
sample of what another CPU can do."""
EPISODE_RTOL_FLOOR = 1e-6
MEAN_RTOL_FLOOR = 1e-7


@dataclass(frozen=True)
class Tolerance:
    """How far one controller's replay may fall from the reference record."""

    episode_rtol: float
    """Relative, per episode and error column."""
    mean_rtol: float
    """Relative, on the controller's mean of each error column over its episodes."""
    episode_count: dict[str, int]
    """Per episode and count column, in counts."""
    total_count: dict[str, int]
    """On the controller's total of each count column."""


def machine_spread(records: dict[str, pd.DataFrame]) -> dict[str, Tolerance]:
    """Per controller, :data:`SPREAD_FACTOR` times the largest difference between any two
    machine kinds' records (relative for the errors, in counts for the counts), never
    below the floors."""
    labels = list(records)
    controllers = sorted(set(records[labels[0]].index.get_level_values("controller")))
    spread: dict[str, Tolerance] = {}
    for name in controllers:
        tables = [records[label].loc[name] for label in labels]
        episode = mean = 0.0
        count = dict.fromkeys(COUNT_COLUMNS, 0)
        total = dict.fromkeys(COUNT_COLUMNS, 0)
        for i, a in enumerate(tables):
            for b in tables[i + 1 :]:
                for column in FLOAT_COLUMNS:
                    episode = max(episode, float(((a[column] - b[column]) / b[column]).abs().max()))
                    mean = max(mean, abs(a[column].mean() / b[column].mean() - 1.0))
                for column in COUNT_COLUMNS:
                    count[column] = max(count[column], int((a[column] - b[column]).abs().max()))
                    total[column] = max(total[column], abs(int(a[column].sum() - b[column].sum())))
        spread[name] = Tolerance(
            episode_rtol=max(EPISODE_RTOL_FLOOR, SPREAD_FACTOR * episode),
            mean_rtol=max(MEAN_RTOL_FLOOR, SPREAD_FACTOR * mean),
            episode_count={c: math.ceil(SPREAD_FACTOR * n) for c, n in count.items()},
            total_count={c: math.ceil(SPREAD_FACTOR * n) for c, n in total.items()},
        )
    return spread


def closed_loop_differences(
    reference: pd.DataFrame, replayed: pd.DataFrame, tolerances: dict[str, Tolerance]
) -> list[str]:
    """Every value of ``replayed`` outside its controller's tolerance around
    ``reference``, one line each naming the controller, the episode and the value."""
    missing = replayed.index.difference(reference.index)
    if len(missing):
        return [f"{len(missing)} replayed episodes have no row in the record: {list(missing)[:5]}"]
    lines: list[str] = []
    for name in sorted(set(replayed.index.get_level_values("controller"))):
        if name not in tolerances:
            lines.append(f"{name}: no tolerance (not in every machine kind's record)")
            continue
        tol = tolerances[name]
        now = replayed.loc[name]
        then = reference.loc[name].loc[now.index]
        for column in FLOAT_COLUMNS:
            moved = (now[column] / then[column] - 1.0).abs()
            for key in now.index[~(moved <= tol.episode_rtol)]:
                lines.append(
                    f"{name} {key} {column}: {now.at[key, column]!r} != recorded "
                    f"{then.at[key, column]!r} (relative {moved[key]:.3g}, "
                    f"tolerance {tol.episode_rtol:.3g})"
                )
            mean_moved = abs(now[column].mean() / then[column].mean() - 1.0)
            if not mean_moved <= tol.mean_rtol:
                lines.append(
                    f"{name} mean {column}: {now[column].mean()!r} != recorded "
                    f"{then[column].mean()!r} (relative {mean_moved:.3g}, "
                    f"tolerance {tol.mean_rtol:.3g})"
                )
        for column in COUNT_COLUMNS:
            moved_count = (now[column] - then[column]).abs()
            for key in now.index[moved_count > tol.episode_count[column]]:
                lines.append(
                    f"{name} {key} {column}: {now.at[key, column]} != recorded "
                    f"{then.at[key, column]} (tolerance {tol.episode_count[column]})"
                )
            moved_total = abs(int(now[column].sum() - then[column].sum()))
            if moved_total > tol.total_count[column]:
                lines.append(
                    f"{name} total {column}: {now[column].sum()} != recorded "
                    f"{then[column].sum()} (tolerance {tol.total_count[column]})"
                )
    return lines
