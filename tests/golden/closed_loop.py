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

A row recorded on one machine kind only (a provisional row,
``mpc_zoo/controllers/provisional.py``) has no spread between kinds to measure. It is
recorded in :data:`SINGLE_KIND_RECORD` with :data:`PERTURBED_REPLAYS` replays of each
episode whose plant state is moved by up to :data:`PERTURBATION_ULPS` last bits on every
step (:func:`run_perturbed`), which is what a different float kernel does to a loop; the
spread among those replays, times :data:`PROXY_FACTOR`, stands in for the spread between
kinds. :data:`VALIDATION_RECORD` holds the same perturbed replays of the catalog rows,
and :func:`proxy_validation` sets them against the spread measured between the kinds.

Write this machine's replay (to add a machine kind as evidence, only where the code is
known unchanged; to re-record every kind after an intended change of behaviour); record
(or re-record) provisional rows on this machine kind, closed and open loop; re-measure
the proxy on the catalog rows; print the validation table from the committed files::

    python -m tests.golden.closed_loop [LABEL]
    python -m tests.golden.closed_loop --single-kind NAME [NAME ...]
    python -m tests.golden.closed_loop --validate
    python -m tests.golden.closed_loop --report
"""

from __future__ import annotations

import argparse
import io
import math
import sys
from collections.abc import Iterable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np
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
SINGLE_KIND_RECORD = GOLDEN_DIR / "closed_loop-single-kind.csv"
"""The rows recorded on one machine kind: per episode the unperturbed replay
(``replay`` 0, the reference) and the perturbed ones (``replay`` 1 ..), with the kind."""
VALIDATION_RECORD = GOLDEN_DIR / "closed_loop-perturbation-validation.csv"
"""The catalog rows' perturbed replays on :data:`VALIDATION_SEEDS`, same columns."""
PENDING_RECORD: tuple[str, ...] = ()
"""Registered rows whose behaviour is still changing: left out of the golden records
until recorded (``--single-kind NAME``). Every other registered row must have a record."""
NOISE_MODES = ("crn", "course")
SEEDS = tuple(range(10))
BENCHMARK_ONLY_SEEDS = (0, 1)
"""Benchmark-only entries are slow (a rebuild every step, a fine GPI grid): two seeds.
The catalog's rows recorded on one kind (:data:`ONE_KIND_CATALOG_ROWS`) take them too."""
ONE_KIND_CATALOG_ROWS: tuple[str, ...] = (
    "nlp-fatrop-c",
    "rti-hpipm",
    "rti-hpipm-c",
    "sqp-hpipm",
    "rti-condensed-daqp",
    "rti-condensed-daqp-c",
    "ltv-cvxpygen",
)
"""Catalog rows built where one machine kind was at hand: pinned, like the provisional
rows, by the single-kind record (:data:`SINGLE_KIND_RECORD`, on :data:`BENCHMARK_ONLY_SEEDS`)
until every kind records them (then on :data:`SEEDS`, in the kinds' records)."""
FLOAT_COLUMNS = (
    "aligned_error_trans",
    "aligned_error_rot",
    "course_error_trans",
    "course_error_rot",
)
COUNT_COLUMNS = ("collision_steps", "n_fallback", "n_failed")
KEY = ("controller", "noise_mode", "seed")
REPLAY_KEY = (*KEY, "replay")
PEER_FAMILY = "peer"
"""Not pinned here: the peer toolkits' closed loops follow their own versions (rockit,
do-mpc, acados), not this project's code; tests/test_peers.py checks that they solve the
shared problem."""

