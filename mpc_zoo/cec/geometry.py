"""The geometry of the CEC problem: the obstacle margins (a fixed sigma multiple or from
a risk level, :mod:`mpc_zoo.risk`), the map bounds, and the obstacle half-spaces the
linearisations take (tangents at a point, or exact along the measured heading's ray).

The map bounds are hard bounds on the predicted positions, ``map_min + map_margin`` and
``map_max - map_margin``, widened where needed to contain the current position
(:func:`map_bounds`): standing still is then always admissible, so a robot that noise
has pushed out of the map still has a feasible problem, and the bounds are the map's own
whenever the robot is inside it. Being simple variable bounds, they cost the solvers
next to nothing (no rows, no slacks).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from mpc_zoo.cec.settings import CECSettings
from mpc_zoo.model import FloatArray, Problem, obstacle_distances
from mpc_zoo.risk import MarginModel, risk_quantile, stage_margins, turn_away_steps


def margins(problem: Problem, settings: CECSettings) -> FloatArray:
    """Obstacle margin for the predicted states x_1 .. x_T, shape (T,), for a state that
    faces no obstacle (with ``heading_room``, :func:`margin_model` gives the rest)."""
    steps = np.minimum(np.arange(1, settings.horizon + 1), settings.margin_growth_steps)
    if settings.margin is not None:
        return np.full(settings.horizon, float(settings.margin))
    sigma_xy = 0.5 * (problem.sigma[0] + problem.sigma[1])
    if settings.margin_rule == "risk":
        return stage_margins(
            sigma_xy,
            settings.horizon,
            settings.collision_risk,
            growth_cap=settings.margin_growth_steps,
            sigma_theta=problem.sigma[2],
            step_length=float(problem.u_upper[0]) * problem.dt,
        )
    return settings.margin_sigmas * sigma_xy * np.sqrt(steps)


def margin_model(problem: Problem, settings: CECSettings) -> MarginModel:
    """The margins of :func:`margins` and, with ``heading_room``, the room a predicted
    state facing an obstacle adds (the noise of the steps it needs to turn side-on)."""
    stage = margins(problem, settings)
    if not settings.heading_room:
        return MarginModel(stage_margins=stage)
    sigma_xy = 0.5 * (problem.sigma[0] + problem.sigma[1])
    z = (
        risk_quantile(settings.collision_risk)
        if settings.margin_rule == "risk"
        else settings.margin_sigmas
    )
    return MarginModel(
        stage_margins=stage,
        room_margin=z * sigma_xy,
        turn_steps=turn_away_steps(float(problem.u_upper[1]), problem.dt),
    )


def map_bounds(
    problem: Problem, settings: CECSettings, x: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Lower and upper bounds (each shape (2,)) on every predicted position x_1 .. x_T:
    the map shrunk by ``map_margin``, widened to contain the current position ``x``."""
    position = np.asarray(x, dtype=float)[:2]
    lower = np.asarray(problem.map_min, dtype=float) + settings.map_margin
    upper = np.asarray(problem.map_max, dtype=float) - settings.map_margin
    return np.minimum(lower, position), np.maximum(upper, position)


def constraint_violation(problem: Problem, settings: CECSettings, states: FloatArray) -> FloatArray:
    """Violation (>= 0) of the obstacle constraints by states x_1 .. x_T, shape (T, n_obs)."""
    d = obstacle_distances(problem, states[1:])
    model = margin_model(problem, settings)
    return np.maximum(0.0, model.state_margins(states[1:], problem.obstacle_centers) - d)


def obstacle_halfspace(
    center: FloatArray, radius: float, point: FloatArray
) -> tuple[FloatArray, float]:
    """The half-space ``n' p >= b`` tangent to the circle (``center``, ``radius``) at the
    projection of ``point`` onto it. ``point`` at the centre takes the +x normal."""
    normals, offsets = obstacle_halfspaces(
        np.asarray(center, dtype=float).reshape(1, 2),
        np.array([[float(radius)]]),
        np.asarray(point, dtype=float)[:2].reshape(1, 2),
    )
    return normals[0, 0], float(offsets[0, 0])


def obstacle_halfspaces(
    centers: FloatArray, radii: FloatArray, points: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """:func:`obstacle_halfspace` for every point and circle at once: ``points`` (T, 2)
    against ``centers`` (m, 2) with radii (T, m) (or (m,)), giving the unit normals
    (T, m, 2) and the offsets (T, m) of ``n' p >= b``."""
    diff = np.asarray(points, dtype=float)[:, None, :2] - centers
    dist = np.hypot(diff[..., 0], diff[..., 1])
    if dist.size == 0 or dist.min() > 1e-9:
        normals = diff / dist[..., None]
    else:
        normals = np.where(
            (dist > 1e-9)[..., None],
            diff / np.maximum(dist, 1e-300)[..., None],
            np.array([1.0, 0.0]),
        )
    return normals, np.einsum("tmi,mi->tm", normals, centers) + radii


def ray_entries(x: FloatArray, centers: FloatArray, radii: FloatArray) -> FloatArray:
    """How far along its heading's ray a robot at ``x`` can go before it enters each
    circle (``centers`` (m, 2), ``radii`` (m,)): (m,), ``inf`` where the ray misses the
    circle or the robot is inside it already."""
    p0 = np.asarray(x, dtype=float)[:2]
    heading = np.array([math.cos(float(x[2])), math.sin(float(x[2]))])
    d = p0 - np.asarray(centers, dtype=float)
    along = d @ heading  # < 0: the ray heads toward the centre
    gap = np.einsum("mi,mi->m", d, d) - np.asarray(radii, dtype=float) ** 2
    discriminant = along**2 - gap
    ahead = (along < 0.0) & (discriminant > 0.0) & (gap > 0.0)
    return np.where(ahead, -along - np.sqrt(np.maximum(discriminant, 0.0)), math.inf)


def ray_halfspaces(
    x: FloatArray, centers: FloatArray, radii: FloatArray
) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
    """Half-spaces ``n' p >= b`` for the next position ``p = p_0 + s h_0`` (``s >= 0``)
    of a robot at ``x`` with heading ``h_0``, one per circle (``centers`` (m, 2), ``radii``
    (m,)), exact along that ray: the tangent where the ray enters the circle, or, when it
    never enters, one that holds along the whole ray (tangent at the ray's point nearest
    the centre). Returns normals (m, 2), offsets (m,) and whether each is defined: not
    where ``p_0`` is inside the circle already (the caller keeps its own there)."""
    p0 = np.asarray(x, dtype=float)[:2]
    heading = np.array([math.cos(float(x[2])), math.sin(float(x[2]))])
    d = p0 - np.asarray(centers, dtype=float)
    radii = np.asarray(radii, dtype=float)
    along = d @ heading  # < 0 when the ray heads toward the centre
    gap = np.einsum("mi,mi->m", d, d) - radii**2
    discriminant = along**2 - gap
    enters = (along < 0.0) & (discriminant > 0.0)
    entry = -along - np.sqrt(np.maximum(discriminant, 0.0))
    # the point of the ray where the half-space touches: the entry point, else the ray's
    # point nearest the centre (its foot, or p_0 itself when the ray heads away)
    reach = np.where(enters, entry, np.maximum(0.0, -along))
    touch = d + reach[:, None] * heading
    length = np.hypot(touch[:, 0], touch[:, 1])
    defined = (gap > 0.0) & (length > 1e-12)
    normals = touch / np.where(defined, length, 1.0)[:, None]
    offsets = np.einsum("mi,mi->m", normals, centers) + radii
    return normals, offsets, defined
