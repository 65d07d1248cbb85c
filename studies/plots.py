"""Figures of a study, drawn from its tables alone (matplotlib, Agg backend).

Each figure is written as PNG (for the Markdown report) and PDF (for papers). Geometry is
drawn to scale: equal aspect, obstacles as circles, the map boundary as a frame.

Every controller has one style (colour, marker, line style) in every figure of every
study: :func:`controller_style` derives it from the controller's place in the registry and
its family, never from its position in one figure's list.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Rectangle
from matplotlib.ticker import LogLocator, NullFormatter, ScalarFormatter

import mpc_zoo.controllers as controllers
from mpc_zoo.model import Problem, noise_floor, reference

FORMATS: tuple[str, ...] = ("png", "pdf")
STYLE = {
    "font.size": 9,
    "axes.titlesize": 9,
    "axes.labelsize": 9,
    "legend.fontsize": 8,
    "xtick.labelsize": 8,
    "ytick.labelsize": 8,
    "axes.grid": True,
    "grid.alpha": 0.3,
    "savefig.dpi": 150,
    "savefig.bbox": "tight",
}
TIME_FLOOR_S = 1e-7
"""Times at or below this (a controller with no solver reports 0) are left off log axes."""

PALETTE: tuple[str, ...] = (
    # Slot i goes to the i-th registered controller (catalog order: baseline, the NLPs, the
    # RTI/SQP QPs, the cvxpy LTV QPs, GPI). tab10 first, so the headline controllers get
    # its familiar colours; the rest were picked greedily from the xkcd colours (lightness
    # 25-68, chroma >= 30) to be as far as possible, in CIE94 delta E, from those already
    # chosen; every pair is at least 12 apart. Reordered by hand so that neighbours in the
    # catalog (members of one family) never share a hue.
    "#000000",  # baseline-p
    "#1f77b4",  # nlp-ipopt
    "#ff7f0e",  # nlp-fatrop
    "#8f99fb",  # nlp-ipopt-rebuild
    "#d62728",  # rti-osqp
    "#17becf",  # rti-clarabel
    "#2ca02c",  # sqp-osqp
    "#e377c2",  # sqp-clarabel
    "#bcbd22",  # rti-daqp
    "#010fcc",  # rti-piqp
    "#840000",  # rti-quadprog
    "#137e6d",  # rti-scs
    "#9467bd",  # ltv-osqp
    "#6f6c0a",  # ltv-clarabel
    "#a00498",  # ltv-scs
    "#fe7b7c",  # ltv-ecos
    "#044a05",  # gpi
    "#8c564b",  # gpi-lookahead
    "#004577",  # gpi-fine
    "#820747",
)
MARKER_SHAPES: tuple[str, ...] = ("o", "s", "D", "^", "v", "<", ">", "p", "h", "P", "X", "*")
"""Slot i gets shape i mod 12, filled for the first 12 slots and open for the next 12, so
that (shape, fill) is unique over 24 slots: more than the palette's 20."""
FAMILY_LINESTYLES: dict[str, Any] = {
    "baseline": (0, (1, 1.5)),
    "cec-nlp": "-",
    "sqp": (0, (5, 1.5)),
    "cec-ltv": (0, (6, 1.5, 1.5, 1.5)),
    "gpi": (0, (2, 1.5, 2, 1.5, 6, 1.5)),
}
"""One line style per family, so that a family can be told apart even in greyscale."""

SETTING_UNITS: dict[str, str] = {
    "horizon": "steps",
    "margin": "m",
    "map_margin": "m",
    "margin_sigmas": "sigma",
    "margin_growth_steps": "steps",
    "dt": "s",
    "n_steps": "steps",
    "position_range": "m",
    "collision_margin": "m",
    "noise_scale": "x course sigma",
}
"""Units of the settings a sweep may vary; weights (Q, R, q), gamma and grid sizes have
none, and say so with "[-]"."""


