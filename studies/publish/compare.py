"""``python -m studies.publish.compare A B``: whether two publications of the reference
set differ in anything but their timing columns.

The reference set is deterministic where it is not a clock: every run builds its own
controller and draws its noise from its seed, so a second publication on the same
machine must reproduce every table except the columns that measure time or memory. This
compares every CSV table that both roots hold, folder by folder, row by row on the
tables' own keys, and prints one line per difference. Pass a subset of the runs as B (a
study rerun on fewer seeds) with ``--subset``: B's rows must then each equal A's row of
the same key, and A's other rows are not asked for.

Exit codes: 0 the same but for timing, 1 a difference, 2 bad input.
"""

from __future__ import annotations

import argparse
import math
import re
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

TIMING_TOKENS = frozenset(
    {
        *("time", "times", "wall", "memory", "setup", "build", "solve", "solver"),
        *("breakdown", "rest", "fill", "speedup", "met", "cold", "attempts"),
        *("date", "s", "ms", "us", "mb"),
    }
)
"""A column whose name holds one of these words measures a clock or memory, or says
whether a speed target was met, which worker ran first, how often a run was retried
after a timeout, or when."""
TIMING_NAMES = frozenset({"ratio"})
"""Whole names that are timings: the peer comparison's time ratio (an error ratio says
``error_ratio``)."""
STEP_STATISTICS = frozenset({"median", "p95", "max", "mean", "first"})
"""``step`` with one of these is a step-time statistic (``collision_steps`` is a count)."""
UNMATCHED_TABLES = frozenset({"provenance.csv"})
"""Tables that say how, where and when a folder was made (its command line, date and
duration), not what it found: not compared."""
KEY_CANDIDATES = (
    ("controller", "scenario", "seed", "noise_mode", "noise_scale"),
    ("controller", "scenario", "noise_mode"),
    ("controller", "scenario"),
    ("peer", "project"),
    ("controller",),
)
"""The row keys tried, longest first: the first whose columns a table has identifies its
rows (a table without any is compared row by row in order)."""
FLOAT_RTOL = 0.0
"""Same machine, same code: values are expected bit for bit."""


def is_timing(column: str) -> bool:
    """Whether the column ``column`` measures time or memory (by the words of its name)."""
    if column in TIMING_NAMES:
        return True
    tokens = set(re.split(r"[^a-z0-9]+", column.lower())) - {""}
    if tokens & TIMING_TOKENS:
        return True
    return "step" in tokens and bool(tokens & STEP_STATISTICS)


@dataclass(frozen=True)
class Difference:
    table: str
    what: str

    def line(self) -> str:
        return f"{self.table}: {self.what}"


def _key(frame: pd.DataFrame) -> list[str]:
    for key in KEY_CANDIDATES:
        if all(c in frame.columns for c in key):
            return list(key)
    return []


def _same(a: object, b: object) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        if math.isnan(a) and math.isnan(b):
            return True
        return a == b or (FLOAT_RTOL > 0 and math.isclose(a, b, rel_tol=FLOAT_RTOL))
    if pd.isna(a) and pd.isna(b):
        return True
    return bool(a == b)


def compare_tables(
    name: str, a: pd.DataFrame, b: pd.DataFrame, subset: bool = False
) -> list[Difference]:
    """The differences of table ``b`` from ``a`` outside the timing columns."""
    out: list[Difference] = []
    columns = [c for c in a.columns if not is_timing(c)]
    extra = sorted(set(b.columns) - set(a.columns))
    missing = sorted(set(a.columns) - set(b.columns))
    if extra or missing:
        out.append(Difference(name, f"columns differ (only in B: {extra}, only in A: {missing})"))
        columns = [c for c in columns if c in b.columns]
    key = _key(a)
    if key and not a.duplicated(key).any() and not b.duplicated(key).any():
        a_rows, b_rows = a.set_index(key), b.set_index(key)
    else:
        if len(a) != len(b) and not subset:
            return [*out, Difference(name, f"{len(a)} rows in A, {len(b)} in B")]
        a_rows, b_rows = a.reset_index(drop=True), b.reset_index(drop=True)
        key = []
    wanted = [c for c in columns if c not in key]
    only_b = b_rows.index.difference(a_rows.index)
    if len(only_b):
        out.append(Difference(name, f"{len(only_b)} rows only in B, e.g. {only_b[0]}"))
    if not subset:
        only_a = a_rows.index.difference(b_rows.index)
        if len(only_a):
            out.append(Difference(name, f"{len(only_a)} rows only in A, e.g. {only_a[0]}"))
    for row in b_rows.index.intersection(a_rows.index):
        ra, rb = a_rows.loc[row], b_rows.loc[row]
        for column in wanted:
            va, vb = ra[column], rb[column]
            if not _same(va, vb):
                out.append(Difference(name, f"row {row}: {column} {va!r} -> {vb!r}"))
    return out


def tables_under(root: Path) -> dict[str, Path]:
    """Every CSV table under ``root``, by its path relative to it."""
    return {str(p.relative_to(root)): p for p in sorted(root.rglob("*.csv"))}


def compare_roots(
    a: Path, b: Path, subset: bool = False, only: Sequence[str] = ()
) -> tuple[list[Difference], int]:
    """The differences between the CSV tables both roots hold (those whose file name is
    in ``only``, when given), and how many were compared."""
    ta, tb = tables_under(a), tables_under(b)
    out: list[Difference] = []
    common = sorted(
        n
        for n in set(ta) & set(tb)
        if Path(n).name not in UNMATCHED_TABLES and (not only or Path(n).name in only)
    )
    for name in common:
        out += compare_tables(name, pd.read_csv(ta[name]), pd.read_csv(tb[name]), subset)
    return out, len(common)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m studies.publish.compare",
        description="Compare the CSV tables of two publications, ignoring timing columns.",
        epilog="Exit codes: 0 the same but for timing, 1 a difference, 2 bad input.",
    )
    parser.add_argument("a", type=Path, help="the first publication (a folder)")
    parser.add_argument("b", type=Path, help="the second publication (a folder)")
    parser.add_argument(
        "--subset", action="store_true", help="B reruns part of A's runs: compare B's rows only"
    )
    parser.add_argument(
        "--only",
        nargs="+",
        default=(),
        metavar="FILE",
        help="compare the tables of these file names only (e.g. runs.csv: a subset rerun's "
        "summaries cover other seeds)",
    )
    parser.add_argument("--limit", type=int, default=20, help="differences printed at most")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    for root in (args.a, args.b):
        if not root.is_dir():
            print(f"error: {root} is not a folder", file=sys.stderr)
            return 2
    differences, n = compare_roots(args.a, args.b, args.subset, args.only)
    if n == 0:
        print(f"error: {args.a} and {args.b} hold no CSV table in common", file=sys.stderr)
        return 2
    for d in differences[: args.limit]:
        print(d.line())
    if len(differences) > args.limit:
        print(f"... and {len(differences) - args.limit} more")
    print(f"{n} tables compared, {len(differences)} differences outside the timing columns")
    return 1 if differences else 0


if __name__ == "__main__":
    sys.exit(main())
