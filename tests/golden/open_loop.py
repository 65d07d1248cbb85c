"""The golden open-loop record: every registered controller's first plan from fixed states.

A closed loop carries a last-bit difference of the CPU's arithmetic along 240 steps and
can amplify it to a visible change (a different active set or ADMM stopping iteration on
one step changes the rest of the episode), so it cannot pin an iterative solver's
formulation tightly. One solve from a fixed state can: each controller, reset (no warm
start, no kept plan), is asked for one step from each of :data:`STATES`, chosen around
the obstacles, off the reference, against the map's edge and late in the period, and the
record keeps its first control and its planned controls.

At record time each case is also solved from :data:`PROBE_COUNT` states moved by
:data:`PROBE_SCALE` (relative) in random directions. That is a far larger disturbance
than a last bit, so the largest change it causes (``probe_spread``) bounds what another
CPU can do to this solve; the check's tolerance for the case is ``PROBE_FACTOR`` times
it, never below :data:`ABS_FLOOR`. A case whose probe moves the solution by more than
:data:`DEGENERATE_SPREAD` is a degenerate solve (an active set that flips within a
hair of the state, a tie of grid controls): it is recorded with ``degenerate=True`` and
the probes' envelope, and a replay must fall inside that envelope (widened by the
floor), not within a tolerance wide enough to hide any change.

The record is machine-independent, so a provisional row (recorded on one machine kind,
``tests/golden/closed_loop.py``) joins it as any other row does. Regenerate every row
(only when a change of behaviour is intended, and say so in the commit), or record the
rows of some controllers only, every other line left as it is::

    python -m tests.golden.open_loop
    python -m tests.golden.open_loop --rows NAME [NAME ...]
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from functools import partial
from pathlib import Path

import numpy as np
import pandas as pd

from tests.golden.closed_loop import PENDING_RECORD, ensure_registered, replace_rows

OPEN_LOOP_FILE = Path(__file__).with_name("open_loop.csv")
PEER_FAMILY = "peer"
PLAN_STEPS = 5
"""Planned controls recorded per case (u_0 .. u_4): enough to see a change of the
problem beyond the first stage without recording a whole horizon."""
PROBE_COUNT = 3
PROBE_SCALE = 1e-11
"""Relative size of the probes' state moves: about 1e5 times a float64 last bit."""
PROBE_FACTOR = 100.0
ABS_FLOOR = 1e-7
"""The smallest tolerance (on controls of order 1): below any change of the problem
worth catching, above the round-off of a converged solve."""
DEGENERATE_SPREAD = 1e-4
"""A probe that moves a control by more than this is a discontinuity, not round-off."""
RNG_SEED = 2024

STATES: tuple[tuple[str, int, tuple[float, float, float]], ...] = (
    # (label, t, state); the course map is [-3, 3]^2, obstacle a is at (-2, -2) and
    # obstacle b at (1, 2), both of radius 0.5; the reference's period is 100 steps.
    ("course-start", 0, (1.5, 0.0, math.pi / 2.0)),
    ("off-reference", 30, (-0.2, -0.8, 2.5)),
    ("heading-reversed", 88, (1.46, -1.54, 1.91)),
    ("reference-through-obstacle-a", 55, (-1.55, -1.5, -1.7)),
    ("inside-margin-of-obstacle-a", 60, (-1.45, -1.85, -1.7)),
    ("beside-obstacle-b", 11, (1.0, 1.38, 0.1)),
    ("turning-past-obstacle-b", 8, (1.25, 1.35, 2.4)),
    ("map-edge-facing-out", 199, (2.9, -0.4, 0.05)),
    ("map-corner", 140, (-2.85, 2.8, 2.0)),
    ("end-of-period", 99, (1.9, 0.1, 1.8)),
)
"""The fixed states: (label, step t, state x)."""

U_COLUMNS = tuple(f"u{i}_{c}" for i in range(PLAN_STEPS) for c in ("v", "w"))
KEY = ("controller", "case")
COLUMNS = (
    *KEY,
    "t",
    "status",
    "iterations",
    "degenerate",
    "probe_spread",
    *U_COLUMNS,
    *(f"{c}_lo" for c in U_COLUMNS),
    *(f"{c}_hi" for c in U_COLUMNS),
)

Mutation = Callable[[str], object]


def pinned_controllers() -> list[str]:
    """Every registered, installed row but the peers' and those pending their record
    (``closed_loop.PENDING_RECORD``); a provisional row counts where it is registered."""
    import mpc_zoo.controllers as controllers

    return [
        n
        for n in controllers.available(include_benchmark=True)
        if controllers.spec(n).family != PEER_FAMILY and n not in PENDING_RECORD
    ]


def plan_vector(result: object) -> np.ndarray:
    """The first :data:`PLAN_STEPS` planned controls, flat (the applied control first;
    a controller without a plan, GPI or the proportional law, repeats it)."""
    control = np.asarray(result.control, dtype=float).reshape(-1)  # type: ignore[attr-defined]
    plan = getattr(result, "plan_controls", None)
    rows = [control]
    if plan is not None:
        plan = np.asarray(plan, dtype=float).reshape(-1, 2)
        rows += [plan[i] if i < len(plan) else plan[-1] for i in range(1, PLAN_STEPS)]
    else:
        rows += [control] * (PLAN_STEPS - 1)
    return np.concatenate(rows)


