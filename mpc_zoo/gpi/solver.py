"""GPI's solver: policy iteration (default) or value iteration on the tables.

The MDP is time-periodic: states at ``t`` only lead to ``t + 1``. A *backward sweep*
updating ``V_t`` from the freshly updated ``V_{t+1}`` for ``t = n_t - 1 .. 0`` contracts
the error by ``gamma ** n_t`` (0.006 for the seed), so value iteration and policy
evaluation converge in a handful of sweeps. Policy iteration starts from value iteration
(backward sweeps until the Bellman residual is below ``tol``), then evaluates and
improves the greedy policy until it is stable; value iteration stops at ``tol`` and
takes the greedy policy of its values.

Every backup is the batched operator of :mod:`mpc_zoo.gpi.bellman`. On the seed grid
this reaches the policy of the dense reference solver
(:mod:`mpc_zoo.gpi.reference_solver`) to the last action, five to seven times faster
(``studies.bench_gpi``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from mpc_zoo.gpi.bellman import QOperator, to_public_layout, to_solver_layout
from mpc_zoo.gpi.progress import progress_bar
from mpc_zoo.gpi.settings import GPISettings
from mpc_zoo.gpi.tables import MDPTables
from mpc_zoo.model import FloatArray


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
    """Peak traced memory of the solve (bytes), measured by
    :func:`~mpc_zoo.gpi.cache.load_or_solve`."""


def _value_sweep(op: QOperator, value: FloatArray) -> float:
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


def _greedy_sweep(op: QOperator, value: FloatArray) -> tuple[FloatArray, NDArray[np.intp], float]:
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
    op: QOperator, value: FloatArray, policy: NDArray[np.intp], settings: GPISettings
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
    op = QOperator(tables)
    value = np.zeros(op.state_shape)
    residuals: list[float] = []
    bar = progress_bar(progress, desc=f"GPI {settings.algorithm}", unit="sweep")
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
    policy_v, policy_w = np.divmod(to_public_layout(policy), op.n_omega)
    return Solution(
        policy_v=policy_v.astype(np.uint16),
        policy_w=policy_w.astype(np.uint16),
        value=to_public_layout(value),
        residuals=residuals,
        iterations=improvements if settings.algorithm == "policy_iteration" else value_sweeps,
        eval_sweeps=eval_sweeps,
        value_sweeps=value_sweeps,
        converged=converged,
        solve_time=time.perf_counter() - start,
    )


def bellman_residual(tables: MDPTables, value: FloatArray) -> float:
    """``max |T V - V|`` over all states (``value`` in the public layout)."""
    _, _, residual = _greedy_sweep(QOperator(tables), to_solver_layout(value))
    return residual
