"""The scaling study's files, written from its run table: the cell and exponent tables,
a log-log figure per axis and ``report.md``.

Every sentence on a method's growth is made from the fitted exponents
(:func:`studies.scaling.fit.growth_words`), never typed.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from studies import plots
from studies.report import environment, header_section, noise_mode_sentence, provenance
from studies.report.tables import (
    ReportTable,
    TableExports,
    format_count,
    format_ms,
    format_number,
    table_lines,
)
from studies.runner import RUN_OK, scenario
from studies.scaling.fit import (
    FIT_COLUMNS,
    FITTED_AGAINST,
    GROWTH_WORDS,
    LINEAR_BAND,
    axis_x,
    cell_table,
    fit_table,
    growth_class,
    growth_words,
)
from studies.scaling.plan import (
    HORIZON_AXIS,
    OBSTACLE_AXIS,
    OBSTACLE_OFFSET,
    OBSTACLE_RADIUS,
    START_CLEARANCE,
    ScalingPlan,
)

CELLS_FILE = "scaling.csv"
EXPONENTS_FILE = "exponents.csv"
REPORT_FILE = "report.md"
FIGURE_STEMS: dict[str, str] = {
    HORIZON_AXIS: "scaling-horizon",
    OBSTACLE_AXIS: "scaling-obstacles",
}
AXIS_LABELS: dict[str, str] = {
    HORIZON_AXIS: "horizon T [steps]",
    OBSTACLE_AXIS: "1 + obstacles",
}
VARIABLES: dict[str, str] = {HORIZON_AXIS: "T", OBSTACLE_AXIS: "1 + n"}
"""How each axis's variable is named in the report's sentences."""
_RICCATI = ("linear", "a Riccati recursion over the stages")
_CONDENSING = (
    "faster",
    "condensing (T^2 blocks) and a dense factor of the condensed Hessian (T^3)",
)
EXPECTED_IN_T: dict[str, tuple[str, str]] = {
    **dict.fromkeys(
        ("rti-hpipm", "rti-hpipm-c", "sqp-hpipm", "nlp-fatrop", "nlp-fatrop-c"), _RICCATI
    ),
    **dict.fromkeys(("rti-condensed-daqp", "rti-condensed-daqp-c"), _CONDENSING),
}
"""The growth in T that a method's structure predicts (a growth class of
:func:`~studies.scaling.fit.growth_class`, and why), for the methods built on it."""


def plot_axis(runs: pd.DataFrame, fits: pd.DataFrame, axis: str, out_dir: Path) -> Path | None:
    """The median step time of each cell against the axis, log-log, one line per
    controller in its colour and marker, its fit ``a * x^b`` dashed beside it; None when
    no run of the axis succeeded."""
    ok = runs[(runs["status"] == RUN_OK) & (runs["axis"] == axis)]
    if ok.empty:
        return None
    import matplotlib.pyplot as plt

    with plt.rc_context(plots.STYLE):
        fig, ax = plt.subplots(figsize=(6.0, 4.2))
        for name in dict.fromkeys(ok["controller"]):
            mine = ok[ok["controller"] == name].assign(_x=lambda f: axis_x(f, axis))
            cells = mine.groupby("_x")["step_time_median"].median().sort_index()
            style = plots.controller_style(str(name))
            fit = fits[(fits["controller"] == name) & (fits["axis"] == axis)]
            b = float(fit["b"].iloc[0]) if not fit.empty else math.nan
            label = f"{name} (b = {b:.2f})" if math.isfinite(b) else str(name)
            ax.plot(
                cells.index,
                cells.to_numpy() * 1e3,
                ls=style.linestyle,
                label=label,
                **style.marker_kwargs(5.0),
            )
            if math.isfinite(b):
                xs = np.geomspace(cells.index.min(), cells.index.max(), 20)
                a = float(fit["a"].iloc[0])
                ax.plot(xs, a * xs**b * 1e3, color=style.color, lw=0.8, ls=":", alpha=0.8)
        from matplotlib.ticker import LogLocator, NullFormatter, ScalarFormatter

        ax.set_xscale("log")
        ax.set_yscale("log")
        ticks = sorted(set(axis_x(ok, axis)))
        ax.set_xticks(ticks, [f"{t:g}" for t in ticks])
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.yaxis.set_major_locator(LogLocator(base=10.0, subs=(1.0, 2.0, 5.0)))
        ax.yaxis.set_major_formatter(ScalarFormatter())
        ax.yaxis.set_minor_formatter(NullFormatter())
        ax.set_xlabel(AXIS_LABELS[axis])
        ax.set_ylabel("median step time [ms]")
        ax.set_title(f"step time against {AXIS_LABELS[axis]}\n(median over seeds; dotted: a x^b)")
        ax.legend(fontsize=7)
        fig.tight_layout()
        return plots.save(fig, out_dir, FIGURE_STEMS[axis])[0]


def cells_report_table(cells: pd.DataFrame) -> ReportTable:
    header = (
        "controller",
        "axis",
        "T",
        "obstacles",
        "runs",
        "failed",
        "step median [ms]",
        "step p95 [ms]",
        "solve median [ms]",
        "solver-reported [ms]",
        "iterations",
    )
    rows = []
    for (name, axis, horizon, count), row in cells.iterrows():
        rows.append(
            [
                f"`{name}`",
                str(axis),
                str(horizon),
                str(count),
                format_count(row["runs"]),
                format_count(row["failed_runs"]),
                format_ms(row["step_time_median"]),
                format_ms(row["step_time_p95"]),
                format_ms(row["solve_time_median"]),
                format_ms(row["solver_reported_time_median"]),
                format_number(row["iterations_mean"], 1),
            ]
        )
    return ReportTable("cells", header, rows)


def _exponent(b: float, se: float) -> str:
    if not math.isfinite(b):
        return format_number(b)
    return f"{b:.2f} ± {se:.2f}" if math.isfinite(se) else f"{b:.2f}"


def exponents_report_table(fits: pd.DataFrame) -> ReportTable:
    header = ("controller", "family", "axis", "fitted against", "points", "b", "solve b")
    rows = [
        [
            f"`{row.controller}`",
            str(row.family),
            str(row.axis),
            str(row.fitted_against),
            str(row.points),
            _exponent(row.b, row.b_se),
            _exponent(row.solve_b, row.solve_b_se),
        ]
        for row in fits.itertuples()
    ]
    return ReportTable("exponents", header, rows)


def family_sentences(fits: pd.DataFrame, axis: str) -> list[str]:
    """One sentence per method family on ``axis``, each member's growth in words from
    its fitted exponent."""
    lines = []
    mine = fits[fits["axis"] == axis]
    variable = VARIABLES[axis]
    for family, group in mine.groupby("family", sort=False):
        parts = [
            f"`{row.controller}` {growth_words(row.b, row.b_se, variable)}"
            for row in group.itertuples()
        ]
        lines.append(f"- **{family}**: " + "; ".join(parts) + ".")
    return lines


def expectation_sentences(fits: pd.DataFrame) -> list[str]:
    """For each fitted method of :data:`EXPECTED_IN_T`: the growth in T its structure
    predicts against the fitted one of its step and of its solver call, and, where the
    step's differs, why the numbers say it does."""
    lines = []
    horizon = fits[fits["axis"] == HORIZON_AXIS]
    for row in horizon.itertuples():
        if row.controller not in EXPECTED_IN_T:
            continue
        expected, why = EXPECTED_IN_T[str(row.controller)]
        step, solve = growth_class(row.b), growth_class(row.solve_b)
        text = (
            f"- `{row.controller}`: {why}, so it should grow {GROWTH_WORDS[expected]} in T; "
            f"its step {growth_words(row.b, row.b_se, 'T')}, its solver call "
            f"{growth_words(row.solve_b, row.solve_b_se, 'T')}"
        )
        if step == expected:
            text += ": as expected."
        elif solve == expected:
            text += (
                ": the solver grows as expected, and the step "
                + ("more slowly" if row.b < row.solve_b else "faster")
                + ", because the rest of the step (building the solver's data and the "
                "Python around it) does not grow like the solve"
                + (
                    ", a cost per step that weighs most at short horizons."
                    if row.b < row.solve_b
                    else "."
                )
            )
        else:
            text += (
                ": not as expected, in the step nor in the solver call; at these horizons "
                "(up to the largest measured) the terms the structure predicts do not yet "
                "dominate the cost of the call."
            )
        lines.append(text)
    return lines


