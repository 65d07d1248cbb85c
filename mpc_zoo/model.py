"""The benchmark problem: the single source of truth every controller and study uses.

Everything here follows ``docs/problem.md``: the Euler-discretised unicycle, the
reference (the course's Lissajous by default, any kind of :mod:`mpc_zoo.references`),
the circular obstacles, the error state and the stage cost. Functions are vectorised
over leading axes so that the MDP builder (GPI) and the metrics use the very same code
as the MPC controllers. This module imports numpy and the reference kinds only (no
pandas, no controller registry), so that workers and tools can load it cheaply.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields, replace
from functools import cached_property
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mpc_zoo.references import (
    Circle,
    Lissajous,
    Reference,
    Samples,
    Waypoints,
    as_reference,
    steps_array,
)
from mpc_zoo.validation import MAX_EPISODE_STEPS, integer, real

__all__ = [
    "CONTROL_DIM",
    "STATE_DIM",
    "Circle",
    "FloatArray",
    "Lissajous",
    "Obstacle",
    "Problem",
    "Reference",
    "Samples",
    "Waypoints",
    "control_cost",
    "error_state",
    "error_step",
    "in_collision",
    "jacobians",
    "noise_floor",
    "obstacle_distances",
    "outside_map",
    "reference",
    "reference_phase",
    "reference_window",
    "rollout_nominal",
    "signed_distance",
    "stage_cost",
    "state_cost",
    "step",
    "step_casadi",
    "wrap_angle",
]

FloatArray = NDArray[np.float64]

STATE_DIM = 3
CONTROL_DIM = 2


def wrap_angle(angle: ArrayLike) -> FloatArray:
    """Wrap an angle to [-pi, pi), the convention of docs/problem.md."""
    return (np.asarray(angle, dtype=float) + np.pi) % (2.0 * np.pi) - np.pi


@dataclass(frozen=True)
class Obstacle:
    """A circular obstacle."""

    center: tuple[float, float]
    radius: float

    def __post_init__(self) -> None:
        center = _as_tuple(self.center, 2, "obstacle.center")
        object.__setattr__(self, "center", center)
        radius = real(self.radius, "obstacle.radius", 0.0, low_open=True)
        object.__setattr__(self, "radius", radius)


def _refuse_booleans(value: Any, name: str, what: str) -> None:
    """A ValueError for ``True``/``False`` (or an array of them) where numbers belong:
    numpy would read them as 1 and 0."""
    try:
        kind = np.asarray(value).dtype.kind
    except (TypeError, ValueError):
        return  # not array-like at all: the caller's conversion names it
    if kind == "b":
        raise ValueError(f"{name} must be {what}, got booleans {value!r}")


def _as_tuple(value: Any, length: int, name: str) -> tuple[float, ...]:
    _refuse_booleans(value, name, f"{length} numbers")
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be {length} numbers, got {value!r}") from exc
    if arr.shape != (length,):
        raise ValueError(f"{name} must have shape ({length},), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return tuple(float(v) for v in arr)


def _as_matrix(value: Any, n: int, name: str) -> tuple[tuple[float, ...], ...]:
    _refuse_booleans(value, name, f"a {n}x{n} matrix")
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a {n}x{n} matrix, got {value!r}") from exc
    if arr.ndim == 0:
        arr = float(arr) * np.eye(n)
    if arr.shape != (n, n):
        raise ValueError(f"{name} must have shape ({n}, {n}), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite")
    if not np.allclose(arr, arr.T, atol=1e-12):
        raise ValueError(f"{name} must be symmetric")
    if np.linalg.eigvalsh(arr).min() <= 0.0:
        raise ValueError(f"{name} must be positive definite, eigenvalues {np.linalg.eigvalsh(arr)}")
    return tuple(tuple(float(v) for v in row) for row in arr)


@dataclass(frozen=True)
class Problem:
    """The tracking problem: dynamics, noise, constraints, reference and cost.

    Frozen and made of tuples, so it is hashable (it keys caches) and picklable (it
    travels to worker processes). ``to_dict``/``from_dict`` give a JSON form.
    The defaults are the course (seed) values of ``docs/problem.md``. ``reference`` is
    any :class:`~mpc_zoo.references.Reference` (or its dict form, with a ``kind`` key).
    """

    dt: float = 0.5
    sigma: tuple[float, float, float] = (0.04, 0.04, 0.004)
    u_min: tuple[float, float] = (0.0, -1.0)
    u_max: tuple[float, float] = (1.0, 1.0)
    obstacles: tuple[Obstacle, ...] = (
        Obstacle((-2.0, -2.0), 0.5),
        Obstacle((1.0, 2.0), 0.5),
    )
    map_min: tuple[float, float] = (-3.0, -3.0)
    map_max: tuple[float, float] = (3.0, 3.0)
    x0: tuple[float, float, float] = (1.5, 0.0, math.pi / 2.0)
    n_steps: int = 240
    Q: tuple[tuple[float, float], tuple[float, float]] = ((1.0, 0.0), (0.0, 1.0))
    R: tuple[tuple[float, float], tuple[float, float]] = ((1.0, 0.0), (0.0, 1.0))
    q: float = 1.0
    gamma: float = 0.95
    reference: Reference = field(default_factory=Lissajous)

    def __post_init__(self) -> None:
        dt = real(self.dt, "dt", 0.0, low_open=True)
        object.__setattr__(self, "dt", dt)
        sigma = _as_tuple(self.sigma, STATE_DIM, "sigma")
        if min(sigma) < 0.0:
            raise ValueError(f"sigma must be >= 0, got {sigma}")
        object.__setattr__(self, "sigma", sigma)
        u_min = _as_tuple(self.u_min, CONTROL_DIM, "u_min")
        u_max = _as_tuple(self.u_max, CONTROL_DIM, "u_max")
        if any(lo > hi for lo, hi in zip(u_min, u_max, strict=True)):
            raise ValueError(f"u_min must not exceed u_max, got u_min={u_min}, u_max={u_max}")
        object.__setattr__(self, "u_min", u_min)
        object.__setattr__(self, "u_max", u_max)
        map_min = _as_tuple(self.map_min, 2, "map_min")
        map_max = _as_tuple(self.map_max, 2, "map_max")
        if any(lo >= hi for lo, hi in zip(map_min, map_max, strict=True)):
            raise ValueError(f"map_min must be below map_max, got {map_min} and {map_max}")
        object.__setattr__(self, "map_min", map_min)
        object.__setattr__(self, "map_max", map_max)
        obstacles = []
        for obs in self.obstacles:
            if isinstance(obs, Obstacle):
                obstacles.append(obs)
            elif isinstance(obs, dict):
                obstacles.append(Obstacle(**obs))
            else:
                try:
                    center, radius = obs
                except (TypeError, ValueError) as exc:
                    raise ValueError(
                        f"obstacles must be Obstacle or (center, radius), got {obs!r}"
                    ) from exc
                obstacles.append(Obstacle(center, radius))
        object.__setattr__(self, "obstacles", tuple(obstacles))
        object.__setattr__(self, "x0", _as_tuple(self.x0, STATE_DIM, "x0"))
        # A rollout keeps every step: the bound keeps a slip from exhausting the memory.
        object.__setattr__(self, "n_steps", integer(self.n_steps, "n_steps", 1, MAX_EPISODE_STEPS))
        object.__setattr__(self, "Q", _as_matrix(self.Q, 2, "Q"))
        object.__setattr__(self, "R", _as_matrix(self.R, 2, "R"))
        object.__setattr__(self, "q", real(self.q, "q", 0.0, low_open=True))
        object.__setattr__(self, "gamma", real(self.gamma, "gamma", 0.0, 1.0, low_open=True))
        object.__setattr__(self, "reference", _reference_field(self.reference, dt))

    # -- array views -----------------------------------------------------------------
    @property
    def Q_matrix(self) -> FloatArray:
        return np.array(self.Q, dtype=float)

    @property
    def R_matrix(self) -> FloatArray:
        return np.array(self.R, dtype=float)

    @property
    def sigma_array(self) -> FloatArray:
        return np.array(self.sigma, dtype=float)

    @property
    def u_lower(self) -> FloatArray:
        return np.array(self.u_min, dtype=float)

    @property
    def u_upper(self) -> FloatArray:
        return np.array(self.u_max, dtype=float)

    @property
    def x0_array(self) -> FloatArray:
        return np.array(self.x0, dtype=float)

    @property
    def obstacle_centers(self) -> FloatArray:
        return np.array([o.center for o in self.obstacles], dtype=float).reshape(-1, 2)

    @property
    def obstacle_radii(self) -> FloatArray:
        return np.array([o.radius for o in self.obstacles], dtype=float)

    @property
    def safe_control(self) -> FloatArray:
        """The control used when a controller has nothing better: stand still."""
        return np.clip(np.zeros(CONTROL_DIM), self.u_lower, self.u_upper)

    def obstacles_at_start(self) -> tuple[int, ...]:
        """The indices of the obstacles whose interior holds the start position ``x0``
        (the collision test of :func:`in_collision`: the boundary itself is free)."""
        distances = obstacle_distances(self, self.x0_array)
        return tuple(int(i) for i in np.flatnonzero(distances < 0.0))

    @cached_property
    def reference_period(self) -> int | None:
        """The reference's period in steps at this ``dt``; None when it never repeats."""
        return self.reference.period_steps(self.dt)

    # -- serialisation -----------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        data = asdict(self)
        data["reference"] = self.reference.to_dict()
        return json.loads(json.dumps(data))

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Problem:
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown Problem fields: {sorted(unknown)}")
        return cls(**data)

    def key(self) -> str:
        """A stable hash of every field, for cache keys."""
        blob = json.dumps(self.to_dict(), sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:16]

    def with_noise_scale(self, scale: float) -> Problem:
        if scale < 0:
            raise ValueError(f"noise scale must be >= 0, got {scale}")
        sx, sy, stheta = self.sigma
        return replace(self, sigma=(scale * sx, scale * sy, scale * stheta))