PERTURBED_REPLAYS = 2
"""Perturbed replays per episode, besides the unperturbed one: three replays are three
pairs, as many as the three machine kinds give."""
PERTURBATION_ULPS = 4
"""Each state component moves by a whole number of last bits drawn from
``-PERTURBATION_ULPS .. PERTURBATION_ULPS`` on every step: the size of the difference
of two float64 kernels (SVML's sine and cosine are within 4 ulps, a BLAS reduction in
another order a few ulps)."""
PERTURBATION_SEED = 20240611
VALIDATION_SEEDS = (0, 1, 2, 3)
"""Seeds of the proxy's validation on the catalog rows (the benchmark-only rows keep
their two)."""
PROXY_FACTOR = 10.0
"""The perturbation spread times this is the estimate of the spread between machine
kinds. On the catalog rows (:func:`proxy_validation`) the largest ratio of the machine
spread to the perturbation spread is 7 (``sqp-clarabel``), but for the rows of
:data:`PROXY_EXCEPTIONS`."""
PROXY_EXCEPTIONS: dict[str, str] = {
    "rti-osqp": "its machine spread is two episodes outside the validation's seeds (crn 5 "
    "and 7: 7.3e-3 and 3.5e-3, where an ADMM stopping iteration moves); on the "
    "validation's seeds the two spreads agree (ratio 1.03)",
    "rti-scs": "SCS does not replay the Intel record to the bit on this Intel machine "
    "(its unperturbed replay is off by 9.5e-5, the size of the machine spread)",
}
"""Catalog rows whose machine spread the estimate does not cover, and why."""
COUNT_FLOOR_SPREAD = 1e-4
"""Where the estimated episode spread is at least this (a loop that takes another
course), the fallback and failure counts are estimated to move by at least one: the
kinds' records show one fallback step moved for ``ltv-osqp``, which the replays of the
validation's seeds do not."""
SOLVER_COUNT_COLUMNS = ("n_fallback", "n_failed")


def golden_cases() -> list[tuple[str, str, int]]:
    """Every (controller, noise mode, seed) the golden records pin: each registered,
    installed row but the peers' and :data:`PENDING_RECORD`. A provisional row counts
    where it is registered (the tests register every one; a plain process none)."""
    import mpc_zoo.controllers as controllers

    cases = []
    for name in controllers.available(include_benchmark=True):
        spec = controllers.spec(name)
        if spec.family == PEER_FAMILY or name in PENDING_RECORD:
            continue
        cases += cases_of(name)
    return cases


def cases_of(name: str, seeds: Iterable[int] | None = None) -> list[tuple[str, str, int]]:
    """The golden cases of one row (its seeds by default)."""
    import mpc_zoo.controllers as controllers

    if seeds is None:
        few = controllers.spec(name).benchmark_only or name in ONE_KIND_CATALOG_ROWS
        seeds = BENCHMARK_ONLY_SEEDS if few else SEEDS
    return [(name, mode, seed) for mode in NOISE_MODES for seed in seeds]


def ensure_registered(name: str) -> None:
    # A worker started without the parent's registrations (spawn) registers the
    # provisional row it is asked to run.
    import mpc_zoo.controllers as controllers
    from mpc_zoo.controllers.provisional import PROVISIONAL, register_provisional

    if name in PROVISIONAL and name not in controllers.registered(include_benchmark=True):
        register_provisional([name])


def _row(name: str, mode: str, seed: int, metrics: dict[str, float]) -> dict[str, object]:
    return {
        "controller": name,
        "noise_mode": mode,
        "seed": seed,
        **{c: float(metrics[c]) for c in FLOAT_COLUMNS},
        **{c: int(metrics[c]) for c in COUNT_COLUMNS},
    }


def run_case(case: tuple[str, str, int]) -> dict[str, object]:
    import mpc_zoo.controllers as controllers
    from mpc_zoo import simulate

    name, mode, seed = case
    ensure_registered(name)
    rollout = simulate(controllers.make(name), seed=seed, noise=mode)
    return _row(name, mode, seed, rollout.metrics())


def run_cases(cases: list[tuple[str, str, int]], jobs: int = 2) -> pd.DataFrame:
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        rows = list(pool.map(run_case, cases))  # one case a task: a row has as few as four
    return pd.DataFrame(rows, columns=[*KEY, *FLOAT_COLUMNS, *COUNT_COLUMNS])


class _MovedState:
    """A controller seen through a plant whose state moves by a few last bits each step.

    ``simulate`` hands each step its row of the episode's state array and steps the plant
    from that row, so moving the row in place moves both what the controller measures
    and where the plant goes from: the effect of a float kernel that rounds the plant's
    step differently, on every step, carried along the loop as another CPU carries it.
    """

    def __init__(self, controller: Any, rng: np.random.Generator) -> None:
        self.controller = controller
        self.rng = rng
        self.moved: list[np.ndarray] = []

    def __getattr__(self, attribute: str) -> Any:
        # problem, setup, name, registry_name: the controller's own
        return getattr(self.controller, attribute)

    def reset(self, **kwargs: Any) -> Any:
        return self.controller.reset(**kwargs)

    def step(self, t: int, x: np.ndarray) -> Any:
        ulps = self.rng.integers(-PERTURBATION_ULPS, PERTURBATION_ULPS + 1, size=x.shape)
        x += ulps * np.spacing(x)
        self.moved.append(x.copy())
        return self.controller.step(t, x)