def _settings_lines(plan: ScalingPlan, runs: pd.DataFrame) -> list[str]:
    config = plan.config
    scen = scenario(config.scenario)
    low, high = LINEAR_BAND
    names = ", ".join(f"`{n}`" for n in dict.fromkeys(runs["controller"]))
    return [
        f"- scenario `{scen.name}`: {scen.description}",
        f"- controllers: {names}",
        f"- seeds {', '.join(map(str, config.seeds))} (the repeats); {config.steps()} steps "
        f"per episode; {noise_mode_sentence(scen.noise_for(config.noise_mode))}",
        f"- horizon axis: T in {', '.join(map(str, plan.horizons))}, on the scenario's own "
        f"{plan.scenario_obstacles} obstacle(s)",
        f"- obstacle axis: n in {', '.join(map(str, plan.obstacle_counts))} at T = "
        f"{plan.obstacle_horizon}, the scenario's obstacles replaced by n placed ones: "
        f"radius {OBSTACLE_RADIUS:g} m, evenly along one loop of the reference (obstacle k "
        f"of n at step round(P (k + 1) / (n + 1)), P the reference period), "
        f"{OBSTACLE_OFFSET:g} m beside it, left and right in turn, the other side where "
        f"the start would be nearer than {START_CLEARANCE:g} m",
        "- the fit: least squares of log(step time) on log(x) over every successful run "
        f"(the seeds pooled), x = {FITTED_AGAINST[HORIZON_AXIS]} or "
        f"{FITTED_AGAINST[OBSTACLE_AXIS]}; b ± its standard error; `about linearly` "
        f"means {low:g} <= b <= {high:g}",
    ]


