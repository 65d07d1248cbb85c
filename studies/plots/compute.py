"""What the compute bought: step and solve time distributions, error against step time."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.axes import Axes
from matplotlib.axis import Axis
from matplotlib.patches import Rectangle
from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

from studies.plots.style import (
    STYLE,
    TIME_FLOOR_S,
    controller_style,
    present_names,
    save,
)


def plot_time_distributions(
    steps: pd.DataFrame,
    out_dir: Path,
    order: Sequence[str] | None = None,
    stem: str = "step_times",
) -> list[Path]:
    """Box plots of controller step time and solver time per controller, log scale."""
    names = present_names(steps, order)
    with plt.rc_context(STYLE):
        fig, axes = plt.subplots(1, 2, figsize=(8.0, 0.45 * len(names) + 1.6), sharey=True)
        for ax, column, title in (
            (axes[0], "step_time", "controller step time"),
            (axes[1], "solve_time", "solver time"),
        ):
            data, labels, shown = [], [], []
            for position, name in enumerate(names):
                values = steps.loc[steps["controller"] == name, column].to_numpy(dtype=float)
                values = values[values > TIME_FLOOR_S] * 1e3
                if values.size:
                    data.append(values)
                    labels.append(name)
                    shown.append(position)
            if data:
                boxes = ax.boxplot(
                    data,
                    positions=shown,
                    orientation="horizontal",
                    widths=0.6,
                    whis=(5, 95),
                    showfliers=True,
                    flierprops={"marker": ".", "ms": 2, "alpha": 0.4},
                    patch_artist=True,
                    medianprops={"color": "k"},
                )
                for patch, label in zip(boxes["boxes"], labels, strict=True):
                    patch.set_facecolor(controller_style(label).color)
                    patch.set_alpha(0.6)
            missing = [n for i, n in enumerate(names) if i not in shown]
            if missing:
                ax.text(
                    0.98,
                    0.02,
                    "no solver time: " + ", ".join(missing),
                    transform=ax.transAxes,
                    ha="right",
                    va="bottom",
                    fontsize=7,
                    color="0.3",
                )
            ax.set_xscale("log")
            ax.set_xlabel(f"{title} [ms] (whiskers p5-p95)")
            ax.set_title(title)
        axes[0].set_yticks(range(len(names)), names)
        axes[0].set_ylim(-0.7, len(names) - 0.3)
        axes[0].invert_yaxis()
        fig.tight_layout()
        return save(fig, out_dir, stem)


CLUSTER_RATIO = 1.1
"""Controllers within this factor of the best mean aligned error form the zoomed cluster."""


@dataclass(frozen=True)
class _ErrorPoint:
    name: str
    time_ms: float
    time_low_ms: float
    time_high_ms: float
    error: float
    error_std: float


def _error_points(runs: pd.DataFrame, summary: pd.DataFrame) -> list[_ErrorPoint]:
    points = []
    for name in summary.index:
        error = float(summary.loc[name, "aligned_error_trans_mean"])
        ok = runs[(runs["controller"] == name) & (runs["status"] == "ok")]
        medians = ok["step_time_median"].to_numpy(dtype=float) * 1e3
        if not np.isfinite(error) or medians.size == 0:
            continue
        std = float(summary.loc[name, "aligned_error_trans_std"])
        points.append(
            _ErrorPoint(
                name=str(name),
                time_ms=float(np.median(medians)),
                time_low_ms=float(medians.min()),
                time_high_ms=float(medians.max()),
                error=error,
                error_std=std if np.isfinite(std) else 0.0,
            )
        )
    return points


def _draw_error_points(
    ax: Axes, points: Sequence[_ErrorPoint], size: float, error_bars: bool = True
) -> None:
    for point in points:
        style = controller_style(point.name)
        ax.errorbar(
            point.time_ms,
            point.error,
            yerr=point.error_std if error_bars else None,
            xerr=[[point.time_ms - point.time_low_ms], [point.time_high_ms - point.time_ms]],
            capsize=2.5,
            elinewidth=0.9,
            ls="none",
            label=point.name,
            **style.marker_kwargs(size),
        )


def _label_points(ax: Axes, points: Sequence[_ErrorPoint]) -> None:
    """Name every point right of its time bar, moved up or down until it overlaps no other
    label, marker or bar.

    Greedy in display coordinates; label sizes are estimated from the text length, which
    is close enough at one font size."""
    ax.figure.canvas.draw()  # the axes' transform is final only once the limits are set
    to_display = ax.transData.transform
    scale = ax.figure.dpi / 72.0  # display pixels per point
    char_w, height, half_marker = 4.2 * scale, 8.0 * scale, 4.0 * scale
    Box = tuple[float, float, float, float]

    def free(box: Box, taken: Sequence[Box]) -> bool:
        return all(box[2] < o[0] or box[0] > o[2] or box[3] < o[1] or box[1] > o[3] for o in taken)

    taken: list[Box] = []
    for point in points:  # markers and their time bars are obstacles to every label
        low_x, y = to_display((point.time_low_ms, point.error))
        high_x, _ = to_display((point.time_high_ms, point.error))
        taken.append((low_x - half_marker, y - half_marker, high_x + half_marker, y + half_marker))
    for point in sorted(points, key=lambda p: (p.error, p.time_ms)):
        x, y = to_display((point.time_ms, point.error))
        bar_end, _ = to_display((point.time_high_ms, point.error))
        dx = (max(bar_end - x, 0.0) + half_marker) / scale + 2.0
        width = char_w * len(point.name)
        for dy in (0, 9, -9, 18, -18, 27, -27, 36, -36, 45, -45):
            left = x + dx * scale
            bottom = y + dy * scale - height / 2
            box = (left, bottom, left + width, bottom + height)
            if free(box, taken):
                break
        taken.append(box)
        ax.annotate(
            point.name,
            (point.time_ms, point.error),
            xytext=(dx, dy),
            textcoords="offset points",
            va="center",
            fontsize=7,
            color=controller_style(point.name).color,
            arrowprops={"arrowstyle": "-", "lw": 0.4, "color": "0.5"} if dy else None,
        )


def _plain_log_axis(axis: Axis) -> None:
    """Ticks at 1, 2 and 5 per decade written as plain numbers, no minor labels: the
    default labels the minor ticks of a short log range, and they overlap."""
    axis.set_major_locator(LogLocator(base=10.0, subs=(1.0, 2.0, 5.0)))
    axis.set_major_formatter(FuncFormatter(lambda value, _: f"{value:g}"))
    axis.set_minor_formatter(NullFormatter())


def _log_ticks(ax: Axes) -> None:
    ax.set_xscale("log")
    ax.set_yscale("log")
    _plain_log_axis(ax.xaxis)
    _plain_log_axis(ax.yaxis)


def plot_error_vs_time(
    runs: pd.DataFrame,
    summary: pd.DataFrame,
    out_dir: Path,
    floor: float | None = None,
    stem: str = "error_vs_time",
) -> list[Path]:
    """Aligned error (mean +/- std over seeds) against median step time, one point each.

    The controllers within :data:`CLUSTER_RATIO` of the best error (the CEC variants, at
    about 22 m on the full episode) sit within a few percent of each other; a second,
    linear panel zooms on them so that they can be told apart."""
    points = _error_points(runs, summary)
    best = min((p.error for p in points), default=math.nan)
    cluster = [p for p in points if p.error <= CLUSTER_RATIO * best]
    zoom = 2 <= len(cluster) < len(points)
    with plt.rc_context(STYLE):
        fig, axes = plt.subplots(
            1, 2 if zoom else 1, figsize=(10.0 if zoom else 6.0, 4.4), squeeze=False
        )
        ax = axes[0, 0]
        _draw_error_points(ax, points, 5.0)
        if floor is not None and floor > 0:
            ax.axhline(floor, color="k", ls=":", lw=1.0, label=f"noise floor {floor:.1f} m")
        _log_ticks(ax)
        ax.set_xlabel("median controller step time [ms] (bar: range over seeds)")
        ax.set_ylabel("aligned position error, sum over episode [m]")
        ax.set_title("Accuracy against compute (error bar: std over seeds)")
        if zoom:
            low = min(p.error - p.error_std for p in cluster)
            high = max(p.error + p.error_std for p in cluster)
            pad = 0.08 * (high - low)
            left = min(p.time_low_ms for p in cluster) / 1.3
            right = max(p.time_high_ms for p in cluster) * 1.3
            ax.add_patch(
                Rectangle((left, low - pad), right - left, high - low + 2 * pad,
                          fill=False, ec="0.4", ls="--", lw=0.8, zorder=0)
            )  # fmt: skip
            detail = axes[0, 1]
            # Without the std bars: every controller meets the same noise per seed, so the
            # seed-to-seed spread is common to all and would hide the differences.
            _draw_error_points(detail, cluster, 6.0, error_bars=False)
            detail.set_xscale("log")
            _plain_log_axis(detail.xaxis)
            detail.set_xlim(left, right)
            means_low = min(p.error for p in cluster)
            means_high = max(p.error for p in cluster)
            margin = 0.15 * max(means_high - means_low, 1e-3 * means_high)
            detail.set_ylim(means_low - margin, means_high + margin)
            _label_points(detail, cluster)
            detail.set_xlabel("median controller step time [ms] (bar: range over seeds)")
            detail.set_ylabel("aligned position error, sum over episode [m]")
            percent = round(100 * (CLUSTER_RATIO - 1))
            detail.set_title(
                f"Zoom: the {len(cluster)} controllers within {percent} % of the best "
                "(linear axis, means only)"
            )
        handles, labels = ax.get_legend_handles_labels()
        fig.tight_layout()
        fig.legend(
            handles,
            labels,
            loc="upper center",
            bbox_to_anchor=(0.5, 0.0),
            ncol=min(6, len(labels)),
            frameon=False,
        )
        return save(fig, out_dir, stem)