@dataclass(frozen=True)
class SeriesStyle:
    """How one controller is drawn: the same in every figure."""

    color: str
    marker: str
    filled: bool
    linestyle: Any

    def marker_kwargs(self, size: float = 5.0) -> dict[str, Any]:
        """Keyword arguments for ``plot``/``errorbar`` that draw this marker."""
        return {
            "marker": self.marker,
            "ms": size,
            "mec": self.color,
            "mfc": self.color if self.filled else "none",
            "color": self.color,
        }


def _family(name: str) -> str:
    try:
        return controllers.spec(name).family
    except controllers.UnknownControllerError:
        return "other"


def _style_slot(name: str) -> int:
    registered = controllers.registered(include_benchmark=True)
    if name in registered:
        return registered.index(name)
    # Not registered (a table from elsewhere): a slot from the name itself, stable across
    # runs (crc32, not hash(), which Python salts per process). Its colour may repeat a
    # registered one; its (shape, fill) then differs from most.
    return len(PALETTE) + zlib.crc32(name.encode()) % len(PALETTE)


def controller_style(name: str) -> SeriesStyle:
    """The controller's colour, marker and line style, the same in every figure."""
    slot = _style_slot(name)
    return SeriesStyle(
        color=PALETTE[slot % len(PALETTE)],
        marker=MARKER_SHAPES[slot % len(MARKER_SHAPES)],
        filled=(slot // len(MARKER_SHAPES)) % 2 == 0,
        linestyle=FAMILY_LINESTYLES.get(_family(name), "-"),
    )


def setting_label(key: str) -> str:
    """An axis label for a swept setting, with its unit: ``horizon [steps]``."""
    return f"{key} [{SETTING_UNITS.get(key, '-')}]"


def save(fig: Figure, out_dir: Path, stem: str, formats: Sequence[str] = FORMATS) -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for fmt in formats:
        path = out_dir / f"{stem}.{fmt}"
        fig.savefig(path, format=fmt)
        paths.append(path)
    plt.close(fig)
    return paths


def _map_frame(problem: Problem) -> Rectangle:
    (x0, y0), (x1, y1) = problem.map_min, problem.map_max
    return Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, lw=0.8, ec="0.3", zorder=1)