def run_perturbed(case: tuple[str, str, int, int]) -> dict[str, object]:
    """One replay of an episode: ``replay`` 0 is :func:`run_case`, replay k > 0 moves
    the state by last bits on every step, from a stream of its own."""
    import mpc_zoo.controllers as controllers
    from mpc_zoo import simulate

    name, mode, seed, replay = case
    if replay == 0:
        return {**run_case((name, mode, seed)), "replay": 0}
    ensure_registered(name)
    rng = np.random.default_rng([PERTURBATION_SEED, seed, NOISE_MODES.index(mode), replay])
    moved = _MovedState(controllers.make(name), rng)
    rollout = simulate(cast(Any, moved), seed=seed, noise=mode)
    if not np.array_equal(rollout.states[:-1], np.asarray(moved.moved)):
        raise RuntimeError(
            "simulate no longer steps the plant from the state row it hands the "
            "controller: the perturbation would not reach the plant"
        )
    return {**_row(name, mode, seed, rollout.metrics()), "replay": replay}


def run_replays(
    names: Iterable[str],
    seeds: Iterable[int] | None = None,
    replays: int = PERTURBED_REPLAYS,
    jobs: int = 2,
) -> pd.DataFrame:
    """The unperturbed and ``replays`` perturbed replays of every case of ``names``."""
    seed_list = None if seeds is None else list(seeds)
    cases = [
        (*case, replay)
        for name in names
        for case in cases_of(name, seed_list)
        for replay in range(replays + 1)
    ]
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        rows = list(pool.map(run_perturbed, cases, chunksize=2))
    return pd.DataFrame(rows, columns=[*REPLAY_KEY, *FLOAT_COLUMNS, *COUNT_COLUMNS])


def load_records() -> dict[str, pd.DataFrame]:
    """Every machine kind's record, indexed by :data:`KEY`."""
    return {
        label: pd.read_csv(path).set_index(list(KEY)).sort_index()
        for label, path in RECORDS.items()
    }


def load_replays(path: Path = SINGLE_KIND_RECORD) -> pd.DataFrame:
    """A file of replays (:data:`SINGLE_KIND_RECORD`, :data:`VALIDATION_RECORD`),
    indexed by :data:`REPLAY_KEY`; empty when the file does not exist."""
    if not path.exists():
        empty = pd.DataFrame(columns=["machine", *REPLAY_KEY, *FLOAT_COLUMNS, *COUNT_COLUMNS])
        return empty.set_index(list(REPLAY_KEY))
    return pd.read_csv(path).set_index(list(REPLAY_KEY)).sort_index()


def replay_tables(replays: pd.DataFrame) -> dict[str, list[pd.DataFrame]]:
    """Per controller, its replays as tables indexed by (noise mode, seed)."""
    tables: dict[str, list[pd.DataFrame]] = {}
    for name in sorted(set(replays.index.get_level_values("controller"))):
        rows = replays.loc[name]
        tables[name] = [
            rows.xs(k, level="replay") for k in sorted(set(rows.index.get_level_values("replay")))
        ]
    return tables


def reference_record(records: dict[str, pd.DataFrame], single_kind: pd.DataFrame) -> pd.DataFrame:
    """The reference record, with the single-kind rows' unperturbed replays added for
    the rows it does not hold."""
    reference = records[REFERENCE_RECORD]
    if single_kind.empty:
        return reference
    own = single_kind.xs(0, level="replay").drop(columns="machine")
    known = set(reference.index.get_level_values("controller"))
    own = own[~own.index.get_level_values("controller").isin(known)]
    return pd.concat([reference, own[reference.columns]]).sort_index()


SPREAD_FACTOR = 3.0
"""A replay may differ from the reference record by this many times the largest
difference measured between two machine kinds: three kinds are three pairs, a small
sample of what another CPU can do."""
EPISODE_RTOL_FLOOR = 1e-6
MEAN_RTOL_FLOOR = 1e-7


@dataclass(frozen=True)
class Spread:
    """The largest difference between any two of a controller's replays."""

    episode: float
    """Relative, per episode and error column."""
    mean: float
    """Relative, on the controller's mean of each error column over its episodes."""
    count: dict[str, int]
    """Per episode and count column, in counts."""
    total: dict[str, int]
    """On the controller's total of each count column."""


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


