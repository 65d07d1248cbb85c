"""GPI's settings: :class:`GPISettings`, its presets, and their binding to a problem.

:func:`resolve_settings` turns a preset name and field overrides into settings;
:func:`bind` fills the problem-dependent defaults (``n_t``, ``position_range``, the cost
weights) that the tables, the solver and the cache key read.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any, Protocol

import numpy as np

from mpc_zoo.model import Problem, _as_matrix
from mpc_zoo.presets import COST_WEIGHTS, DEFAULT_PRESET, resolve_preset
from mpc_zoo.risk import risk_quantile, stage_margins
from mpc_zoo.validation import MAX_HORIZON, describe, integer, real

KERNELS = ("smoothed", "gaussian")
COLLISION_RULES = ("cost", "forbid")
MARGIN_RULES = ("fixed", "risk")
ALGORITHMS = ("policy_iteration", "value_iteration")
SPACINGS = ("tanh", "uniform")

MAX_GRID_STATES = 20_000_000
"""Most points of the state grid, time included (the fine preset has 2.0 million): the
value function, the policy and every sweep scale with it."""
MAX_GRID_CONTROLS = 4096
"""Most grid controls n_v * n_omega (the fine preset has 231): each backup minimises over
all of them at every state."""
MAX_GPI_ITERATIONS = 10_000
"""Most improvement steps, value-iteration sweeps or evaluation sweeps of one solve."""


@dataclass(frozen=True)
class GPISettings:
    """Every setting of the discretised MDP and of its solver."""

    n_t: int | None = None
    """Time points of the periodic MDP; None takes the reference period. Must be a
    multiple of the period (the error dynamics repeat with it)."""
    n_x: int = 21
    """Grid points of the x position error over [-position_range, position_range]."""
    n_y: int = 21
    """Grid points of the y position error over [-position_range, position_range]."""
    n_theta: int = 10
    """Grid points of the heading error over [-pi, pi) (periodic)."""
    n_v: int = 6
    """Linear-speed controls, uniform over [u_min[0], u_max[0]] (ends included)."""
    n_omega: int = 11
    """Turn-rate controls, uniform over [u_min[1], u_max[1]] (ends included)."""
    position_range: float | None = None
    """Half-width L of the position-error grid [-L, L] (errors beyond are clipped); None
    takes half the map's larger side (3.0 for the course map): the widest error a robot
    half a map away from its reference can have."""
    spacing: str = "tanh"
    """``"tanh"``: ``g(u) = S * artanh(u tanh(beta)) / beta`` on uniform ``u`` in
    [-1, 1] (S = position_range or pi), the uniform grid of tanh-space mapped back, so
    that the grid is denser near zero error; ``"uniform"``: evenly spaced."""
    position_concentration: float = 4.0
    """beta of the tanh spacing for x and y: the spacing at zero is ``tanh(beta)/beta``
    times the uniform one (4.0: 0.25x)."""
    theta_concentration: float = 2.0
    """beta of the tanh spacing for the heading error."""
    kernel: str = "smoothed"
    """1-D transition kernel, ``"smoothed"`` or ``"gaussian"`` (:mod:`mpc_zoo.gpi.kernel`)."""
    stencil: tuple[int, int, int] = (5, 5, 3)
    """Neighbouring grid points per axis (x, y, theta) that carry transition weight: a
    contiguous window around the mean (centred on the nearest point for odd sizes, on
    the bracketing pair for even sizes)."""
    collision_rule: str = "cost"
    """``"cost"`` or ``"forbid"`` (:mod:`mpc_zoo.gpi`, "Collision rule")."""
    collision_margin: float = 0.1
    """Obstacles are inflated by this much (m) for the unsafe-state test (rule "fixed")."""
    margin_rule: str = "fixed"
    """``"fixed"``: ``collision_margin``; ``"risk"``: from ``collision_risk``
    (:mod:`mpc_zoo.gpi`, "Collision rule")."""
    collision_risk: float = 3.2e-5
    """Per-step collision risk of the ``"risk"`` margin (3.2e-5: 4 standard deviations)."""
    margin_growth_steps: int = 1
    """Steps of position noise the ``"risk"`` margin covers."""
    collision_cost: float = 100.0
    """Extra stage cost of an unsafe state (both rules)."""
    gamma: float | None = None
    """Discount factor; None takes the problem's. The presets take it, like ``Q``, ``R``
    and ``q``, from the shared :data:`mpc_zoo.presets.COST_WEIGHTS`; the fields are here
    so that a study can override one weight."""
    Q: tuple[tuple[float, float], tuple[float, float]] | None = None
    """Position-error weight; None takes the problem's."""
    R: tuple[tuple[float, float], tuple[float, float]] | None = None
    """Control weight; None takes the problem's."""
    q: float | None = None
    """Heading-error weight; None takes the problem's."""
    algorithm: str = "policy_iteration"
    """``"policy_iteration"`` or ``"value_iteration"`` (:mod:`mpc_zoo.gpi.solver`)."""
    tol: float = 1e-6
    """Stop when the Bellman residual ``max |T V - V|`` falls below this (PI also stops
    when the policy is stable); PI's value-iteration start stops here too."""
    eval_tol: float = 1e-9
    """Policy evaluation stops when a backward sweep changes V by less than this."""
    max_iterations: int = 200
    """Most improvement steps (PI) or sweeps (VI, and PI's value-iteration start)."""
    max_eval_sweeps: int = 100
    """Most backward sweeps per policy evaluation."""

    def __post_init__(self) -> None:
        if self.n_t is not None:
            _check_int(self, "n_t", 1)
        for name in ("n_x", "n_y", "n_theta", "n_v", "n_omega"):
            _check_int(self, name, 2, 65535)  # grid indices are stored as uint16
        # The grid's size, not one axis, is what fills the memory and the time of a sweep.
        check_grid_size(self.n_t, self.n_x, self.n_y, self.n_theta)
        controls = self.n_v * self.n_omega
        if controls > MAX_GRID_CONTROLS:
            raise ValueError(
                f"GPI control grid n_v * n_omega = {self.n_v} * {self.n_omega} = {controls} "
                f"controls; at most {MAX_GRID_CONTROLS}"
            )
        for name in ("position_range", "position_concentration", "theta_concentration"):
            if getattr(self, name) is None and name == "position_range":
                continue
            value = real(getattr(self, name), name, 0.0, low_open=True)
            object.__setattr__(self, name, value)
        _check_choice(self, "spacing", SPACINGS)
        _check_choice(self, "kernel", KERNELS)
        _check_choice(self, "collision_rule", COLLISION_RULES)
        _check_choice(self, "algorithm", ALGORITHMS)
        try:
            stencil = tuple(int(k) for k in self.stencil)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"stencil must be three integers, got {self.stencil!r}") from exc
        if len(stencil) != 3 or any(k != s for k, s in zip(stencil, self.stencil, strict=True)):
            raise ValueError(f"stencil must be three integers, got {self.stencil!r}")
        if any(isinstance(k, bool | np.bool_) for k in self.stencil):
            raise ValueError(f"stencil must be three integers, got {self.stencil!r}")
        for k, n, axis in zip(stencil, (self.n_x, self.n_y, self.n_theta), "xyt", strict=True):
            if not 1 <= k <= n:
                raise ValueError(f"stencil entries must be in [1, grid size], got {k} for {axis}")
        object.__setattr__(self, "stencil", stencil)
        margin = real(self.collision_margin, "collision_margin", 0.0)
        object.__setattr__(self, "collision_margin", margin)
        _check_choice(self, "margin_rule", MARGIN_RULES)
        real(self.collision_risk, "collision_risk", 0.0, 0.5, low_open=True, high_open=True)
        risk_quantile(self.collision_risk)  # a ValueError naming collision_risk if bad
        # The risk margin sums this many steps of noise: the CEC horizon's bound.
        _check_int(self, "margin_growth_steps", 1, MAX_HORIZON)
        cost = real(self.collision_cost, "collision_cost", 0.0)
        object.__setattr__(self, "collision_cost", cost)
        if self.gamma is not None:
            gamma = real(self.gamma, "gamma")
            if not 0.0 < gamma < 1.0:
                raise ValueError(f"gamma must be in (0, 1) for GPI, got {self.gamma!r}")
            object.__setattr__(self, "gamma", gamma)
        for name in ("Q", "R"):
            if getattr(self, name) is not None:
                object.__setattr__(self, name, _as_matrix(getattr(self, name), 2, name))
        if self.q is not None:
            object.__setattr__(self, "q", real(self.q, "q", 0.0, low_open=True))
        for name in ("tol", "eval_tol"):
            object.__setattr__(self, name, real(getattr(self, name), name, 0.0, low_open=True))
        # Each iteration is a sweep over the whole grid: the caps bound the solve's time.
        _check_int(self, "max_iterations", 1, MAX_GPI_ITERATIONS)
        _check_int(self, "max_eval_sweeps", 1, MAX_GPI_ITERATIONS)

    @property
    def n_states(self) -> int:
        n_t = self.n_t if self.n_t is not None else 0
        return n_t * self.n_x * self.n_y * self.n_theta


