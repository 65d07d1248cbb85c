"""Where the robot went: the trajectory overview, the full grid and the GIF."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.animation import FuncAnimation, PillowWriter
from matplotlib.artist import Artist
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.typing import RcKeyType

from mpc_zoo.model import Problem, reference
from studies.plots.style import (
    STYLE,
    by_family,
    controller_style,
    draw_scene,
    family_of,
    map_frame,
    pick_seed,
    present_names,
    save,
)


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
    frame = map_frame(problem)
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
    return {family: members[0] for family, members in by_family(names).items()}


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
    seed = pick_seed(steps, seed)
    of_seed = steps[steps["seed"] == seed]
    names = present_names(of_seed, order)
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
            family = family_of(name)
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
    seed = pick_seed(steps, seed)
    of_seed = steps[steps["seed"] == seed]
    names = present_names(of_seed, order)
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


ANIMATION_STYLE: dict[RcKeyType, Any] = {**STYLE, "savefig.bbox": None}
"""A GIF's frames must all have the same size: no tight bounding box."""


def rollout_animation(
    steps: pd.DataFrame,
    problem: Problem,
    controller: str,
    seed: int,
    stride: int = 2,
) -> tuple[Figure, FuncAnimation]:
    """The animation of one rollout: the robot with its heading, its trail and the
    reference point, the legend below the map."""
    run = steps[(steps["controller"] == controller) & (steps["seed"] == seed)].sort_values("t")
    if run.empty:
        raise ValueError(f"no steps for controller {controller!r} seed {seed}")
    xs, ys = _path(run)
    th = np.concatenate([run["theta"].to_numpy()[:1], run["next_theta"].to_numpy()])
    refs = reference(problem, np.arange(len(xs)))
    frames = list(range(0, len(xs), stride))
    color = controller_style(controller).color
    with plt.rc_context(ANIMATION_STYLE):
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

        def update(k: int) -> tuple[Artist, ...]:
            trail.set_data(xs[: k + 1], ys[: k + 1])
            ref_dot.set_data([refs[k, 0]], [refs[k, 1]])
            arrow.set_offsets([[xs[k], ys[k]]])
            arrow.set_UVC([math.cos(th[k])], [math.sin(th[k])])
            title.set_text(f"{controller}, seed {seed}: t = {k * problem.dt:5.1f} s")
            return trail, ref_dot, arrow, title

        return fig, FuncAnimation(fig, update, frames=frames, blit=False)


def animate_rollout(
    steps: pd.DataFrame,
    problem: Problem,
    path: Path,
    controller: str,
    seed: int,
    fps: int = 12,
    stride: int = 2,
) -> Path:
    """Write :func:`rollout_animation` of one rollout as a GIF."""
    fig, animation = rollout_animation(steps, problem, controller, seed, stride)
    path.parent.mkdir(parents=True, exist_ok=True)
    with plt.rc_context(ANIMATION_STYLE):
        animation.save(path, writer=PillowWriter(fps=fps))
    plt.close(fig)
    return path