def pairwise_spread(tables: list[pd.DataFrame]) -> Spread:
    """The largest difference between any two of ``tables`` (one controller's replays of
    the same episodes): relative for the errors, in counts for the counts."""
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
    return Spread(episode, mean, count, total)


def tolerance_from(spread: Spread, factor: float) -> Tolerance:
    """``factor`` times ``spread``, never below the floors."""
    return Tolerance(
        episode_rtol=max(EPISODE_RTOL_FLOOR, factor * spread.episode),
        mean_rtol=max(MEAN_RTOL_FLOOR, factor * spread.mean),
        episode_count={c: math.ceil(factor * n) for c, n in spread.count.items()},
        total_count={c: math.ceil(factor * n) for c, n in spread.total.items()},
    )


def machine_spreads(records: dict[str, pd.DataFrame]) -> dict[str, Spread]:
    """Per controller in every machine kind's record, the spread between the kinds."""
    labels = list(records)
    names = set.intersection(
        *(set(records[label].index.get_level_values("controller")) for label in labels)
    )
    return {
        name: pairwise_spread([records[label].loc[name] for label in labels])
        for name in sorted(names)
    }


def machine_spread(records: dict[str, pd.DataFrame]) -> dict[str, Tolerance]:
    """Per controller, :data:`SPREAD_FACTOR` times the largest difference between any two
    machine kinds' records (relative for the errors, in counts for the counts), never
    below the floors."""
    return {
        name: tolerance_from(spread, SPREAD_FACTOR)
        for name, spread in machine_spreads(records).items()
    }


def perturbation_spreads(replays: pd.DataFrame) -> dict[str, Spread]:
    """Per controller, the spread among its unperturbed and perturbed replays."""
    return {name: pairwise_spread(tables) for name, tables in replay_tables(replays).items()}


def estimated_machine_spread(perturbed: Spread) -> Spread:
    """The spread between machine kinds estimated from a perturbation spread:
    :data:`PROXY_FACTOR` times it, the solver counts at least one where the loop takes
    another course (:data:`COUNT_FLOOR_SPREAD`)."""
    episode = PROXY_FACTOR * perturbed.episode
    floor = 1 if episode >= COUNT_FLOOR_SPREAD else 0

    def counts(measured: dict[str, int]) -> dict[str, int]:
        return {
            c: max(math.ceil(PROXY_FACTOR * n), floor if c in SOLVER_COUNT_COLUMNS else 0)
            for c, n in measured.items()
        }

    return Spread(
        episode, PROXY_FACTOR * perturbed.mean, counts(perturbed.count), counts(perturbed.total)
    )


def tolerances(records: dict[str, pd.DataFrame], single_kind: pd.DataFrame) -> dict[str, Tolerance]:
    """Per controller, the tolerance of a replay: from the spread between machine kinds
    where every kind has the row, else :data:`SPREAD_FACTOR` times the estimate of that
    spread from the row's perturbation spread (:func:`estimated_machine_spread`)."""
    found = machine_spread(records)
    for name, spread in perturbation_spreads(single_kind).items():
        if name not in found:
            found[name] = tolerance_from(estimated_machine_spread(spread), SPREAD_FACTOR)
    return found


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
            lines.append(
                f"{name}: no tolerance (neither in every machine kind's record nor in the "
                "single-kind record)"
            )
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


def _covers(estimate: Spread, measured: Spread) -> bool:
    return (
        estimate.episode >= measured.episode
        and estimate.mean >= measured.mean
        and all(estimate.count[c] >= n for c, n in measured.count.items())
        and all(estimate.total[c] >= n for c, n in measured.total.items())
    )


