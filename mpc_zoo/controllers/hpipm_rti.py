"""The real-time iteration on HPIPM with the whole step in one compiled call.

:class:`HPIPMRTIController` is ``rti-hpipm`` (the real-time iteration, the QP in its
stage form on HPIPM, started from the last solution shifted by one stage) whose step
runs in C through HPIPM's own C API (:mod:`mpc_zoo.controllers.qp.hpipm_step`): HPIPM's
objects are created once at build, and the Python left per step is taking the kept plan
shifted to the step, one call, and the result. It solves the plugin row's QPs with the
plugin row's settings (mode, tolerance, iteration cap, warm start, the retry in robust
mode after a stall), checked on a set of QPs when it is built, so its closed loop
follows ``rti-hpipm``'s. Its build is ``rti-hpipm``'s (the QP, the compiled fill, the
plugin backend, used for that check and by
:meth:`~mpc_zoo.controllers.sqp.SQPController.solve_linearised`) plus compiling the
step once per machine into the cache. A failed solve falls back as every planning
controller does (:meth:`~mpc_zoo.controllers.planning.PlanningController.fall_back`).
"""

from __future__ import annotations

import functools
from typing import Any

from mpc_zoo.cec import DEFAULT_PRESET, CECSettings
from mpc_zoo.controllers.base import ControllerError, Status, StepResult
from mpc_zoo.controllers.planning import StepTimes
from mpc_zoo.controllers.qp.backends.hpipm import RETRY_MODE, STATUSES, HPIPMBackend
from mpc_zoo.controllers.qp.hpipm_step import NO_SETUP, HPIPMStep, hpipm_step
from mpc_zoo.controllers.sqp import SQPController
from mpc_zoo.model import FloatArray, Problem

BACKEND = "hpipm"


@functools.cache
def _status(first: int, status: int, retried: bool) -> str:
    """The step's solver status as ``rti-hpipm`` words it: the backend, the retry, what
    HPIPM's status says (kept per status: the step's Python is most of what the compiled
    call leaves)."""
    if status == NO_SETUP:
        return f"{BACKEND}: HPIPM's objects were not created"
    text = STATUSES.get(status, f"status {status}")
    if retried:
        text = f"{STATUSES.get(first, f'status {first}')}, retried in {RETRY_MODE} mode: {text}"
    return f"{BACKEND}: {text}"


class HPIPMRTIController(SQPController):
    """RTI on the stage-form QP (HPIPM's C API), each step one compiled call."""

    name = "rti-hpipm-c"

    def __init__(
        self,
        problem: Problem | None = None,
        preset: str | CECSettings = DEFAULT_PRESET,
        *,
        qp_tol: float | None = None,
        qp_max_iter: int | None = None,
        **cec_overrides: Any,
    ) -> None:
        self._step: HPIPMStep | None = None
        self._stepped: int | None = None
        """The step whose plan the compiled step holds (None: none, or the kept plan is
        another, a fallback's)."""
        super().__init__(
            problem,
            preset,
            mode="rti",
            backend=BACKEND,
            qp_tol=qp_tol,
            qp_max_iter=qp_max_iter,
            fill="compiled",
            **cec_overrides,
        )

    def _build(self) -> None:
        self._stepped = None
        super()._build()
        backend = self._backend
        assert isinstance(backend, HPIPMBackend)
        step, reason = hpipm_step(self._compiled, backend, self.cec, self._layout)
        if step is None:
            raise ControllerError(f"the compiled HPIPM step is not available: {reason}")
        self._step = step

    def on_reset(self) -> None:
        super().on_reset()
        self._stepped = None
        if self._step is not None:
            self._step.reset()

    def compute(self, t: int, x: FloatArray) -> StepResult:
        step = self._step
        assert step is not None
        plan = self._plan
        horizon = self.settings.horizon
        if plan is not None and plan.t == self._stepped and 0 <= t - plan.t < horizon:
            # the compiled step still holds that plan: it shifts it itself
            status = step.step(t, x, t - plan.t)
        else:
            controls = self.planned_controls(t)
            if controls is None:
                controls = self.cec.feasible_guess(t, x).controls
            status = step.step(t, x, -1, controls)
        text = _status(step.first_status, status, step.retried)
        if status != 0:
            self._stepped = None
            return self.fall_back(
                t,
                x,
                "QP failed",
                StepTimes(build=step.build_time, solve=step.solve_time),
                iterations=max(step.iterations, 0),
                solver_status=text,
                info={"sqp_iterations": 1.0, "accepted_steps": 0.0},
            )
        states, controls = step.plan_states.copy(), step.plan_controls.copy()
        self.keep_plan(t, states, controls)
        self._stepped = t
        # the spans as StepTimes.apply sets them, without the object: the Python left in
        # this step is most of what the compiled call does not do
        return StepResult(
            control=controls[0].copy(),
            status=Status.OK,
            iterations=step.iterations,
            plan_states=states,
            plan_controls=controls,
            solver_status=text,
            build_time=step.build_time,
            solve_time=step.solve_time,
            info={
                "sqp_iterations": 1.0,
                "accepted_steps": 1.0,
                "max_slack": step.max_slack,
                "first_stage_slack": step.first_stage_slack,
            },
        )