def write_outputs(
    plan: ScalingPlan,
    runs: pd.DataFrame,
    out_dir: Path,
    command_line: Sequence[str],
    elapsed_s: float,
    make_plots: bool = True,
) -> dict[str, Path]:
    """The tables, figures and report into ``out_dir``; the files by role."""
    cells = cell_table(runs)
    fits = fit_table(runs)
    written = {
        "cells": out_dir / CELLS_FILE,
        "exponents": out_dir / EXPONENTS_FILE,
        "report": out_dir / REPORT_FILE,
    }
    cells.to_csv(written["cells"])
    fits[list(FIT_COLUMNS)].to_csv(written["exponents"], index=False)
    figures = {}
    if make_plots:
        for axis in (HORIZON_AXIS, OBSTACLE_AXIS):
            figure = plot_axis(runs, fits, axis, out_dir)
            if figure is not None:
                figures[axis] = figure
                written[f"figure-{axis}"] = figure
    exports = TableExports(written["report"])
    lines = header_section(
        "Scaling: cost against the horizon and the obstacles",
        environment(),
        provenance(command_line),
        elapsed_s,
        exports,
    )
    lines += ["## Settings", "", *_settings_lines(plan, runs), ""]
    lines += ["## Fitted exponents", "", "step_time ~ a * x^b per method and axis.", ""]
    lines += [*table_lines(exponents_report_table(fits), exports), ""]
    for axis, title in ((HORIZON_AXIS, "In the horizon"), (OBSTACLE_AXIS, "In the obstacles")):
        sentences = family_sentences(fits, axis)
        if sentences:
            lines += [f"### {title}", "", *sentences, ""]
        expectations = expectation_sentences(fits) if axis == HORIZON_AXIS else []
        if expectations:
            lines += ["Against what each structure-exploiting method's structure predicts:", ""]
            lines += [*expectations, ""]
        if axis in figures:
            lines += [f"![step time against {axis}]({figures[axis].name})", ""]
    failed = runs[runs["status"] != RUN_OK]
    if not failed.empty:
        first = failed.iloc[0]
        lines += [
            f"{len(failed)} of {len(runs)} runs failed (left out of the fits); first: "
            f"`{first['controller']}` {first['axis']} T = {first['horizon']}, "
            f"{first['n_obstacles']} obstacle(s), seed {first['seed']}: {first['error']}",
            "",
        ]
    lines += ["## Cells", "", "Per cell, the median over its seeds of each run's figure.", ""]
    lines += [*table_lines(cells_report_table(cells), exports), ""]
    exports.write()
    written["report"].write_text("\n".join(lines), encoding="utf-8")
    return written
