"""How far from the reference, over time: one row per family, with each member's
difference to the family's first."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.axes import Axes

from mpc_zoo.model import Problem, noise_floor
from studies.plots.style import (
    STYLE,
    by_family,
    controller_style,
    present_names,
    save,
)


def _error_by_step(steps: pd.DataFrame, name: str) -> pd.DataFrame:
    """The position error of one controller as a (t x seed) table."""
    mine = steps[steps["controller"] == name]
    return mine.pivot_table(index="t", columns="seed", values="pos_error", aggfunc="first")


def _comparison_groups(names: Sequence[str]) -> list[tuple[str, list[str]]]:
    """Families as panels; when every family has a single member, one panel of all."""
    families = by_family(names)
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
    names = present_names(steps, order)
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