def proxy_validation(records: dict[str, pd.DataFrame], replays: pd.DataFrame) -> pd.DataFrame:
    """Per catalog row of ``replays``: the spread between machine kinds (over the whole
    records and over the replayed episodes only), the perturbation spread, their ratios,
    and whether the estimate (:func:`estimated_machine_spread`) covers the spread between
    kinds, over the whole records (``covered``) and over the same episodes
    (``covered_same_episodes``)."""
    subset = {
        label: record.loc[record.index.isin(replays.xs(0, level="replay").index)]
        for label, record in records.items()
    }
    machine, machine_subset = machine_spreads(records), machine_spreads(subset)
    rows = []
    for name, perturbed in perturbation_spreads(replays).items():
        full, part = machine[name], machine_subset[name]
        estimate = estimated_machine_spread(perturbed)
        rows.append(
            {
                "controller": name,
                "machine_episode": full.episode,
                "machine_episode_same": part.episode,
                "perturbation_episode": perturbed.episode,
                "episode_ratio": _ratio(full.episode, perturbed.episode),
                "episode_ratio_same": _ratio(part.episode, perturbed.episode),
                "machine_mean": full.mean,
                "perturbation_mean": perturbed.mean,
                "mean_ratio": _ratio(full.mean, perturbed.mean),
                "machine_count": max(full.count.values()),
                "machine_total": max(full.total.values()),
                "perturbation_count": max(perturbed.count.values()),
                "perturbation_total": max(perturbed.total.values()),
                "covered": _covers(estimate, full),
                "covered_same_episodes": _covers(estimate, part),
            }
        )
    return pd.DataFrame(rows).set_index("controller")


def _ratio(machine: float, perturbed: float) -> float:
    """Machine spread over perturbation spread: what factor the proxy needs."""
    if machine == 0.0:
        return 0.0
    return machine / perturbed if perturbed > 0.0 else math.inf


def replace_rows(path: Path, table: pd.DataFrame) -> None:
    """Write ``table``'s rows into the CSV at ``path`` in place of that file's rows of the
    same controllers, leaving every other line as it is, byte for byte."""
    text = io.StringIO()
    table.to_csv(text, index=False, float_format="%.17g")
    header, *new = text.getvalue().splitlines(keepends=True)
    if path.exists():
        old_header, *old = path.read_text().splitlines(keepends=True)
        if old_header != header:
            raise ValueError(f"{path}: columns differ from the record's ({old_header.strip()})")
    else:
        old = []
    column = list(table.columns).index("controller")
    fresh: dict[str, list[str]] = {}
    for line in new:
        fresh.setdefault(line.split(",", column + 1)[column], []).append(line)
    lines = [header]
    for line in old:
        name = line.split(",", column + 1)[column]
        if name not in fresh:
            lines.append(line)
        elif fresh[name]:  # a re-recorded row keeps its place in the file
            lines += fresh[name]
            fresh[name] = []
    lines += [line for rows in fresh.values() for line in rows]
    path.write_text("".join(lines))


def record_single_kind(names: list[str], replays: int, jobs: int) -> None:
    """Record ``names`` (provisional rows, or :data:`ONE_KIND_CATALOG_ROWS`) on this
    machine kind: their closed-loop replays into :data:`SINGLE_KIND_RECORD` and their
    open-loop cases."""
    from mpc_zoo.controllers.provisional import PROVISIONAL, register_provisional
    from tests.golden.open_loop import record_rows

    known = {*PROVISIONAL, *ONE_KIND_CATALOG_ROWS}
    unknown = [n for n in names if n not in known]
    if unknown:
        raise ValueError(
            f"--single-kind takes provisional rows and the catalog rows recorded on one "
            f"kind; unknown: {unknown}, known: {', '.join(sorted(known))}"
        )
    register_provisional([n for n in names if n in PROVISIONAL])
    table = run_replays(names, replays=replays, jobs=jobs)
    table.insert(0, "machine", numerics_platform())
    replace_rows(SINGLE_KIND_RECORD, table)
    print(f"wrote {len(table)} replays of {', '.join(names)} to {SINGLE_KIND_RECORD}")
    for name, spread in perturbation_spreads(table.set_index(list(REPLAY_KEY))).items():
        print(
            f"  {name}: perturbation spread {spread.episode:.3g} per episode, "
            f"{spread.mean:.3g} on the mean, counts {spread.count}"
        )
    record_rows(names)