def _reference_field(value: Any, dt: float) -> Reference:
    """The ``reference`` field as a Reference; an old Lissajous dict may still carry the
    ``period`` that is now derived, which is accepted only where it agrees."""
    if (
        isinstance(value, Mapping)
        and "period" in value
        and value.get("kind", "lissajous") == ("lissajous")
    ):
        stated = value["period"]
        value = {k: v for k, v in value.items() if k != "period"}
        ref = as_reference(value)
        derived = ref.period_steps(dt)
        if stated != derived:
            raise ValueError(
                f"reference.period is derived from dt and the frequencies ({derived} steps "
                f"at dt={dt}); drop it, got {stated!r}"
            )
        return ref
    return as_reference(value)


# -- reference ---------------------------------------------------------------------------
def reference(problem: Problem, t: ArrayLike) -> FloatArray:
    """Reference ``(rx, ry, alpha)`` at integer step(s) ``t``; shape ``t.shape + (3,)``."""
    steps = np.asarray(t)
    if steps.dtype.kind not in "iu":
        steps = steps_array(steps)
    return problem.reference.evaluate(steps, problem.dt)


def reference_window(problem: Problem, t: int, length: int) -> FloatArray:
    """References ``r_t .. r_{t+length-1}``, shape ``(length, 3)``."""
    return problem.reference.evaluate(np.arange(t, t + length), problem.dt)


