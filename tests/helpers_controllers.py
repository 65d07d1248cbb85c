"""Tiny controllers for the tests, importable by worker processes.

They are registered by the tests (``controllers.register``) and travel to workers inside
each task's ControllerSpec, so spawned processes and dask workers can build them too.
:class:`DenseQPController` is a whole CEC controller on a new solver, for the contract
tests.
"""

from __future__ import annotations

import os
import signal
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import qpsolvers

from mpc_zoo import cec
from mpc_zoo.cec import CECProblem, LinearisedQP
from mpc_zoo.controllers.base import Controller, ControllerError, Status, StepResult
from mpc_zoo.controllers.baseline import ProportionalController
from mpc_zoo.controllers.planning import PlanningController, StepTimes
from mpc_zoo.controllers.qp.backends.qpsolvers import PD_REGULARISATION
from mpc_zoo.model import FloatArray, Problem


class BrokenController(Controller):
    """Raises a ControllerError mid-episode (at step ``fail_at``), which ends the run."""

    name = "test-broken"

    def __init__(self, problem: Problem | None = None, fail_at: int = 3) -> None:
        super().__init__(problem)
        self.fail_at = int(fail_at)

    def compute(self, t: int, x: FloatArray) -> StepResult:
        if t >= self.fail_at:
            raise ControllerError(f"deliberate failure at step {t}")
        return StepResult(control=np.array([0.2, 0.0]), status=Status.OK, iterations=0)


class UnbuildableController(Controller):
    """Fails in its constructor (for example a solver that cannot be set up)."""

    name = "test-unbuildable"

    def __init__(self, problem: Problem | None = None) -> None:
        super().__init__(problem)
        raise RuntimeError("deliberate failure while building")

    def compute(self, t: int, x: FloatArray) -> StepResult:  # pragma: no cover
        raise AssertionError("never built")


class WorkerKillerController(ProportionalController):
    """The baseline, but it SIGKILLs its own process on seed ``kill_seed``.

    With ``marker_dir`` it kills only on the first attempt (it leaves a marker file), so
    a retry succeeds; without it, every attempt dies."""

    name = "test-killer"

    def __init__(
        self, problem: Problem | None = None, kill_seed: int = 1, marker_dir: str | None = None
    ) -> None:
        super().__init__(problem)
        self.kill_seed = int(kill_seed)
        self.marker_dir = marker_dir
        self._seed: int | None = None

    def reset(self, seed: int | None = None, problem: Problem | None = None) -> None:
        self._seed = seed
        super().reset(seed=seed, problem=problem)

    def compute(self, t: int, x: FloatArray) -> StepResult:
        if t == 2 and self._seed == self.kill_seed:
            marker = Path(self.marker_dir) / f"killed-{self._seed}" if self.marker_dir else None
            if marker is None or not marker.exists():
                if marker is not None:
                    marker.touch()
                os.kill(os.getpid(), signal.SIGKILL)
        return super().compute(t, x)


class SlowController(ProportionalController):
    """The baseline, sleeping ``delay`` seconds a step (for run timeouts)."""

    name = "test-slow"

    def __init__(self, problem: Problem | None = None, delay: float = 0.2) -> None:
        super().__init__(problem)
        self.delay = float(delay)

    def compute(self, t: int, x: FloatArray) -> StepResult:
        time.sleep(self.delay)
        return super().compute(t, x)


