"""CEC as a linear time-varying MPC written in cvxpy (one convex QP per step): the controller.

Each step linearises the shared problem (:meth:`mpc_zoo.cec.CECProblem.linearise`)
about the nominal of :class:`~mpc_zoo.controllers.planning.PlanningController` (the
previous plan shifted by one step and rolled out from the measured state, or the
proportional-law guess), writes it into the parameters of the DPP cvxpy problem of
:mod:`mpc_zoo.controllers.ltv.formulation` and solves it. The heading is recentred by a
multiple of 2*pi before the QP is filled (dynamics and cost are periodic in it), so the QP
data stay small however far the robot has turned.

Re-solves after the first take cvxpy's route for a compiled DPP problem
(:mod:`mpc_zoo.controllers.ltv.bypass`): the solver gets the same numbers in the same
calls as under ``problem.solve``, without its per-call checks and full unpacking.
``fast_path=False`` keeps ``problem.solve``.

Timings: ``solve_time`` is the ``perf_counter`` span of the solve call, the solver's
own reported time is ``solver_reported_time``, ``info["cvxpy_overhead"]`` the difference
(parameter map, data hand-over, unpacking), ``info["cvxpy_compile"]`` cvxpy's compilation
time of that call. The first call compiles the problem: that compile is the set-up's
``setup_time`` (:class:`~mpc_zoo.controllers.setup.LTVSetup`) and counts as that step's
``build_time``, not its solve.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, replace
from typing import Any, ClassVar

import cvxpy as cp
import numpy as np
from cvxpy.error import SolverError

from mpc_zoo.cec import DEFAULT_PRESET, CECSettings, Nominal
from mpc_zoo.controllers.base import Status, StepResult
from mpc_zoo.controllers.ltv.bypass import FastPath, attach_fast_path, forget_solver_state
from mpc_zoo.controllers.ltv.formulation import CvxpyQP
from mpc_zoo.controllers.ltv.options import LTVOptions
from mpc_zoo.controllers.ltv.solvers import WARM_STARTABLE
from mpc_zoo.controllers.ltv.solvers import solver_options as resolve_solver_options
from mpc_zoo.controllers.planning import PlanningController, StepTimes
from mpc_zoo.controllers.qp import compiled_fill as qp_fill
from mpc_zoo.controllers.setup import LTVSetup
from mpc_zoo.model import FloatArray, Problem


@dataclass
class _SolveOutcome:
    """What one ``problem.solve`` gave."""

    status: str
    message: str
    iterations: int
    info: dict[str, float]
    states: FloatArray | None = None
    """The solution's x_0 .. x_T (recentred heading), None without one."""
    controls: FloatArray | None = None
    plan: Nominal | None = None
    """The QP's plan (its predicted states, its controls inside U) when it solved."""


