"""GPI on the discretised, time-periodic error-state MDP of PROBLEM.md.

The MDP
-------
States are ``(t, e_x, e_y, e_theta)`` on a grid of ``n_t x n_x x n_y x n_theta`` points
(``t`` modulo the reference period, ``e_theta`` wrapped), controls a uniform grid of
``n_v x n_omega`` points over U. The stage cost is the shared
:func:`mpc_zoo.model.stage_cost`; states whose world position (error plus reference) lies
in an obstacle inflated by ``collision_margin`` or outside the map are *unsafe*.

Transitions
-----------
The mean next error state is the shared noise-free :func:`mpc_zoo.model.error_step`. The
noise is diagonal and the mean's x-component depends only on ``(t, e_x, e_theta, v)``,
its y-component only on ``(t, e_y, e_theta, v)`` and its theta-component only on
``(t, e_theta, omega)``. The transition kernel is a product of 1-D kernels, so it is
stored *separably*: per axis, the indices of ``k`` neighbouring grid points (a
contiguous window around the mean, wrapped for theta) and their weights, in
``uint16``/``float32``. The joint probability of a next grid point is the product of
the three 1-D weights, formed on the fly. For the seed grid this is about 3 MB instead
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

Solving
-------
The MDP is time-periodic: states at ``t`` only lead to ``t + 1``. A *backward sweep*
updating ``V_t`` from the freshly updated ``V_{t+1}`` for ``t = n_t - 1 .. 0`` contracts
the error by ``gamma ** n_t`` (0.006 for the seed), so both policy evaluation (sweeps of
the fixed policy) and value iteration converge in a handful of sweeps. Policy
improvement computes all Q-values per ``t`` with small dense matrix products per axis
(the 1-D kernels scattered into ``n x n`` matrices), which is what makes a full Bellman
backup over 29 million state-control pairs take about a second.

Tables and solutions are cached on disk (``MPC_ZOO_CACHE``, default
``~/.cache/mpc_zoo``), keyed by a hash of the settings that determine them and
``problem.key()``.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.special import ndtr
from tqdm.auto import tqdm

from mpc_zoo.cache import cache_dir, exclusive
from mpc_zoo.cec import PRESETS as CEC_PRESETS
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
from mpc_zoo.presets import resolve_preset

CACHE_VERSION = "gpi-1"
"""Bumped whenever the table or solution format or meaning changes."""

KERNELS = ("smoothed", "gaussian")
COLLISION_RULES = ("cost", "forbid")
ALGORITHMS = ("policy_iteration", "value_iteration")
SPACINGS = ("tanh", "uniform")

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
    position_range: float = 3.0
    """Half-width L of the position-error grid [-L, L] (errors beyond are clipped)."""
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
    """Obstacles are inflated by this much (m) for the unsafe-state test."""
    collision_cost: float = 100.0
    """Extra stage cost of an unsafe state (both rules)."""
    gamma: float | None = None
    """Discount factor; None takes the problem's."""
    Q: tuple[tuple[float, float], tuple[float, float]] | None = None
    """Position-error weight; None takes the problem's."""
    R: tuple[tuple[float, float], tuple[float, float]] | None = None
    """Control weight; None takes the problem's."""
    q: float | None = None
    """Heading-error weight; None takes the problem's."""
    algorithm: str = "policy_iteration"
    """``"policy_iteration"`` or ``"value_iteration"``."""
    tol: float = 1e-6
    """Stop when the Bellman residual ``max |T V - V|`` falls below this (PI also stops
    when the policy is stable)."""
    eval_tol: float = 1e-9
    """Policy evaluation stops when a backward sweep changes V by less than this."""
    max_iterations: int = 200
    """Most improvement steps (PI) or sweeps (VI)."""
    max_eval_sweeps: int = 100
    """Most backward sweeps per policy evaluation."""

    def __post_init__(self) -> None:
        if self.n_t is not None:
            _check_int(self, "n_t", 1)
        for name in ("n_x", "n_y", "n_theta", "n_v", "n_omega"):
            _check_int(self, name, 2, 65535)
        for name in ("position_range", "position_concentration", "theta_concentration"):
            value = float(getattr(self, name))
            if not math.isfinite(value) or value <= 0.0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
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
        for k, n, axis in zip(stencil, (self.n_x, self.n_y, self.n_theta), "xyt", strict=True):
            if not 1 <= k <= n:
                raise ValueError(f"stencil entries must be in [1, grid size], got {k} for {axis}")
        object.__setattr__(self, "stencil", stencil)
        margin = float(self.collision_margin)
        if not math.isfinite(margin) or margin < 0.0:
            raise ValueError(f"collision_margin must be >= 0, got {self.collision_margin!r}")
        object.__setattr__(self, "collision_margin", margin)
        cost = float(self.collision_cost)
        if not math.isfinite(cost) or cost < 0.0:
            raise ValueError(f"collision_cost must be >= 0, got {self.collision_cost!r}")
        object.__setattr__(self, "collision_cost", cost)
        if self.gamma is not None:
            gamma = float(self.gamma)
            if not 0.0 < gamma < 1.0:
                raise ValueError(f"gamma must be in (0, 1) for GPI, got {self.gamma!r}")
            object.__setattr__(self, "gamma", gamma)
        for name in ("Q", "R"):
            if getattr(self, name) is not None:
                object.__setattr__(self, name, _as_matrix(getattr(self, name), 2, name))
        if self.q is not None:
            q = float(self.q)
            if not math.isfinite(q) or q <= 0.0:
                raise ValueError(f"q must be > 0, got {self.q!r}")
            object.__setattr__(self, "q", q)
        for name in ("tol", "eval_tol"):
            value = float(getattr(self, name))
            if not math.isfinite(value) or value <= 0.0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
            object.__setattr__(self, name, value)
        _check_int(self, "max_iterations", 1)
        _check_int(self, "max_eval_sweeps", 1)

    @property
    def n_states(self) -> int:
        n_t = self.n_t if self.n_t is not None else 0
        return n_t * self.n_x * self.n_y * self.n_theta


