"""Collision risk against tracking error across a safety study's variants.

A safety study (``python -m studies.safety --variant ...``) runs each controller under
several settings on the same seeds. This report reads its run tables and sets, per noise
mode, each setting's risk beside the error it pays::

    python -m studies.frontier results/safety/frontier-rti-1000 --reference sigma

- **risk**: the expected collision steps per 1000 episodes (the exact per-step
  probability that the noise takes the next position into an obstacle, summed over each
  episode: the same expectation as the collision count, with far less spread), the
  share of it carried by the single riskiest episode (how far the estimate rests on one
  draw), the collision episodes counted, with their exact one-sided Clopper-Pearson
  bound, and the chance of no collision step in ``--target`` episodes at the estimated
  rate (Poisson);
- **error**: the mean aligned error, and its change against the ``--reference``
  variant on the same seeds, with the standard error of that paired difference.

It writes ``frontier.csv`` and ``frontier.md`` into each study folder (each table of
the report also as CSV and LaTeX under ``tables/``) and prints the Markdown.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from mpc_zoo.risk import clopper_pearson_upper
from studies import catalog
from studies.report.tables import ReportTable, TableExports, table_lines
from studies.runner import RUN_OK
from studies.variants import base_of, variant_of

FRONTIER_COLUMNS: dict[str, str] = {
    "part": "scenario and noise mode",
    "controller": "controller, with its variant label after '@'",
    "variant": "the variant label ('' for the controller's default)",
    "episodes": "episodes that ran to the end",
    "failed_runs": "runs recorded failed",
    "collision_episodes": "episodes with at least one collision step",
    "episode_upper": "one-sided Clopper-Pearson bound on the per-episode collision risk",
    "expected_per_1000": "expected collision steps per 1000 episodes",
    "largest_episode_share": "share of the expected collision steps of the riskiest episode",
    "risk_vs_default": "expected collision steps against the controller's default's",
    "p_none_in_target": "chance of no collision step in --target episodes at that rate",
    "aligned_error_mean": "mean aligned position error per episode",
    "error_vs_reference_pct": "paired change of the aligned error against --reference, in %",
    "error_vs_reference_se_pct": "standard error of that paired change, in %",
}


class FrontierError(ValueError):
    """A study folder or option this report cannot use (one-line message)."""


def part_runs(folder: Path) -> dict[str, pd.DataFrame]:
    """Each part's run table of a finished safety study folder, by part name."""
    if not folder.is_dir():
        raise FrontierError(f"{folder}: no such study folder")
    parts = {
        path.parent.name: pd.read_csv(path, keep_default_na=False, na_values=[""])
        for path in sorted(folder.glob("*/runs.csv"))
    }
    if not parts:
        raise FrontierError(f"{folder}: no part folder with a runs.csv (is the study finished?)")
    return parts


def frontier_table(
    runs: pd.DataFrame,
    reference: str,
    part: str = "",
    target_episodes: int = 2000,
    confidence: float = 0.95,
) -> pd.DataFrame:
    """One row per controller of one part's run table: the columns of
    :data:`FRONTIER_COLUMNS`. ``reference`` is a variant label ("" for the default);
    each controller's error is compared with ``controller@reference`` (or the controller
    itself for ``""``) on the seeds both ran."""
    if target_episodes < 1:
        raise FrontierError(
            f"--target must be a positive number of episodes, got {target_episodes}"
        )
    ok = runs[runs["status"] == RUN_OK]
    by_name = {str(name): group.set_index("seed") for name, group in ok.groupby("controller")}
    names = list(dict.fromkeys(str(n) for n in runs["controller"]))
    references = {
        base_of(n): (base_of(n) + f"@{reference}" if reference else base_of(n)) for n in names
    }
    missing = sorted({r for r in references.values() if r not in names})
    if missing:
        labels = sorted({variant_of(n) or "''" for n in names})
        raise FrontierError(
            f"reference variant {reference!r}: no runs of {', '.join(missing)} "
            f"in part {part or '?'} (variants there: {', '.join(labels)})"
        )
    rows: list[dict[str, Any]] = []
    for name in names:
        group = by_name.get(name, pd.DataFrame(columns=runs.columns).set_index("seed"))
        failed = int((runs["controller"] == name).sum()) - len(group)
        row: dict[str, Any] = {
            "part": part,
            "controller": name,
            "variant": variant_of(name),
            "episodes": len(group),
            "failed_runs": failed,
        }
        if len(group):
            expected = group["expected_collision_steps"].astype(float)
            total = float(expected.sum())
            rate = total / len(group)
            collisions = int((group["collision_steps"] > 0).sum())
            row.update(
                collision_episodes=collisions,
                episode_upper=clopper_pearson_upper(collisions, len(group), confidence),
                expected_per_1000=1000.0 * rate,
                largest_episode_share=float(expected.max()) / total if total > 0 else np.nan,
                p_none_in_target=math.exp(-target_episodes * rate),
                aligned_error_mean=float(group["aligned_error_trans"].mean()),
            )
            row.update(_paired_error(group, by_name.get(references[base_of(name)])))
        rows.append(row)
    table = pd.DataFrame(rows, columns=list(FRONTIER_COLUMNS))
    defaults = dict(zip(table["controller"], table["expected_per_1000"], strict=True))
    table["risk_vs_default"] = [
        value / defaults[base_of(n)] if defaults.get(base_of(n), 0) else np.nan
        for n, value in zip(table["controller"], table["expected_per_1000"], strict=True)
    ]
    return table