def reference_phase(problem: Problem, t: int) -> int:
    """Step ``t`` reduced modulo the reference period (``t`` itself when aperiodic): the
    key under which a controller may cache per-step reference data."""
    period = problem.reference_period
    return int(t) % period if period is not None else int(t)


# -- dynamics ----------------------------------------------------------------------------
def step(problem: Problem, x: ArrayLike, u: ArrayLike, w: ArrayLike | None = None) -> FloatArray:
    """One Euler step of the unicycle, vectorised over leading axes of ``x`` and ``u``."""
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    theta = x[..., 2]
    v = u[..., 0]
    omega = u[..., 1]
    dx = np.stack(np.broadcast_arrays(v * np.cos(theta), v * np.sin(theta), omega), axis=-1)
    nxt = x + problem.dt * dx
    if w is not None:
        nxt = nxt + np.asarray(w, dtype=float)
    return nxt


def step_casadi(problem: Problem, x: Any, u: Any) -> Any:
    """The CasADi twin of :func:`step` (noise-free); works for SX and MX."""
    import casadi as ca

    return x + problem.dt * ca.vertcat(u[0] * ca.cos(x[2]), u[0] * ca.sin(x[2]), u[1])


def jacobians(problem: Problem, x: ArrayLike, u: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Analytic Jacobians ``A = d step / dx`` and ``B = d step / du``.

    Vectorised: for leading shape ``S`` returns ``A`` of shape ``S + (3, 3)`` and
    ``B`` of shape ``S + (3, 2)``.
    """
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    shape = np.broadcast_shapes(x.shape[:-1], u.shape[:-1])
    theta = np.broadcast_to(x[..., 2], shape)
    v = np.broadcast_to(u[..., 0], shape)
    c, s = np.cos(theta), np.sin(theta)
    dt = problem.dt
    A = np.broadcast_to(np.eye(STATE_DIM), (*shape, STATE_DIM, STATE_DIM)).copy()
    A[..., 0, 2] = -dt * v * s
    A[..., 1, 2] = dt * v * c
    B = np.zeros((*shape, STATE_DIM, CONTROL_DIM))
    B[..., 0, 0] = dt * c
    B[..., 1, 0] = dt * s
    B[..., 2, 1] = dt
    return A, B


def rollout_nominal(problem: Problem, x: ArrayLike, controls: ArrayLike) -> FloatArray:
    """Noise-free states ``x_0 .. x_T`` under ``controls`` of shape ``(T, 2)``."""
    controls = np.asarray(controls, dtype=float)
    states = np.empty((controls.shape[0] + 1, STATE_DIM))
    states[0] = x
    for i, u in enumerate(controls):
        states[i + 1] = step(problem, states[i], u)
    return states


# -- error state -------------------------------------------------------------------------
def error_state(problem: Problem, t: ArrayLike, x: ArrayLike) -> FloatArray:
    """``e = (p - r_t, wrap(theta - alpha_t))``."""
    x = np.asarray(x, dtype=float)
    r = reference(problem, t)
    e = x - r
    e[..., 2] = wrap_angle(e[..., 2])
    return e


def error_step(
    problem: Problem,
    t: ArrayLike,
    e: ArrayLike,
    u: ArrayLike,
    w: ArrayLike | None = None,
) -> FloatArray:
    """The error dynamics of docs/problem.md, angle wrapped; vectorised."""
    e = np.asarray(e, dtype=float)
    u = np.asarray(u, dtype=float)
    t = np.asarray(t)
    r_now = reference(problem, t)
    r_next = reference(problem, t + 1)
    theta = e[..., 2] + r_now[..., 2]
    v = u[..., 0]
    omega = u[..., 1]
    dt = problem.dt
    nxt_x = e[..., 0] + dt * v * np.cos(theta) + r_now[..., 0] - r_next[..., 0]
    nxt_y = e[..., 1] + dt * v * np.sin(theta) + r_now[..., 1] - r_next[..., 1]
    nxt_th = e[..., 2] + dt * omega + r_now[..., 2] - r_next[..., 2]
    if w is not None:
        w = np.asarray(w, dtype=float)
        nxt_x = nxt_x + w[..., 0]
        nxt_y = nxt_y + w[..., 1]
        nxt_th = nxt_th + w[..., 2]
    return np.stack(np.broadcast_arrays(nxt_x, nxt_y, wrap_angle(nxt_th)), axis=-1)


# -- cost --------------------------------------------------------------------------------
def state_cost(problem: Problem, e: ArrayLike) -> FloatArray:
    """``p~' Q p~ + q (1 - cos(theta~))^2``, vectorised."""
    e = np.asarray(e, dtype=float)
    p = e[..., :2]
    quad = np.einsum("...i,ij,...j->...", p, problem.Q_matrix, p)
    return quad + problem.q * (1.0 - np.cos(e[..., 2])) ** 2


def control_cost(problem: Problem, u: ArrayLike) -> FloatArray:
    """``u' R u``, vectorised."""
    u = np.asarray(u, dtype=float)
    return np.einsum("...i,ij,...j->...", u, problem.R_matrix, u)


def stage_cost(problem: Problem, e: ArrayLike, u: ArrayLike) -> FloatArray:
    """The stage cost ``l(e, u)`` of docs/problem.md, vectorised."""
    return state_cost(problem, e) + control_cost(problem, u)


# -- geometry ----------------------------------------------------------------------------
def obstacle_distances(problem: Problem, p: ArrayLike) -> FloatArray:
    """Signed distance from positions to each obstacle boundary (negative inside).

    ``p`` has shape ``S + (2,)`` (extra trailing state entries are ignored); the result
    has shape ``S + (n_obstacles,)``.
    """
    p = np.asarray(p, dtype=float)[..., :2]
    diff = p[..., None, :] - problem.obstacle_centers
    return np.linalg.norm(diff, axis=-1) - problem.obstacle_radii


def signed_distance(problem: Problem, p: ArrayLike) -> FloatArray:
    """Signed distance to the nearest obstacle (negative inside one)."""
    d = obstacle_distances(problem, p)
    if d.shape[-1] == 0:
        return np.full(d.shape[:-1], np.inf)
    return d.min(axis=-1)


def in_collision(problem: Problem, p: ArrayLike, margin: float = 0.0) -> NDArray[np.bool_]:
    """True where the position lies inside an obstacle inflated by ``margin``."""
    return signed_distance(problem, p) < margin


def outside_map(problem: Problem, p: ArrayLike) -> NDArray[np.bool_]:
    p = np.asarray(p, dtype=float)[..., :2]
    lo = np.array(problem.map_min)
    hi = np.array(problem.map_max)
    return np.any((p < lo) | (p > hi), axis=-1)


def noise_floor(problem: Problem, n_steps: int | None = None) -> float:
    """Expected aligned position error over ``n_steps`` (default: the problem's episode)
    from one step of noise alone.

    ``E||w_xy|| = sigma sqrt(pi/2)`` for isotropic 2-D Gaussian noise (docs/problem.md).
    """
    steps = problem.n_steps if n_steps is None else int(n_steps)
    sx, sy = problem.sigma[0], problem.sigma[1]
    return float(steps * 0.5 * (sx + sy) * math.sqrt(math.pi / 2.0))
