"""The settings of continuous-value GPI: :class:`ContinuousGPISettings` and its presets.

:func:`resolve_continuous` turns a preset name and field overrides into settings;
:func:`bind_continuous` fills the problem-dependent defaults (``n_t``,
``position_range``, the cost weights), as :func:`mpc_zoo.gpi.bind` does for the grid MDP.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from mpc_zoo.gpi.settings import (
    MAX_GPI_ITERATIONS,
    MAX_GRID_CONTROLS,
    bind_time_and_weights,
    check_grid_size,
    position_range,
)
from mpc_zoo.model import Problem, _as_matrix
from mpc_zoo.presets import COST_WEIGHTS, DEFAULT_PRESET, resolve_preset
from mpc_zoo.validation import describe, integer, real

QUADRATURES = ("gauss-hermite",)
COLLISION_RULES = ("next", "state")
"""Where the collision cost is charged (:attr:`ContinuousGPISettings.collision_rule`)."""
"""The rules for the expectation over the noise (one tensor rule per axis)."""
MAX_QUADRATURE_POINTS = 32
"""Most quadrature points per axis: beyond a few the rule is exact to far below the
interpolation error, and each point widens every stencil."""


@dataclass(frozen=True)
class ContinuousGPISettings:
    """Every setting of continuous-value GPI: the grid its value lives on, the rule of
    its expectations, the controls of its backups, the weights and the solver."""

    n_t: int | None = None
    """Time points of the periodic value; None takes the reference period. Must be a
    multiple of the period (the error dynamics repeat with it)."""
    n_x: int = 41
    """Grid points of the x position error over [-position_range, position_range]."""
    n_y: int = 41
    """Grid points of the y position error over [-position_range, position_range]."""
    n_theta: int = 24
    """Grid points of the heading error over [-pi, pi) (periodic)."""
    position_range: float | None = None
    """Half-width L of the position-error grid; None takes half the map's larger side.
    The interpolant is constant beyond it (the error is clipped)."""
    position_concentration: float = 4.0
    """beta of the tanh spacing of x and y (:attr:`mpc_zoo.gpi.GPISettings.spacing`): the
    spacing at zero error is ``tanh(beta)/beta`` times the uniform one."""
    theta_concentration: float = 2.0
    """beta of the tanh spacing of the heading error."""
    quadrature: str = "gauss-hermite"
    """The rule for ``E[V(mean + w)]`` (:data:`QUADRATURES`): Gauss-Hermite, a tensor
    product of the 1-D rules below (the noise is diagonal)."""
    quadrature_points: tuple[int, int, int] = (5, 5, 1)
    """Points of the 1-D rule per axis (x, y, theta), each in [1, 32]. One point is the
    mean alone: right for the heading, whose noise (0.004 rad) is a small fraction of its
    grid's spacing, so the interpolant is linear across nearly all of it."""
    n_v: int = 11
    """Linear-speed controls of the backups, uniform over [u_min[0], u_max[0]]."""
    n_omega: int = 21
    """Turn-rate controls of the backups, uniform over [u_min[1], u_max[1]]."""
    collision_margin: float = 0.1
    """Obstacles are inflated by this much (m) for the unsafe-state test and for the
    admissible controls (:mod:`mpc_zoo.gpi.continuous.admissible`)."""
    collision_rule: str = "next"
    """``"next"``: a step costs ``collision_cost`` times the probability, by the position
    rule at the continuous mean, that the next world position lies in an inflated
    obstacle or outside the map (:mod:`mpc_zoo.gpi.continuous.collision`); ``"state"``:
    each grid state there costs ``collision_cost`` (the grid MDP's "cost" rule), which
    the interpolant then spreads over the cells around it."""
    collision_cost: float = 100.0
    """The cost of a collision under either rule."""
    gamma: float | None = None
    """Discount factor; None takes the problem's. The presets take it, like ``Q``, ``R``
    and ``q``, from :data:`mpc_zoo.presets.COST_WEIGHTS`."""
    Q: tuple[tuple[float, float], tuple[float, float]] | None = None
    """Position-error weight; None takes the problem's."""
    R: tuple[tuple[float, float], tuple[float, float]] | None = None
    """Control weight; None takes the problem's."""
    q: float | None = None
    """Heading-error weight; None takes the problem's."""
    tol: float = 1e-3
    """Value iteration stops when the error left in V after a backward sweep, bounded by
    the sweep's largest change times ``gamma ** n_t / (1 - gamma ** n_t)``, is below
    this (the values the lookahead compares are of order 1 to 1000)."""
    max_sweeps: int = 60
    """Most backward value-iteration sweeps (each contracts the error by gamma ** n_t)."""

    def __post_init__(self) -> None:
        if self.n_t is not None:
            _set_int(self, "n_t", 1)
        for name in ("n_x", "n_y", "n_theta", "n_v", "n_omega"):
            _set_int(self, name, 2, 65535)  # the stencils store grid indices as uint16
        check_grid_size(self.n_t, self.n_x, self.n_y, self.n_theta)
        if self.n_v * self.n_omega > MAX_GRID_CONTROLS:
            raise ValueError(
                f"n_v * n_omega = {self.n_v} * {self.n_omega} = {self.n_v * self.n_omega} "
                f"backup controls; at most {MAX_GRID_CONTROLS}"
            )
        if self.position_range is not None:
            value = real(self.position_range, "position_range", 0.0, low_open=True)
            object.__setattr__(self, "position_range", value)
        for name in ("position_concentration", "theta_concentration"):
            object.__setattr__(self, name, real(getattr(self, name), name, 0.0, low_open=True))
        if self.quadrature not in QUADRATURES:
            raise ValueError(f"quadrature must be one of {QUADRATURES}, got {self.quadrature!r}")
        object.__setattr__(self, "quadrature_points", _points(self.quadrature_points))
        if self.collision_rule not in COLLISION_RULES:
            raise ValueError(
                f"collision_rule must be one of {COLLISION_RULES}, got {self.collision_rule!r}"
            )
        margin = real(self.collision_margin, "collision_margin", 0.0)
        object.__setattr__(self, "collision_margin", margin)
        cost = real(self.collision_cost, "collision_cost", 0.0)
        object.__setattr__(self, "collision_cost", cost)
        if self.gamma is not None:
            gamma = real(self.gamma, "gamma", 0.0, 1.0, low_open=True, high_open=True)
            object.__setattr__(self, "gamma", gamma)
        for name in ("Q", "R"):
            if getattr(self, name) is not None:
                object.__setattr__(self, name, _as_matrix(getattr(self, name), 2, name))
        if self.q is not None:
            object.__setattr__(self, "q", real(self.q, "q", 0.0, low_open=True))
        object.__setattr__(self, "tol", real(self.tol, "tol", 0.0, low_open=True))
        # Each sweep is a backup of the whole grid: the cap bounds the solve's time.
        _set_int(self, "max_sweeps", 1, MAX_GPI_ITERATIONS)


