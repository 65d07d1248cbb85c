"""GPI on the discretised, time-periodic error-state MDP of PROBLEM.md.

The MDP
-------
States are ``(t, e_x, e_y, e_theta)`` on a grid of ``n_t x n_x x n_y x n_theta`` points
(``t`` modulo the reference period, ``e_theta`` wrapped), controls a uniform grid of
``n_v x n_omega`` points over U. The stage cost is the shared
:func:`mpc_zoo.model.stage_cost`; states whose world position (error plus reference) lies
in an obstacle inflated by the collision margin (:func:`collision_margin`) or outside
the map are *unsafe*.

Transitions
-----------
The mean next error state is the shared noise-free :func:`mpc_zoo.model.error_step`. The
noise is diagonal and the mean's x-component depends only on ``(t, e_x, e_theta, v)``,
its y-component only on ``(t, e_y, e_theta, v)`` and its theta-component only on
``(t, e_theta, omega)``. The transition kernel is a product of 1-D kernels, so it is
stored *separably*: per axis, the indices of ``k`` neighbouring grid points (a
contiguous window around the mean, wrapped for theta) and their weights, in
``uint16``/``float32``. The joint probability of a next grid point is the product of
the three 1-D weights, formed on the fly. For the seed grid this is about 8 MB instead
of the hours-to-build dense table of the seed report. Two 1-D kernels are offered:

``"gaussian"``
    the seed's rule: the Gaussian density of the noise evaluated at the window's grid
    points, normalised to sum to one.
``"smoothed"`` (default)
    the Gaussian noise integrated against the piecewise-linear "hat" basis of the grid,
    ``w_j = E[phi_j(mean + w)]``, renormalised over the window. It is a Gaussian around
    the mean too, but it also preserves the mean when the noise is much smaller than the
    grid spacing (here sigma_theta = 0.004 rad against a spacing of ~0.3 rad), where the
    density rule degenerates into rounding to the nearest point: a small control then
    never changes the grid state and the policy cannot see it.

Collision rule (``collision_rule``)
-----------------------------------
``"cost"`` (default)
    transitions are kept; every step spent in an unsafe state costs ``collision_cost``
    on top of the stage cost.
``"forbid"``
    joint transitions into unsafe grid points are removed and the rest renormalised; if
    no safe point of the stencil carries probability the transition is kept as it is
    (the unsafe state is then charged ``collision_cost`` as under ``"cost"``).

The margin (``margin_rule``) is expressed as for CEC (:mod:`mpc_zoo.risk`):
``"fixed"`` (default) inflates by ``collision_margin`` metres; ``"risk"`` by the chance
constraint's ``Phi^{-1}(1 - collision_risk)`` standard deviations of the position noise
accumulated over ``margin_growth_steps`` steps (:func:`mpc_zoo.risk.stage_margins`).

Solving
-------
The MDP is time-periodic: states at ``t`` only lead to ``t + 1``. A *backward sweep*
updating ``V_t`` from the freshly updated ``V_{t+1}`` for ``t = n_t - 1 .. 0`` contracts
the error by ``gamma ** n_t`` (0.006 for the seed), so value iteration and policy
evaluation converge in a handful of sweeps. Policy iteration starts from value iteration
(backward sweeps until the Bellman residual is below ``tol``), then evaluates and
improves the greedy policy until it is stable; value iteration stops at ``tol`` and
takes the greedy policy of its values.

One backup computes the Q-values of every grid state and control at one ``t`` with
three batched matrix products over the separable kernel (:class:`_QOperator`): the
heading stencil only reaches a few neighbouring headings, so the two position products
run over those (6 of 10 on the seed grid) rather than over all 11 turn rates, and the
last product, over the heading, leaves the controls adjacent in memory so that the
minimum over them is one contiguous reduction. The control cost rides along in that
last product as an extra column. The products run a few headings at a time, so each
chunk's Q-values are reduced while they are still in cache. On the seed grid this
reaches the previous solver's policy (:mod:`mpc_zoo.gpi_reference`) to the last action,
five to seven times faster (``studies.bench_gpi``).

Tables and solutions are cached on disk (``MPC_ZOO_CACHE``, default
``~/.cache/mpc_zoo``), keyed by a hash of the settings that determine them and
``problem.key()``.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
import tracemalloc
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
from numpy.typing import NDArray
from scipy.special import ndtr
from tqdm.auto import tqdm

from mpc_zoo.cache import cache_dir, exclusive
from mpc_zoo.fileio import replaced_atomically
from mpc_zoo.model import (
    FloatArray,
    Problem,
    _as_matrix,
    control_cost,
    error_step,
    in_collision,
    outside_map,
    reference,
    state_cost,
    wrap_angle,
)
from mpc_zoo.presets import COST_WEIGHTS, DEFAULT_PRESET, resolve_preset
from mpc_zoo.risk import risk_quantile, stage_margins
from mpc_zoo.validation import MAX_HORIZON, describe, integer, real

CACHE_VERSION = "gpi-2"
"""Bumped whenever the table or solution format or meaning changes."""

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

T = TypeVar("T")
IndexArray = NDArray[np.uint16]
WeightArray = NDArray[np.float32]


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
    """1-D transition kernel, ``"smoothed"`` or ``"gaussian"`` (module docstring)."""
    stencil: tuple[int, int, int] = (5, 5, 3)
    """Neighbouring grid points per axis (x, y, theta) that carry transition weight: a
    contiguous window around the mean (centred on the nearest point for odd sizes, on
    the bracketing pair for even sizes)."""
    collision_rule: str = "cost"
    """``"cost"`` or ``"forbid"`` (module docstring)."""
    collision_margin: float = 0.1
    """Obstacles are inflated by this much (m) for the unsafe-state test (rule "fixed")."""
    margin_rule: str = "fixed"
    """``"fixed"``: ``collision_margin``; ``"risk"``: from ``collision_risk`` (module
    docstring, "Collision rule")."""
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
    """``"policy_iteration"`` or ``"value_iteration"`` (module docstring)."""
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
    period = problem.reference_period
    if period is None:
        raise ValueError(
            "GPI needs a periodic reference (its MDP is time-periodic); this one never repeats"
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
        raise ValueError("gamma must be < 1 for the infinite-horizon MDP; set gamma")
    bound = replace(settings, n_t=n_t, position_range=position_range(problem, settings))
    return replace(problem, **costs), bound


def position_range(problem: Problem, settings: GPISettings) -> float:
    """The settings' ``position_range``, or half the map's larger side when it is None."""
    if settings.position_range is not None:
        return settings.position_range
    return 0.5 * max(hi - lo for lo, hi in zip(problem.map_min, problem.map_max, strict=True))


# -- grids ------------------------------------------------------------------------------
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


# -- 1-D kernels ------------------------------------------------------------------------
def _node_coord(nodes: FloatArray, j: NDArray[np.intp], periodic: bool) -> FloatArray:
    """Coordinate of (unwrapped) node index ``j``: periodic copies shifted by 2 pi."""
    n = len(nodes)
    if periodic:
        return nodes[np.mod(j, n)] + 2.0 * math.pi * np.floor_divide(j, n)
    # np.minimum/np.maximum rather than np.clip: the same numbers, with less overhead
    # for the lookahead's small arrays (here and below).
    return nodes[np.minimum(np.maximum(j, 0), n - 1)]


def axis_weights(
    nodes: FloatArray,
    means: FloatArray,
    sigma: float,
    k: int,
    periodic: bool,
    kernel: str,
) -> tuple[NDArray[np.intp], FloatArray]:
    """Indices ``(..., k)`` and normalised weights ``(..., k)`` of a 1-D transition.

    ``means`` may have any shape. Non-periodic axes clip the mean to the grid range;
    the periodic axis (heading) wraps it to [-pi, pi).
    """
    # The lookahead calls this every step on a few dozen means, so it counts numpy calls:
    # indices that are in range by construction are not clipped again.
    n = len(nodes)
    means = np.asarray(means, dtype=float)
    if periodic:
        means = wrap_angle(means)
        # Below the first node the bracket is (last node - 2 pi, first node).
        lower = np.searchsorted(nodes, means, side="right") - 1
    else:
        means = np.minimum(np.maximum(means, nodes[0]), nodes[-1])
        lower = np.searchsorted(nodes, means, side="right") - 1
        lower = np.minimum(np.maximum(lower, 0), n - 2)
    if k % 2 == 1:
        if periodic:
            left = _node_coord(nodes, lower, periodic)
            right = _node_coord(nodes, lower + 1, periodic)
        else:  # lower is in [0, n - 2]
            left, right = nodes[lower], nodes[lower + 1]
        centre = np.where(means - left <= right - means, lower, lower + 1)
        start = centre - k // 2
    else:
        start = lower - k // 2 + 1
    if not periodic:
        start = np.minimum(np.maximum(start, 0), n - k)
    # The window and the node beyond each end (the hat basis reads its neighbours).
    extended = start[..., None] + np.arange(-1, k + 1)
    extended_coords = _node_coord(nodes, extended, periodic)
    window = extended[..., 1:-1]
    coords = extended_coords[..., 1:-1]
    sig = max(float(sigma), 1e-12)
    m = means[..., None]
    if kernel == "gaussian":
        logw = -0.5 * ((coords - m) / sig) ** 2
        w = np.exp(logw - logw.max(axis=-1, keepdims=True))
    elif kernel == "smoothed":
        w = _hat_expectations(n, window, extended_coords, m, sig, periodic)
    else:
        raise ValueError(f"kernel must be one of {KERNELS}, got {kernel!r}")
    total = w.sum(axis=-1, keepdims=True)
    # A mean far beyond a truncated window can leave no mass: fall back to the nearest.
    empty = total[..., 0] <= 1e-300
    if np.any(empty):
        nearest = np.argmin(np.abs(coords - m), axis=-1)
        w[empty] = 0.0
        w[empty, nearest[empty]] = 1.0
        total = w.sum(axis=-1, keepdims=True)
    w = w / total
    index = np.mod(window, n) if periodic else window
    return index, w


def _hat_expectations(
    n: int,
    window: NDArray[np.intp],
    extended_coords: FloatArray,
    mean: FloatArray,
    sigma: float,
    periodic: bool,
) -> FloatArray:
    """``E[phi_j(mean + w)]`` for the hat basis ``phi_j`` of each window node, from the
    coordinates of the window and of the node beyond each end (``k + 2``)."""
    k = window.shape[-1]
    # The Gaussian's density and distribution at those nodes, evaluated once: node j's
    # hat reads them at j - 1, j and j + 1, so the neighbours share them.
    z = (extended_coords - mean) / sigma
    pdf = np.exp(-0.5 * z * z) / math.sqrt(2.0 * math.pi)
    cdf = ndtr(z)
    prev, coords, nxt = (
        extended_coords[..., :k],
        extended_coords[..., 1:-1],
        extended_coords[..., 2:],
    )
    pdf_a, pdf_b, pdf_c = pdf[..., :k], pdf[..., 1:-1], pdf[..., 2:]
    cdf_a, cdf_b, cdf_c = cdf[..., :k], cdf[..., 1:-1], cdf[..., 2:]
    with np.errstate(divide="ignore", invalid="ignore"):
        rise = ((mean - prev) * (cdf_b - cdf_a) + sigma * (pdf_a - pdf_b)) / (coords - prev)
        fall = ((nxt - mean) * (cdf_c - cdf_b) - sigma * (pdf_b - pdf_c)) / (nxt - coords)
    if not periodic:
        # The end nodes' basis functions stay 1 beyond the grid (partition of unity).
        # Their neighbour beyond the grid is the node itself, so these are the only
        # entries whose division above was by zero.
        rise = np.where(window == 0, cdf_b, rise)
        fall = np.where(window == n - 1, 1.0 - cdf_b, fall)
    return np.maximum(rise + fall, 0.0)


# -- tables -----------------------------------------------------------------------------
@dataclass
class MDPTables:
    """The discretised MDP, transitions stored per axis (module docstring)."""

    grids: Grids
    x_index: IndexArray
    """(n_t, n_x, n_theta, n_v, k_x): x neighbours of the next state."""
    x_weight: WeightArray
    y_index: IndexArray
    """(n_t, n_y, n_theta, n_v, k_y)."""
    y_weight: WeightArray
    theta_index: IndexArray
    """(n_t, n_theta, n_omega, k_theta)."""
    theta_weight: WeightArray
    state_cost: WeightArray
    """(n_x, n_y, n_theta): the error part of the stage cost."""
    control_cost: WeightArray
    """(n_v, n_omega)."""
    unsafe: NDArray[np.bool_]
    """(n_t, n_x, n_y): error + reference in an inflated obstacle or outside the map."""
    gamma: float
    collision_cost: float
    forbid: bool
    build_time: float = 0.0
    """Seconds the build took (stored with the tables, so a cached copy keeps it)."""
    build_peak_memory: float = 0.0
    """Peak traced memory of the build (bytes), measured by :func:`load_or_solve`."""

    @property
    def n_t(self) -> int:
        return int(self.unsafe.shape[0])

    @property
    def shape(self) -> tuple[int, int, int, int]:
        return (self.n_t, len(self.grids.x), len(self.grids.y), len(self.grids.theta))

    @property
    def nbytes(self) -> int:
        arrays: list[NDArray[Any]] = [self.x_index, self.x_weight, self.y_index, self.y_weight]
        arrays += [self.theta_index, self.theta_weight, self.state_cost, self.control_cost]
        return int(sum(a.nbytes for a in arrays) + self.unsafe.nbytes)

    def stage_cost_t(self, t: int) -> FloatArray:
        """Stage cost at time ``t``, shape (n_x, n_y, n_theta, n_v, n_omega)."""
        state = self.state_cost.astype(float) + self.collision_cost * self.unsafe[t][..., None]
        return state[..., None, None] + self.control_cost.astype(float)


def build_tables(
    problem: Problem, settings: GPISettings, progress: bool | None = None
) -> MDPTables:
    """Build the MDP for ``problem``, vectorised over all states and controls.

    ``settings`` must be bound (:func:`bind`); ``problem`` is the cost problem.
    """
    if settings.n_t is None:
        raise ValueError("n_t must be set; call bind(problem, settings) first")
    start = time.perf_counter()
    s = settings
    g = make_grids(problem, s)
    t = np.arange(settings.n_t)
    sigma = problem.sigma
    kx, ky, kth = s.stencil
    zeros = np.zeros(1)
    bar = tqdm(total=4, desc="GPI tables", disable=_disable(progress), leave=False)

    # The x-mean depends on (t, e_x, e_theta, v) only: evaluate the shared error_step there.
    u = _stack(g.v[None, None, :], zeros, None)  # (1, 1, n_v, 2)
    e = _stack(g.x[:, None, None], zeros, g.theta[None, :, None])  # (n_x, n_th, 1, 3)
    x_index, x_weight = _position_kernel(problem, s.kernel, settings.n_t, g.x, e, u, 0, kx)
    bar.update()
    e = _stack(zeros, g.y[:, None, None], g.theta[None, :, None])
    y_index, y_weight = _position_kernel(problem, s.kernel, settings.n_t, g.y, e, u, 1, ky)
    bar.update()
    e = _stack(zeros, zeros, g.theta[:, None])  # (n_th, 1, 3)
    u = _stack(zeros, g.omega[None, :], None)  # (1, n_w, 2)
    mean_th = error_step(problem, t[:, None, None], e[None], u[None])[..., 2]
    th_index, th_weight = axis_weights(g.theta, mean_th, sigma[2], kth, True, s.kernel)
    bar.update()

    ex, ey, eth = np.meshgrid(g.x, g.y, g.theta, indexing="ij")
    scost = state_cost(problem, np.stack([ex, ey, eth], axis=-1))
    ccost = control_cost(problem, g.controls)
    ref = reference(problem, t)
    px = g.x[None, :, None] + ref[:, 0, None, None]
    py = g.y[None, None, :] + ref[:, 1, None, None]
    world = np.stack(np.broadcast_arrays(px, py), axis=-1)
    unsafe = in_collision(problem, world, collision_margin(problem, s)) | outside_map(
        problem, world
    )
    bar.update()
    bar.close()
    return MDPTables(
        grids=g,
        x_index=x_index,
        x_weight=x_weight,
        y_index=y_index,
        y_weight=y_weight,
        theta_index=th_index.astype(np.uint16),
        theta_weight=th_weight.astype(np.float32),
        state_cost=scost.astype(np.float32),
        control_cost=ccost.astype(np.float32),
        unsafe=unsafe,
        gamma=problem.gamma,
        collision_cost=s.collision_cost,
        forbid=s.collision_rule == "forbid",
        build_time=time.perf_counter() - start,
    )


_TABLE_CHUNK_MEANS = 2**14
"""Transition means per chunk of :func:`_position_kernel`: the kernel's temporaries then
stay in cache (and the build's peak memory small) instead of spanning every step."""


def _position_kernel(
    problem: Problem,
    kernel: str,
    n_t: int,
    nodes: FloatArray,
    e: FloatArray,
    u: FloatArray,
    axis: int,
    k: int,
) -> tuple[IndexArray, WeightArray]:
    """The x (``axis`` 0) or y (1) kernel for every time step, error grid point ``e``
    and speed ``u``, a few time steps at a time."""
    shape = np.broadcast_shapes(e.shape[:-1], u.shape[:-1])
    index = np.empty((n_t, *shape, k), dtype=np.uint16)
    weight = np.empty((n_t, *shape, k), dtype=np.float32)
    steps = max(1, _TABLE_CHUNK_MEANS // int(np.prod(shape)))
    for first in range(0, n_t, steps):
        t = np.arange(first, min(first + steps, n_t))
        means = error_step(problem, t[:, None, None, None], e[None], u[None])[..., axis]
        chunk = slice(first, first + len(t))
        index[chunk], weight[chunk] = axis_weights(
            nodes, means, problem.sigma[axis], k, False, kernel
        )
    return index, weight


def _stack(a: Any, b: Any, c: Any) -> FloatArray:
    parts = [np.asarray(p, dtype=float) for p in (a, b, c) if p is not None]
    return np.stack(np.broadcast_arrays(*parts), axis=-1)


def _disable(progress: bool | None) -> bool | None:
    # tqdm's None means "only on a terminal".
    return None if progress is None else not progress


def transition_rows(
    tables: MDPTables,
    t: int,
    ix: Any,
    iy: Any,
    ith: Any,
    iv: Any,
    iw: Any,
) -> tuple[NDArray[np.intp], FloatArray]:
    """The joint transition rows of grid state-controls, for checks and inspection.

    Indices broadcast together to a shape ``S``; returns next-state indices
    ``S + (K, 3)`` (x, y, theta; the next time is ``t + 1``) and probabilities
    ``S + (K,)`` with ``K = k_x k_y k_theta``, the collision rule applied.
    """
    ix, iy, ith, iv, iw = np.broadcast_arrays(*(np.asarray(a) for a in (ix, iy, ith, iv, iw)))
    nx_i = tables.x_index[t][ix, ith, iv].astype(np.intp)
    nx_w = tables.x_weight[t][ix, ith, iv].astype(float)
    ny_i = tables.y_index[t][iy, ith, iv].astype(np.intp)
    ny_w = tables.y_weight[t][iy, ith, iv].astype(float)
    nt_i = tables.theta_index[t][ith, iw].astype(np.intp)
    nt_w = tables.theta_weight[t][ith, iw].astype(float)
    kx, ky, kt = nx_i.shape[-1], ny_i.shape[-1], nt_i.shape[-1]
    shape = ix.shape
    jx = np.broadcast_to(nx_i[..., :, None, None], (*shape, kx, ky, kt))
    jy = np.broadcast_to(ny_i[..., None, :, None], (*shape, kx, ky, kt))
    jt = np.broadcast_to(nt_i[..., None, None, :], (*shape, kx, ky, kt))
    prob = nx_w[..., :, None, None] * ny_w[..., None, :, None] * nt_w[..., None, None, :]
    if tables.forbid:
        safe = ~tables.unsafe[(t + 1) % tables.n_t][jx, jy]
        kept = np.where(safe, prob, 0.0)
        mass = kept.sum(axis=(-3, -2, -1), keepdims=True)
        prob = np.where(mass > 1e-12, kept / np.where(mass > 1e-12, mass, 1.0), prob)
    index = np.stack([jx, jy, jt], axis=-1).reshape(*shape, kx * ky * kt, 3)
    return index, prob.reshape(*shape, kx * ky * kt)


# -- Bellman operators ------------------------------------------------------------------
# The solver keeps values and policies in its own layout, ``(n_t, n_theta, n_y, n_x)``,
# in which the batched products below need no large transposes; the public layout of
# :class:`Solution` is ``(n_t, n_x, n_y, n_theta)``. Swapping axes 1 and 3 converts
# either way.
def _to_solver_layout(array: NDArray[Any]) -> NDArray[Any]:
    return np.ascontiguousarray(array.transpose(0, 3, 2, 1))


_to_public_layout = _to_solver_layout


def _dense(index: IndexArray, weight: WeightArray, n: int) -> FloatArray:
    """Scatter a 1-D stencil (..., m, k) into dense rows (..., m, n)."""
    out = np.zeros((*index.shape[:-1], n))
    np.put_along_axis(out, index.astype(np.intp), weight.astype(float), axis=-1)
    return out


def _cyclic_windows(reach: NDArray[np.bool_]) -> tuple[NDArray[np.intp], int]:
    """The smallest cyclic window holding every True entry of each row of ``reach``
    (shape ``(..., n)``): its start per row, and the widest window's width."""
    n = reach.shape[-1]
    counts = np.concatenate([np.zeros((*reach.shape[:-1], 1), int), reach, reach], axis=-1)
    counts = np.cumsum(counts, axis=-1)
    starts = np.arange(n)[:, None]
    widths = np.arange(1, n + 1)[None, :]
    # held[..., s, w - 1]: entries inside the window of width w starting at s
    held = counts[..., starts + widths] - counts[..., starts]
    covers = held == reach.sum(axis=-1)[..., None, None]
    width = np.argmax(covers.any(axis=-2), axis=-1) + 1  # a full-width window always covers
    start = np.argmax(np.take_along_axis(covers, (width - 1)[..., None, None], axis=-1)[..., 0], -1)
    return start, int(width.max())


class _Stencils:
    """Dense blocks of one axis's 1-D kernels, filled per time step from the stencil.

    Scattering the ``k`` weights of each row into a reused buffer costs a fraction of the
    product they feed, and keeps the solver's memory at the size of the tables instead of
    a dense copy for every time step (about 356 MB for the "fine" grid).
    """

    def __init__(
        self, index: IndexArray, weight: WeightArray, n: int, order: tuple[int, ...]
    ) -> None:
        """``index``/``weight``: ``(n_t, *rows, k)``; the dense block ``(*rows, n)`` is
        stored with its axes permuted by ``order``."""
        n_t = index.shape[0]
        block = (*index.shape[1:-1], n)
        self.buffer = np.zeros(tuple(block[axis] for axis in order))
        # Element strides of the permuted buffer, per axis of the unpermuted block.
        strides = [0] * len(block)
        for position, axis in enumerate(order):
            strides[axis] = self.buffer.strides[position] // self.buffer.itemsize
        flat = index.astype(np.int64) * strides[-1]  # the column: the stencil's node
        for axis, (size, stride) in enumerate(zip(block[:-1], strides[:-1], strict=True)):
            shape = [1] * index.ndim
            shape[axis + 1] = size
            flat += (np.arange(size) * stride).reshape(shape)
        dtype = np.int32 if self.buffer.size < 2**31 else np.int64
        self.flat_index = flat.reshape(n_t, -1).astype(dtype)
        self.weight = weight.reshape(n_t, -1)  # float32: exact in the float64 buffer

    def at(self, t: int) -> FloatArray:
        """The dense blocks of time step ``t`` (overwritten by the next call)."""
        flat = self.buffer.reshape(-1)
        flat.fill(0.0)
        flat[self.flat_index[t]] = self.weight[t]
        return self.buffer


_CHUNK_VALUES = 2**16
"""Q-values per chunk of :meth:`_QOperator.q_chunks` (512 KiB: a core's L2 cache)."""


class _QOperator:
    """Q-values of every grid state and control at one time step, by three products.

    ``q_values(t, V_{t+1})`` is ``gamma E[V_{t+1}(e')] + l_u(u)`` (without the state
    cost) with shape ``(n_theta, n_v * n_omega, n_y * n_x)``, controls in the public
    order ``v * n_omega + omega``. For the "cost" rule it is computed as

    1. ``P[th, k, y', x'] = V_{t+1}[h(th, k), y', x']`` over the ``K`` headings ``h``
       that the heading stencil reaches from ``th`` (with any turn rate);
    2. the x kernel, then the y kernel, as batched matrix products per ``(th, v)``:
       ``G[th, v, k, y, x]``, the expectation over the position noise;
    3. one product per ``(th, v)`` of ``[gamma T_theta | l_u(v, .)]`` with ``[G ; 1]``,
       which sums over the heading stencil and adds the control cost in one pass.

    Under "forbid" the last product gives the plain expectations; the rule, ``gamma``
    and the control cost are then applied elementwise.
    """

    def __init__(self, tables: MDPTables) -> None:
        n_t, nx, ny, nth = tables.shape
        nv, nw = tables.control_cost.shape
        self.n_t, self.n_theta, self.n_y, self.n_x = n_t, nth, ny, nx
        self.n_v, self.n_omega, self.n_controls = nv, nw, nv * nw
        self.gamma = tables.gamma
        self.forbid = tables.forbid
        self.control_cost = tables.control_cost.astype(float)  # (v, w)
        # x kernel as (th, v, x', x) (right factor), y kernel as (th, v, y, y') (left).
        self.x_kernel = _Stencils(tables.x_index, tables.x_weight, nx, (1, 2, 3, 0))
        self.y_kernel = _Stencils(tables.y_index, tables.y_weight, ny, (1, 2, 0, 3))
        theta = _dense(tables.theta_index, tables.theta_weight, nth)  # (t, th, w, th')
        start, width = _cyclic_windows(np.asarray((theta > 0.0).any(axis=2)))
        self.width = width
        self.headings = (start[..., None] + np.arange(width)) % nth  # (t, th, K)
        reached = np.take_along_axis(theta, self.headings[:, :, None, :], axis=-1)
        self.theta_op = np.zeros((n_t, nth, nv, nw, width + 1))
        if self.forbid:
            self.theta_op[..., :width] = reached[:, :, None]
        else:
            self.theta_op[..., :width] = self.gamma * reached[:, :, None]
            self.theta_op[..., width] = self.control_cost
        # [G ; 1]: the first K rows are refilled per step, the last carries the cost.
        self.stacked = np.zeros((nth, nv, width + 1, ny, nx))
        self.stacked[:, :, width] = 1.0
        state = tables.state_cost.astype(float).transpose(2, 1, 0)  # (th, y, x)
        unsafe = tables.unsafe.transpose(0, 2, 1)  # (t, y, x)
        self.state_cost = state[None] + tables.collision_cost * unsafe[:, None]
        self.safe = (~unsafe).astype(float)
        per_chunk = max(1, _CHUNK_VALUES // (self.n_controls * ny * nx))
        self._chunks = [slice(h, min(h + per_chunk, nth)) for h in range(0, nth, per_chunk)]

    @property
    def state_shape(self) -> tuple[int, int, int, int]:
        return (self.n_t, self.n_theta, self.n_y, self.n_x)

    def q_chunks(self, t: int, v_next: FloatArray) -> Iterator[tuple[slice, FloatArray]]:
        """:meth:`q_values` a few headings at a time, ``(headings, q[headings])``: small
        enough to stay in cache between the last product and the reduction that reads it
        (the "fine" grid has 4.7 million Q-values per time step)."""
        if self.forbid:
            yield slice(None), self.q_values(t, v_next)
            return
        x_kernel, y_kernel = self.x_kernel.at(t), self.y_kernel.at(t)
        stacked = self.stacked.reshape(self.n_theta, self.n_v, self.width + 1, -1)
        for headings in self._chunks:
            self._position_expectations(t, v_next, x_kernel, y_kernel, headings)
            q = np.matmul(self.theta_op[t][headings], stacked[headings])
            yield headings, q.reshape(-1, self.n_controls, self.n_y * self.n_x)

    def q_values(self, t: int, v_next: FloatArray) -> FloatArray:
        """``gamma E[V_{t+1}] + l_u`` for every state and control (class docstring)."""
        if not self.forbid:
            self._position_expectations(t, v_next)
            stacked = self.stacked.reshape(self.n_theta, self.n_v, self.width + 1, -1)
            q = np.matmul(self.theta_op[t], stacked)  # (th, v, w, y x)
            return q.reshape(self.n_theta, self.n_controls, -1)
        safe = self.safe[(t + 1) % self.n_t]
        by_control = (self.n_theta, self.n_v, self.n_omega, self.n_y * self.n_x)
        plain = self._heading_product(t, v_next).reshape(by_control)
        kept = self._heading_product(t, v_next * safe).reshape(by_control)
        mass = self._position_mass(t, safe)  # (th, v, 1, y x): the same for every omega
        ok = mass > 1e-12
        expected = np.where(ok, kept / np.where(ok, mass, 1.0), plain)
        q = self.gamma * expected + self.control_cost[None, :, :, None]
        return q.reshape(self.n_theta, self.n_controls, -1)

    def _heading_product(self, t: int, v_next: FloatArray) -> FloatArray:
        """The plain expectations ``E[V_{t+1}]`` (the "forbid" theta operator)."""
        nth, nv, width = self.n_theta, self.n_v, self.width
        self._position_expectations(t, v_next)
        stacked = self.stacked.reshape(nth, nv, width + 1, -1)
        return np.matmul(self.theta_op[t], stacked).reshape(nth, self.n_controls, -1)

    def _position_expectations(
        self,
        t: int,
        v_next: FloatArray,
        x_kernel: FloatArray | None = None,
        y_kernel: FloatArray | None = None,
        headings: slice = slice(None),
    ) -> None:
        """``G`` (class docstring) into the first K rows of :attr:`stacked`, for the
        ``headings`` only (the kernels are time step ``t``'s, filled when not given)."""
        ny, nx, nv, width = self.n_y, self.n_x, self.n_v, self.width
        x_kernel = self.x_kernel.at(t) if x_kernel is None else x_kernel
        y_kernel = self.y_kernel.at(t) if y_kernel is None else y_kernel
        reached = v_next[self.headings[t, headings]]  # (th, K, y', x')
        reached = reached.reshape(-1, 1, width * ny, nx)
        after_x = np.matmul(reached, x_kernel[headings]).reshape(-1, nv, width, ny, nx)
        # One (y, y') block per (th, v), the same for every reached heading k.
        out = self.stacked[headings, :, :width]
        np.matmul(y_kernel[headings, :, None], after_x, out=out)

    def _position_mass(self, t: int, safe: FloatArray) -> FloatArray:
        """Probability of a safe next position, per ``(th, v, y, x)``, as (th, v, 1, y x)."""
        nth, ny, nx, nv = self.n_theta, self.n_y, self.n_x, self.n_v
        after_x = np.matmul(safe, self.x_kernel.at(t))  # (th, v, y', x)
        mass = np.matmul(self.y_kernel.at(t), after_x)  # (th, v, y, x)
        return mass.reshape(nth, nv, 1, ny * nx)


@dataclass
class Solution:
    """A solved MDP: the greedy policy (grid-control indices) and its value."""

    policy_v: NDArray[np.uint16]
    """(n_t, n_x, n_y, n_theta) index into the v grid."""
    policy_w: NDArray[np.uint16]
    value: NDArray[np.float64]
    """(n_t, n_x, n_y, n_theta)."""
    residuals: list[float] = field(default_factory=list)
    """Bellman residual max |T V - V| per value-iteration sweep (PI's start included),
    then, for PI, per improvement step."""
    iterations: int = 0
    """Improvement steps (PI) or value-iteration sweeps (VI)."""
    eval_sweeps: int = 0
    """Backward sweeps of policy evaluation (PI)."""
    value_sweeps: int = 0
    """Value-iteration sweeps (VI, or PI's start)."""
    converged: bool = False
    solve_time: float = 0.0
    """Seconds the solve took (stored with the solution, so a cached copy keeps it)."""
    solve_peak_memory: float = 0.0
    """Peak traced memory of the solve (bytes), measured by :func:`load_or_solve`."""


def _value_sweep(op: _QOperator, value: FloatArray) -> float:
    """One backward (Gauss-Seidel in time) value-iteration sweep, in place; its residual."""
    residual = 0.0
    best = np.empty((op.n_theta, op.n_y * op.n_x))
    for t in range(op.n_t - 1, -1, -1):
        for headings, q in op.q_chunks(t, value[(t + 1) % op.n_t]):
            q.min(axis=1, out=best[headings])
        updated = best.reshape(value.shape[1:]) + op.state_cost[t]
        residual = max(residual, float(np.max(np.abs(updated - value[t]))))
        value[t] = updated
    return residual


def _greedy_sweep(op: _QOperator, value: FloatArray) -> tuple[FloatArray, NDArray[np.intp], float]:
    """One Bellman backup of every state from ``value`` (Jacobi): the new values, the
    greedy policy (control index ``v * n_omega + w``) and the residual.

    Ties go to the lowest index, as ``argmin`` would (the mask is cheaper: ``argmin``
    over a middle axis copies the array).
    """
    new = np.empty_like(value)
    policy = np.empty(value.shape, dtype=np.intp)
    order = np.arange(op.n_controls)[None, :, None]
    best = np.empty((op.n_theta, op.n_y * op.n_x))
    first = np.empty(best.shape, dtype=np.intp)
    for t in range(op.n_t - 1, -1, -1):
        for headings, q in op.q_chunks(t, value[(t + 1) % op.n_t]):
            q.min(axis=1, out=best[headings])
            ties = np.where(q == best[headings, None], order, op.n_controls)
            ties.min(axis=1, out=first[headings])
        new[t] = best.reshape(value.shape[1:]) + op.state_cost[t]
        policy[t] = first.reshape(value.shape[1:])
    return new, policy, float(np.max(np.abs(new - value)))


def _evaluate(
    op: _QOperator, value: FloatArray, policy: NDArray[np.intp], settings: GPISettings
) -> tuple[FloatArray, int]:
    """Policy evaluation by backward (Gauss-Seidel in time) sweeps until a sweep changes
    V by less than ``eval_tol``; the policy's Q-value is read off the all-controls
    product, which is a few dense products, far cheaper than gathering its stencil."""
    chosen = policy.reshape(op.n_t, op.n_theta, 1, -1)  # (t, th, 1, y x)
    value = value.copy()
    policy_q = np.empty((op.n_theta, op.n_y * op.n_x))
    sweeps = 0
    for sweeps in range(1, settings.max_eval_sweeps + 1):  # noqa: B007 - reported
        change = 0.0
        for t in range(op.n_t - 1, -1, -1):
            for headings, q in op.q_chunks(t, value[(t + 1) % op.n_t]):
                policy_q[headings] = np.take_along_axis(q, chosen[t, headings], axis=1)[:, 0]
            updated = op.state_cost[t] + policy_q.reshape(value.shape[1:])
            change = max(change, float(np.max(np.abs(updated - value[t]))))
            value[t] = updated
        if change < settings.eval_tol:
            break
    return value, sweeps


def solve(tables: MDPTables, settings: GPISettings, progress: bool | None = None) -> Solution:
    """Policy iteration (default) or value iteration (module docstring), the residual
    recorded per sweep and per improvement step."""
    start = time.perf_counter()
    op = _QOperator(tables)
    value = np.zeros(op.state_shape)
    residuals: list[float] = []
    bar = tqdm(
        desc=f"GPI {settings.algorithm}", unit="sweep", disable=_disable(progress), leave=False
    )
    converged = False
    # Value iteration: all of VI, and PI's start (its greedy policy is usually optimal
    # already, so PI then needs one evaluation and one improvement step to confirm it).
    for _ in range(settings.max_iterations):
        residuals.append(_value_sweep(op, value))
        bar.update()
        bar.set_postfix(residual=f"{residuals[-1]:.2e}")
        if residuals[-1] < settings.tol:
            converged = True
            break
    value_sweeps = len(residuals)
    eval_sweeps = improvements = 0
    # The policy greedy with respect to the values (a Jacobi backup).
    _, policy, _ = _greedy_sweep(op, value)
    bar.update()
    if settings.algorithm == "policy_iteration":
        converged = False
        for improvements in range(1, settings.max_iterations + 1):  # noqa: B007 - reported
            value, sweeps = _evaluate(op, value, policy, settings)
            eval_sweeps += sweeps
            _, improved, residual = _greedy_sweep(op, value)
            residuals.append(residual)
            bar.update(sweeps + 1)
            bar.set_postfix(residual=f"{residual:.2e}")
            stable = np.array_equal(improved, policy)
            policy = improved
            if stable or residual < settings.tol:
                converged = True
                break
    bar.close()
    policy_v, policy_w = np.divmod(_to_public_layout(policy), op.n_omega)
    return Solution(
        policy_v=policy_v.astype(np.uint16),
        policy_w=policy_w.astype(np.uint16),
        value=_to_public_layout(value),
        residuals=residuals,
        iterations=improvements if settings.algorithm == "policy_iteration" else value_sweeps,
        eval_sweeps=eval_sweeps,
        value_sweeps=value_sweeps,
        converged=converged,
        solve_time=time.perf_counter() - start,
    )


def bellman_residual(tables: MDPTables, value: FloatArray) -> float:
    """``max |T V - V|`` over all states (``value`` in the public layout)."""
    _, _, residual = _greedy_sweep(_QOperator(tables), _to_solver_layout(value))
    return residual


# -- cache ------------------------------------------------------------------------------
TABLE_FIELDS = (
    "n_t",
    "n_x",
    "n_y",
    "n_theta",
    "n_v",
    "n_omega",
    "position_range",
    "spacing",
    "position_concentration",
    "theta_concentration",
    "kernel",
    "stencil",
    "collision_rule",
    "collision_margin",
    "collision_cost",
    "gamma",
    "Q",
    "R",
    "q",
)
"""The settings that determine the tables; the solution is keyed by every setting."""


def cache_key(problem: Problem, settings: GPISettings, what: str) -> str:
    """Hash of ``problem.key()`` and the settings behind ``what`` ("tables"/"solution")."""
    data = asdict(settings)
    # The tables see the margin rule only through the margin it gives: key by that value
    # (so the default's keys, and caches, are those of before the rule existed).
    data["collision_margin"] = collision_margin(problem, settings)
    for name in ("margin_rule", "collision_risk", "margin_growth_steps"):
        del data[name]
    if what == "tables":
        data = {name: data[name] for name in TABLE_FIELDS}
    elif what != "solution":
        raise ValueError(f"what must be 'tables' or 'solution', got {what!r}")
    blob = json.dumps(
        {"version": CACHE_VERSION, "what": what, "problem": problem.key(), "settings": data},
        sort_keys=True,
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


def _save(path: Path, arrays: dict[str, NDArray[Any]]) -> None:
    with replaced_atomically(path) as tmp, open(tmp, "wb") as handle:
        # numpy's stubs read **arrays as possibly filling allow_pickle (numpy >= 2.1);
        # passing it would store an array of that name on numpy 1.26.
        np.savez(handle, **arrays)  # type: ignore[arg-type]


def _load(path: Path, key: str) -> dict[str, NDArray[Any]] | None:
    if not path.exists():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {name: data[name] for name in data.files}
    except (OSError, ValueError, EOFError):
        return None  # a corrupt or foreign file is rebuilt, never trusted
    if str(arrays.get("key", "")) != key:
        return None
    return arrays


def _tables_to_arrays(tables: MDPTables, key: str) -> dict[str, NDArray[Any]]:
    g = tables.grids
    return {
        "key": np.array(key),
        "grid_x": g.x,
        "grid_y": g.y,
        "grid_theta": g.theta,
        "grid_v": g.v,
        "grid_omega": g.omega,
        "x_index": tables.x_index,
        "x_weight": tables.x_weight,
        "y_index": tables.y_index,
        "y_weight": tables.y_weight,
        "theta_index": tables.theta_index,
        "theta_weight": tables.theta_weight,
        "state_cost": tables.state_cost,
        "control_cost": tables.control_cost,
        "unsafe": tables.unsafe,
        "scalars": np.array([tables.gamma, tables.collision_cost, float(tables.forbid)]),
        "build_time": np.array(tables.build_time),
        "build_peak_memory": np.array(tables.build_peak_memory),
    }


def _tables_from_arrays(a: dict[str, NDArray[Any]]) -> MDPTables:
    gamma, collision_cost, forbid = (float(v) for v in a["scalars"])
    return MDPTables(
        grids=Grids(a["grid_x"], a["grid_y"], a["grid_theta"], a["grid_v"], a["grid_omega"]),
        x_index=a["x_index"],
        x_weight=a["x_weight"],
        y_index=a["y_index"],
        y_weight=a["y_weight"],
        theta_index=a["theta_index"],
        theta_weight=a["theta_weight"],
        state_cost=a["state_cost"],
        control_cost=a["control_cost"],
        unsafe=a["unsafe"],
        gamma=gamma,
        collision_cost=collision_cost,
        forbid=bool(forbid),
        build_time=float(a["build_time"]),
        build_peak_memory=float(a["build_peak_memory"]),
    )


def _solution_to_arrays(solution: Solution, key: str) -> dict[str, NDArray[Any]]:
    return {
        "key": np.array(key),
        "policy_v": solution.policy_v,
        "policy_w": solution.policy_w,
        "value": solution.value,
        "residuals": np.array(solution.residuals, dtype=float),
        "counts": np.array(
            [
                solution.iterations,
                solution.eval_sweeps,
                solution.value_sweeps,
                int(solution.converged),
            ]
        ),
        "solve_time": np.array(solution.solve_time),
        "solve_peak_memory": np.array(solution.solve_peak_memory),
    }


def _solution_from_arrays(a: dict[str, NDArray[Any]]) -> Solution:
    iterations, eval_sweeps, value_sweeps, converged = (int(c) for c in a["counts"])
    return Solution(
        policy_v=a["policy_v"],
        policy_w=a["policy_w"],
        value=a["value"],
        residuals=[float(r) for r in a["residuals"]],
        iterations=iterations,
        eval_sweeps=eval_sweeps,
        value_sweeps=value_sweeps,
        converged=bool(converged),
        solve_time=float(a["solve_time"]),
        solve_peak_memory=float(a["solve_peak_memory"]),
    )


def _read_entry(path: Path, key: str, convert: Callable[[dict[str, NDArray[Any]]], T]) -> T | None:
    """The cache entry at ``path``, or None when it is missing, corrupt or foreign."""
    arrays = _load(path, key)
    if arrays is None:
        return None
    try:
        return convert(arrays)
    except (KeyError, TypeError, ValueError):
        return None  # an entry without the fields this version writes is rebuilt


class MemoryTrace:
    """Peak traced memory (tracemalloc, bytes) above the level at creation, per phase:
    :meth:`phase_peak` returns the peak since the previous call and restarts. Starts
    tracing if it is off (and :meth:`close` stops it then); if it is on, the peaks of an
    enclosing measurement restart too, so measure enclosing blocks with a phase of their
    own (as ``studies.bench_gpi`` does)."""

    def __init__(self) -> None:
        self._own = not tracemalloc.is_tracing()
        if self._own:
            tracemalloc.start()
        self._base = tracemalloc.get_traced_memory()[0]
        tracemalloc.reset_peak()

    def phase_peak(self) -> float:
        peak = tracemalloc.get_traced_memory()[1] - self._base
        tracemalloc.reset_peak()
        return float(max(peak, 0))

    def close(self) -> None:
        if self._own:
            tracemalloc.stop()


@dataclass
class SolvedMDP:
    """Tables and solution, with where they came from and what they cost."""

    problem: Problem
    """The cost problem (weights from the settings)."""
    settings: GPISettings
    tables: MDPTables
    solution: Solution
    tables_cached: bool
    solution_cached: bool
    build_time: float
    """Seconds spent building the tables in this call (0 when loaded)."""
    solve_time: float
    """Seconds spent solving in this call (0 when loaded)."""
    load_time: float
    peak_memory: float
    """Peak traced memory of this call (bytes): loading, building and solving."""

    @property
    def cold_build_time(self) -> float:
        """Seconds the tables took when they were built, here or for the cache."""
        return self.tables.build_time

    @property
    def cold_solve_time(self) -> float:
        """Seconds the solution took when it was computed, here or for the cache."""
        return self.solution.solve_time

    @property
    def cold_setup_time(self) -> float:
        """Seconds a call without the cache takes to build and solve (the cold figures)."""
        return self.tables.build_time + self.solution.solve_time

    @property
    def cold_peak_memory(self) -> float:
        """Peak traced memory (bytes) of building and solving without the cache: the
        larger phase, each measured when it ran and stored with its cache entry."""
        return max(self.tables.build_peak_memory, self.solution.solve_peak_memory)


def load_or_solve(
    problem: Problem,
    settings: GPISettings,
    cache: bool = True,
    progress: bool | None = None,
) -> SolvedMDP:
    """The solved MDP, from the cache when both keys match, else built and stored."""
    if not cache:
        return _load_or_solve(problem, settings, cache, progress)
    solution_key = cache_key(problem, bind(problem, settings)[1], "solution")
    with exclusive(cache_dir() / f"gpi-{solution_key}.lock"):
        return _load_or_solve(problem, settings, cache, progress)


def _load_or_solve(
    problem: Problem,
    settings: GPISettings,
    cache: bool,
    progress: bool | None,
) -> SolvedMDP:
    cost_problem, bound = bind(problem, settings)
    directory = cache_dir()
    tables_key = cache_key(problem, bound, "tables")
    solution_key = cache_key(problem, bound, "solution")
    tables_path = directory / f"gpi-tables-{tables_key}.npz"
    solution_path = directory / f"gpi-solution-{solution_key}.npz"
    trace = MemoryTrace()
    try:
        load_start = time.perf_counter()
        tables = solution = None
        if cache:
            tables = _read_entry(tables_path, tables_key, _tables_from_arrays)
            if tables is not None:
                solution = _read_entry(solution_path, solution_key, _solution_from_arrays)
        load_time = time.perf_counter() - load_start
        peak = trace.phase_peak()
        tables_cached = tables is not None
        solution_cached = solution is not None
        build_time = solve_time = 0.0
        if tables is None:
            tables = build_tables(cost_problem, bound, progress)
            tables.build_peak_memory = trace.phase_peak()
            peak = max(peak, tables.build_peak_memory)
            build_time = tables.build_time
            if cache:
                _save(tables_path, _tables_to_arrays(tables, tables_key))
        if solution is None:
            solution = solve(tables, bound, progress)
            solution.solve_peak_memory = trace.phase_peak()
            peak = max(peak, solution.solve_peak_memory)
            solve_time = solution.solve_time
            if cache:
                _save(solution_path, _solution_to_arrays(solution, solution_key))
    finally:
        trace.close()
    return SolvedMDP(
        problem=cost_problem,
        settings=bound,
        tables=tables,
        solution=solution,
        tables_cached=tables_cached,
        solution_cached=solution_cached,
        build_time=build_time,
        solve_time=solve_time,
        load_time=load_time,
        peak_memory=peak,
    )
