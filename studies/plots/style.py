"""The look shared by every figure: one style per controller, the rc settings, the map
scene and how figures are saved."""

from __future__ import annotations

from collections.abc import Sequence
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
from matplotlib.patches import Circle, Rectangle
from matplotlib.typing import RcKeyType

import mpc_zoo.controllers as controllers
from mpc_zoo.controllers.family import NAME_MARKERS, Family, linestyle, look_from_name
from mpc_zoo.model import Problem, reference

FORMATS: tuple[str, ...] = ("png", "pdf")
STYLE: dict[RcKeyType, Any] = {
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

MARKER_SHAPES: tuple[str, ...] = NAME_MARKERS
"""The marker shapes, for figures that need more than a controller's own."""
FAMILY_LINESTYLES: dict[str, Any] = {family.value: family.linestyle for family in Family}
"""One line style per built-in family (the registry's :class:`Family`), so that a family
can be told apart even in greyscale."""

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
    "noise_scale": "x the course's sigma",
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


def family_of(name: str) -> str:
    try:
        return str(controllers.spec(name).family)
    except controllers.UnknownControllerError:
        return "other"


def controller_style(name: str) -> SeriesStyle:
    """The controller's colour, marker and line style, the same in every figure: its
    registry entry's look (:attr:`~mpc_zoo.controllers.ControllerSpec.look`), or for a
    name the registry does not hold (a table from elsewhere) one from the name alone."""
    try:
        look = controllers.spec(name).drawn_as
    except controllers.UnknownControllerError:
        look = look_from_name(name)
    return SeriesStyle(
        color=look.colour,
        marker=look.marker,
        filled=look.filled,
        linestyle=linestyle(family_of(name)),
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


def map_frame(problem: Problem) -> Rectangle:
    (x0, y0), (x1, y1) = problem.map_min, problem.map_max
    return Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, lw=0.8, ec="0.3", zorder=1)


def draw_scene(ax: Axes, problem: Problem, reference_label: str | None = "reference") -> None:
    """Map frame, obstacles and the full reference loop, to scale."""
    (x0, y0), (x1, y1) = problem.map_min, problem.map_max
    ax.add_patch(map_frame(problem))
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


def pick_seed(steps: pd.DataFrame, seed: int | None) -> int:
    seeds = sorted(steps["seed"].unique())
    if seed is None:
        return int(seeds[0])
    if seed not in seeds:
        raise ValueError(f"seed {seed} is not in the step table; seeds: {seeds}")
    return int(seed)


def present_names(steps: pd.DataFrame, order: Sequence[str] | None) -> list[str]:
    names = list(order) if order is not None else list(dict.fromkeys(steps["controller"]))
    present = set(steps["controller"])
    return [n for n in names if n in present]


def by_family(names: Sequence[str]) -> dict[str, list[str]]:
    """Names grouped by family, families in order of their first member."""
    families: dict[str, list[str]] = {}
    for name in names:
        families.setdefault(family_of(name), []).append(name)
    return families