def _paired_error(group: pd.DataFrame, reference: pd.DataFrame | None) -> dict[str, float]:
    seeds = group.index.intersection(reference.index) if reference is not None else []
    if reference is None or len(seeds) < 2:
        return {"error_vs_reference_pct": np.nan, "error_vs_reference_se_pct": np.nan}
    mine = group.loc[seeds, "aligned_error_trans"].astype(float)
    theirs = reference.loc[seeds, "aligned_error_trans"].astype(float)
    scale = 100.0 / float(theirs.mean())
    difference = mine - theirs
    return {
        "error_vs_reference_pct": float(difference.mean()) * scale,
        "error_vs_reference_se_pct": float(difference.std(ddof=1)) / math.sqrt(len(seeds)) * scale,
    }


def frontier_markdown(
    table: pd.DataFrame,
    reference: str,
    target_episodes: int,
    exports: TableExports | None = None,
) -> list[str]:
    """The table as Markdown, one section per part (each table also among ``exports``,
    as ``frontier-<part>``)."""
    ref = f"`@{reference}`" if reference else "the default"
    header = [
        "controller",
        "episodes",
        "collision episodes (95 % bound)",
        "expected collision steps per 1000",
        "riskiest episode's share",
        "vs default",
        f"P(none in {target_episodes})",
        "aligned error",
        f"vs {ref} (paired SE)",
    ]
    lines: list[str] = []
    for part, rows in table.groupby("part", sort=False):
        cells: list[list[str]] = []
        for row in rows.itertuples():
            if not row.episodes:
                cells.append([f"`{row.controller}`", f"0 ({row.failed_runs} failed)", *[""] * 7])
                continue
            failed = f" ({row.failed_runs} failed)" if row.failed_runs else ""
            cells.append(
                [
                    f"`{row.controller}`",
                    f"{row.episodes}{failed}",
                    f"{row.collision_episodes} (<= {100 * row.episode_upper:.3f} %)",
                    f"{row.expected_per_1000:.3f}",
                    _fraction(row.largest_episode_share),
                    _ratio(row.risk_vs_default),
                    f"{100 * row.p_none_in_target:.0f} %",
                    f"{row.aligned_error_mean:.2f}",
                    f"{_signed(row.error_vs_reference_pct)} "
                    f"({_plain(row.error_vs_reference_se_pct)})",
                ]
            )
        frame = ReportTable(f"frontier-{part}", header, cells)
        lines += [f"### {part}", "", *table_lines(frame, exports), ""]
    lines += [
        "Expected collision steps: the exact probability, given each visited state and "
        "applied control, that the noise takes the next position into an obstacle, summed "
        "over the episode; an estimate (a few episodes carry most of it), not a bound. "
        f"P(none in {target_episodes}): exp(-{target_episodes} x that rate per episode).",
        "",
    ]
    return lines


def _fraction(value: float) -> str:
    return "-" if not np.isfinite(value) else f"{100 * value:.0f} %"


def _ratio(value: float) -> str:
    return "-" if not np.isfinite(value) else f"{value:.2f}x"


def _signed(value: float) -> str:
    return "-" if not np.isfinite(value) else f"{value:+.2f} %"


def _plain(value: float) -> str:
    return "-" if not np.isfinite(value) else f"{value:.2f} %"


def build_parser() -> argparse.ArgumentParser:
    entry = catalog.entry("studies.frontier")
    parser = argparse.ArgumentParser(prog=entry.command, description=__doc__.splitlines()[0])
    parser.add_argument("folders", nargs="+", type=Path, help="finished safety study folders")
    parser.add_argument(
        "--reference",
        default="",
        help="variant label the error is compared with (default: each controller's default)",
    )
    parser.add_argument(
        "--target", type=int, default=2000, help="episodes of the 'no collision in N' chance"
    )
    parser.add_argument("--confidence", type=float, default=0.95, help="of the upper bounds")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        for folder in args.folders:
            tables = [
                frontier_table(runs, args.reference, part, args.target, args.confidence)
                for part, runs in part_runs(folder).items()
            ]
            table = pd.concat(tables, ignore_index=True)
            exports = TableExports(folder / "frontier.md")
            lines = [f"# Risk against error: {folder.name}", ""]
            lines += frontier_markdown(table, args.reference, args.target, exports)
            table.to_csv(folder / "frontier.csv", index=False)
            exports.write()  # first: the report links these files
            (folder / "frontier.md").write_text("\n".join(lines))
            print("\n".join(lines))
    except (FrontierError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
