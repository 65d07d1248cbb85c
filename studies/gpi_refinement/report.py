"""The refinement study's files, from its run and build tables: ``refinement.csv`` (one row
per method and grid), a figure against the grid's size and ``report.md``.

Every row is compared with the CEC reference on the seeds both ran (paired differences
with their standard errors), on the aligned error and on the objective both minimise,
the discounted stage cost under the shared weights (``shared_discounted_cost``, from
t = 0, and ``shared_discounted_cost_avg``, averaged over start times). The sentences are
written from those numbers.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from studies import plots
from studies.gpi_refinement.builds import BUILD_COLUMNS
from studies.gpi_refinement.plan import (
    METHODS,
    NO_GRID,
    REFERENCE,
    REFERENCE_METHOD,
    RefinementPlan,
)
from studies.report import environment, header_section, provenance
from studies.report.tables import ReportTable, TableExports, format_number, table_lines
from studies.runner import RUN_OK

TABLE_FILE = "refinement.csv"
BUILDS_FILE = "builds.csv"
REPORT_FILE = "report.md"
FIGURE_STEM = "refinement"
METRICS: dict[str, str] = {
    "aligned_error_trans": "aligned error",
    "shared_discounted_cost": "shared cost",
    "shared_discounted_cost_avg": "shared cost, start avg",
    "discounted_cost": "problem-weight cost",
}
"""The per-episode figures compared, and how the report names them."""
ERROR_TARGET = 1.10
"""The aligned error a GPI row aims at, as a multiple of the reference's."""


def _se(values: pd.Series) -> float:
    n = int(values.notna().sum())
    return float(values.std(ddof=1)) / math.sqrt(n) if n > 1 else math.nan


def _paired(mine: pd.DataFrame, reference: pd.DataFrame | None, metric: str) -> tuple[float, float]:
    """Mean and standard error of ``mine - reference`` on their common seeds."""
    if reference is None or metric not in mine or metric not in reference:
        return math.nan, math.nan
    a = mine.set_index("seed")[metric].astype(float)
    b = reference.set_index("seed")[metric].astype(float)
    seeds = a.index.intersection(b.index)
    difference = (a.loc[seeds] - b.loc[seeds]).dropna()
    if len(difference) < 2:
        return math.nan, math.nan
    return float(difference.mean()), _se(difference)


def refinement_table(runs: pd.DataFrame, builds: pd.DataFrame) -> pd.DataFrame:
    """One row per (method, grid): the runs' means and standard errors of :data:`METRICS`,
    each paired with the reference on the same seeds, the median step and the build."""
    ok = runs[runs["status"] == RUN_OK]
    reference = ok[ok["method"] == REFERENCE_METHOD]
    ref = reference if not reference.empty else None
    rows: list[dict[str, Any]] = []
    for (method, grid), group in runs.groupby(["method", "grid"], sort=False):
        good = ok[(ok["method"] == method) & (ok["grid"] == grid)]
        row: dict[str, Any] = {
            "method": method,
            "grid": grid,
            "controller": str(group["controller"].iloc[0]),
            "n_states": int(group["n_states"].iloc[0]),
            "runs": len(good),
            "failed_runs": len(group) - len(good),
            "collision_steps": int(good["collision_steps"].sum()) if len(good) else 0,
            "step_median_ms": float(good["step_time_median"].median()) * 1e3
            if len(good)
            else math.nan,
        }
        for metric in METRICS:
            values = good[metric].astype(float) if metric in good else pd.Series(dtype=float)
            row[f"{metric}_mean"] = float(values.mean()) if len(values) else math.nan
            row[f"{metric}_se"] = _se(values)
            mean, se = _paired(good, ref, metric) if method != REFERENCE_METHOD else (0.0, 0.0)
            row[f"{metric}_vs_cec"] = mean
            row[f"{metric}_vs_cec_se"] = se
        rows.append(row)
    table = pd.DataFrame(rows)
    if table.empty:
        return table
    reference_error = table.loc[table["method"] == REFERENCE_METHOD, "aligned_error_trans_mean"]
    scale = float(reference_error.iloc[0]) if len(reference_error) else math.nan
    table["error_ratio_to_cec"] = table["aligned_error_trans_mean"] / scale
    built = builds.set_index(["method", "grid"])
    for column in ("build_s", "solve_s", "peak_memory_gib", "iterations", "from_cache"):
        table[column] = [
            built[column].get((m, g), math.nan) if column in built else math.nan
            for m, g in zip(table["method"], table["grid"], strict=True)
        ]
    return table