def _check_int(settings: GPISettings, name: str, low: int, high: int | None = None) -> None:
    value = getattr(settings, name)
    # Counts are integers proper here: a whole float (5.0) is refused too.
    if isinstance(value, bool | np.bool_) or not isinstance(value, int | np.integer):
        raise ValueError(f"{name} must be an integer, got {describe(value)}")
    object.__setattr__(settings, name, integer(value, name, low, high))


def check_grid_size(n_t: int | None, n_x: int, n_y: int, n_theta: int) -> None:
    """A ValueError unless the state grid (``n_t`` time points, None: one, until the
    reference's period is known) has at most :data:`MAX_GRID_STATES` points."""
    slices = n_x * n_y * n_theta
    states = slices * (n_t if n_t is not None else 1)
    if states > MAX_GRID_STATES:
        product = f"{n_x} * {n_y} * {n_theta}"
        product = product if n_t is None else f"{n_t} * {product}"
        names = "n_x * n_y * n_theta" if n_t is None else "n_t * n_x * n_y * n_theta"
        raise ValueError(
            f"GPI state grid {names} = {product} = {states} states; at most {MAX_GRID_STATES}"
        )


def _check_choice(settings: GPISettings, name: str, choices: tuple[str, ...]) -> None:
    value = getattr(settings, name)
    if value not in choices:
        raise ValueError(f"{name} must be one of {choices}, got {value!r}")


