"""The suite's written outputs: the tables as CSV, the figures (PNG and PDF) and the
Markdown report, whose every table is also written as CSV and LaTeX under ``tables/``
(:class:`~studies.report.tables.TableExports`)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pandas as pd

from mpc_zoo.fileio import replaced_atomically
from mpc_zoo.metrics import shared_weights_text
from studies.report.tables import ReportTable, TableExports, table_lines
from studies.suite.figures import plot_heatmap, plot_thumbnails
from studies.suite.plan import SuitePlan
from studies.suite.scoring import (
    ERROR_SHIFT,
    TIME_SHIFT,
    aggregate_table,
    per_scenario_table,
    scenario_table,
)

PER_SCENARIO_FILE = "per_scenario.csv"
AGGREGATE_FILE = "aggregate.csv"
SCENARIOS_FILE = "scenarios.csv"
SKIPPED_FILE = "skipped.csv"
REPORT_FILE = "suite.md"
HEATMAP_STEM = "heatmap"
THUMBNAILS_STEM = "thumbnails"


def _number(value: Any, digits: int = 2) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def _table(name: str, frame: pd.DataFrame, columns: Sequence[tuple[str, str, int]]) -> ReportTable:
    """``frame``'s ``columns`` (column, title, decimals; decimals < 0: a name in code)."""
    rows = [
        [_number(row[c], d) if d >= 0 else f"`{row[c]}`" for c, _, d in columns]
        for _, row in frame.iterrows()
    ]
    return ReportTable(name, [title for _, title, _ in columns], rows)


def _figure_lines(title: str, figure: Path) -> list[str]:
    """A figure, linked by name (it lies beside the report), with its PDF where written."""
    pdf = figure.with_suffix(".pdf")
    extra = f" ([PDF]({pdf.name}))" if pdf.exists() else ""
    return [f"![{title}]({figure.name}){extra}", ""]


AGGREGATE_COLUMNS = (
    ("controller", "controller", -1),
    ("family", "family", 0),
    ("success_rate", "success rate", 2),
    ("error_ratio_sgm", f"aligned error / best (SGM, shift {ERROR_SHIFT:g})", 2),
    ("shared_cost_ratio_sgm", f"shared cost / best (SGM, shift {ERROR_SHIFT:g})", 2),
    ("step_median_ratio_sgm", f"median step time / best (SGM, shift {TIME_SHIFT:g})", 2),
    ("step_p95_ratio_sgm", f"p95 step time / best (SGM, shift {TIME_SHIFT:g})", 2),
    ("scenarios", "scenarios", 0),
    ("skipped", "skipped", 0),
)
SCENARIO_COLUMNS = (
    ("controller", "controller", -1),
    ("success_rate", "success", 2),
    ("aligned_error", "aligned error", 1),
    ("aligned_error_std", "± std", 1),
    ("error_ratio", "/ best", 2),
    ("shared_cost", "shared cost", 2),
    ("shared_cost_ratio", "/ best", 2),
    ("collision_steps", "collision steps", 0),
    ("failed_steps", "failed steps", 0),
    ("run_failures", "failed runs", 0),
    ("step_median_ms", "step median [ms]", 3),
    ("step_p95_ms", "step p95 [ms]", 3),
)


