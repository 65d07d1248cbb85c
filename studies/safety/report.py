"""The safety study's report, ``safety.md``, built from its tables only. Each part's
table is also written as CSV and LaTeX under ``tables/``
(:class:`~studies.report.tables.TableExports`)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from mpc_zoo.fileio import replaced_atomically
from studies.report import (
    NOT_MEASURED,
    PROBLEM_DOC,
    environment,
    noise_mode_sentence,
    provenance,
)
from studies.report.provenance import NOT_INSTALLED
from studies.report.tables import ReportTable, TableExports, table_lines
from studies.runner import scenario
from studies.safety.plan import SafetyPlan, part_title

REPORT_FILE = "safety.md"
SUMMARY_FILE = "summary.csv"


def _number(value: Any, digits: int = 3) -> str:
    if value is None or (isinstance(value, float) and not np.isfinite(value)):
        return NOT_MEASURED
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    return f"{value:.{digits}g}"


def percent_text(value: Any, digits: int = 2) -> str:
    if value is None or not np.isfinite(value):
        return NOT_MEASURED
    return f"{100.0 * value:.{digits}f} %"


SUMMARY_ALIGN = "lrrrrrrrrrlrl"


def summary_report_table(
    table: pd.DataFrame, confidence: float, name: str = "safety"
) -> ReportTable:
    """One part's risk table, one row per controller."""
    level = f"{100 * confidence:g} %"
    header = [
        "controller",
        "episodes",
        "collision steps",
        "episodes with a collision",
        f"per-episode risk (≤ {level})",
        f"per-step risk (≤ {level})",
        "expected collision steps / 1000 episodes",
        "smallest clearance [m]",
        "near misses",
        "outside-map steps",
        "aligned error",
        "vs base",
        "shared cost",
    ]
    rows: list[list[str]] = []
    for row in table.itertuples(index=False):
        if not row.episodes:
            rows.append([f"`{row.controller}`", "0", *([NOT_MEASURED] * 11)])
            continue
        error = f"{row.aligned_error_mean:.2f} ± {_number(row.aligned_error_std, 2)}"
        versus = (
            f"{row.aligned_error_vs_base_pct:+.1f} %"
            if np.isfinite(row.aligned_error_vs_base_pct)
            else NOT_MEASURED
        )
        failed = f" ({row.failed_runs} failed)" if row.failed_runs else ""
        rows.append(
            [
                f"`{row.controller}`",
                f"{row.episodes}{failed}",
                str(row.collision_steps),
                str(row.collision_episodes),
                f"{percent_text(row.episode_probability)} (≤ {percent_text(row.episode_upper, 3)})",
                f"{row.step_probability:.2e} (≤ {row.step_upper:.2e})",
                _number(row.expected_collision_steps_per_1000),
                f"{row.min_clearance:.4f}",
                str(row.near_miss_episodes),
                str(row.outside_map_steps),
                error,
                versus,
                _shared_cost(row),
            ]
        )
    return ReportTable(name, header, rows, align=SUMMARY_ALIGN)


def _shared_cost(row: Any) -> str:
    """The shared cost's mean ± std, or :data:`NOT_MEASURED` for runs without it."""
    mean = getattr(row, "shared_cost_mean", np.nan)
    if not np.isfinite(mean):
        return NOT_MEASURED
    return f"{mean:.2f} ± {_number(getattr(row, 'shared_cost_std', np.nan), 2)}"


def summary_markdown(table: pd.DataFrame, confidence: float) -> list[str]:
    """One part's risk table as Markdown lines."""
    return summary_report_table(table, confidence).markdown().splitlines()


def _carried_lines(carried: Mapping[str, int]) -> list[str]:
    """The sentence saying which runs came from earlier studies (``--reuse``)."""
    if not sum(carried.values()):
        return []
    parts = ", ".join(f"{n} in {part_title(name)}" for name, n in carried.items() if n)
    return [
        f"{sum(carried.values())} of these runs were carried over from earlier studies "
        f"(`--reuse`; {parts}), not run again: each controller's first carried run was "
        "rerun and reproduced its stored outcome to the bit.",
        "",
    ]


