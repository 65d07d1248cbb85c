"""The real-time iteration on the condensed QP with the whole step in one compiled call.

:class:`CondensedRTIController` is ``rti-condensed-daqp`` (the real-time iteration, the
states eliminated, DAQP warm-started from the last active set moved one stage on) whose
step runs in C (:mod:`mpc_zoo.controllers.qp.condensed_step`): the Python left is taking
the kept plan shifted to the step, one call, and the result. It solves the same QP as
``rti-condensed-daqp`` (checked on a set of QPs when it is built), so the two closed
loops agree to DAQP's tolerance. Its build is ``rti-condensed-daqp``'s (the QP, the
compiled fill, the numpy backend, used for that check and by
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
from mpc_zoo.controllers.qp.backends.condensed_daqp import EXIT_FLAGS, CondensedDAQPBackend
from mpc_zoo.controllers.qp.condensed_step import SETUP_FLAGS, CondensedStep, condensed_step
from mpc_zoo.controllers.sqp import SQPController
from mpc_zoo.model import FloatArray, Problem

BACKEND = "condensed-daqp"


@functools.cache
def _status(flag: int) -> str:
    """The step's solver status: the backend and what DAQP's (or the step's) flag says
    (kept per flag: the step's Python is most of what the compiled call leaves)."""
    text = EXIT_FLAGS.get(flag) or SETUP_FLAGS.get(flag, f"exit flag {flag}")
    return f"{BACKEND}: {text}"


class CondensedRTIController(SQPController):
    """RTI on the condensed QP (DAQP), each step one compiled call."""

    name = "rti-condensed-c"

    def __init__(
        self,
        problem: Problem | None = None,
        preset: str | CECSettings = DEFAULT_PRESET,
        *,
        qp_tol: float | None = None,
        qp_max_iter: int | None = None,
        **cec_overrides: Any,
    ) -> None:
        self._step: CondensedStep | None = None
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
        assert isinstance(backend, CondensedDAQPBackend)
        step, reason = condensed_step(self._compiled, backend, self.cec)
        if step is None:
            raise ControllerError(f"the compiled condensed step is not available: {reason}")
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
            flag = step.step(t, x, t - plan.t)
        else:
            controls = self.planned_controls(t)
            if controls is None:
                controls = self.cec.feasible_guess(t, x).controls
            flag = step.step(t, x, -1, controls)
        status = _status(flag)
        if flag <= 0:
            self._stepped = None
            return self.fall_back(
                t,
                x,
                "QP failed",
                StepTimes(build=step.build_time, solve=step.solve_time),
                iterations=step.iterations,
                solver_status=status,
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
            solver_status=status,
            build_time=step.build_time,
            solve_time=step.solve_time,
            info={
                "sqp_iterations": 1.0,
                "accepted_steps": 1.0,
                "max_slack": step.max_slack,
                "first_stage_slack": step.first_stage_slack,
            },
        )