def _set_int(settings: ContinuousGPISettings, name: str, low: int, high: int | None = None) -> None:
    value = getattr(settings, name)
    # Counts are integers proper: a whole float (5.0) is refused too.
    if isinstance(value, bool | np.bool_) or not isinstance(value, int | np.integer):
        raise ValueError(f"{name} must be an integer, got {describe(value)}")
    object.__setattr__(settings, name, integer(value, name, low, high))


def _points(value: Any) -> tuple[int, int, int]:
    message = f"quadrature_points must be three integers in [1, {MAX_QUADRATURE_POINTS}]"
    try:
        items = tuple(value)
    except TypeError as exc:
        raise ValueError(f"{message}, got {value!r}") from exc
    if len(items) != 3 or any(
        isinstance(k, bool | np.bool_) or not isinstance(k, int | np.integer) for k in items
    ):
        raise ValueError(f"{message}, got {value!r}")
    if not all(1 <= int(k) <= MAX_QUADRATURE_POINTS for k in items):
        raise ValueError(f"{message}, got {value!r}")
    return (int(items[0]), int(items[1]), int(items[2]))


CONTINUOUS_PRESETS: dict[str, ContinuousGPISettings] = {
    # The shared tuned weights (mpc_zoo.presets) on the default grid and rule.
    "tuned": ContinuousGPISettings(**COST_WEIGHTS["tuned"].stage_fields()),
    # The seed's weights (the problem's own) on the default grid.
    "seed": ContinuousGPISettings(**COST_WEIGHTS["seed"].stage_fields()),
    # For tests: small enough to build and solve in a fraction of a second.
    "tiny": ContinuousGPISettings(
        n_x=7,
        n_y=7,
        n_theta=6,
        n_v=3,
        n_omega=5,
        quadrature_points=(3, 3, 1),
        **COST_WEIGHTS["tuned"].stage_fields(),
    ),
}
"""The presets of :class:`ContinuousGPISettings`, "tuned" the default."""


def resolve_continuous(
    preset: str | ContinuousGPISettings = DEFAULT_PRESET, **overrides: Any
) -> ContinuousGPISettings:
    """Settings from a preset name (or instance) and field overrides."""
    return resolve_preset(
        ContinuousGPISettings, CONTINUOUS_PRESETS, preset, overrides, "continuous GPI"
    )


def bind_continuous(
    problem: Problem, settings: ContinuousGPISettings
) -> tuple[Problem, ContinuousGPISettings]:
    """The problem whose weights the value uses (``Q``, ``R``, ``q`` and ``gamma``
    replaced where the settings set them) and settings with ``n_t`` and
    ``position_range`` filled."""
    weighted, n_t = bind_time_and_weights(problem, settings, "continuous GPI", "value")
    half_width = position_range(problem, settings)
    return weighted, replace(settings, n_t=n_t, position_range=half_width)
