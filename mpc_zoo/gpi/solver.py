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

:class:`GPISolveOptions` chooses how the solution is computed, not what it solves:
``"reference"`` (default) is the above, bit for bit the solution every catalog row is
recorded with; ``"heading-first"`` is value iteration on
:class:`~mpc_zoo.gpi.bellman.HeadingFirstOperator` (fewer products per backup), the
greedy policy taken in the last sweep rather than in a backup of its own, the headings of
each time step shared among ``workers`` threads with numpy's BLAS held at one thread
(:mod:`mpc_zoo.gpi.blas`). It agrees with the reference value iteration to the
tolerance, not bit for bit, so its cache entries are keyed apart (:func:`options_key`).
"""

from __future__ import annotations

import hashlib
import json
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from mpc_zoo.gpi.bellman import (
    HeadingFirstOperator,
    QOperator,
    Workspace,
    to_public_layout,
    to_solver_layout,
)
from mpc_zoo.gpi.blas import blas_threads
from mpc_zoo.gpi.progress import progress_bar
from mpc_zoo.gpi.settings import GPISettings
from mpc_zoo.gpi.tables import MDPTables
from mpc_zoo.model import FloatArray
from mpc_zoo.validation import describe, integer

SOLVE_METHODS = ("reference", "heading-first")
MAX_SOLVE_WORKERS = 64
"""Most threads of a heading-first solve (each works on its share of the headings)."""


@dataclass(frozen=True)
class GPISolveOptions:
    """How :func:`solve` computes the solution (what it solves is the
    :class:`~mpc_zoo.gpi.GPISettings`'), checked on construction."""

    method: str = "reference"
    """``"reference"``: the settings' algorithm on :class:`~mpc_zoo.gpi.bellman.QOperator`,
    the solution of every catalog row; ``"heading-first"``: value iteration on
    :class:`~mpc_zoo.gpi.bellman.HeadingFirstOperator`, the greedy policy taken in the last
    sweep (it needs ``algorithm="value_iteration"`` and ``collision_rule="cost"``)."""
    workers: int = 1
    """Threads that share each time step's headings ("heading-first" only; numpy's BLAS
    is then held at one thread, :mod:`mpc_zoo.gpi.blas`). The solution is the same for
    every count."""

    def __post_init__(self) -> None:
        if self.method not in SOLVE_METHODS:
            raise ValueError(f"method must be one of {SOLVE_METHODS}, got {self.method!r}")
        if isinstance(self.workers, bool | np.bool_) or not isinstance(
            self.workers, int | np.integer
        ):
            raise ValueError(f"workers must be an integer, got {describe(self.workers)}")
        workers = integer(self.workers, "workers", 1, MAX_SOLVE_WORKERS)
        if workers > 1 and self.method != "heading-first":
            raise ValueError(
                f"workers must be 1 for method {self.method!r} (it runs in the calling "
                f"thread), got {workers}"
            )
        object.__setattr__(self, "workers", workers)

    def check(self, settings: GPISettings) -> None:
        """A ValueError naming the setting when ``settings`` need another method."""
        if self.method != "heading-first":
            return
        if settings.algorithm != "value_iteration":
            raise ValueError(
                "algorithm must be 'value_iteration' for the heading-first solve, got "
                f"{settings.algorithm!r}"
            )
        if settings.collision_rule != "cost":
            raise ValueError(
                "collision_rule must be 'cost' for the heading-first solve, got "
                f"{settings.collision_rule!r}"
            )


def options_key(key: str, options: GPISolveOptions | None) -> str:
    """A solution's cache key ``key`` for ``options``: unchanged for the reference method
    (so its entries are those it always had), else a hash of both. The worker count is
    left out: it does not change the solution."""
    if options is None or options.method == "reference":
        return key
    blob = json.dumps({"key": key, "method": options.method}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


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


def solve(
    tables: MDPTables,
    settings: GPISettings,
    progress: bool | None = None,
    options: GPISolveOptions | None = None,
) -> Solution:
    """Policy iteration (default) or value iteration (module docstring), the residual
    recorded per sweep and per improvement step; ``options`` choose the method (default
    the reference one)."""
    if options is not None and options.method == "heading-first":
        options.check(settings)
        return _solve_heading_first(tables, settings, options, progress)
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


def _heading_first_sweep(
    op: HeadingFirstOperator,
    value: FloatArray,
    pool: ThreadPoolExecutor | None,
    works: list[Workspace],
    policy: NDArray[np.uint16] | None,
) -> float:
    """One backward (Gauss-Seidel in time) value-iteration sweep, in place, its residual;
    the greedy control index into ``policy`` (``(n_t, n_theta, n_y * n_x)``) when given."""
    residual = 0.0
    best = np.empty((op.n_theta, op.n_y * op.n_x))
    n = len(works)
    shares = [range(i * op.n_theta // n, (i + 1) * op.n_theta // n) for i in range(n)]
    for t in range(op.n_t - 1, -1, -1):
        v_next = value[(t + 1) % op.n_t]
        chosen = None if policy is None else policy[t]
        # The calling thread takes the first share itself: one thread fewer to wake per
        # time step, which on a busy machine is most of what the hand-over costs.
        jobs = [
            pool.submit(op.backup, t, v_next, share, work, best, chosen)
            for share, work in zip(shares[1:], works[1:], strict=True)
            if pool is not None
        ]
        op.backup(t, v_next, shares[0], works[0], best, chosen)
        for job in jobs:
            job.result()  # a worker's error is raised here
        updated = best.reshape(value.shape[1:]) + op.state_cost[t]
        residual = max(residual, float(np.max(np.abs(updated - value[t]))))
        value[t] = updated
    return residual


def _solve_heading_first(
    tables: MDPTables, settings: GPISettings, options: GPISolveOptions, progress: bool | None
) -> Solution:
    """Value iteration on the heading-first operator; the greedy policy is computed in the
    sweep predicted to be the last (its residual below ``tol`` at the rate of the last
    two), and in one more sweep when a sweep ends below ``tol`` without it."""
    start = time.perf_counter()
    op = HeadingFirstOperator(tables)
    value = np.zeros(op.state_shape)
    policy = np.zeros((op.n_t, op.n_theta, op.n_y * op.n_x), dtype=np.uint16)
    residuals: list[float] = []
    bar = progress_bar(progress, desc="GPI heading-first value_iteration", unit="sweep")
    works = [op.workspace() for _ in range(options.workers)]
    pool = ThreadPoolExecutor(options.workers - 1) if options.workers > 1 else None
    converged = has_policy = False
    try:
        with blas_threads(1):
            for sweep in range(1, settings.max_iterations + 2):
                last_allowed = sweep >= settings.max_iterations
                predicted_last = (
                    len(residuals) >= 2
                    and residuals[-1] > 0.0
                    and (residuals[-1] ** 2 / residuals[-2] < settings.tol)
                )
                wanted = converged or last_allowed or predicted_last
                residual = _heading_first_sweep(op, value, pool, works, policy if wanted else None)
                residuals.append(residual)
                has_policy = wanted
                bar.update()
                bar.set_postfix(residual=f"{residual:.2e}")
                converged = converged or residual < settings.tol
                if has_policy and (converged or last_allowed):
                    break
    finally:
        if pool is not None:
            pool.shutdown()
        bar.close()
    public = to_public_layout(policy.reshape(op.state_shape))
    policy_v, policy_w = np.divmod(public, op.n_omega)
    return Solution(
        policy_v=policy_v.astype(np.uint16),
        policy_w=policy_w.astype(np.uint16),
        value=to_public_layout(value),
        residuals=residuals,
        iterations=len(residuals),
        value_sweeps=len(residuals),
        converged=converged,
        solve_time=time.perf_counter() - start,
    )


def bellman_residual(tables: MDPTables, value: FloatArray) -> float:
    """``max |T V - V|`` over all states (``value`` in the public layout)."""
    _, _, residual = _greedy_sweep(QOperator(tables), to_solver_layout(value))
    return residual