PRESETS: dict[str, GPISettings] = {
    # The seed report's configuration: (100, 21, 21, 10) states, (6, 11) controls and the
    # seed cost weights (the problem's own).
    "seed": GPISettings(**COST_WEIGHTS["seed"].stage_fields()),
    # The seed grid with the shared tuned weights (mpc_zoo.presets): position error weighs
    # more than effort, so the policy keeps pace with the reference instead of trading
    # lag for speed cost. With the seed's Q = R = I the optimal policy lags by design.
    "tuned": GPISettings(**COST_WEIGHTS["tuned"].stage_fields()),
    # About 11x the states and 3.5x the controls of the seed grid, tuned weights. Value
    # iteration: it reaches the same policy as policy iteration (tests).
    "fine": GPISettings(
        n_x=31,
        n_y=31,
        n_theta=21,
        n_v=11,
        n_omega=21,
        algorithm="value_iteration",
        **COST_WEIGHTS["tuned"].stage_fields(),
    ),
    # For tests: small enough to build and solve in a fraction of a second.
    "tiny": GPISettings(
        n_x=7,
        n_y=7,
        n_theta=6,
        n_v=3,
        n_omega=5,
        stencil=(3, 3, 2),
        algorithm="value_iteration",
        **COST_WEIGHTS["seed"].stage_fields(),
    ),
}