def _machine_line(env: Mapping[str, Any]) -> str:
    versions = ", ".join(
        f"{name} {version}"
        for name, version in env["libraries"].items()
        if version != NOT_INSTALLED
    )
    return (
        f"Ran on {env['cpu']} (numerics platform `{env['numerics']}`, {env['usable_cores']} "
        f"usable cores), Python {env['python']}, {versions}. Collision counts are draws of "
        "the closed loops: on another CPU or with other solver versions the same seeds "
        "take slightly different paths, so compare rates and bounds, not single episodes."
    )


def write_report(
    plan: SafetyPlan,
    tables: Mapping[str, pd.DataFrame],
    summaries: Mapping[str, pd.DataFrame],
    out_dir: Path,
    figure: Sequence[Path],
    elapsed_s: float,
    command_line: Sequence[str] | None = None,
    carried: Mapping[str, int] | None = None,
) -> Path:
    made = provenance(command_line)
    path = out_dir / REPORT_FILE
    exports = TableExports(path)
    first = plan.first
    seeds = first.seeds
    names = first.controller_names()
    level = f"{100 * plan.confidence:g} %"
    lines = [
        "# Safety study: collision risk over many episodes",
        "",
        f"mpc_zoo {made.version}, commit `{made.commit or 'unknown'}`"
        + (" (with uncommitted changes)" if made.dirty else "")
        + (f"; command `{made.command}`" if made.command else ""),
        "",
        _machine_line(environment()),
        "",
        f"{len(seeds)} episodes per controller and part (seeds {seeds[0]}-{seeds[-1]}, "
        f"{first.steps()} steps each), {len(names)} controllers, "
        f"{sum(len(t) for t in tables.values())} runs in {elapsed_s:.0f} s. The problem and "
        f"its scoring: `{PROBLEM_DOC}`.",
        "",
        *_carried_lines(carried or {}),
        "## How to read it",
        "",
        f"- **per-episode risk**: the fraction of episodes with at least one step inside an "
        f"obstacle, and in brackets its exact one-sided Clopper-Pearson upper bound at {level} "
        "confidence. Episodes are independent, so this bound is the figure to quote; zero "
        f"collisions in n episodes bounds the risk below 1 - {1 - plan.confidence:g}^(1/n) "
        "(about 3/n).",
        "- **per-step risk**: collision steps over all steps, with the same bound computed "
        "as if steps were independent trials. They are not (a collision often lasts two "
        "steps, and risk concentrates where the reference passes an obstacle), so read it as "
        "a rate, not a guarantee.",
        "- **expected collision steps**: for every step, the exact probability that the "
        "plant's noise puts the next state inside an obstacle given the state and control "
        "applied (noncentral chi-square), summed. It estimates the same expectation as the "
        "collision count with far less spread, so it tells rules apart where counts of 0-5 "
        "cannot.",
        f"- **near misses**: episodes whose smallest clearance is below {plan.near_miss_m} m.",
        "- **vs base**: a variant's mean aligned error against its base controller's on the "
        "same seeds and noise.",
        "",
    ]
    for part in plan.parts:
        label = part.name
        lines += [
            f"## {part_title(label)}",
            "",
            f"Scenario `{part.scenario}` ({scenario(part.scenario).description}); "
            + noise_mode_sentence(scenario(part.scenario).noise_for(part.noise_mode))
            + ".",
            "",
            *table_lines(
                summary_report_table(summaries[label], plan.confidence, f"safety-{label}"),
                exports,
            ),
            "",
        ]
    if figure:
        pdf = [f for f in figure if f.suffix == ".pdf"]
        lines += [
            "## Smallest clearance near zero" + (f" ([PDF]({pdf[0].name}))" if pdf else ""),
            "",
            f"![smallest clearance per episode]({figure[0].name})",
            "",
            "Per part, the fraction of episodes whose smallest clearance lies below c (log "
            "scale). At c = 0 it is the per-episode collision rate; the dotted line is the "
            "near-miss distance.",
            "",
        ]
    lines += ["## Settings", ""]
    for name in names:
        settings = first.controller_settings(name)
        shown = ", ".join(f"`{k}={v!r}`" for k, v in settings.items()) or "defaults"
        lines.append(f"- `{name}`: {shown}")
    lines.append("")
    exports.write()  # first: the report links these files
    with replaced_atomically(path) as tmp:
        tmp.write_text("\n".join(lines), encoding="utf-8")
    return path