class DenseQPController(PlanningController):
    """A CEC controller on a new solver in one small class: the shared linearisation
    (:meth:`mpc_zoo.cec.CECProblem.linearise`) as one dense QP, solved by any
    dense :mod:`qpsolvers` solver (quadprog by default), as the real-time iteration.

    It shows what a new CEC solver needs: translate a :class:`LinearisedQP` into the
    solver's form; the plan, the nominal, the fallback and the timing are the base's.
    Variables ``z = (u_0..u_{T-1}, x_1..x_T, s)``."""

    name = "test-dense-cec"

    def __init__(
        self,
        problem: Problem | None = None,
        preset: str | cec.CECSettings = cec.DEFAULT_PRESET,
        solver: str = "quadprog",
        **cec_overrides: Any,
    ) -> None:
        super().__init__(problem, preset, cec_overrides)
        self.solver = solver

    def compute(self, t: int, x: FloatArray) -> StepResult:
        times = StepTimes()
        with times.building():
            T = self.settings.horizon
            qp = _dense_qp(self.cec, self.cec.linearise(t, x, self.nominal(t, x)))
        with times.solving():
            z = qpsolvers.solve_qp(
                qp.P, qp.q, qp.G, qp.h, qp.A, qp.b, qp.lb, qp.ub, solver=self.solver
            )
        if z is None or not np.all(np.isfinite(z)):
            return self.fall_back(t, x, f"{self.solver} found no solution", times)
        controls = np.clip(z[: 2 * T].reshape(T, 2), self.problem.u_lower, self.problem.u_upper)
        states = self.cec.rollout(x, controls)
        self.keep_plan(t, states, controls)
        return times.apply(
            StepResult(
                control=controls[0].copy(),
                status=Status.OK,
                plan_states=states,
                plan_controls=controls,
                solver_status="found",
            )
        )


@dataclass(frozen=True)
class DenseQP:
    """``min 1/2 z'Pz + q'z  s.t.  G z <= h,  A z = b,  lb <= z <= ub``."""

    P: FloatArray
    q: FloatArray
    G: FloatArray
    h: FloatArray
    A: FloatArray
    b: FloatArray
    lb: FloatArray
    ub: FloatArray


def _dense_qp(problem: CECProblem, lin: LinearisedQP) -> DenseQP:
    """:class:`LinearisedQP`'s problem as a dense QP in ``z``."""
    T, m = problem.horizon, problem.n_obstacles
    U = np.arange(2 * T).reshape(T, 2)
    X = 2 * T + np.arange(3 * T).reshape(T, 3)
    S = 5 * T + np.arange(m * T).reshape(T, m)
    n = 5 * T + m * T
    # quadprog needs P positive definite; the slacks have no curvature of their own.
    P = np.eye(n) * PD_REGULARISATION["quadprog"]
    q = np.zeros(n)
    heading_weight = problem.state_weights * problem.weights.q
    theta_bar = lin.nominal.states[1:, 2]
    for i in range(T):
        P[np.ix_(U[i], U[i])] += 2.0 * problem.discounts[i] * problem.weights.R
        P[np.ix_(X[i, :2], X[i, :2])] += 2.0 * problem.state_weights[i] * problem.weights.Q
        q[X[i, :2]] = lin.reference.position_linear[i]
        sine, versine = lin.heading_sine[i], lin.heading_versine[i]
        P[X[i, 2], X[i, 2]] += 2.0 * heading_weight[i] * sine**2
        q[X[i, 2]] = 2.0 * heading_weight[i] * sine * (versine - sine * theta_bar[i])
        q[S[i]] = problem.slack_weights[i]
    A = np.zeros((3 * T, n))
    b = lin.offsets.ravel().copy()
    for i in range(T):
        rows = slice(3 * i, 3 * i + 3)
        A[rows, X[i]] = np.eye(3)
        A[rows, U[i]] = -lin.B[i]
        if i == 0:
            b[rows] += lin.A[0] @ lin.x0
        else:
            A[rows, X[i - 1]] = -lin.A[i]
    G_rows, h = [], []
    for i in range(T):
        for j in range(m):  # -(n' p + s) <= -b
            row = np.zeros(n)
            row[X[i, :2]] = -lin.normals[i, j]
            row[S[i, j]] = -1.0
            G_rows.append(row)
            h.append(-lin.bounds[i, j])
    G = np.array(G_rows).reshape(-1, n)
    lb = np.full(n, -np.inf)
    ub = np.full(n, np.inf)
    lb[U], ub[U] = problem.u_lower, problem.u_upper
    lb[X[:, :2]], ub[X[:, :2]] = lin.map_lower, lin.map_upper
    lb[S] = 0.0
    return DenseQP(P, q, G, np.array(h), A, b, lb, ub)
