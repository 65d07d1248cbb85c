"""The grids of GPI's MDP: the error-state axes and the control axes.

The position and heading errors are spaced by ``spacing``: ``"tanh"`` maps the uniform
grid of tanh-space back (:attr:`GPISettings.spacing`), so the points concentrate near
zero error where the closed loop spends its time; ``"uniform"`` spaces them evenly. The
heading axis is periodic, ``[-pi, pi)``; the controls are uniform over U.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from mpc_zoo.gpi.settings import GPISettings, position_range
from mpc_zoo.model import FloatArray, Problem, wrap_angle


@dataclass(frozen=True)
class Grids:
    """The grid points of every state and control axis."""

    x: FloatArray
    y: FloatArray
    theta: FloatArray
    """Ascending in [-pi, pi); periodic with period 2 pi."""
    v: FloatArray
    omega: FloatArray

    @property
    def controls(self) -> FloatArray:
        """All grid controls, shape ``(n_v, n_omega, 2)``."""
        vv, ww = np.meshgrid(self.v, self.omega, indexing="ij")
        return np.stack([vv, ww], axis=-1)


def _spaced(u: FloatArray, scale: float, spacing: str, concentration: float) -> FloatArray:
    if spacing == "uniform":
        return scale * u
    beta = concentration
    return scale * np.arctanh(u * np.tanh(beta)) / beta


def make_grids(problem: Problem, settings: GPISettings) -> Grids:
    """The state and control grids (position and heading denser near zero for "tanh")."""
    s = settings
    half_width = position_range(problem, s)
    u_x = np.linspace(-1.0, 1.0, s.n_x)
    u_y = np.linspace(-1.0, 1.0, s.n_y)
    # Periodic heading grid: u_j = 2 j / n with j symmetric about 0, so it always holds
    # zero error and, for even n, also -pi.
    j = np.arange(-(s.n_theta // 2), s.n_theta - s.n_theta // 2)
    u_th = 2.0 * j / s.n_theta
    theta = _spaced(u_th, math.pi, s.spacing, s.theta_concentration)
    theta[0] = max(theta[0], -math.pi)
    return Grids(
        x=_spaced(u_x, half_width, s.spacing, s.position_concentration),
        y=_spaced(u_y, half_width, s.spacing, s.position_concentration),
        theta=theta,
        v=np.linspace(problem.u_min[0], problem.u_max[0], s.n_v),
        omega=np.linspace(problem.u_min[1], problem.u_max[1], s.n_omega),
    )


def nearest_index(nodes: FloatArray, values: FloatArray, periodic: bool) -> NDArray[np.intp]:
    """Index of the nearest grid point (wrap-around for a periodic axis)."""
    values = np.asarray(values, dtype=float)
    if periodic:
        dist = np.abs(wrap_angle(values[..., None] - nodes))
        return np.argmin(dist, axis=-1)
    pos = np.clip(np.searchsorted(nodes, values), 1, len(nodes) - 1)
    left = nodes[pos - 1]
    right = nodes[pos]
    return np.where(values - left <= right - values, pos - 1, pos)
