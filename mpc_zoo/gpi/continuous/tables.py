"""The separable backup tables of continuous-value GPI, from the quadrature stencils.

The grid MDP's tables (:class:`mpc_zoo.gpi.MDPTables`) hold, per axis, a stencil of grid
points and weights for every time step, grid state and control; the batched Bellman
operator (:class:`mpc_zoo.gpi.bellman.QOperator`) contracts them. Here the stencils are
the quadrature expectations of the multilinear interpolant at the mean next error state
(:mod:`mpc_zoo.gpi.continuous.quadrature`), each window wide enough for every point the
rule reaches, so that one backup is the exact Bellman operator of the interpolated value
under the rule. The mean's x-component depends only on ``(t, e_x, e_theta, v)``, its
y-component on ``(t, e_y, e_theta, v)`` and its heading on ``(t, e_theta, omega)``
(:func:`mpc_zoo.model.error_step`), which keeps the tables small (a few MB): they are
built a few time steps at a time, so the build's temporaries stay small too.
"""

from __future__ import annotations

import math
import time

import numpy as np
from numpy.typing import NDArray

from mpc_zoo.gpi.continuous.admissible import admissible
from mpc_zoo.gpi.continuous.collision import UnsafeSet
from mpc_zoo.gpi.continuous.quadrature import axis_stencil, gauss_hermite, stencil_width
from mpc_zoo.gpi.continuous.settings import ContinuousGPISettings
from mpc_zoo.gpi.grid import Grids
from mpc_zoo.gpi.kernel import IndexArray, WeightArray
from mpc_zoo.gpi.tables import MDPTables
from mpc_zoo.model import (
    FloatArray,
    Problem,
    control_cost,
    error_step,
    in_collision,
    outside_map,
    reference,
    state_cost,
)

CHUNK_MEANS = 2**15
"""Means per chunk of a stencil build: its temporaries (a few per window slot and
quadrature point) then stay at a few MB."""


def _tanh_spaced(u: FloatArray, scale: float, beta: float) -> FloatArray:
    """The uniform grid ``u`` of tanh-space in [-1, 1] mapped back to [-scale, scale]."""
    return scale * np.arctanh(u * np.tanh(beta)) / beta