def _check_int(settings: GPISettings, name: str, low: int, high: int | None = None) -> None:
    value = getattr(settings, name)
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    if value < low or (high is not None and value > high):
        bound = f">= {low}" if high is None else f"in [{low}, {high}]"
        raise ValueError(f"{name} must be {bound}, got {value!r}")
    object.__setattr__(settings, name, int(value))


def _check_choice(settings: GPISettings, name: str, choices: tuple[str, ...]) -> None:
    value = getattr(settings, name)
    if value not in choices:
        raise ValueError(f"{name} must be one of {choices}, got {value!r}")


_TUNED = CEC_PRESETS["tuned"]
TUNED_WEIGHTS: dict[str, Any] = {"Q": _TUNED.Q, "R": _TUNED.R, "q": _TUNED.q}
"""The CEC controllers' tuned weights (mpc_zoo.cec, "tuned"): position error weighs more
than effort, so the policy keeps pace with the reference instead of trading lag for
speed cost. With the seed's Q = R = I the optimal policy lags by design."""

PRESETS: dict[str, GPISettings] = {
    # The seed report's configuration: (100, 21, 21, 10) states, (6, 11) controls and the
    # problem's (seed) weights.
    "seed": GPISettings(),
    # The seed grid with the tuned weights.
    "tuned": GPISettings(**TUNED_WEIGHTS),
    # About 11x the states and 3.5x the controls of the seed grid, tuned weights. Value
    # iteration: it reaches the same policy as policy iteration (tests) in a third of
    # the sweeps, because each backward sweep contracts by gamma ** n_t.
    "fine": GPISettings(
        n_x=31,
        n_y=31,
        n_theta=21,
        n_v=11,
        n_omega=21,
        algorithm="value_iteration",
        **TUNED_WEIGHTS,
    ),
    # For tests: small enough to build and solve in about a second.
    "tiny": GPISettings(
        n_x=7, n_y=7, n_theta=6, n_v=3, n_omega=5, stencil=(3, 3, 2), algorithm="value_iteration"
    ),
}


def resolve_settings(preset: str | GPISettings = "seed", **overrides: Any) -> GPISettings:
    """A :class:`GPISettings` from a preset name (or instance) and field overrides."""
    return resolve_preset(GPISettings, PRESETS, preset, overrides, "GPI")


