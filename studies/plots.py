"""Figures of a study, drawn from its tables alone (matplotlib, Agg backend).

Each figure is written as PNG (for the Markdown report) and PDF (for papers). Geometry is
drawn to scale: equal aspect, obstacles as circles, the map boundary as a frame.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.axes import Axes
from matplotlib.figure import Figure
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


def _palette() -> list[tuple[float, ...]]:
    # saturated qualitative colours only: tab20's pale half vanishes on white
    colors: list[tuple[float, ...]] = []
    for name in ("tab10", "Dark2", "Set1"):
        cmap = plt.get_cmap(name)
        colors.extend(cmap(i) for i in range(cmap.N))
    return colors


MARKERS = "osD^v<>ph*"


def _colors(names: Sequence[str]) -> dict[str, tuple[float, ...]]:
    palette = _palette()
    return {name: palette[i % len(palette)] for i, name in enumerate(names)}


def save(fig: Figure, out_dir: Path, stem: str, formats: Sequence[str] = FORMATS) -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for fmt in formats:
        path = out_dir / f"{stem}.{fmt}"
        fig.savefig(path, format=fmt)
        paths.append(path)
    plt.close(fig)
    return paths


def draw_scene(ax: Axes, problem: Problem, reference_label: str | None = "reference") -> None:
    """Map frame, obstacles and the full reference loop, to scale."""
    (x0, y0), (x1, y1) = problem.map_min, problem.map_max
    ax.add_patch(
        Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, lw=0.8, ec="0.3", ls="-", zorder=1)
    )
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
    loop = reference(problem, np.arange(problem.reference.period + 1))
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


def plot_trajectories(
    steps: pd.DataFrame,
    problem: Problem,
    out_dir: Path,
    seed: int | None = None,
    order: Sequence[str] | None = None,
    stem: str = "trajectories",
) -> list[Path]:
    """One panel per controller: its path for one seed over the reference and obstacles."""
    seed = _pick_seed(steps, seed)
    names = list(order) if order is not None else list(steps["controller"].unique())
    names = [n for n in names if ((steps["controller"] == n) & (steps["seed"] == seed)).any()]
    if not names:
        raise ValueError(f"no steps for seed {seed}")
    colors = _colors(names)
    ncols = min(3, len(names))
    nrows = math.ceil(len(names) / ncols)
    with plt.rc_context(STYLE):
        fig, axes = plt.subplots(
            nrows, ncols, figsize=(3.1 * ncols, 3.1 * nrows + 0.4), squeeze=False
        )
        for ax, name in zip(axes.flat, names, strict=False):
            run = steps[(steps["controller"] == name) & (steps["seed"] == seed)].sort_values("t")
            draw_scene(ax, problem)
            path_x = np.concatenate([run["x"].to_numpy()[:1], run["next_x"].to_numpy()])
            path_y = np.concatenate([run["y"].to_numpy()[:1], run["next_y"].to_numpy()])
            ax.plot(path_x, path_y, lw=1.3, color=colors[name], zorder=4, label="robot")
            ax.plot(path_x[0], path_y[0], "o", ms=4, color="k", zorder=5, label="start")
            hit = run["clearance"].to_numpy() < 0
            ax.plot(
                run["next_x"].to_numpy()[hit],
                run["next_y"].to_numpy()[hit],
                "x",
                ms=4,
                color="crimson",
                zorder=6,
                label="inside an obstacle",
            )
            ax.set_title(f"{name}: {int(hit.sum())} collision step(s)")
        for ax in list(axes.flat)[len(names) :]:
            ax.set_visible(False)
        handles, labels = axes.flat[0].get_legend_handles_labels()
        fig.suptitle(
            f"Closed-loop trajectories against the Lissajous reference "
            f"(seed {seed}, {int(steps['t'].max()) + 1} steps)",
            y=1.0,
        )
        fig.tight_layout()
        fig.legend(
            handles,
            [("robot (colour per controller)" if lab == "robot" else lab) for lab in labels],
            loc="upper center",
            bbox_to_anchor=(0.5, 0.0),
            ncol=len(labels),
            frameon=False,
        )
        return save(fig, out_dir, stem)


def _family(name: str) -> str:
    try:
        return controllers.spec(name).family
    except controllers.UnknownControllerError:
        return "other"


def plot_position_error(
    steps: pd.DataFrame,
    problem: Problem,
    out_dir: Path,
    order: Sequence[str] | None = None,
    noise_scale: float = 1.0,
    stem: str = "position_error",
) -> list[Path]:
    """Aligned position error ||p_{t+1} - r_{t+1}|| over time: mean over seeds and the
    10-90 % band.

    With more than a few controllers, one panel per family (shared axes), so that the
    lines of one family can be told apart and the families compared."""
    names = list(order) if order is not None else list(steps["controller"].unique())
    names = [n for n in names if (steps["controller"] == n).any()]
    colors = _colors(names)
    families: dict[str, list[str]] = {}
    for name in names:
        families.setdefault(_family(name), []).append(name)
    panels = list(families.items()) if len(names) > 5 else [("", names)]
    per_step_floor = noise_floor(problem) / problem.n_steps * noise_scale
    n_seeds_total = steps["seed"].nunique()
    with plt.rc_context(STYLE):
        fig, axes = plt.subplots(
            len(panels),
            1,
            figsize=(7.0, 0.6 + 2.1 * len(panels)),
            sharex=True,
            sharey=True,
            squeeze=False,
        )
        for ax, (family, members) in zip(axes[:, 0], panels, strict=True):
            banded = len(members) <= 4  # more bands than that hide each other
            for name in members:
                by_t = steps[steps["controller"] == name].groupby("t")["pos_error"]
                t = by_t.mean().index.to_numpy() * problem.dt
                ax.plot(t, by_t.mean().to_numpy(), lw=1.1, color=colors[name], label=name)
                if banded and int(by_t.count().max()) > 1:
                    ax.fill_between(
                        t,
                        by_t.quantile(0.1).to_numpy(),
                        by_t.quantile(0.9).to_numpy(),
                        color=colors[name],
                        alpha=0.15,
                    )
            if per_step_floor > 0:
                ax.axhline(
                    per_step_floor,
                    color="k",
                    ls=":",
                    lw=1.0,
                    label=f"noise floor {per_step_floor:.3f} m/step",
                )
            ax.set_yscale("log")
            ax.set_ylabel("position error [m]")
            if family:
                ax.set_title(family, loc="left", fontsize="medium")
            ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
        axes[-1, 0].set_xlabel("time [s]")
        banded_panels = [len(m) <= 4 for _, m in panels]
        band = ""
        if n_seeds_total > 1 and any(banded_panels):
            where = "" if all(banded_panels) else " where shown"
            band = f", bands{where}: 10-90 % over seeds"
        fig.suptitle(f"Aligned position error (mean over {n_seeds_total} seed(s){band})")
        fig.tight_layout()
        return save(fig, out_dir, stem)


def plot_time_distributions(
    steps: pd.DataFrame,
    out_dir: Path,
    order: Sequence[str] | None = None,
    stem: str = "step_times",
) -> list[Path]:
    """Box plots of controller step time and solver time per controller, log scale."""
    names = list(order) if order is not None else list(steps["controller"].unique())
    names = [n for n in names if (steps["controller"] == n).any()]
    colors = _colors(names)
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
                    patch.set_facecolor(colors[label])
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


def plot_error_vs_time(
    runs: pd.DataFrame,
    summary: pd.DataFrame,
    out_dir: Path,
    floor: float | None = None,
    stem: str = "error_vs_time",
) -> list[Path]:
    """Aligned error (mean +/- std over seeds) against median step time, one point each."""
    names = [n for n in summary.index if np.isfinite(summary.loc[n, "aligned_error_trans_mean"])]
    colors = _colors(list(summary.index))
    markers = {n: MARKERS[i % len(MARKERS)] for i, n in enumerate(summary.index)}
    with plt.rc_context(STYLE):
        fig, ax = plt.subplots(figsize=(6.0, 4.0))
        for name in names:
            ok = runs[(runs["controller"] == name) & (runs["status"] == "ok")]
            step_medians = ok["step_time_median"].to_numpy(dtype=float) * 1e3
            x = float(np.median(step_medians))
            xerr = np.array([[x - step_medians.min()], [step_medians.max() - x]])
            y = float(summary.loc[name, "aligned_error_trans_mean"])
            yerr = float(summary.loc[name, "aligned_error_trans_std"])
            ax.errorbar(
                x,
                y,
                yerr=yerr,
                xerr=xerr,
                fmt=markers[name],
                ms=5,
                capsize=3,
                color=colors[name],
                label=name,
            )
            if len(names) <= 6:  # beyond that, labels collide: the legend names them
                offset = (6, 5 - 10 * (names.index(name) % 3))
                ax.annotate(name, (x, y), textcoords="offset points", xytext=offset, fontsize=7)
        if floor is not None and floor > 0:
            ax.axhline(floor, color="k", ls=":", lw=1.0, label=f"noise floor {floor:.1f} m")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.yaxis.set_major_locator(LogLocator(base=10.0, subs=(1.0, 2.0, 5.0)))
        ax.yaxis.set_major_formatter(ScalarFormatter())
        ax.yaxis.set_minor_formatter(NullFormatter())
        ax.set_xlabel("median controller step time [ms] (bar: range over seeds)")
        ax.set_ylabel("aligned position error, sum over episode [m]")
        ax.set_title("Accuracy against compute (error bar: std over seeds)")
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
        fig.tight_layout()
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
    xs = np.concatenate([run["x"].to_numpy()[:1], run["next_x"].to_numpy()])
    ys = np.concatenate([run["y"].to_numpy()[:1], run["next_y"].to_numpy()])
    th = np.concatenate([run["theta"].to_numpy()[:1], run["next_theta"].to_numpy()])
    refs = reference(problem, np.arange(len(xs)))
    frames = list(range(0, len(xs), stride))
    with plt.rc_context({**STYLE, "savefig.bbox": None}):
        fig, ax = plt.subplots(figsize=(4.2, 4.2), dpi=90)
        draw_scene(ax, problem)
        (trail,) = ax.plot([], [], lw=1.2, color="tab:blue", label="robot")
        (ref_dot,) = ax.plot([], [], "o", ms=5, color="tab:orange", label="reference r_t")
        arrow = ax.quiver(
            [xs[0]],
            [ys[0]],
            [math.cos(th[0])],
            [math.sin(th[0])],
            color="tab:blue",
            scale=12,
            width=0.012,
            zorder=6,
        )
        title = ax.set_title("")
        ax.legend(loc="upper right", framealpha=0.85)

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