def collision_margin(problem: Problem, settings: GPISettings) -> float:
    """The inflation (m) of the obstacles in the unsafe-state test, by ``margin_rule``."""
    if settings.margin_rule == "fixed":
        return settings.collision_margin
    sigma_xy = 0.5 * (problem.sigma[0] + problem.sigma[1])
    steps = settings.margin_growth_steps
    return float(stage_margins(sigma_xy, steps, settings.collision_risk)[-1])


def resolve_settings(preset: str | GPISettings = DEFAULT_PRESET, **overrides: Any) -> GPISettings:
    """A :class:`GPISettings` from a preset name (or instance) and field overrides."""
    return resolve_preset(GPISettings, PRESETS, preset, overrides, "GPI")


def bind(problem: Problem, settings: GPISettings) -> tuple[Problem, GPISettings]:
    """Resolve the problem-dependent defaults: ``n_t``, ``position_range`` and the cost
    weights.

    Returns the problem whose weights the MDP uses (the given one with ``Q``, ``R``, ``q``
    and ``gamma`` replaced where the settings set them) and settings with ``n_t`` and
    ``position_range`` filled.
    """
    weighted, n_t = bind_time_and_weights(problem, settings, "GPI", "MDP")
    bound = replace(settings, n_t=n_t, position_range=position_range(problem, settings))
    return weighted, bound


class GridFields(Protocol):
    """The fields every GPI settings class shares for its binding to a problem (read
    only: the settings are frozen)."""

    @property
    def n_t(self) -> int | None: ...

    @property
    def n_x(self) -> int: ...

    @property
    def n_y(self) -> int: ...

    @property
    def n_theta(self) -> int: ...

    @property
    def position_range(self) -> float | None: ...

    @property
    def Q(self) -> tuple[tuple[float, float], tuple[float, float]] | None: ...

    @property
    def R(self) -> tuple[tuple[float, float], tuple[float, float]] | None: ...

    @property
    def q(self) -> float | None: ...

    @property
    def gamma(self) -> float | None: ...


def bind_time_and_weights(
    problem: Problem, settings: GridFields, solver: str, solved: str
) -> tuple[Problem, int]:
    """The problem with the settings' cost weights, and the time points of the grid
    (the reference's period unless ``n_t`` sets a multiple of it), checked: ``solver``
    ("GPI") names who needs the periodic reference in the errors, ``solved`` ("MDP")
    what is time-periodic and infinite-horizon."""
    period = problem.reference_period
    if period is None:
        raise ValueError(
            f"{solver} needs a periodic reference (its {solved} is time-periodic); "
            "this one never repeats"
        )
    n_t = settings.n_t if settings.n_t is not None else period
    if n_t % period != 0:
        raise ValueError(f"n_t must be a multiple of the reference period {period}, got {n_t}")
    # A long periodic reference makes a long time axis: the grid's bound holds with it.
    check_grid_size(n_t, settings.n_x, settings.n_y, settings.n_theta)
    costs = {
        name: getattr(settings, name)
        for name in ("Q", "R", "q", "gamma")
        if getattr(settings, name) is not None
    }
    if problem.gamma >= 1.0 and "gamma" not in costs:
        raise ValueError(f"gamma must be < 1 for the infinite-horizon {solved}; set gamma")
    return replace(problem, **costs), n_t


def position_range(problem: Problem, settings: GridFields) -> float:
    """The settings' ``position_range``, or half the map's larger side when it is None."""
    if settings.position_range is not None:
        return settings.position_range
    return 0.5 * max(hi - lo for lo, hi in zip(problem.map_min, problem.map_max, strict=True))