class LTVController(PlanningController):
    """Receding-horizon CEC as a DPP-compiled cvxpy QP, linearised about the shifted plan.

    Parameters
    ----------
    problem:
        The tracking problem (default: the course's).
    preset, **cec_overrides:
        The shared CEC settings (:func:`mpc_zoo.cec.resolve_settings`).
    solver, solver_options, canon_backend, fast_path:
        The :class:`~mpc_zoo.controllers.ltv.options.LTVOptions` fields, checked and held
        as :attr:`options`.
    """

    name: ClassVar[str] = "ltv"
    setup: LTVSetup

    def __init__(
        self,
        problem: Problem | None = None,
        preset: str | CECSettings = DEFAULT_PRESET,
        solver: str = "OSQP",
        solver_options: dict[str, Any] | None = None,
        canon_backend: str | None = "COO",
        fast_path: bool = True,
        **cec_overrides: Any,
    ) -> None:
        super().__init__(problem, preset, cec_overrides)
        self.options = LTVOptions(
            solver=solver,
            solver_options={} if solver_options is None else solver_options,
            canon_backend=canon_backend,
            fast_path=fast_path,
        )
        self.solver_options: dict[str, Any] = resolve_solver_options(
            self.options.solver, self.options.solver_options
        )
        """What the solver is handed: its defaults under :attr:`LTVOptions.solver_options`."""
        self._build()

    # -- construction --------------------------------------------------------------------
    def _build(self) -> None:
        start = time.perf_counter()
        self._qp = CvxpyQP.build(self.cec)
        self.cvx_problem = self._qp.problem
        self._vars = self._qp.variables
        self._pack = self._qp.pack
        self._compiled = False
        self._fast: FastPath | None = None
        self._attach_pending = True  # the fast path is set up after the next problem.solve
        self._rollout = qp_fill.compiled_rollout(self.cec)
        self.setup = LTVSetup(construct_time=time.perf_counter() - start)

    def rollout(self, x: FloatArray, controls: FloatArray) -> FloatArray:
        if self._rollout is not None:
            return self._rollout(x, controls)
        return self.cec.rollout(x, controls)

    def on_rebind(self) -> None:
        # Input bounds, weights, margins, dt and the obstacle count are constants of the QP.
        self._build()

    def on_reset(self) -> None:
        super().on_reset()
        # cvxpy keeps the solver between solves to warm-start the next one (OSQP's
        # factorisation, rho and last iterate; SCS's last iterate), and so does the fast
        # path: a new episode starts the solver cold, as a new controller does, and sets
        # the fast path up again after its first solve.
        forget_solver_state(self.cvx_problem)
        self._fast = None
        self._attach_pending = True

    # -- one step ------------------------------------------------------------------------
    def compute(self, t: int, x: FloatArray) -> StepResult:
        times = StepTimes()
        with times.building():
            nominal = self.nominal(t, x)
        outcome = self._solve_about(t, x, nominal, times)
        outcome.info["nominal_from_plan"] = float(nominal.source == "shifted-plan")
        if outcome.plan is None:
            return self.fall_back(
                t,
                x,
                outcome.message or f"solver status {outcome.status!r}",
                times,
                iterations=outcome.iterations,
                solver_status=outcome.status,
                info=outcome.info,
            )
        self.keep_plan(t, outcome.plan.states, outcome.plan.controls)
        return self._solved(outcome, outcome.plan, times)

    def solve_linearised(
        self,
        t: int,
        x: FloatArray,
        nominal_states: FloatArray,
        nominal_controls: FloatArray,
    ) -> StepResult:
        """Solve the QP linearised about ``(nominal_states (T+1,3), nominal_controls (T,2))``
        from state ``x``. A non-optimal status (or a solver error) returns the nominal
        controls (FALLBACK). The controller's plan is left untouched."""
        x, nominal = self.given_nominal(x, nominal_states, nominal_controls)
        times = StepTimes()
        outcome = self._solve_about(int(t), x, nominal, times)
        if outcome.plan is None:
            reason = outcome.message or f"solver status {outcome.status!r}"
            return self.nominal_returned(
                nominal, reason, times, iterations=outcome.iterations, solver_status=outcome.status
            )
        return self._solved(outcome, outcome.plan, times)

    def _solved(self, outcome: _SolveOutcome, plan: Nominal, times: StepTimes) -> StepResult:
        return times.apply(
            StepResult(
                control=plan.controls[0].copy(),
                status=Status.OK,
                iterations=outcome.iterations,
                plan_states=plan.states,
                plan_controls=plan.controls,
                solver_status=outcome.status,
                message=outcome.message,
                info=outcome.info,
            )
        )

    def _solve_about(
        self, t: int, x: FloatArray, nominal: Nominal, times: StepTimes
    ) -> _SolveOutcome:
        """Fill the QP linearised about ``nominal`` and solve it; the outcome's plan is
        None unless the solver reached an optimal, finite solution."""
        with times.building():
            # Dynamics and cost are 2*pi-periodic in the heading, which grows without bound
            # over an episode: solving with the heading recentred near zero keeps the QP
            # data small.
            turns = 2.0 * np.pi * np.round(x[2] / (2.0 * np.pi))
            shift = np.array([0.0, 0.0, turns])
            centred = Nominal(nominal.states - shift, nominal.controls, nominal.source)
            self._qp.fill(self.cec.linearise(t, x - shift, centred))
        outcome = self._solve(times)
        X_all, U = outcome.states, outcome.controls
        if (
            outcome.status == cp.OPTIMAL
            and X_all is not None
            and U is not None
            and np.all(np.isfinite(X_all))
            and np.all(np.isfinite(U))
        ):
            outcome.plan = Nominal(
                np.vstack([x, X_all[1:] + shift]),
                np.clip(U, self.problem.u_lower, self.problem.u_upper),
                "given",
            )
        return outcome

    def _solve(self, times: StepTimes) -> _SolveOutcome:
        """One solve on the filled parameters, timed: through the fast path once it is
        set up, else ``problem.solve`` (the first call's compile counts as building, the
        rest of the call as solving; the first call of an episode sets the fast path up)."""
        if self._fast is not None:
            return self._solve_fast(self._fast, times)
        first_solve = not self._compiled
        solver, canon_backend = self.options.solver, self.options.canon_backend
        solve_kwargs: dict[str, Any] = {
            "solver": solver,
            "warm_start": solver in WARM_STARTABLE,
            **self.solver_options,
        }
        if canon_backend is not None:
            solve_kwargs["canon_backend"] = canon_backend
        message = ""
        start = time.perf_counter()
        try:
            with warnings.catch_warnings():
                # cvxpy warns on inaccurate solutions; the status is handled below instead.
                warnings.simplefilter("ignore", UserWarning)
                self.cvx_problem.solve(**solve_kwargs)
            status = str(self.cvx_problem.status)
        except SolverError as exc:
            status = "solver_error"
            message = f"SolverError: {exc}"
        wall = time.perf_counter() - start
        self._compiled = True
        # cvxpy's own clock may differ from perf_counter: never more than the call.
        compile_time = min(float(self.cvx_problem.compilation_time or 0.0), wall)
        if first_solve:
            self.setup = replace(self.setup, setup_time=compile_time)
            times.build += compile_time
            times.solve += wall - compile_time
        else:
            times.solve += wall
        if self._attach_pending:
            self._attach_pending = False
            if self.options.fast_path:
                self._fast = attach_fast_path(
                    self.cvx_problem,
                    self._vars,
                    solve_kwargs,
                    self.solver_options,
                    direct=status == cp.OPTIMAL,
                )
        stats = self.cvx_problem.solver_stats
        reported = stats.solve_time if stats is not None else None
        iterations = int(stats.num_iters) if stats is not None and stats.num_iters else -1
        outcome = _outcome(status, message, iterations, wall, compile_time, reported, times)
        outcome.states, outcome.controls = self._vars["x"].value, self._vars["u"].value
        return outcome

    def _solve_fast(self, fast: FastPath, times: StepTimes) -> _SolveOutcome:
        start = time.perf_counter()
        message = ""
        try:
            states, controls, status, iterations, reported = fast.solve(self.solver_options)
        except SolverError as exc:
            states = controls = None
            status, iterations, reported = "solver_error", -1, None
            message = f"SolverError: {exc}"
        wall = time.perf_counter() - start
        times.solve += wall
        outcome = _outcome(status, message, iterations, wall, 0.0, reported, times)
        outcome.states, outcome.controls = states, controls
        return outcome


def _outcome(
    status: str,
    message: str,
    iterations: int,
    wall: float,
    compile_time: float,
    reported: float | None,
    times: StepTimes,
) -> _SolveOutcome:
    # cvxpy's overhead (parameter map, hand-over, unpacking): known only when the solver
    # reports its own time.
    info = {"cvxpy_compile": compile_time, "solve_wall": wall, "cvxpy_overhead": math.nan}
    if reported is not None and math.isfinite(reported):
        times.add_reported(float(reported))
        info["cvxpy_overhead"] = max(0.0, wall - float(reported))
    return _SolveOutcome(status, message, iterations, info)
