"""The look shared by every figure: one style per controller, the rc settings, the map
scene and how figures are saved."""

from __future__ import annotations

import zlib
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

PALETTE: tuple[str, ...] = (
    # Slot i goes to the i-th registered controller (catalog order: baseline, the NLPs, the
    # RTI/SQP QPs, the cvxpy LTV QPs, GPI, the peer toolkits). tab10 first, so the headline
    # controllers get its familiar colours; the rest were picked greedily from the xkcd
    # colours (lightness 25-70, chroma >= 25) to be as far as possible, in CIE94 delta E,
    # from those already chosen; every pair is at least 12 apart. The first 20 were
    # reordered by hand so that neighbours in the catalog never share a hue.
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
    "#820747",  # the peer toolkits from here on, in their registration order
    "#01c08d",
    "#da467d",
    "#ae8b0c",
    "#01889f",
    "#60460f",
    "#be6400",
    "#8fb67b",
    "#0652ff",
    "#7a9703",
    "#895b7b",
    "#287c37",
    "#069af3",
)
MARKER_SHAPES: tuple[str, ...] = (
    *("o", "s", "D", "^", "v", "<", ">", "p"),
    *("h", "P", "X", "*", "d", "8", "H"),
)
"""Slot i gets shape i mod 15, filled for the first 15 slots and open for the next 15, so
that (shape, fill) is unique over 30 slots (the colour, over the palette's 32)."""
FAMILY_LINESTYLES: dict[str, Any] = {
    "baseline": (0, (1, 1.5)),
    "cec-nlp": "-",
    "sqp": (0, (5, 1.5)),
    "cec-ltv": (0, (6, 1.5, 1.5, 1.5)),
    "gpi": (0, (2, 1.5, 2, 1.5, 6, 1.5)),
    "peer": (0, (3, 1, 1, 1, 1, 1)),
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
        linestyle=FAMILY_LINESTYLES.get(family_of(name), "-"),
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