def draw_scene(ax: Axes, problem: Problem, reference_label: str | None = "reference") -> None:
    """Map frame, obstacles and the full reference loop, to scale."""
    (x0, y0), (x1, y1) = problem.map_min, problem.map_max
    ax.add_patch(_map_frame(problem))
    for index, obstacle in enumerate(problem.obstacles):
        ax.add_patch(
            Circle(
                obstacle.center,
                obstacle.radius,
                fc="0.75",
                ec="0.2",
                lw=0.8,
                zorder=2,
                label="obstacle" if index == 0 else None,
            )
        )
    # one full loop; a reference that never repeats is drawn over one episode
    period = problem.reference_period
    loop = reference(problem, np.arange((period if period is not None else problem.n_steps) + 1))
    ax.plot(loop[:, 0], loop[:, 1], ls="--", lw=0.8, color="0.45", zorder=3, label=reference_label)
    pad = 0.2
    ax.set_xlim(x0 - pad, x1 + pad)
    ax.set_ylim(y0 - pad, y1 + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")


def _pick_seed(steps: pd.DataFrame, seed: int | None) -> int:
    seeds = sorted(steps["seed"].unique())
    if seed is None:
        return int(seeds[0])
    if seed not in seeds:
        raise ValueError(f"seed {seed} is not in the step table; seeds: {seeds}")
    return int(seed)


def _names(steps: pd.DataFrame, order: Sequence[str] | None) -> list[str]:
    names = list(order) if order is not None else list(dict.fromkeys(steps["controller"]))
    present = set(steps["controller"])
    return [n for n in names if n in present]


def _by_family(names: Sequence[str]) -> dict[str, list[str]]:
    """Names grouped by family, families in order of their first member."""
    families: dict[str, list[str]] = {}
    for name in names:
        families.setdefault(_family(name), []).append(name)
    return families


def _path(run: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    """The positions x_0 .. x_T of one run (sorted by t)."""
    xs = np.concatenate([run["x"].to_numpy()[:1], run["next_x"].to_numpy()])
    ys = np.concatenate([run["y"].to_numpy()[:1], run["next_y"].to_numpy()])
    return xs, ys


def _draw_path(
    ax: Axes,
    run: pd.DataFrame,
    problem: Problem,
    name: str,
    label: str,
    linestyle: Any | None = None,
) -> None:
    """One robot path, clipped to the map frame, its collisions and map exits marked."""
    style = controller_style(name)
    xs, ys = _path(run)
    # A path that leaves the map (the baseline does) would otherwise set the axes' extent
    # or run over the frame; it is cut at the map boundary and its exits are marked.
    frame = _map_frame(problem)
    frame.set_transform(ax.transData)  # a clip region in data coordinates, not drawn
    line_style = style.linestyle if linestyle is None else linestyle
    (line,) = ax.plot(xs, ys, lw=1.2, color=style.color, ls=line_style, zorder=4, label=label)
    line.set_clip_path(frame)
    lo, hi = np.array(problem.map_min), np.array(problem.map_max)
    inside = np.all((np.stack([xs, ys], -1) >= lo) & (np.stack([xs, ys], -1) <= hi), axis=-1)
    exits = np.flatnonzero(inside[:-1] & ~inside[1:])
    if exits.size:
        ex = np.clip(xs[exits + 1], lo[0], hi[0])
        ey = np.clip(ys[exits + 1], lo[1], hi[1])
        ax.plot(ex, ey, ">", ms=5, mfc="none", mec=style.color, zorder=6)
    hit = run["clearance"].to_numpy() < 0
    ax.plot(
        run["next_x"].to_numpy()[hit],
        run["next_y"].to_numpy()[hit],
        "x",
        ms=4,
        color="crimson",
        zorder=6,
    )


def _path_label(name: str, run: pd.DataFrame, problem: Problem) -> str:
    xs, ys = _path(run)
    lo, hi = np.array(problem.map_min), np.array(problem.map_max)
    points = np.stack([xs[1:], ys[1:]], -1)
    outside = int(np.any((points < lo) | (points > hi), axis=-1).sum())
    collisions = int((run["clearance"].to_numpy() < 0).sum())
    notes = [f"{collisions} collision step(s)"] if collisions else []
    notes += [f"{outside} step(s) off the map"] if outside else []
    return name + (f" ({', '.join(notes)})" if notes else "")


def _marker_legend_entries() -> list[Line2D]:
    return [
        Line2D([], [], ls="none", marker="o", ms=4, color="k", label="start"),
        Line2D([], [], ls="none", marker="x", ms=4, color="crimson", label="inside an obstacle"),
        Line2D([], [], ls="none", marker=">", ms=5, mfc="none", mec="k", label="leaves the map"),
    ]


def family_representatives(names: Sequence[str]) -> dict[str, str]:
    """The first controller of each family in ``names``: the one drawn for its family."""
    return {family: members[0] for family, members in _by_family(names).items()}


def plot_trajectories(
    steps: pd.DataFrame,
    problem: Problem,
    out_dir: Path,
    seed: int | None = None,
    order: Sequence[str] | None = None,
    stem: str = "trajectories",
    representatives: Mapping[str, str] | None = None,
    full_grid: bool = False,
) -> list[Path]:
    """One map with one representative controller per family overlaid, for one seed.

    ``representatives`` maps family to controller (default: each family's first member in
    ``order``). With ``full_grid``, the one-panel-per-controller figure is written as well
    (``<stem>_grid``); the overview's files come first in the returned list."""
    seed = _pick_seed(steps, seed)
    of_seed = steps[steps["seed"] == seed]
    names = _names(of_seed, order)
    if not names:
        raise ValueError(f"no steps for seed {seed}")
    chosen = dict(representatives or family_representatives(names))
    shown = [n for n in names if n in set(chosen.values())]
    n_steps = int(of_seed["t"].max()) + 1
    with plt.rc_context(STYLE):
        fig, ax = plt.subplots(figsize=(5.6, 6.4))
        draw_scene(ax, problem)
        for name in shown:
            run = of_seed[of_seed["controller"] == name].sort_values("t")
            family = _family(name)
            _draw_path(ax, run, problem, name, f"{family}: {_path_label(name, run, problem)}")
        first = of_seed[of_seed["controller"] == shown[0]].sort_values("t")
        ax.plot(first["x"].iloc[0], first["y"].iloc[0], "o", ms=4, color="k", zorder=7)
        handles, _ = ax.get_legend_handles_labels()
        ax.legend(
            handles=handles + _marker_legend_entries(),
            loc="upper center",
            bbox_to_anchor=(0.5, -0.1),
            ncol=2,
            frameon=False,
        )
        ax.set_title(f"Closed-loop paths, one controller per family (seed {seed}, {n_steps} steps)")
        paths = save(fig, out_dir, stem)
    if full_grid:
        paths += plot_trajectory_grid(steps, problem, out_dir, seed, names, f"{stem}_grid")
    return paths


def plot_trajectory_grid(
    steps: pd.DataFrame,
    problem: Problem,
    out_dir: Path,
    seed: int | None = None,
    order: Sequence[str] | None = None,
    stem: str = "trajectories_grid",
) -> list[Path]:
    """One panel per controller: its path for one seed over the reference and obstacles."""
    seed = _pick_seed(steps, seed)
    of_seed = steps[steps["seed"] == seed]
    names = _names(of_seed, order)
    if not names:
        raise ValueError(f"no steps for seed {seed}")
    ncols = min(4, len(names))
    nrows = math.ceil(len(names) / ncols)
    with plt.rc_context(STYLE):
        fig, axes = plt.subplots(
            nrows,
            ncols,
            figsize=(2.5 * ncols, 2.6 * nrows + 0.5),
            squeeze=False,
            sharex=True,
            sharey=True,
        )
        for ax, name in zip(axes.flat, names, strict=False):
            run = of_seed[of_seed["controller"] == name].sort_values("t")
            draw_scene(ax, problem)
            # one controller per panel: the family's line style is not needed to tell it
            _draw_path(ax, run, problem, name, "robot", linestyle="-")
            ax.plot(run["x"].iloc[0], run["y"].iloc[0], "o", ms=3, color="k", zorder=7)
            ax.set_title(_path_label(name, run, problem), fontsize=7)
        for index, ax in enumerate(axes.flat):
            if index >= len(names):
                ax.set_visible(False)
                continue
            # x labels on the lowest shown panel of each column, y labels on the first
            lowest = index + ncols >= len(names)
            ax.tick_params(labelbottom=lowest, labelleft=index % ncols == 0)
            ax.set_xlabel("x [m]" if lowest else "")
            ax.set_ylabel("y [m]" if index % ncols == 0 else "")
        fig.suptitle(f"Closed-loop paths of every controller (seed {seed})")
        height = 2.6 * nrows + 0.5
        fig.tight_layout(rect=(0.0, 0.0, 1.0, 1.0 - 0.3 / height))  # room for the title
        handles = [
            Line2D([], [], ls="--", lw=0.8, color="0.45", label="reference"),
            *_marker_legend_entries(),
        ]
        fig.legend(
            handles=handles,
            loc="upper center",
            bbox_to_anchor=(0.5, 0.0),
            ncol=len(handles),
            frameon=False,
        )
        return save(fig, out_dir, stem)


def _error_by_step(steps: pd.DataFrame, name: str) -> pd.DataFrame:
    """The position error of one controller as a (t x seed) table."""
    mine = steps[steps["controller"] == name]
    return mine.pivot_table(index="t", columns="seed", values="pos_error", aggfunc="first")


def _comparison_groups(names: Sequence[str]) -> list[tuple[str, list[str]]]:
    """Families as panels; when every family has a single member, one panel of all."""
    families = _by_family(names)
    if all(len(members) == 1 for members in families.values()):
        return [("all controllers", list(names))]
    return list(families.items())


def plot_position_error(
    steps: pd.DataFrame,
    problem: Problem,
    out_dir: Path,
    order: Sequence[str] | None = None,
    noise_scale: float = 1.0,
    stem: str = "position_error",
) -> list[Path]:
    """Aligned position error ||p_{t+1} - r_{t+1}|| over time, one row per family.

    Left: the mean over seeds (10-90 % band for families of up to three). Right: each
    member's difference to the family's first member, paired by seed and step, so that
    controllers whose error curves lie on top of each other can still be told apart; the
    legend gives the mean absolute difference."""
    names = _names(steps, order)
    groups = _comparison_groups(names)
    per_step_floor = noise_floor(problem) / problem.n_steps * noise_scale
    n_seeds_total = steps["seed"].nunique()
    with plt.rc_context(STYLE):
        fig, axes = plt.subplots(
            len(groups),
            2,
            figsize=(10.0, 0.7 + 2.0 * len(groups)),
            sharex=True,
            squeeze=False,
            gridspec_kw={"width_ratios": (3, 2)},
        )
        for row, (group, members) in enumerate(groups):
            _error_panel(axes[row, 0], steps, problem, members, per_step_floor, group)
            _difference_panel(axes[row, 1], steps, problem, members)
        for ax in axes[1:, 0]:
            ax.sharey(axes[0, 0])
        axes[-1, 0].set_xlabel("time [s]")
        axes[-1, 1].set_xlabel("time [s]")
        band = ", bands: 10-90 % over seeds" if n_seeds_total > 1 else ""
        fig.suptitle(f"Aligned position error (mean over {n_seeds_total} seed(s){band})")
        fig.tight_layout()
        return save(fig, out_dir, stem)


MARKS_PER_CURVE = 8
"""Markers on a time curve: curves that coincide still show every member's markers, placed
at staggered steps."""


def _staggered(position: int, count: int, n_points: int) -> tuple[int, int]:
    """``markevery`` for the position-th of count curves over n_points points."""
    every = max(1, n_points // MARKS_PER_CURVE)
    return (every * position // max(count, 1), every)


def _error_panel(
    ax: Axes,
    steps: pd.DataFrame,
    problem: Problem,
    members: Sequence[str],
    per_step_floor: float,
    title: str,
) -> None:
    banded = len(members) <= 3  # more bands than that hide each other
    for position, name in enumerate(members):
        style = controller_style(name)
        table = _error_by_step(steps, name)
        t = table.index.to_numpy() * problem.dt
        mean = table.mean(axis=1).to_numpy()
        ax.plot(
            t,
            mean,
            lw=1.1,
            ls=style.linestyle,
            label=name,
            markevery=_staggered(position, len(members), len(t)),
            **style.marker_kwargs(3.5),
        )
        if banded and table.shape[1] > 1:
            low, high = table.quantile(0.1, axis=1), table.quantile(0.9, axis=1)
            ax.fill_between(t, low.to_numpy(), high.to_numpy(), color=style.color, alpha=0.15)
    if per_step_floor > 0:
        ax.axhline(per_step_floor, color="k", ls=":", lw=1.0, label="noise floor")
        ax.annotate(
            f"noise floor {per_step_floor:.3f} m/step",
            (0.0, per_step_floor),
            xycoords=("axes fraction", "data"),
            xytext=(2, -9),
            textcoords="offset points",
            fontsize=7,
        )
    ax.set_yscale("log")
    ax.set_ylabel("position error [m]")
    ax.set_title(title, loc="left", fontsize="medium")


def _difference_panel(
    ax: Axes, steps: pd.DataFrame, problem: Problem, members: Sequence[str]
) -> None:
    reference_name = members[0]
    base = _error_by_step(steps, reference_name)
    ref_style = controller_style(reference_name)
    ax.axhline(0.0, color=ref_style.color, ls=ref_style.linestyle, lw=1.1, label=reference_name)
    for position, name in enumerate(members[1:], start=1):
        style = controller_style(name)
        table = _error_by_step(steps, name)
        # paired by (t, seed): the noise is common to both (crn), the difference is the
        # controllers' own
        difference = (table - base).dropna(how="all")
        mean = difference.mean(axis=1)
        mean_abs = float(np.nanmean(np.abs(difference.to_numpy())))
        ax.plot(
            mean.index.to_numpy() * problem.dt,
            mean.to_numpy(),
            lw=1.0,
            ls=style.linestyle,
            label=f"{name} (mean |diff| {mean_abs:.2g} m)",
            markevery=_staggered(position, len(members), len(mean)),
            **style.marker_kwargs(3.5),
        )
    if len(members) == 1:
        ax.text(0.5, 0.5, "one member: nothing to compare", ha="center", va="center",
                transform=ax.transAxes, fontsize=7, color="0.3")  # fmt: skip
        ax.tick_params(labelleft=False)
    ax.set_ylabel(f"minus {reference_name} [m]")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0, fontsize=7)


def plot_time_distributions(
    steps: pd.DataFrame,
    out_dir: Path,
    order: Sequence[str] | None = None,
    stem: str = "step_times",
) -> list[Path]:
    """Box plots of controller step time and solver time per controller, log scale."""
    names = _names(steps, order)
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


def _log_ticks(ax: Axes) -> None:
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.yaxis.set_major_locator(LogLocator(base=10.0, subs=(1.0, 2.0, 5.0)))
    ax.yaxis.set_major_formatter(ScalarFormatter())
    ax.yaxis.set_minor_formatter(NullFormatter())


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
            detail.xaxis.set_major_locator(LogLocator(base=10.0, subs=(1.0, 2.0, 5.0)))
            detail.xaxis.set_major_formatter(ScalarFormatter())
            detail.xaxis.set_minor_formatter(NullFormatter())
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


def animate_rollout(
    steps: pd.DataFrame,
    problem: Problem,
    path: Path,
    controller: str,
    seed: int,
    fps: int = 12,
    stride: int = 2,
) -> Path:
    """A GIF of one rollout: the robot with its heading, its trail and the reference point."""
    from matplotlib.animation import FuncAnimation, PillowWriter

    run = steps[(steps["controller"] == controller) & (steps["seed"] == seed)].sort_values("t")
    if run.empty:
        raise ValueError(f"no steps for controller {controller!r} seed {seed}")
    xs, ys = _path(run)
    th = np.concatenate([run["theta"].to_numpy()[:1], run["next_theta"].to_numpy()])
    refs = reference(problem, np.arange(len(xs)))
    frames = list(range(0, len(xs), stride))
    color = controller_style(controller).color
    with plt.rc_context({**STYLE, "savefig.bbox": None}):
        fig, ax = plt.subplots(figsize=(4.2, 4.8), dpi=90)
        draw_scene(ax, problem)
        (trail,) = ax.plot([], [], lw=1.2, color=color, label="robot")
        # grey, not a colour of the palette: the reference is no controller
        (ref_dot,) = ax.plot([], [], "*", ms=8, color="0.35", label="reference r_t")
        arrow = ax.quiver(
            [xs[0]],
            [ys[0]],
            [math.cos(th[0])],
            [math.sin(th[0])],
            color=color,
            scale=12,
            width=0.012,
            zorder=6,
        )
        title = ax.set_title("")
        # below the map, never over it: the robot passes every corner of the map
        fig.subplots_adjust(left=0.14, right=0.97, top=0.93, bottom=0.2)
        handles, labels = ax.get_legend_handles_labels()
        fig.legend(handles, labels, loc="lower center", ncol=2, frameon=False)

        def update(k: int) -> tuple[object, ...]:
            trail.set_data(xs[: k + 1], ys[: k + 1])
            ref_dot.set_data([refs[k, 0]], [refs[k, 1]])
            arrow.set_offsets([[xs[k], ys[k]]])
            arrow.set_UVC([math.cos(th[k])], [math.sin(th[k])])
            title.set_text(f"{controller}, seed {seed}: t = {k * problem.dt:5.1f} s")
            return trail, ref_dot, arrow, title

        animation = FuncAnimation(fig, update, frames=frames, blit=False)
        path.parent.mkdir(parents=True, exist_ok=True)
        animation.save(path, writer=PillowWriter(fps=fps))
        plt.close(fig)
    return path