def print_validation(table: pd.DataFrame) -> None:
    print(
        f"{'controller':<18} {'machine':>8} {'(same)':>8} {'perturb':>8} {'ratio':>7} "
        f"{'(same)':>6} {'machine':>8} {'perturb':>8} {'ratio':>6} {'counts':>9} covered"
    )
    print(f"{'':<18} {'episode relative':^48} {'mean relative':^24} {'m/p':^9} (same)")
    for name, row in table.iterrows():
        counts = (
            f"{row.machine_count}+{row.machine_total}/"
            f"{row.perturbation_count}+{row.perturbation_total}"
        )
        print(
            f"{name:<18} {row.machine_episode:8.2g} {row.machine_episode_same:8.2g} "
            f"{row.perturbation_episode:8.2g} {row.episode_ratio:7.3g} "
            f"{row.episode_ratio_same:6.3g} {row.machine_mean:8.2g} "
            f"{row.perturbation_mean:8.2g} {row.mean_ratio:6.3g} {counts:>9} "
            f"{bool(row.covered)!s:<5} ({bool(row.covered_same_episodes)})"
        )
    kept = table.drop(index=[n for n in PROXY_EXCEPTIONS if n in table.index])
    print(
        f"largest ratio: episode {table['episode_ratio'].max():.3g} "
        f"({table['episode_ratio'].idxmax()}), mean {table['mean_ratio'].max():.3g}; "
        f"without {', '.join(PROXY_EXCEPTIONS)}: episode {kept['episode_ratio'].max():.3g} "
        f"({kept['episode_ratio'].idxmax()}), mean {kept['mean_ratio'].max():.3g}"
    )
    print(
        f"PROXY_FACTOR = {PROXY_FACTOR:g}: rows not covered over the whole records: "
        f"{list(table.index[~table['covered'].astype(bool)])}; over the same episodes: "
        f"{list(table.index[~table['covered_same_episodes'].astype(bool)])}"
    )


def validate(replays: int, jobs: int) -> None:
    """Re-measure the catalog rows' perturbation spread into :data:`VALIDATION_RECORD`."""
    import mpc_zoo.controllers as controllers
    from mpc_zoo.controllers.provisional import PROVISIONAL

    records = load_records()
    names = [
        n
        for n in sorted(set(records[REFERENCE_RECORD].index.get_level_values("controller")))
        if n not in PROVISIONAL and n in controllers.available(include_benchmark=True)
    ]
    seeds = {
        n: BENCHMARK_ONLY_SEEDS if controllers.spec(n).benchmark_only else VALIDATION_SEEDS
        for n in names
    }
    cases = [
        (*case, replay)
        for name in names
        for case in cases_of(name, seeds[name])
        for replay in range(replays + 1)
    ]
    rows = []
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        for i, row in enumerate(pool.map(run_perturbed, cases, chunksize=2), 1):
            rows.append(row)
            if i % 40 == 0 or i == len(cases):
                print(f"  {i}/{len(cases)} replays ({row['controller']})", flush=True)
    table = pd.DataFrame(rows, columns=[*REPLAY_KEY, *FLOAT_COLUMNS, *COUNT_COLUMNS])
    table.insert(0, "machine", numerics_platform())
    table.to_csv(VALIDATION_RECORD, index=False, float_format="%.17g")
    print(f"wrote {len(table)} replays to {VALIDATION_RECORD}")
    unperturbed = table[table["replay"] == 0].set_index(list(KEY))
    reference = records[REFERENCE_RECORD].loc[unperturbed.index]
    same = (unperturbed[reference.columns] == reference).all(axis=None)
    print(f"unperturbed replays equal the {REFERENCE_RECORD} record to the bit: {bool(same)}")


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="python -m tests.golden.closed_loop")
    parser.add_argument("label", nargs="?", help="this machine kind's label (a record)")
    parser.add_argument(
        "--single-kind",
        nargs="+",
        metavar="NAME",
        help="record these provisional rows on this machine kind",
    )
    parser.add_argument(
        "--validate",
        action="store_true",
        help="re-measure the proxy's validation on the catalog rows",
    )
    parser.add_argument(
        "--report", action="store_true", help="print the validation table from the committed files"
    )
    parser.add_argument("--replays", type=int, default=PERTURBED_REPLAYS)
    parser.add_argument("--jobs", type=int, default=2)
    args = parser.parse_args(argv)
    if args.replays < 1:
        parser.error(f"--replays must be >= 1, got {args.replays}")
    if args.single_kind:
        record_single_kind(args.single_kind, args.replays, args.jobs)
        return 0
    if args.validate or args.report:
        if args.validate:
            validate(args.replays, args.jobs)
        print_validation(proxy_validation(load_records(), load_replays(VALIDATION_RECORD)))
        return 0
    label = args.label or numerics_platform()
    target = RECORDS.get(label, GOLDEN_DIR / f"closed_loop-{label}.csv")
    table = run_cases(golden_cases())
    table.to_csv(target, index=False, float_format="%.17g")
    print(f"wrote {len(table)} rows to {target} (numerics platform {numerics_platform()})")
    print("a new machine kind joins RECORDS; after an intended change, re-record every kind")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