def write_report(
    path: Path,
    plan: SuitePlan,
    per_scenario: pd.DataFrame,
    aggregate: pd.DataFrame,
    figures: dict[str, Path],
    elapsed_s: float,
    command_line: Sequence[str],
) -> Path:
    config = plan.config
    exports = TableExports(path)
    length = (
        "each scenario's own episode length"
        if config.n_steps is None
        else f"{config.n_steps} steps per episode"
    )
    lines = [
        f"# mpc_zoo scenario suite `{plan.suite}`",
        "",
        f"Command: `{' '.join(command_line)}`",
        "",
        f"{len(plan.scenarios)} scenarios, seeds {', '.join(map(str, config.seeds))}, "
        f"{length}, "
        f"noise mode `{config.noise_mode}` unless a scenario fixes its own; "
        f"{len(plan.tasks)} runs, {len(plan.skipped)} controller/scenario pairs skipped; "
        f"{elapsed_s:.0f} s with executor `{config.executor}` ({config.jobs} job(s)).",
        "",
        "## Aggregate",
        "",
        "Success: an episode with no collision, no failed step and no failed run. The shared "
        "cost is the discounted cost under the weights the default controllers minimise "
        f"({shared_weights_text()}), from t = 0. Ratios are "
        "to the best controller on each scenario (aligned error; shared cost; median and p95 "
        "step time, "
        "each the median over the seeds), combined over scenarios by the shifted geometric "
        "mean `SGM = prod(r + s)^(1/n) - s` with the shift `s` in the header. A scenario on "
        "which every run of a controller failed counts with the worst ratio seen there; "
        "skipped pairs do not count. Timings are wall-clock on a shared machine.",
        "",
        *table_lines(_table("aggregate", aggregate, AGGREGATE_COLUMNS), exports),
        "",
    ]
    for title, figure in figures.items():
        lines += _figure_lines(title, figure)
    if plan.skipped:
        lines += ["## Skipped (by design, not failures)", ""]
        lines += [f"- `{s.controller}` on `{s.scenario}`: {s.reason}" for s in plan.skipped]
        lines.append("")
    lines += ["## Per scenario", ""]
    descriptions = {s.name: s for s in plan.scenarios}
    for scen, table in per_scenario[per_scenario["skipped"] == ""].groupby("scenario", sort=False):
        info = descriptions[str(scen)]
        lines += [
            f"### `{scen}`",
            "",
            f"{info.description} (reference `{info.problem.reference.kind}`, "
            f"{len(info.problem.obstacles)} obstacle(s), dt {info.problem.dt:g} s, "
            f"plant noise x{info.noise_scale:g}).",
            "",
            *table_lines(_table(f"scenario-{scen}", table, SCENARIO_COLUMNS), exports),
            "",
        ]
        failed = table[table["first_error"] != ""]
        lines += [
            f"- `{r.controller}` failed runs, first: {r.first_error}" for r in failed.itertuples()
        ]
        if not failed.empty:
            lines.append("")
    exports.write()  # first: the report links these files
    with replaced_atomically(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def write_outputs(
    plan: SuitePlan,
    runs: pd.DataFrame,
    steps: pd.DataFrame,
    out_dir: Path,
    elapsed_s: float,
    command_line: Sequence[str],
    make_plots: bool = True,
) -> dict[str, Path]:
    """The tables, figures and report of a finished suite study."""
    order = list(plan.config.controller_names())
    per_scenario = per_scenario_table(runs, plan.skipped)
    aggregate = aggregate_table(per_scenario, order)
    written = {
        "per_scenario": out_dir / PER_SCENARIO_FILE,
        "aggregate": out_dir / AGGREGATE_FILE,
        "scenarios": out_dir / SCENARIOS_FILE,
        "skipped": out_dir / SKIPPED_FILE,
    }
    per_scenario.to_csv(written["per_scenario"], index=False)
    aggregate.to_csv(written["aggregate"], index=False)
    scenario_table(plan.scenarios, plan.config.n_steps).to_csv(written["scenarios"], index=False)
    pd.DataFrame(
        [vars(s) for s in plan.skipped], columns=["controller", "scenario", "reason"]
    ).to_csv(written["skipped"], index=False)
    figures: dict[str, Path] = {}
    if make_plots and not per_scenario.empty:
        figures["Aligned error relative to the best, per scenario"] = plot_heatmap(
            per_scenario, order, out_dir / f"{HEATMAP_STEM}.png"
        )
        if not steps.empty:
            seed = int(plan.config.seeds[0])
            figures[f"Trajectories, seed {seed}"] = plot_thumbnails(
                steps,
                plan.scenarios,
                order,
                seed,
                out_dir / f"{THUMBNAILS_STEM}.png",
                plan.config.n_steps,
            )
    written.update({f"figure:{k}": v for k, v in figures.items()})
    written["report"] = write_report(
        out_dir / REPORT_FILE, plan, per_scenario, aggregate, figures, elapsed_s, command_line
    )
    return written
