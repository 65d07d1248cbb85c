"""Collision risk: exact binomial bounds on a measured rate, and obstacle margins from a
target risk.

Measuring a rate
----------------
A study that sees ``k`` collisions in ``n`` independent trials (episodes or steps) can
quote the *exact* Clopper-Pearson bounds on the true probability ``p``:
:func:`clopper_pearson_upper` is the largest ``p`` under which seeing ``k`` or fewer
events still has probability ``alpha = 1 - confidence`` (one-sided, the default: "the
risk is below this at 95 % confidence"), or ``alpha / 2`` for the two-sided interval.
For ``k = 0`` the one-sided bound is ``1 - alpha^(1/n)`` (about ``3 / n`` at 95 %, the
"rule of three"): zero collisions in 2000 episodes bounds the per-episode risk below
0.15 %.

Margins from a risk
-------------------
The CEC problem keeps each predicted position ``p_k`` (``k = 1 .. T``) at least ``r +
m_k`` from an obstacle of radius ``r``. Let ``p_k`` be the noise-free prediction and the
true position ``p_k + d_k``. A circle lies entirely inside the half-space beyond the
tangent at the point nearest to ``p_k``, so the robot can only be inside it when the
component of ``d_k`` along that tangent's normal exceeds ``m_k``. With ``d_k`` Gaussian
of standard deviation ``s_k`` along any direction, the chance constraint
``P(collision at stage k) <= eps`` therefore holds for ``m_k = Phi^{-1}(1 - eps) s_k``.

``s_k`` is the open-loop spread of the prediction. The position noise (``sigma_xy`` per
axis and step) adds up over the steps: ``sigma_xy^2 k``. The heading noise
(``sigma_theta``) turns every later step of length ``v dt`` by the heading error
accumulated so far, which moves the position sideways by ``v dt sum_i dtheta_i``: a
variance of ``(v dt sigma_theta)^2 (1^2 + 2^2 + ... + (k-1)^2)`` at speed ``v``
(linearised; :func:`predicted_position_std` uses the largest speed, an upper bound).

The controller replans at every step, so a push is answered one step later, *if* the
robot can move away from the obstacle. It cannot always: ``v >= 0``, so a robot facing
the obstacle must first turn, at most ``omega_max dt`` per step. ``growth_cap`` stops the
accumulation after that many steps (the steps the robot may need before it can react);
``None`` accumulates over the whole horizon.

Heading room
------------
Where the robot will face the obstacle, it cannot answer a push at all until it has
turned side-on: up to ``(pi / 2) / (omega_max dt)`` steps (3.1 on the course problem)
during which the noise keeps adding up. :class:`MarginModel` adds those steps to the
accumulation of a predicted state that faces an obstacle, scaled smoothly by how
squarely it faces it: ``turn_steps * max(0, cos phi)^2``, with ``phi`` the angle between
the heading and the direction to the obstacle's centre (0 side-on or facing away, the
full turn facing the centre). Closed-loop episodes show why it matters: the collisions
of the CEC controllers happen where the reference turns faster than the robot can
(about 2.4 rad in four steps past C2) and the robot, stopped and turning in place
through the heading that faces C2, is walked into it by the noise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.special import ndtri

from mpc_zoo.model import FloatArray


def _check_counts(k: int, n: int, confidence: float) -> tuple[int, int]:
    if int(n) != n or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    if int(k) != k or not 0 <= k <= n:
        raise ValueError(f"k must be an integer in [0, n={n}], got {k!r}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence!r}")
    return int(k), int(n)


def clopper_pearson_upper(
    k: int, n: int, confidence: float = 0.95, two_sided: bool = False
) -> float:
    """Exact upper confidence bound on a probability from ``k`` events in ``n`` trials.

    One-sided by default (``P(p <= bound) >= confidence``); ``two_sided=True`` gives the
    upper end of the classic two-sided Clopper-Pearson interval (``alpha / 2`` per tail).
    """
    # scipy.stats is imported here, not at module level: it takes a noticeable fraction
    # of a second and mpc_zoo.cec (imported by every CEC controller) imports this module.
    from scipy.stats import beta

    k, n = _check_counts(k, n, confidence)
    alpha = 1.0 - confidence
    tail = alpha / 2.0 if two_sided else alpha
    if k == n:
        return 1.0
    return float(beta.ppf(1.0 - tail, k + 1, n - k))


def clopper_pearson_lower(
    k: int, n: int, confidence: float = 0.95, two_sided: bool = False
) -> float:
    """Exact lower confidence bound on a probability from ``k`` events in ``n`` trials
    (one-sided by default; see :func:`clopper_pearson_upper`)."""
    from scipy.stats import beta

    k, n = _check_counts(k, n, confidence)
    alpha = 1.0 - confidence
    tail = alpha / 2.0 if two_sided else alpha
    if k == 0:
        return 0.0
    return float(beta.ppf(tail, k, n - k + 1))


def risk_quantile(collision_risk: float) -> float:
    """``Phi^{-1}(1 - eps)``: standard deviations of one-sided margin for risk ``eps``."""
    if not math.isfinite(collision_risk) or not 0.0 < collision_risk < 0.5:
        raise ValueError(f"collision_risk must be in (0, 0.5), got {collision_risk!r}")
    return float(-ndtri(collision_risk))


def predicted_position_std(
    sigma_xy: float,
    horizon: int,
    growth_cap: int | None = None,
    sigma_theta: float = 0.0,
    step_length: float = 0.0,
) -> FloatArray:
    """Standard deviation, along any direction, of the predicted position's open-loop
    error at stages k = 1 .. ``horizon``, shape (T,).

    ``step_length`` is ``v dt``, the distance one step covers (the heading noise's lever
    arm); the accumulation stops after ``growth_cap`` steps (``None``: never).
    """
    if int(horizon) != horizon or horizon < 1:
        raise ValueError(f"horizon must be a positive integer, got {horizon!r}")
    if growth_cap is not None and (int(growth_cap) != growth_cap or growth_cap < 1):
        raise ValueError(f"growth_cap must be a positive integer or None, got {growth_cap!r}")
    for name, value in (
        ("sigma_xy", sigma_xy),
        ("sigma_theta", sigma_theta),
        ("step_length", step_length),
    ):
        if not math.isfinite(value) or value < 0.0:
            raise ValueError(f"{name} must be >= 0, got {value!r}")
    steps = np.arange(1, int(horizon) + 1, dtype=float)
    if growth_cap is not None:
        steps = np.minimum(steps, float(growth_cap))
    # 1^2 + ... + (n-1)^2 = (n-1) n (2n-1) / 6
    lever = (steps - 1.0) * steps * (2.0 * steps - 1.0) / 6.0
    variance = sigma_xy**2 * steps + (step_length * sigma_theta) ** 2 * lever
    return np.sqrt(variance)


def stage_margins(
    sigma_xy: float,
    horizon: int,
    collision_risk: float,
    growth_cap: int | None = None,
    sigma_theta: float = 0.0,
    step_length: float = 0.0,
) -> FloatArray:
    """Obstacle margin of each predicted stage k = 1 .. ``horizon`` (shape (T,)) so that
    the chance of the true position lying inside the obstacle at that stage is at most
    ``collision_risk``: ``Phi^{-1}(1 - eps)`` times :func:`predicted_position_std`."""
    z = risk_quantile(collision_risk)
    return z * predicted_position_std(sigma_xy, horizon, growth_cap, sigma_theta, step_length)


def step_collision_probability(
    centers: FloatArray, radii: FloatArray, predicted: FloatArray, sigma_xy: float
) -> FloatArray:
    """Probability that the next position lies inside any obstacle, given its noise-free
    prediction: ``predicted`` (..., 2) positions, isotropic Gaussian noise of
    ``sigma_xy`` per axis; shape (...).

    ``||p + w - c||^2 / sigma^2`` is noncentral chi-square (2 degrees of freedom,
    noncentrality ``||p - c||^2 / sigma^2``), so each circle's probability is exact; the
    circles of the course problem are disjoint, so the probabilities add. Summed over an
    episode's steps, with ``predicted`` the position each applied control leads to
    without noise, it is the expected number of collision steps given the states the
    robot visited: an unbiased estimate of the collision-step rate with far less
    spread than counting collisions.
    """
    from scipy.stats import ncx2

    if not math.isfinite(sigma_xy) or sigma_xy <= 0.0:
        raise ValueError(f"sigma_xy must be > 0, got {sigma_xy!r}")
    points = np.asarray(predicted, dtype=float)[..., :2]
    diff = points[..., None, :] - np.asarray(centers, dtype=float)
    noncentrality = np.sum(diff**2, axis=-1) / sigma_xy**2
    threshold = (np.asarray(radii, dtype=float) / sigma_xy) ** 2
    return np.sum(ncx2.cdf(threshold, 2, noncentrality), axis=-1)


def turn_away_steps(turn_rate_max: float, dt: float) -> float:
    """Steps a robot facing an obstacle needs to turn side-on: ``(pi/2) / (omega_max dt)``."""
    if not turn_rate_max > 0.0 or not dt > 0.0:
        raise ValueError(f"turn_rate_max and dt must be > 0, got {turn_rate_max!r}, {dt!r}")
    return 0.5 * math.pi / (turn_rate_max * dt)


def facing_room_steps(facing_cosine: Any, turn_steps: float) -> Any:
    """The extra open-loop steps of a state whose heading makes ``cos phi`` with the
    direction to an obstacle: ``turn_steps * max(0, cos phi)^2``. Written with ``abs``
    and arithmetic only, so that it takes numpy arrays and CasADi expressions alike (and
    is continuously differentiable, which the NLP solvers need)."""
    toward = 0.5 * (facing_cosine + abs(facing_cosine))
    return turn_steps * toward * toward


@dataclass(frozen=True)
class MarginModel:
    """The obstacle margin of every predicted stage, and its heading room.

    ``stage_margins[k-1]`` is the margin of stage k for a state that faces no obstacle,
    ``z`` times the prediction's spread there. With ``turn_steps > 0`` a state facing an
    obstacle adds ``facing_room_steps(cos phi, turn_steps)`` steps of position noise to
    that spread, in quadrature: ``sqrt(m_k^2 + room_margin^2 * room)``, where
    ``room_margin = z * sigma_xy`` is the margin one step of noise asks for (module
    docstring, "Heading room").
    """

    stage_margins: FloatArray
    """(T,) margins of stages 1 .. T without heading room."""
    room_margin: float = 0.0
    """``z * sigma_xy``: the margin of one step of position noise."""
    turn_steps: float = 0.0
    """Steps to turn side-on from facing an obstacle; 0 turns the heading room off."""

    @property
    def heading_aware(self) -> bool:
        return self.turn_steps > 0.0 and self.room_margin > 0.0

    def state_margins(self, states: FloatArray, centers: FloatArray) -> FloatArray:
        """(T, m) the margin of each predicted state x_1 .. x_T (``states`` (T, 3))
        against each obstacle centre (``centers`` (m, 2))."""
        states = np.asarray(states, dtype=float)
        base = np.broadcast_to(self.stage_margins[:, None], (states.shape[0], len(centers)))
        if not self.heading_aware:
            return base.copy()
        to_centre = np.asarray(centers, dtype=float)[None, :, :] - states[:, None, :2]
        distance = np.maximum(np.hypot(to_centre[..., 0], to_centre[..., 1]), 1e-9)
        heading = states[:, 2, None]
        facing = (np.cos(heading) * to_centre[..., 0] + np.sin(heading) * to_centre[..., 1]) / (
            distance
        )
        room = facing_room_steps(facing, self.turn_steps)
        return np.sqrt(base**2 + self.room_margin**2 * room)

    def state_margin_gradients(
        self, states: FloatArray, centers: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """:meth:`state_margins` and its derivatives in each state's position and heading:
        ``(margins (T, m), d/dp (T, m, 2), d/dtheta (T, m))`` (zero without heading room).

        With ``M = sqrt(m_k^2 + a^2 room(cos phi))``, ``dM = a^2 room'(cos phi) dcos / (2 M)``;
        ``cos phi = h' w / |w|`` with ``h`` the heading and ``w = c - p``, so ``dcos/dtheta
        = h_perp' w / |w|`` and ``dcos/dp = -(h - cos phi w / |w|) / |w|``."""
        states = np.asarray(states, dtype=float)
        margins = self.state_margins(states, centers)
        d_position = np.zeros((*margins.shape, 2))
        d_heading = np.zeros(margins.shape)
        if not self.heading_aware:
            return margins, d_position, d_heading
        to_centre = np.asarray(centers, dtype=float)[None, :, :] - states[:, None, :2]
        distance = np.maximum(np.hypot(to_centre[..., 0], to_centre[..., 1]), 1e-9)
        unit = to_centre / distance[..., None]
        heading = np.stack([np.cos(states[:, 2]), np.sin(states[:, 2])], axis=-1)[:, None, :]
        normal = np.stack([-np.sin(states[:, 2]), np.cos(states[:, 2])], axis=-1)[:, None, :]
        facing = np.sum(heading * unit, axis=-1)
        # room = turn_steps * max(0, c)^2, so room' = 2 turn_steps max(0, c)
        d_room = 2.0 * self.turn_steps * np.maximum(facing, 0.0)
        scale = self.room_margin**2 * d_room / (2.0 * margins)
        d_heading = scale * np.sum(normal * unit, axis=-1)
        d_position = -scale[..., None] * (heading - facing[..., None] * unit) / distance[..., None]
        return margins, d_position, d_heading

    def symbolic_margin(self, stage: int, x: Any, center: FloatArray, distance: Any) -> Any:
        """The margin of predicted state ``x`` (CasADi, stage 1 .. T) against one
        obstacle, ``distance`` being the expression of ``||p - center||``."""
        import casadi as ca

        base = float(self.stage_margins[stage - 1])
        if not self.heading_aware:
            return base
        facing = (
            ca.cos(x[2]) * (float(center[0]) - x[0]) + ca.sin(x[2]) * (float(center[1]) - x[1])
        ) / distance
        room = facing_room_steps(facing, self.turn_steps)
        return ca.sqrt(base**2 + self.room_margin**2 * room)
