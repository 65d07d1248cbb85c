"""The tables of GPI's MDP: separable transition kernels, stage costs, unsafe states.

The mean next error state is the shared noise-free :func:`mpc_zoo.model.error_step`. The
mean's x-component depends only on ``(t, e_x, e_theta, v)``, its y-component only on
``(t, e_y, e_theta, v)`` and its theta-component only on ``(t, e_theta, omega)``, so the
transition kernel, a product of 1-D kernels (:mod:`mpc_zoo.gpi.kernel`), is stored
*separably*: per axis, the indices of ``k`` neighbouring grid points and their weights,
in ``uint16``/``float32``. The joint probability of a next grid point is the product of
the three 1-D weights, formed on the fly (:func:`transition_rows` forms it for checks).
For the seed grid this is about 8 MB instead of the hours-to-build dense table of the
seed report.

The stage cost is the shared :func:`mpc_zoo.model.stage_cost`, split into its state and
control parts; states whose world position (error plus reference) lies in an obstacle
inflated by the collision margin (:func:`mpc_zoo.gpi.settings.collision_margin`) or
outside the map are *unsafe*, and the collision rule (:mod:`mpc_zoo.gpi`) acts on them.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mpc_zoo.gpi.grid import Grids, make_grids
from mpc_zoo.gpi.kernel import IndexArray, WeightArray, axis_weights
from mpc_zoo.gpi.progress import progress_bar
from mpc_zoo.gpi.settings import GPISettings, collision_margin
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
    """Peak traced memory of the build (bytes), measured by
    :func:`~mpc_zoo.gpi.cache.load_or_solve`."""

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

    ``settings`` must be bound (:func:`~mpc_zoo.gpi.settings.bind`); ``problem`` is the
    cost problem.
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
    bar = progress_bar(progress, total=4, desc="GPI tables")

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
