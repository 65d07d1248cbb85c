"""The real-time iteration whose whole step is one compiled call: what its rows share.

A compiled step (:mod:`mpc_zoo.controllers.qp.condensed_step`,
:mod:`mpc_zoo.controllers.qp.hpipm_step`) keeps the last plan itself, shifts it, fills
the linearised QP, solves it and rolls the controls out in C. The controller around it
(:class:`CompiledRTIController`) is an :class:`~mpc_zoo.controllers.sqp.SQPController`
in RTI mode with the compiled fill, whose build adds the step and whose
:meth:`~CompiledRTIController.compute` is the Python left: whether the step still holds
the kept plan (then it shifts it itself) or is handed the controls to start from, one
call, and the result. A failed solve falls back as every planning controller does
(:meth:`~mpc_zoo.controllers.planning.PlanningController.fall_back`). A row is a
subclass that names its backend and says how to build its step and read its flags.
"""

from __future__ import annotations

from typing import Any, ClassVar, Protocol

from mpc_zoo.cec import DEFAULT_PRESET, CECSettings
from mpc_zoo.controllers.base import ControllerError, Status, StepResult
from mpc_zoo.controllers.planning import StepTimes
from mpc_zoo.controllers.sqp import SQPController
from mpc_zoo.model import FloatArray, Problem


class CompiledStep(Protocol):
    """What :class:`CompiledRTIController` reads of a compiled step."""

    plan_states: FloatArray
    plan_controls: FloatArray

    def step(self, t: int, x: FloatArray, shift: int, controls: FloatArray | None = None) -> int:
        """One step from state ``x`` at time ``t``: the held plan moved ``shift`` steps on,
        or (``shift`` -1) ``controls``; the step's flag."""
        ...

    def reset(self) -> None:
        """Forget the held plan and the warm start."""
        ...

    @property
    def iterations(self) -> int: ...

    @property
    def build_time(self) -> float: ...

    @property
    def solve_time(self) -> float: ...

    @property
    def max_slack(self) -> float: ...

    @property
    def first_stage_slack(self) -> float: ...


class CompiledRTIController(SQPController):
    """RTI on :attr:`backend`'s QP, each step one compiled call (module docstring)."""

    backend: ClassVar[str]
    """The QP backend whose QP the step solves (built for the check before use and for
    :meth:`~mpc_zoo.controllers.sqp.SQPController.solve_linearised`)."""
    step_title: ClassVar[str]
    """How the error of a missing step names it (``"the compiled HPIPM step"``)."""

    def __init__(
        self,
        problem: Problem | None = None,
        preset: str | CECSettings = DEFAULT_PRESET,
        *,
        qp_tol: float | None = None,
        qp_max_iter: int | None = None,
        **cec_overrides: Any,
    ) -> None:
        self._step: CompiledStep | None = None
        self._stepped: int | None = None
        """The step whose plan the compiled step holds (None: none, or the kept plan is
        another, a fallback's)."""
        super().__init__(
            problem,
            preset,
            mode="rti",
            backend=self.backend,
            qp_tol=qp_tol,
            qp_max_iter=qp_max_iter,
            fill="compiled",
            **cec_overrides,
        )

    # -- what a row says ---------------------------------------------------------------
    def make_step(self) -> tuple[CompiledStep | None, str | None]:
        """The compiled step for the built QP, or None and the reason."""
        raise NotImplementedError

    def solved(self, flag: int) -> bool:
        """Whether the step's ``flag`` is a solution."""
        raise NotImplementedError

    def status_text(self, step: Any, flag: int) -> str:
        """The step's solver status in words, for ``flag``."""
        raise NotImplementedError

    def failed_iterations(self, step: Any) -> int:
        """The iterations a failed step reports."""
        return int(step.iterations)

    # -- the shared part -----------------------------------------------------------------
    def _build(self) -> None:
        self._stepped = None
        super()._build()
        step, reason = self.make_step()
        if step is None:
            raise ControllerError(f"{self.step_title} is not available: {reason}")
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
        status = self.status_text(step, flag)
        if not self.solved(flag):
            self._stepped = None
            return self.fall_back(
                t,
                x,
                "QP failed",
                StepTimes(build=step.build_time, solve=step.solve_time),
                iterations=self.failed_iterations(step),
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
