"""The suite's figures: the controllers-by-scenarios heat map of error ratios and one sheet
of trajectory thumbnails, one per scenario; each written as PNG (at the path given) and
PDF beside it."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

import mpc_zoo.controllers as controllers
from mpc_zoo.model import reference
from mpc_zoo.scenarios import Scenario


def plot_heatmap(per_scenario: pd.DataFrame, order: Sequence[str], path: Path) -> Path:
    """Controllers x scenarios, colour = aligned-error ratio to the best (log scale);
    x marks a collision or a failed step/run, grey hatching a skipped pair."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    scenarios = list(dict.fromkeys(per_scenario["scenario"]))
    table = per_scenario.set_index(["controller", "scenario"])
    ratios = np.full((len(order), len(scenarios)), np.nan)
    for i, name in enumerate(order):
        for j, scen in enumerate(scenarios):
            if (name, scen) in table.index:
                ratios[i, j] = table.loc[(name, scen), "error_ratio"]
    finite = ratios[np.isfinite(ratios)]
    vmax = max(2.0, float(finite.max())) if finite.size else 2.0
    fig, ax = plt.subplots(
        figsize=(max(6.0, 0.32 * len(scenarios) + 2.5), max(3.0, 0.32 * len(order) + 1.8))
    )
    ax.set_facecolor("0.9")
    image = ax.imshow(
        np.ma.masked_invalid(ratios), cmap="viridis_r", norm=LogNorm(1.0, vmax), aspect="auto"
    )
    for i, name in enumerate(order):
        for j, scen in enumerate(scenarios):
            if (name, scen) not in table.index:
                continue
            row = table.loc[(name, scen)]
            if row["skipped"]:
                ax.add_patch(
                    plt.Rectangle(
                        (j - 0.5, i - 0.5), 1, 1, fill=False, hatch="///", ec="0.55", lw=0
                    )
                )
                continue
            if math.isfinite(ratios[i, j]):
                dark = ratios[i, j] > math.sqrt(vmax)  # the dark end of viridis_r
                ax.text(
                    j,
                    i + 0.3,
                    f"{ratios[i, j]:.2g}",
                    ha="center",
                    va="center",
                    fontsize=5,
                    color="white" if dark else "black",
                )
            if row["collision_steps"] > 0 or row["failed_steps"] > 0 or row["run_failures"] > 0:
                ax.plot(j, i - 0.1, marker="x", color="red", markersize=6, mew=1.6)
    ax.set_xticks(range(len(scenarios)), scenarios, rotation=70, ha="right", fontsize=7)
    ax.set_yticks(range(len(order)), list(order), fontsize=8)
    ax.set_xlabel("scenario")
    ax.set_ylabel("controller")
    bar = fig.colorbar(image, ax=ax, fraction=0.03, pad=0.01)
    bar.set_label("aligned error / best [-]")
    ax.set_title(
        "Aligned error relative to the best controller on each scenario\n"
        "x: a collision or a failed step or run; hatched: skipped by design",
        fontsize=8,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    fig.savefig(path.with_suffix(".pdf"))  # the write-up's vector copy
    plt.close(fig)
    return path


def representatives(order: Sequence[str]) -> list[str]:
    """The first controller of each family, in study order (the thumbnails' lines)."""
    chosen: dict[str, str] = {}
    for name in order:
        family = controllers.spec(name).family if name in controllers.registered() else name
        chosen.setdefault(family, name)
    return list(chosen.values())


def plot_thumbnails(
    steps: pd.DataFrame,
    scenarios: Sequence[Scenario],
    order: Sequence[str],
    seed: int,
    path: Path,
    n_steps: int | None = None,
) -> Path:
    """One small map per scenario: obstacles, the reference over the episode, and the
    path of one representative controller per family on ``seed``."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle

    lines = representatives(order)
    colours = {name: plt.get_cmap("tab10")(i % 10) for i, name in enumerate(lines)}
    columns = min(6, len(scenarios))
    rows = math.ceil(len(scenarios) / columns)
    fig, axes = plt.subplots(
        rows, columns, figsize=(2.1 * columns, 2.2 * rows + 0.6), squeeze=False
    )
    seed_steps = steps[steps["seed"] == seed] if not steps.empty else steps
    for ax, scen in zip(axes.ravel(), scenarios, strict=False):
        problem = scen.problem
        length = problem.n_steps if n_steps is None else n_steps
        for obstacle in problem.obstacles:
            ax.add_patch(Circle(obstacle.center, obstacle.radius, fc="0.75", ec="0.3", lw=0.5))
        ref = reference(problem, np.arange(length + 1))
        ax.plot(ref[:, 0], ref[:, 1], ls="--", lw=0.6, color="0.4")
        mine = (
            seed_steps[seed_steps["scenario"] == scen.name] if not seed_steps.empty else seed_steps
        )
        for name in lines:
            run = mine[mine["controller"] == name] if not mine.empty else mine
            if not run.empty:
                ax.plot(run["next_x"], run["next_y"], lw=0.8, color=colours[name])
        ax.plot(*problem.x0[:2], marker="o", ms=3, color="black")
        (x0, y0), (x1, y1) = problem.map_min, problem.map_max
        ax.set_xlim(x0, x1)
        ax.set_ylim(y0, y1)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(scen.name, fontsize=7)
    for ax in axes.ravel()[len(scenarios) :]:
        ax.axis("off")
    handles = [plt.Line2D([], [], color=colours[n], lw=1.2, label=n) for n in lines]
    handles.append(plt.Line2D([], [], color="0.4", ls="--", lw=0.8, label="reference"))
    fig.legend(handles=handles, loc="lower center", ncol=min(len(handles), 6), fontsize=7)
    fig.suptitle(f"Closed-loop paths, seed {seed} (each panel spans its map)", fontsize=9)
    fig.tight_layout(rect=(0, 0.05, 1, 0.97))
    fig.savefig(path, dpi=120)
    fig.savefig(path.with_suffix(".pdf"))  # the write-up's vector copy
    plt.close(fig)
    return path
