"""The straightforward (dense, slow) GPI solver and lookahead: the references of the
fast ones.

It is the solver the seed report's figures came from: one dense all-controls backup
per time step (the 1-D kernels scattered into ``n x n`` matrices, contracted axis by
axis with the axes moved between products), policy iteration from the greedy policy of
one backward sweep, and policy evaluation that reads the policy's Q-value off the
all-controls backup; and the lookahead that builds the kernels for every candidate
control. Two uses: the tests check that the fast solver reaches the same policy on every
grid and collision rule they try and that the fast lookahead picks the same control,
and ``studies.bench_gpi`` times both as the same-run baselines. Neither is registered as
a controller.
"""

from __future__ import annotations

import time

import numpy as np
from numpy.typing import NDArray

from mpc_zoo.gpi.cache import SolvedMDP
from mpc_zoo.gpi.kernel import axis_weights, dense_rows
from mpc_zoo.gpi.settings import GPISettings
from mpc_zoo.gpi.solver import Solution
from mpc_zoo.gpi.tables import MDPTables
from mpc_zoo.model import FloatArray, Problem, error_step


class _Backup:
    """Expected next values E[V_{t+1}] for all grid states and controls at one ``t``."""

    def __init__(self, tables: MDPTables) -> None:
        self.tables = tables
        self.nx, self.ny, self.nth = tables.shape[1:]
        self.nv, self.nw = tables.control_cost.shape

    def operators(self, t: int) -> tuple[FloatArray, FloatArray, FloatArray]:
        tb = self.tables
        # (n_th, n_v, n_x, n_x'), (n_th, n_v, n_y, n_y'), (n_w, n_th, n_th')
        tx = dense_rows(tb.x_index[t], tb.x_weight[t], self.nx).transpose(1, 2, 0, 3)
        ty = dense_rows(tb.y_index[t], tb.y_weight[t], self.ny).transpose(1, 2, 0, 3)
        tth = dense_rows(tb.theta_index[t], tb.theta_weight[t], self.nth).transpose(1, 0, 2)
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


def _greedy_sweep(
    tables: MDPTables, value: FloatArray, backup: _Backup, gauss_seidel: bool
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


def solve(tables: MDPTables, settings: GPISettings) -> Solution:
    """Policy iteration (default) or value iteration; residual recorded per iteration."""
    start = time.perf_counter()
    backup = _Backup(tables)
    value = np.zeros(tables.shape)
    residuals: list[float] = []
    eval_sweeps = 0
    converged = False
    if settings.algorithm == "value_iteration":
        for _ in range(settings.max_iterations):
            value, pol_v, pol_w, residual = _greedy_sweep(tables, value, backup, True)
            residuals.append(residual)
            if residual < settings.tol:
                converged = True
                break
        # The policy greedy with respect to the converged values (a Jacobi backup).
        _, pol_v, pol_w, _ = _greedy_sweep(tables, value, backup, False)
    else:
        # Start from the greedy policy of one backward (Gauss-Seidel) sweep from V = 0:
        # it already sees a whole period ahead, unlike the myopic policy of V = 0.
        start_value, _, _, _ = _greedy_sweep(tables, value, backup, True)
        _, pol_v, pol_w, _ = _greedy_sweep(tables, start_value, backup, False)
        value = start_value
        for _ in range(settings.max_iterations):
            value, sweeps = _evaluate(tables, value, pol_v, pol_w, settings, backup)
            eval_sweeps += sweeps
            _, new_v, new_w, residual = _greedy_sweep(tables, value, backup, False)
            residuals.append(residual)
            stable = np.array_equal(new_v, pol_v) and np.array_equal(new_w, pol_w)
            pol_v, pol_w = new_v, new_w
            if stable or residual < settings.tol:
                converged = True
                break
    return Solution(
        policy_v=pol_v.astype(np.uint16),
        policy_w=pol_w.astype(np.uint16),
        value=value,
        residuals=residuals,
        iterations=len(residuals),
        eval_sweeps=eval_sweeps,
        value_sweeps=len(residuals) if settings.algorithm == "value_iteration" else 0,
        converged=converged,
        solve_time=time.perf_counter() - start,
    )


def per_candidate_lookahead(
    mdp: SolvedMDP,
    problem: Problem,
    candidates: FloatArray,
    candidate_cost: FloatArray,
    t: int,
    e: FloatArray,
) -> tuple[int, float]:
    """The previous lookahead of :class:`mpc_zoo.controllers.gpi.GPIController`: the 1-D
    kernels at every candidate's mean and the joint expectation over the whole stencil.
    Returns the best candidate's index and its Q-value."""
    tables, settings = mdp.tables, mdp.settings
    grids, sigma = tables.grids, problem.sigma
    kx, ky, kth = settings.stencil
    k_next = (t + 1) % tables.n_t
    means = error_step(problem, t, e, candidates)
    ix, wx = axis_weights(grids.x, means[:, 0], sigma[0], kx, False, settings.kernel)
    iy, wy = axis_weights(grids.y, means[:, 1], sigma[1], ky, False, settings.kernel)
    ith, wth = axis_weights(grids.theta, means[:, 2], sigma[2], kth, True, settings.kernel)
    jx = ix[:, :, None, None]
    jy = iy[:, None, :, None]
    prob = wx[:, :, None, None] * wy[:, None, :, None] * wth[:, None, None, :]
    values = mdp.solution.value[k_next][jx, jy, ith[:, None, None, :]]
    if tables.forbid:
        safe = ~tables.unsafe[k_next][jx, jy]
        kept = np.where(safe, prob, 0.0)
        mass = kept.sum(axis=(1, 2, 3), keepdims=True)
        prob = np.where(mass > 1e-12, kept / np.where(mass > 1e-12, mass, 1.0), prob)
    expected = np.einsum("mijk,mijk->m", prob, values)
    q = candidate_cost + tables.gamma * expected
    best = int(np.argmin(q))
    return best, float(q[best])