def continuous_grids(problem: Problem, settings: ContinuousGPISettings) -> Grids:
    """The value's grid (denser near zero error, heading periodic in [-pi, pi)) and the
    backups' controls; ``settings`` bound (:func:`bind_continuous`)."""
    s = settings
    if s.position_range is None:
        raise ValueError("position_range must be set; call bind_continuous first")
    j = np.arange(-(s.n_theta // 2), s.n_theta - s.n_theta // 2)
    # Symmetric about zero: the grid holds zero error and, for even n_theta, -pi.
    theta = _tanh_spaced(2.0 * j / s.n_theta, math.pi, s.theta_concentration)
    theta[0] = max(theta[0], -math.pi)
    return Grids(
        x=_tanh_spaced(np.linspace(-1.0, 1.0, s.n_x), s.position_range, s.position_concentration),
        y=_tanh_spaced(np.linspace(-1.0, 1.0, s.n_y), s.position_range, s.position_concentration),
        theta=theta,
        v=np.linspace(problem.u_min[0], problem.u_max[0], s.n_v),
        omega=np.linspace(problem.u_min[1], problem.u_max[1], s.n_omega),
    )


def quadrature_rules(settings: ContinuousGPISettings) -> list[tuple[FloatArray, FloatArray]]:
    """The 1-D rule ``(z, c)`` of each axis (x, y, theta)."""
    return [gauss_hermite(k) for k in settings.quadrature_points]


def stencil_widths(grids: Grids, sigma: FloatArray, settings: ContinuousGPISettings) -> list[int]:
    """The window width of each axis's stencils (every point its rule reaches)."""
    rules = quadrature_rules(settings)
    axes = ((grids.x, False), (grids.y, False), (grids.theta, True))
    return [
        stencil_width(nodes, float(sigma[i]), rules[i][0], periodic)
        for i, (nodes, periodic) in enumerate(axes)
    ]


def build_continuous_tables(problem: Problem, settings: ContinuousGPISettings) -> MDPTables:
    """The tables of the backups; ``problem`` is the cost problem and ``settings`` bound
    (:func:`~mpc_zoo.gpi.continuous.settings.bind_continuous`)."""
    if settings.n_t is None:
        raise ValueError("n_t must be set; call bind_continuous first")
    start = time.perf_counter()
    n_t = settings.n_t
    g = continuous_grids(problem, settings)
    sigma = problem.sigma_array
    rules = quadrature_rules(settings)
    widths = stencil_widths(g, sigma, settings)
    # The x-mean depends on (t, e_x, e_theta, v): e = (x, 0, theta), u = (v, 0).
    e_x = _stack(g.x[:, None, None], 0.0, g.theta[None, :, None])  # (n_x, n_th, 1, 3)
    e_y = _stack(0.0, g.y[:, None, None], g.theta[None, :, None])
    u_v = _stack(g.v[None, None, :], 0.0)  # (1, 1, n_v, 2)
    x_index, x_weight = _stencils(problem, n_t, g.x, e_x, u_v, 0, rules[0], widths[0], False)
    y_index, y_weight = _stencils(problem, n_t, g.y, e_y, u_v, 1, rules[1], widths[1], False)
    e_th = _stack(0.0, 0.0, g.theta[:, None])  # (n_th, 1, 3)
    u_w = _stack(0.0, g.omega[None, :])  # (1, n_w, 2)
    th_index, th_weight = _stencils(problem, n_t, g.theta, e_th, u_w, 2, rules[2], widths[2], True)
    ex, ey, eth = np.meshgrid(g.x, g.y, g.theta, indexing="ij")
    scost = state_cost(problem, np.stack([ex, ey, eth], axis=-1))
    ref = reference(problem, np.arange(n_t))
    px = g.x[None, :, None] + ref[:, 0, None, None]
    py = g.y[None, None, :] + ref[:, 1, None, None]
    world = np.stack(np.broadcast_arrays(px, py), axis=-1)
    unsafe = in_collision(problem, world, settings.collision_margin) | outside_map(problem, world)
    return MDPTables(
        grids=g,
        x_index=x_index,
        x_weight=x_weight,
        y_index=y_index,
        y_weight=y_weight,
        theta_index=th_index,
        theta_weight=th_weight,
        state_cost=scost.astype(np.float32),
        control_cost=control_cost(problem, g.controls).astype(np.float32),
        unsafe=unsafe,
        gamma=problem.gamma,
        # Under "next" the collision is charged on the transition (collision_table).
        collision_cost=settings.collision_cost if settings.collision_rule == "state" else 0.0,
        forbid=False,
        build_time=time.perf_counter() - start,
    )


def _stencils(
    problem: Problem,
    n_t: int,
    nodes: FloatArray,
    e: FloatArray,
    u: FloatArray,
    axis: int,
    rule: tuple[FloatArray, FloatArray],
    width: int,
    periodic: bool,
) -> tuple[IndexArray, WeightArray]:
    """One axis's stencils for every time step, error grid point ``e`` and control
    ``u`` (broadcast), a few time steps at a time."""
    shape = np.broadcast_shapes(e.shape[:-1], u.shape[:-1])
    index = np.empty((n_t, *shape, width), dtype=np.uint16)
    weight = np.empty((n_t, *shape, width), dtype=np.float32)
    steps = max(1, CHUNK_MEANS // int(np.prod(shape)))
    sigma = float(problem.sigma_array[axis])
    for first in range(0, n_t, steps):
        t = np.arange(first, min(first + steps, n_t)).reshape(-1, *([1] * len(shape)))
        means = error_step(problem, t, e[None], u[None])[..., axis]
        chunk = slice(first, first + means.shape[0])
        idx, w = axis_stencil(nodes, means, sigma, rule[0], rule[1], periodic, width)
        index[chunk], weight[chunk] = idx, w
    return index, weight


def _stack(*parts: object) -> FloatArray:
    arrays = [np.asarray(p, dtype=float) for p in parts]
    return np.stack(np.broadcast_arrays(*arrays), axis=-1)


def collision_table(
    problem: Problem, settings: ContinuousGPISettings, grids: Grids
) -> NDArray[np.float32]:
    """What a step adds to the backups' Q-values per ``(t, theta, v, y x)``, float32:
    ``inf`` where the speed is not admissible (:mod:`mpc_zoo.gpi.continuous.admissible`)
    and, under the rule "next", ``gamma * collision_cost * P(next position unsafe)``
    (:mod:`mpc_zoo.gpi.continuous.collision`); ``problem`` is the cost problem and
    ``settings`` bound."""
    if settings.n_t is None:
        raise ValueError("n_t must be set; call bind_continuous first")
    rules = quadrature_rules(settings)
    g = grids
    n_t, nth, nv, ny, nx = settings.n_t, len(g.theta), len(g.v), len(g.y), len(g.x)
    table = np.zeros((n_t, nth, nv, ny * nx), dtype=np.float32)
    scale = problem.gamma * settings.collision_cost
    charged = settings.collision_rule == "next"
    e_x = _stack(g.x[:, None, None], 0.0, g.theta[None, :, None])  # (n_x, n_th, 1, 3)
    e_y = _stack(0.0, g.y[:, None, None], g.theta[None, :, None])
    u_v = _stack(g.v[None, None, :], 0.0)
    unsafe = UnsafeSet(problem, settings.collision_margin, rules)
    ref = reference(problem, np.arange(1, n_t + 1))
    for t in range(n_t):
        mx = error_step(problem, t, e_x, u_v)[..., 0]  # (x, th, v)
        my = error_step(problem, t, e_y, u_v)[..., 1]  # (y, th, v)
        # (th, v, y, x) in world coordinates: the y mean varies along y, the x along x.
        world_x = mx.transpose(1, 2, 0)[:, :, None, :] + ref[t, 0]
        world_y = my.transpose(1, 2, 0)[:, :, :, None] + ref[t, 1]
        cost = scale * unsafe.probability(world_x, world_y) if charged else 0.0
        allowed = admissible(unsafe.violation(world_x, world_y), axis=1)
        table[t] = np.where(allowed, cost, np.inf).reshape(nth, nv, ny * nx)
    return table