def _pm(mean: Any, se: Any, digits: int = 2) -> str:
    if not np.isfinite(mean):
        return "–"
    return f"{mean:.{digits}f}" + (f" ± {se:.{digits}f}" if np.isfinite(se) else "")


def _signed(mean: Any, se: Any, digits: int = 2) -> str:
    if not np.isfinite(mean):
        return "–"
    return f"{mean:+.{digits}f}" + (f" ± {se:.{digits}f}" if np.isfinite(se) else "")


def report_table(table: pd.DataFrame) -> ReportTable:
    header = (
        "method",
        "grid",
        "states",
        "aligned error",
        "vs cec (paired)",
        "/ cec",
        "shared cost",
        "vs cec (paired)",
        "shared cost, start avg",
        "vs cec (paired)",
        "problem-weight cost",
        "build + solve [s]",
        "peak [GiB]",
        "step median [ms]",
        "collision steps",
        "runs",
    )
    cells = []
    for row in table.itertuples():
        reference = row.method == REFERENCE_METHOD
        failed = f" ({row.failed_runs} failed)" if row.failed_runs else ""
        cells.append(
            [
                row.method,
                row.grid,
                f"{row.n_states:,}" if row.n_states else "–",
                _pm(row.aligned_error_trans_mean, row.aligned_error_trans_se),
                "–"
                if reference
                else _signed(row.aligned_error_trans_vs_cec, row.aligned_error_trans_vs_cec_se),
                f"{row.error_ratio_to_cec:.3f}" if np.isfinite(row.error_ratio_to_cec) else "–",
                _pm(row.shared_discounted_cost_mean, row.shared_discounted_cost_se),
                "–"
                if reference
                else _signed(
                    row.shared_discounted_cost_vs_cec, row.shared_discounted_cost_vs_cec_se
                ),
                _pm(row.shared_discounted_cost_avg_mean, row.shared_discounted_cost_avg_se),
                "–"
                if reference
                else _signed(
                    row.shared_discounted_cost_avg_vs_cec, row.shared_discounted_cost_avg_vs_cec_se
                ),
                _pm(row.discounted_cost_mean, row.discounted_cost_se),
                format_number(row.build_s + row.solve_s) if not reference else "–",
                format_number(row.peak_memory_gib) if not reference else "–",
                format_number(row.step_median_ms),
                str(row.collision_steps),
                f"{row.runs}{failed}",
            ]
        )
    return ReportTable("refinement", header, cells)


def plot_refinement(table: pd.DataFrame, out_dir: Path) -> Path | None:
    """Four panels against the grid's states (log): the aligned error and the shared cost
    as multiples of the reference's, the build and solve time, the peak memory; a line
    per method in its controller's style."""
    gpi_rows = table[table["method"] != REFERENCE_METHOD]
    if gpi_rows.empty:
        return None
    import matplotlib.pyplot as plt

    reference = table[table["method"] == REFERENCE_METHOD]
    panels = (
        ("error_ratio_to_cec", "aligned error / cec's", True),
        ("shared_cost_ratio", "shared cost / cec's", True),
        ("build_total_s", "build + solve [s]", False),
        ("peak_memory_gib", "peak memory [GiB]", False),
    )
    frame = gpi_rows.assign(
        shared_cost_ratio=gpi_rows["shared_discounted_cost_mean"]
        / (float(reference["shared_discounted_cost_mean"].iloc[0]) if len(reference) else math.nan),
        build_total_s=gpi_rows["build_s"] + gpi_rows["solve_s"],
    )
    with plt.rc_context(plots.STYLE):
        fig, axes = plt.subplots(2, 2, figsize=(8.0, 6.0), sharex=True)
        for ax, (column, label, relative) in zip(axes.ravel(), panels, strict=True):
            for method, rows in frame.groupby("method", sort=False):
                rows = rows.sort_values("n_states")
                style = plots.controller_style(str(rows["controller"].iloc[0]))
                ax.plot(
                    rows["n_states"],
                    rows[column],
                    ls=style.linestyle,
                    label=str(method),
                    **style.marker_kwargs(5.0),
                )
            if relative and len(reference):
                ax.axhline(1.0, color="0.3", lw=0.8, ls="--", label=f"{REFERENCE} (cec)")
                if column == "error_ratio_to_cec":
                    ax.axhline(
                        ERROR_TARGET, color="0.6", lw=0.8, ls=":", label=f"{ERROR_TARGET:g} x"
                    )
            ax.set_xscale("log")
            if not relative:
                ax.set_yscale("log")
            ax.set_ylabel(label)
        for ax in axes[1]:
            ax.set_xlabel("grid states (time included)")
        axes[0, 0].legend(fontsize=7)
        fig.suptitle("GPI against its grid: accuracy, objective, cost")
        fig.tight_layout()
        return plots.save(fig, out_dir, FIGURE_STEM)[0]


