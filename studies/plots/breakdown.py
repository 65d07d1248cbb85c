"""Where a step's time goes: one stacked bar per controller, solver, problem fill/update and
the rest (Python overhead), from the summary's pooled medians
(:func:`studies.runner.summary.time_breakdown`).

Step times span three decades (the baseline and GPI about 0.02-0.05 ms, the cvxpy LTV QP
a few ms), and a stacked bar cannot be drawn on a log axis without distorting its parts.
So the figure has two panels on the same rows: the parts in ms on a linear axis, each bar
labelled with its total, and the same parts as shares of the step, where the fastest
controllers are as readable as the slowest."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.axes import Axes
from matplotlib.colors import to_rgb, to_rgba
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

from studies.plots.style import STYLE, controller_style, save
from studies.runner.summary import BREAKDOWN_PARTS, time_breakdown

PART_LABELS: dict[str, str] = {
    "solve": "solver",
    "build": "problem fill/update",
    "rest": "rest (Python overhead)",
}
"""The legend's words for each part of :data:`BREAKDOWN_PARTS`, in stacking order."""

SHARE_LABEL_MIN = 0.12
"""A share is written inside its segment when it is at least this large."""


def _part_style(color: str, part: str) -> dict[str, Any]:
    """Solver solid, fill hatched and pale, rest open: each controller keeps its colour."""
    if part == "solve":
        return {"facecolor": color, "edgecolor": color}
    if part == "build":
        return {"facecolor": to_rgba(color, 0.3), "edgecolor": color, "hatch": "////"}
    return {"facecolor": "white", "edgecolor": color}


def _text_colour(color: str) -> str:
    r, g, b = to_rgb(color)
    return "black" if 0.299 * r + 0.587 * g + 0.114 * b > 0.55 else "white"


def _stack(ax: Axes, rows: pd.DataFrame, column_suffix: str, scale: float) -> None:
    for position, (name, row) in enumerate(rows.iterrows()):
        color = controller_style(str(name)).color
        left = 0.0
        for key in BREAKDOWN_PARTS:
            width = float(row[f"{key}_{column_suffix}"]) * scale
            if not math.isfinite(width):
                continue
            ax.barh(position, width, left=left, height=0.62, lw=0.8, **_part_style(color, key))
            share = float(row[f"{key}_share"])
            if column_suffix == "share" and math.isfinite(share) and share >= SHARE_LABEL_MIN:
                ax.text(
                    left + width / 2,
                    position,
                    f"{100 * share:.0f} %",
                    ha="center",
                    va="center",
                    fontsize=7,
                    color=_text_colour(color) if key == "solve" else "black",
                )
            left += width


def _legend_handles() -> list[Patch | Line2D]:
    grey = "0.35"
    handles: list[Patch | Line2D] = [
        Patch(label=label, lw=0.8, **_part_style(grey, key)) for key, label in PART_LABELS.items()
    ]
    step = "median step (the parts' medians need not add up to it)"
    handles.append(Line2D([], [], color="k", marker="|", ms=9, mew=1.4, ls="none", label=step))
    return handles


def plot_time_breakdown(
    summary: pd.DataFrame,
    out_dir: Path,
    order: Sequence[str] | None = None,
    stem: str = "time_breakdown",
) -> list[Path]:
    """One stacked bar per controller: median solver, fill/update and rest time per warm
    step, in ms (left, with the median step marked and written beside the bar) and as
    shares of their sum (right). Controllers without a measured breakdown are named in a
    note, and so is every controller with steps whose rest was negative."""
    rows = time_breakdown(summary, order)
    names = list(rows.index)
    with plt.rc_context(STYLE):
        fig, axes = plt.subplots(
            1, 2, figsize=(10.0, 0.42 * max(len(names), 1) + 1.9), sharey=True,
            gridspec_kw={"width_ratios": (1.25, 1.0)},
        )  # fmt: skip
        absolute, shares = axes
        _stack(absolute, rows, "ms", 1.0)
        _stack(shares, rows, "share", 100.0)
        longest = float(np.nanmax(rows[["total_ms", "step_ms"]].to_numpy())) if names else 1.0
        for position, (_, row) in enumerate(rows.iterrows()):
            step = float(row["step_ms"])
            if not math.isfinite(step):
                continue
            absolute.plot(step, position, marker="|", ms=13, mew=1.4, color="k")
            absolute.text(
                max(step, float(row["total_ms"])) + 0.015 * longest,
                position,
                f"step {step:.3g} ms",
                va="center",
                ha="left",
                fontsize=7,
            )
        absolute.set_xlim(0.0, 1.25 * longest)
        absolute.set_xlabel("median time per warm step [ms] (linear)")
        absolute.set_title("Parts of a step")
        shares.set_xlim(0.0, 100.0)
        shares.set_xlabel("share of the step (sum of the parts' medians) [%]")
        shares.set_title("Shares, readable for the fastest controllers too")
        absolute.set_yticks(range(len(names)), names)
        absolute.set_ylim(-0.7, len(names) - 0.3)
        absolute.invert_yaxis()
        for ax in axes:
            ax.grid(axis="y", visible=False)
            ax.set_axisbelow(True)  # the grid behind the bars
        notes = [
            f"{name}: rest < 0 in {int(row['negative_rest_steps'])} warm steps (a timing bug; "
            "clipped at 0)"
            for name, row in rows.iterrows()
            if math.isfinite(row["negative_rest_steps"]) and row["negative_rest_steps"] > 0
        ]
        missing = [str(n) for n in (order if order is not None else summary.index)]
        missing = [n for n in missing if n in summary.index and n not in rows.index]
        if missing:
            notes.append("no breakdown measured: " + ", ".join(missing))
        if not names:
            absolute.text(0.5, 0.5, "no breakdown measured", transform=absolute.transAxes,
                          ha="center", va="center")  # fmt: skip
        fig.tight_layout()
        legend = fig.legend(
            handles=_legend_handles(),
            loc="upper center",
            bbox_to_anchor=(0.5, 0.0),
            ncol=4,
            frameon=False,
        )
        if notes:  # below the legend, where it cannot cover a bar
            fig.canvas.draw()
            bottom = legend.get_window_extent().transformed(fig.transFigure.inverted()).y0
            fig.text(0.5, bottom - 0.01, "\n".join(notes), ha="center", va="top", fontsize=7,
                     color="tab:red")  # fmt: skip
        return save(fig, out_dir, stem)