def solve_cases(
    name: str,
    make: Callable[[str], object] | None = None,
    probes_per_case: int = PROBE_COUNT,
    states: tuple[tuple[str, int, tuple[float, float, float]], ...] = STATES,
) -> list[dict[str, object]]:
    """A new controller's first step from each of ``states``, with its probes.

    ``make`` builds the controller (``controllers.make`` by default); the mutation tests
    pass one that builds a changed controller."""
    import mpc_zoo.controllers as controllers

    if make is None:
        ensure_registered(name)
    build = make or controllers.make

    def first_step(t: int, x: np.ndarray) -> object:
        # A new controller for every solve: reset() keeps a solver's own warm start in
        # some backends (cvxpy's OSQP), and a record must not depend on solve order.
        return build(name).step(t, x)  # type: ignore[attr-defined]

    rng = np.random.default_rng(RNG_SEED)
    rows = []
    for label, t, state in states:
        x = np.asarray(state, dtype=float)
        result = first_step(t, x)
        plan = plan_vector(result)
        probes = [plan]
        for _ in range(probes_per_case):
            moved = x * (1.0 + PROBE_SCALE * rng.standard_normal(3))
            probes.append(plan_vector(first_step(t, moved)))
        stacked = np.vstack(probes)
        spread = float(np.max(np.abs(stacked - plan)))
        row: dict[str, object] = {
            "controller": name,
            "case": label,
            "t": t,
            "status": str(result.status),  # type: ignore[attr-defined]
            "iterations": int(result.iterations),  # type: ignore[attr-defined]
            "degenerate": spread > DEGENERATE_SPREAD,
            "probe_spread": spread,
        }
        for i, column in enumerate(U_COLUMNS):
            row[column] = float(plan[i])
            row[f"{column}_lo"] = float(stacked[:, i].min())
            row[f"{column}_hi"] = float(stacked[:, i].max())
        rows.append(row)
    return rows


def run_all(
    names: list[str] | None = None, jobs: int = 2, probes_per_case: int = PROBE_COUNT
) -> pd.DataFrame:
    """Every case of ``names`` (default: every pinned controller); a replay needs no
    probes (``probes_per_case=0``), the record does."""
    names = names if names is not None else pinned_controllers()
    solve = partial(solve_cases, probes_per_case=probes_per_case)
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        rows = [row for rows in pool.map(solve, names) for row in rows]
    return pd.DataFrame(rows, columns=list(COLUMNS))


def tolerance(record: pd.DataFrame) -> pd.Series:
    """Per case: ``PROBE_FACTOR`` times the recorded probe spread, at least the floor."""
    return np.maximum(PROBE_FACTOR * record["probe_spread"], ABS_FLOOR)


def differences(record: pd.DataFrame, replayed: pd.DataFrame) -> list[str]:
    """Every planned control of ``replayed`` outside the record's tolerance, one line each
    naming the controller, the case and the value that moved."""
    record = record.set_index(list(KEY))
    replayed = replayed.set_index(list(KEY))
    missing = replayed.index.difference(record.index)
    if len(missing):
        return [f"{len(missing)} replayed cases have no row in the record: {list(missing)[:5]}"]
    record = record.loc[replayed.index]
    tol = tolerance(record)
    lines = []
    for key in replayed.index:
        status_now, status_then = replayed.at[key, "status"], record.at[key, "status"]
        if status_now != status_then:
            lines.append(f"{key[0]} {key[1]}: status {status_now} != recorded {status_then}")
        for column in U_COLUMNS:
            value = float(replayed.at[key, column])
            if record.at[key, "degenerate"]:
                lo = record.at[key, f"{column}_lo"] - ABS_FLOOR
                hi = record.at[key, f"{column}_hi"] + ABS_FLOOR
                if not lo <= value <= hi:
                    lines.append(
                        f"{key[0]} {key[1]} {column}: {value!r} outside the recorded "
                        f"degenerate envelope [{lo!r}, {hi!r}]"
                    )
                continue
            expected = float(record.at[key, column])
            if not abs(value - expected) <= tol[key]:
                lines.append(
                    f"{key[0]} {key[1]} {column}: {value!r} != recorded {expected!r} "
                    f"(moved {value - expected:+.3g}, tolerance {tol[key]:.3g})"
                )
    return lines


def _print_degenerate(table: pd.DataFrame) -> None:
    degenerate = table[table["degenerate"]]
    print(f"{len(degenerate)} degenerate cases")
    for _, row in degenerate.iterrows():
        spread = row["probe_spread"]
        print(f"  degenerate: {row['controller']} {row['case']} (probe spread {spread:.3g})")


def record_rows(names: list[str]) -> None:
    """Record the cases of ``names`` (with their probes) in place of their rows of the
    record, every other line of the file left byte for byte."""
    table = run_all(names)
    replace_rows(OPEN_LOOP_FILE, table)
    print(f"wrote {len(table)} open-loop rows of {', '.join(names)} to {OPEN_LOOP_FILE}")
    _print_degenerate(table)


def main(argv: list[str]) -> int:
    from mpc_zoo.controllers.provisional import PROVISIONAL, register_provisional

    parser = argparse.ArgumentParser(prog="python -m tests.golden.open_loop")
    parser.add_argument(
        "--rows", nargs="+", metavar="NAME", help="record these controllers' rows only"
    )
    args = parser.parse_args(argv)
    # The record holds the provisional rows too; a plain process registers none.
    register_provisional([n for n in PROVISIONAL if n not in PENDING_RECORD])
    if args.rows:
        record_rows(args.rows)
        return 0
    table = run_all()
    table.to_csv(OPEN_LOOP_FILE, index=False, float_format="%.17g")
    print(f"wrote {len(table)} rows to {OPEN_LOOP_FILE}")
    _print_degenerate(table)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