def finding_sentences(table: pd.DataFrame) -> list[str]:
    """What the table says about the best GPI row, in sentences made from its numbers."""
    gpi_rows = table[(table["method"] != REFERENCE_METHOD) & (table["runs"] > 0)]
    if gpi_rows.empty or not (table["method"] == REFERENCE_METHOD).any():
        return []
    best = gpi_rows.loc[gpi_rows["shared_discounted_cost_mean"].idxmin()]
    most_accurate = gpi_rows.loc[gpi_rows["aligned_error_trans_mean"].idxmin()]
    diff, se = best["shared_discounted_cost_vs_cec"], best["shared_discounted_cost_vs_cec_se"]
    verdict = (
        "at most the reference's"
        if np.isfinite(diff) and diff <= 0
        else f"above the reference's by {_signed(diff, se)} (paired)"
    )
    lines = [
        f"The lowest shared cost of a GPI row is `{best['method']}` on {best['grid']} "
        f"({best['shared_discounted_cost_mean']:.3f}): {verdict}; its aligned error is "
        f"{best['error_ratio_to_cec']:.3f} x {REFERENCE}'s (aim: at most {ERROR_TARGET:g} x), "
        f"its build and solve {best['build_s'] + best['solve_s']:.1f} s at a peak of "
        f"{best['peak_memory_gib']:.2f} GiB, its median step {best['step_median_ms']:.3f} ms.",
    ]
    if most_accurate.name != best.name:
        lines.append(
            f"The lowest aligned error of a GPI row is `{most_accurate['method']}` on "
            f"{most_accurate['grid']}: {most_accurate['error_ratio_to_cec']:.3f} x {REFERENCE}'s."
        )
    return [" ".join(lines)]


def write_outputs(
    plan: RefinementPlan,
    runs: pd.DataFrame,
    builds: pd.DataFrame,
    out_dir: Path,
    command_line: Sequence[str],
    elapsed_s: float,
    make_plots: bool = True,
) -> dict[str, Path]:
    """The tables, the figure and the report into ``out_dir``; the files by role."""
    table = refinement_table(runs, builds)
    written = {
        "table": out_dir / TABLE_FILE,
        "builds": out_dir / BUILDS_FILE,
        "report": out_dir / REPORT_FILE,
    }
    table.to_csv(written["table"], index=False)
    builds.to_csv(written["builds"], index=False)
    figure = plot_refinement(table, out_dir) if make_plots and not table.empty else None
    if figure is not None:
        written["figure"] = figure
    exports = TableExports(written["report"])
    lines = header_section(
        "GPI refinement: what a finer grid buys each way of solving the MDP",
        environment(),
        provenance(command_line),
        elapsed_s,
        exports,
    )
    seeds = plan.config.seeds
    lines += [
        "## Methods",
        "",
        *[f"- `{m.label}` (`{m.controller}`): {m.what}." for m in plan.methods],
        f"- `{REFERENCE_METHOD}` (`{REFERENCE}`): the certainty-equivalent NLP, the reference.",
        "",
        f"Scenario `{plan.config.scenario}`, seeds {seeds[0]}-{seeds[-1]} ({len(seeds)}, common "
        f"random numbers), {plan.n_t} time points per grid. The shared cost is the discounted "
        "stage cost under the weights the default controllers minimise "
        "(docs/columns.md: `shared_discounted_cost`); differences are paired on the seeds.",
        "",
    ]
    if not table.empty:
        lines += ["## Results", "", *finding_sentences(table), ""]
        lines += [*table_lines(report_table(table), exports), ""]
    if figure is not None:
        lines += [f"![GPI against its grid]({figure.name})", ""]
    failed = builds[builds["status"] != "ok"]
    if not failed.empty:
        lines += ["## Builds that failed", ""]
        lines += [f"- `{r.method}` {r.grid}: {r.error}" for r in failed.itertuples()]
        lines += [""]
    lines += ["## Build columns", "", *[f"- `{k}`: {v}" for k, v in BUILD_COLUMNS.items()], ""]
    exports.write()
    written["report"].write_text("\n".join(lines), encoding="utf-8")
    return written


__all__ = ["METHODS", "NO_GRID", "refinement_table", "write_outputs"]