def bind(problem: Problem, settings: GPISettings) -> tuple[Problem, GPISettings]:
    """Resolve the problem-dependent defaults: ``n_t`` and the cost weights.

    Returns the problem whose weights the MDP uses (the given one with ``Q``, ``R``, ``q``
    and ``gamma`` replaced where the settings set them) and settings with ``n_t`` filled.
    """
    period = problem.reference_period
    if period is None:
        raise ValueError(
            "GPI needs a periodic reference (its MDP is time-periodic); this one never repeats"
        )
    n_t = settings.n_t if settings.n_t is not None else period
    if n_t % period != 0:
        raise ValueError(f"n_t must be a multiple of the reference period {period}, got {n_t}")
    costs = {
        name: getattr(settings, name)
        for name in ("Q", "R", "q", "gamma")
        if getattr(settings, name) is not None
    }
    if problem.gamma >= 1.0 and "gamma" not in costs:
        raise ValueError("gamma must be < 1 for the infinite-horizon MDP; set gamma")
    return replace(problem, **costs), replace(settings, n_t=n_t)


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
    u_x = np.linspace(-1.0, 1.0, s.n_x)
    u_y = np.linspace(-1.0, 1.0, s.n_y)
    # Periodic heading grid: u_j = 2 j / n with j symmetric about 0, so it always holds
    # zero error and, for even n, also -pi.
    j = np.arange(-(s.n_theta // 2), s.n_theta - s.n_theta // 2)
    u_th = 2.0 * j / s.n_theta
    theta = _spaced(u_th, math.pi, s.spacing, s.theta_concentration)
    theta[0] = max(theta[0], -math.pi)
    return Grids(
        x=_spaced(u_x, s.position_range, s.spacing, s.position_concentration),
        y=_spaced(u_y, s.position_range, s.spacing, s.position_concentration),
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
    return nodes[np.clip(j, 0, n - 1)]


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
    n = len(nodes)
    means = np.asarray(means, dtype=float)
    if periodic:
        means = wrap_angle(means)
        # Below the first node the bracket is (last node - 2 pi, first node).
        lower = np.searchsorted(nodes, means, side="right") - 1
    else:
        means = np.clip(means, nodes[0], nodes[-1])
        lower = np.clip(np.searchsorted(nodes, means, side="right") - 1, 0, n - 2)
    if k % 2 == 1:
        left = _node_coord(nodes, lower, periodic)
        right = _node_coord(nodes, lower + 1, periodic)
        centre = np.where(means - left <= right - means, lower, lower + 1)
        start = centre - k // 2
    else:
        start = lower - k // 2 + 1
    if not periodic:
        start = np.clip(start, 0, n - k)
    window = start[..., None] + np.arange(k)
    coords = _node_coord(nodes, window, periodic)
    sig = max(float(sigma), 1e-12)
    m = means[..., None]
    if kernel == "gaussian":
        logw = -0.5 * ((coords - m) / sig) ** 2
        w = np.exp(logw - logw.max(axis=-1, keepdims=True))
    elif kernel == "smoothed":
        w = _hat_expectations(nodes, window, coords, m, sig, periodic)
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
    nodes: FloatArray,
    window: NDArray[np.intp],
    coords: FloatArray,
    mean: FloatArray,
    sigma: float,
    periodic: bool,
) -> FloatArray:
    """``E[phi_j(mean + w)]`` for the hat basis ``phi_j`` of each window node."""
    n = len(nodes)
    prev = _node_coord(nodes, window - 1, periodic)
    nxt = _node_coord(nodes, window + 1, periodic)
    a = (prev - mean) / sigma
    b = (coords - mean) / sigma
    c = (nxt - mean) / sigma
    pdf_a, pdf_b, pdf_c = (np.exp(-0.5 * z * z) / math.sqrt(2.0 * math.pi) for z in (a, b, c))
    cdf_a, cdf_b, cdf_c = ndtr(a), ndtr(b), ndtr(c)
    with np.errstate(divide="ignore", invalid="ignore"):
        rise = ((mean - prev) * (cdf_b - cdf_a) + sigma * (pdf_a - pdf_b)) / (coords - prev)
        fall = ((nxt - mean) * (cdf_c - cdf_b) - sigma * (pdf_b - pdf_c)) / (nxt - coords)
    if not periodic:
        # The end nodes' basis functions stay 1 beyond the grid (partition of unity).
        first = window == 0
        last = window == n - 1
        rise = np.where(first, cdf_b, rise)
        fall = np.where(last, 1.0 - cdf_b, fall)
    return np.clip(np.nan_to_num(rise) + np.nan_to_num(fall), 0.0, None)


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

    @property
    def n_t(self) -> int:
        return int(self.unsafe.shape[0])

    @property
    def shape(self) -> tuple[int, int, int, int]:
        return (self.n_t, len(self.grids.x), len(self.grids.y), len(self.grids.theta))

    @property
    def nbytes(self) -> int:
        arrays = (self.x_index, self.x_weight, self.y_index, self.y_weight)
        arrays += (self.theta_index, self.theta_weight, self.state_cost, self.control_cost)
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
    t = np.arange(s.n_t)
    sigma = problem.sigma
    kx, ky, kth = s.stencil
    zeros = np.zeros(1)
    bar = tqdm(total=4, desc="GPI tables", disable=_disable(progress), leave=False)

    # The x-mean depends on (t, e_x, e_theta, v) only: evaluate the shared error_step there.
    e = _stack(g.x[:, None, None], zeros, g.theta[None, :, None])  # (n_x, n_th, 1, 3)
    u = _stack(g.v[None, None, :], zeros, None)  # (1, 1, n_v, 2)
    mean_x = error_step(problem, t[:, None, None, None], e[None], u[None])[..., 0]
    x_index, x_weight = axis_weights(g.x, mean_x, sigma[0], kx, False, s.kernel)
    bar.update()
    e = _stack(zeros, g.y[:, None, None], g.theta[None, :, None])
    mean_y = error_step(problem, t[:, None, None, None], e[None], u[None])[..., 1]
    y_index, y_weight = axis_weights(g.y, mean_y, sigma[1], ky, False, s.kernel)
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
    unsafe = in_collision(problem, world, s.collision_margin) | outside_map(problem, world)
    bar.update()
    bar.close()
    return MDPTables(
        grids=g,
        x_index=x_index.astype(np.uint16),
        x_weight=x_weight.astype(np.float32),
        y_index=y_index.astype(np.uint16),
        y_weight=y_weight.astype(np.float32),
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
def _dense(index: IndexArray, weight: WeightArray, n: int) -> FloatArray:
    """Scatter a 1-D stencil (..., m, k) into dense rows (..., m, n)."""
    out = np.zeros((*index.shape[:-1], n))
    np.put_along_axis(out, index.astype(np.intp), weight.astype(float), axis=-1)
    return out


class _Backup:
    """Expected next values E[V_{t+1}] for all grid states and controls at one ``t``."""

    def __init__(self, tables: MDPTables) -> None:
        self.tables = tables
        self.nx, self.ny, self.nth = tables.shape[1:]
        self.nv, self.nw = tables.control_cost.shape

    def operators(self, t: int) -> tuple[FloatArray, FloatArray, FloatArray]:
        tb = self.tables
        # (n_th, n_v, n_x, n_x'), (n_th, n_v, n_y, n_y'), (n_w, n_th, n_th')
        tx = _dense(tb.x_index[t], tb.x_weight[t], self.nx).transpose(1, 2, 0, 3)
        ty = _dense(tb.y_index[t], tb.y_weight[t], self.ny).transpose(1, 2, 0, 3)
        tth = _dense(tb.theta_index[t], tb.theta_weight[t], self.nth).transpose(1, 0, 2)
        return tx, ty, tth

    def expected(self, t: int, v_next: FloatArray) -> FloatArray:
        """E[V_{t+1}(e')] with shape (n_x, n_y, n_theta, n_v, n_omega)."""
        tx, ty, tth = self.operators(t)
        if not self.tables.forbid:
            return self._contract(tx, ty, tth, v_next)
        safe = (~self.tables.unsafe[(t + 1) % self.tables.n_t]).astype(float)
        plain = self._contract(tx, ty, tth, v_next)
        num = self._contract(tx, ty, tth, v_next * safe[..., None])
        mass = self._mass(tx, ty, safe)
        ok = mass > 1e-12
        return np.where(ok, num / np.where(ok, mass, 1.0), plain)

    def _contract(
        self, tx: FloatArray, ty: FloatArray, tth: FloatArray, v_next: FloatArray
    ) -> FloatArray:
        nx, ny, nth, nv, nw = self.nx, self.ny, self.nth, self.nv, self.nw
        # theta: a[x', y', w, th] = sum_th' tth[w, th, th'] v[x', y', th']
        a = np.tensordot(v_next, tth, axes=([2], [2]))
        a = a.transpose(3, 1, 0, 2).reshape(nth, 1, ny, nx * nw)  # (th, 1, y', x' w)
        b = np.matmul(ty, a)  # (th, v, y, x' w)
        b = b.reshape(nth, nv, ny, nx, nw).transpose(0, 1, 3, 2, 4).reshape(nth, nv, nx, ny * nw)
        c = np.matmul(tx, b).reshape(nth, nv, nx, ny, nw)  # (th, v, x, y, w)
        return c.transpose(2, 3, 0, 1, 4)

    def _mass(self, tx: FloatArray, ty: FloatArray, safe: FloatArray) -> FloatArray:
        b = np.matmul(ty, safe.T[None, None])  # (th, v, y, x')
        c = np.matmul(tx, b.transpose(0, 1, 3, 2))  # (th, v, x, y)
        return c.transpose(2, 3, 0, 1)[..., None]  # (x, y, th, v, 1)


@dataclass
class Solution:
    """A solved MDP: the greedy policy (grid-control indices) and its value."""

    policy_v: NDArray[np.uint16]
    """(n_t, n_x, n_y, n_theta) index into the v grid."""
    policy_w: NDArray[np.uint16]
    value: NDArray[np.float64]
    """(n_t, n_x, n_y, n_theta)."""
    residuals: list[float] = field(default_factory=list)
    """Bellman residual max |T V - V| per improvement step (PI) or sweep (VI)."""
    iterations: int = 0
    eval_sweeps: int = 0
    converged: bool = False
    solve_time: float = 0.0


def _greedy_sweep(
    tables: MDPTables, value: FloatArray, backup: _Backup, gauss_seidel: bool, bar: Any
) -> tuple[FloatArray, NDArray[np.intp], NDArray[np.intp], float]:
    """One Bellman backup of every state: new values, greedy policy and residual."""
    n_t = tables.n_t
    new = value.copy() if gauss_seidel else np.empty_like(value)
    pol = np.empty((*value.shape, 2), dtype=np.intp)
    nv, nw = tables.control_cost.shape
    for t in range(n_t - 1, -1, -1):
        source = new if gauss_seidel else value
        q = tables.stage_cost_t(t) + tables.gamma * backup.expected(t, source[(t + 1) % n_t])
        flat = q.reshape(*q.shape[:3], nv * nw)
        best = np.argmin(flat, axis=-1)
        new[t] = np.take_along_axis(flat, best[..., None], axis=-1)[..., 0]
        pol[t, ..., 0], pol[t, ..., 1] = np.divmod(best, nw)
        bar.update()
    residual = float(np.max(np.abs(new - value)))
    return new, pol[..., 0], pol[..., 1], residual


def _evaluate(
    tables: MDPTables,
    value: FloatArray,
    policy_v: NDArray[np.intp],
    policy_w: NDArray[np.intp],
    settings: GPISettings,
    backup: _Backup,
) -> tuple[FloatArray, int]:
    """Policy evaluation by backward (Gauss-Seidel in time) sweeps.

    The policy's expected next value is read off the all-controls backup: its dense
    per-axis products are several times faster than gathering the policy's own stencil.
    """
    n_t = tables.n_t
    nw = tables.control_cost.shape[1]
    chosen = (policy_v * nw + policy_w)[..., None]
    cost = np.empty(value.shape)
    for t in range(n_t):
        flat = tables.stage_cost_t(t).reshape(*value.shape[1:], -1)
        cost[t] = np.take_along_axis(flat, chosen[t], axis=-1)[..., 0]
    value = value.copy()
    sweeps = 0
    for sweeps in range(1, settings.max_eval_sweeps + 1):  # noqa: B007 - reported
        change = 0.0
        for t in range(n_t - 1, -1, -1):
            expected = backup.expected(t, value[(t + 1) % n_t])
            flat = expected.reshape(*value.shape[1:], -1)
            nxt = np.take_along_axis(flat, chosen[t], axis=-1)[..., 0]
            updated = cost[t] + tables.gamma * nxt
            change = max(change, float(np.max(np.abs(updated - value[t]))))
            value[t] = updated
        if change < settings.eval_tol:
            break
    return value, sweeps


def solve(tables: MDPTables, settings: GPISettings, progress: bool | None = None) -> Solution:
    """Policy iteration (default) or value iteration; residual recorded per iteration."""
    start = time.perf_counter()
    backup = _Backup(tables)
    value = np.zeros(tables.shape)
    residuals: list[float] = []
    eval_sweeps = 0
    converged = False
    bar = tqdm(desc=f"GPI {settings.algorithm}", unit="t", disable=_disable(progress), leave=False)
    if settings.algorithm == "value_iteration":
        for _ in range(settings.max_iterations):
            value, pol_v, pol_w, residual = _greedy_sweep(tables, value, backup, True, bar)
            residuals.append(residual)
            bar.set_postfix(residual=f"{residual:.2e}")
            if residual < settings.tol:
                converged = True
                break
        # The policy greedy with respect to the converged values (a Jacobi backup).
        _, pol_v, pol_w, _ = _greedy_sweep(tables, value, backup, False, bar)
    else:
        # Start from the greedy policy of one backward (Gauss-Seidel) sweep from V = 0:
        # it already sees a whole period ahead, unlike the myopic policy of V = 0.
        start_value, _, _, _ = _greedy_sweep(tables, value, backup, True, bar)
        _, pol_v, pol_w, _ = _greedy_sweep(tables, start_value, backup, False, bar)
        value = start_value
        for _ in range(settings.max_iterations):
            value, sweeps = _evaluate(tables, value, pol_v, pol_w, settings, backup)
            eval_sweeps += sweeps
            _, new_v, new_w, residual = _greedy_sweep(tables, value, backup, False, bar)
            residuals.append(residual)
            bar.set_postfix(residual=f"{residual:.2e}")
            stable = np.array_equal(new_v, pol_v) and np.array_equal(new_w, pol_w)
            pol_v, pol_w = new_v, new_w
            if stable or residual < settings.tol:
                converged = True
                break
    bar.close()
    return Solution(
        policy_v=pol_v.astype(np.uint16),
        policy_w=pol_w.astype(np.uint16),
        value=value,
        residuals=residuals,
        iterations=len(residuals),
        eval_sweeps=eval_sweeps,
        converged=converged,
        solve_time=time.perf_counter() - start,
    )


def bellman_residual(tables: MDPTables, value: FloatArray) -> float:
    """``max |T V - V|`` over all states."""
    with tqdm(disable=True) as bar:
        _, _, _, residual = _greedy_sweep(tables, value, _Backup(tables), False, bar)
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
        np.savez(handle, **arrays)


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
    )


@dataclass
class SolvedMDP:
    """Tables and solution, with where they came from."""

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
    load_time: float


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
    load_start = time.perf_counter()
    tables = solution = None
    if cache:
        arrays = _load(tables_path, tables_key)
        tables = _tables_from_arrays(arrays) if arrays is not None else None
        arrays = _load(solution_path, solution_key) if tables is not None else None
        if arrays is not None:
            solution = Solution(
                policy_v=arrays["policy_v"],
                policy_w=arrays["policy_w"],
                value=arrays["value"],
                residuals=[float(r) for r in arrays["residuals"]],
                iterations=int(arrays["counts"][0]),
                eval_sweeps=int(arrays["counts"][1]),
                converged=bool(arrays["counts"][2]),
                solve_time=float(arrays["solve_time"]),
            )
    load_time = time.perf_counter() - load_start
    tables_cached = tables is not None
    solution_cached = solution is not None
    build_time = solve_time = 0.0
    if tables is None:
        tables = build_tables(cost_problem, bound, progress)
        build_time = tables.build_time
        if cache:
            _save(tables_path, _tables_to_arrays(tables, tables_key))
    if solution is None:
        solution = solve(tables, bound, progress)
        solve_time = solution.solve_time
        if cache:
            _save(
                solution_path,
                {
                    "key": np.array(solution_key),
                    "policy_v": solution.policy_v,
                    "policy_w": solution.policy_w,
                    "value": solution.value,
                    "residuals": np.array(solution.residuals, dtype=float),
                    "counts": np.array(
                        [solution.iterations, solution.eval_sweeps, int(solution.converged)]
                    ),
                    "solve_time": np.array(solution.solve_time),
                },
            )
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
    )
