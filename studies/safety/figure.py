"""The safety study's figure: per part, the distribution of each episode's smallest
clearance near zero (PNG and PDF), from the run tables only."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pandas as pd

from studies.runner import RUN_OK
from studies.safety.plan import part_title
from studies.variants import base_of, variant_of

FIGURE_STEM = "clearance"
CLEARANCE_AXIS_M = (-0.06, 0.25)
VARIANT_LINESTYLES = ("-", "--", ":", "-.")


def plot_clearance(
    tables: Mapping[str, pd.DataFrame], out_dir: Path, near_miss_m: float
) -> list[Path]:
    """Per part, the fraction of episodes whose smallest clearance lies below ``c``
    against ``c`` (log scale): its value at 0 is the per-episode collision rate, and the
    curve's slope near 0 says how much room separates a controller from it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from studies.plots.style import controller_style, save

    names = [str(n) for runs in tables.values() for n in runs["controller"].unique()]
    variant_labels = sorted({variant_of(n) for n in names}, key=lambda v: (v != "", v))
    fig, axes = plt.subplots(
        1, len(tables), figsize=(5.2 * len(tables), 4.0), squeeze=False, sharey=True
    )
    grid = np.linspace(*CLEARANCE_AXIS_M, 400)
    floor = 1.0
    for ax, (label, runs) in zip(axes[0], tables.items(), strict=True):
        ok = runs[runs["status"] == RUN_OK]
        for name, group in ok.groupby("controller", sort=False):
            clearance = np.sort(group["min_clearance"].to_numpy(dtype=float))
            below = np.searchsorted(clearance, grid, side="right") / len(clearance)
            floor = min(floor, 0.5 / len(clearance))
            # a variant takes its base's colour and a line style of its own, so that each
            # pair reads as one controller under two rules
            style = controller_style(base_of(str(name)))
            variant_index = variant_labels.index(variant_of(str(name)))
            ax.step(
                grid,
                np.where(below > 0, below, np.nan),
                where="post",
                color=style.color,
                ls=VARIANT_LINESTYLES[variant_index % len(VARIANT_LINESTYLES)],
                lw=1.4,
                label=f"{name} (n={len(clearance)})",
            )
        ax.axvline(0.0, color="0.2", lw=1.0)
        ax.axvline(near_miss_m, color="0.5", lw=0.8, ls=":")
        ax.set_yscale("log")
        ax.set_xlim(*CLEARANCE_AXIS_M)
        ax.set_title(part_title(label))
        ax.set_xlabel("smallest clearance of an episode, c [m]")
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].set_ylabel("episodes with smallest clearance < c [fraction]")
    axes[0][0].set_ylim(floor, 1.0)
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=min(4, len(labels)), fontsize=8)
    fig.tight_layout(rect=(0, 0.06 + 0.03 * ((len(labels) - 1) // 4), 1, 1))
    return save(fig, out_dir, FIGURE_STEM)
