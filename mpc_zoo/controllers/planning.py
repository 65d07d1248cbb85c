"""The base of every CEC controller that plans over a horizon (NLP, sparse QP, cvxpy).

:class:`PlanningController` owns what the three families share: the problem object
(:class:`mpc_zoo.cec.CECProblem`, built from the settings), the plan kept from
the last step, the nominal trajectory of the next one (that plan shifted to the step and
rolled out from the measured state, or the proportional-law guess), one failure policy
(:meth:`PlanningController.fall_back`), and the step's build and solve spans
(:class:`StepTimes`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from mpc_zoo import cec
from mpc_zoo.cec import CECProblem, Nominal
from mpc_zoo.controllers.base import Controller, Status, StepResult, shifted_plan
from mpc_zoo.model import FloatArray, Problem


class _Span:
    """Adds the perf_counter time spent inside a ``with`` block to one field."""

    __slots__ = ("_field", "_start", "_times")

    def __init__(self, times: StepTimes, field_name: str) -> None:
        self._times = times
        self._field = field_name
        self._start = 0.0

    def __enter__(self) -> None:
        self._start = time.perf_counter()

    def __exit__(self, *_: object) -> None:
        elapsed = time.perf_counter() - self._start
        setattr(self._times, self._field, getattr(self._times, self._field) + elapsed)


@dataclass
class StepTimes:
    """The build and solve spans of one step (``time.perf_counter``, seconds), summed
    over the step's solver calls; disjoint, so together never more than the step."""

    build: float = 0.0
    solve: float = 0.0
    solver_reported: float = math.nan
    """The solver's own account of its time (its clock), NaN where it gives none."""
    _spans: dict[str, _Span] = field(default_factory=dict, repr=False)

    def building(self) -> _Span:
        """``with times.building():`` around filling the problem."""
        return self._span("build")

    def solving(self) -> _Span:
        """``with times.solving():`` around the solver call."""
        return self._span("solve")

    def _span(self, name: str) -> _Span:
        span = self._spans.get(name)
        if span is None:
            span = self._spans[name] = _Span(self, name)
        return span

    def add_reported(self, seconds: float) -> None:
        """Add a solver-reported time (NaN stays NaN only while none was reported)."""
        if math.isnan(self.solver_reported):
            self.solver_reported = 0.0
        self.solver_reported += seconds

    def apply(self, result: StepResult) -> StepResult:
        result.build_time = self.build
        result.solve_time = self.solve
        result.solver_reported_time = self.solver_reported
        return result


@dataclass(frozen=True)
class Plan:
    """The plan made at step ``t``: states x_t .. x_{t+T} and controls u_t .. u_{t+T-1}."""

    t: int
    states: FloatArray
    controls: FloatArray


class PlanningController(Controller):
    """A receding-horizon CEC controller: the shared problem, plan and failure policy.

    Subclasses build their solver from :attr:`cec` in ``__init__`` (and again in
    :meth:`on_rebind`), implement :meth:`compute`, and call :meth:`keep_plan` after a
    successful solve and :meth:`fall_back` after a failed one.
    """

    preset_names: ClassVar[tuple[str, ...]] = cec.PRESET_NAMES
    """The presets this family accepts (:data:`mpc_zoo.cec.PRESET_NAMES`: aliases too)."""

    def __init__(
        self,
        problem: Problem | None,
        preset: str | cec.CECSettings,
        cec_overrides: dict[str, Any],
    ) -> None:
        super().__init__(problem)
        self.settings = cec.resolve_settings(preset, **cec_overrides)
        self.cec = CECProblem(self.problem, self.settings)
        self._plan: Plan | None = None

    # -- the problem -------------------------------------------------------------------
    def rebind(self, problem: Problem) -> None:
        self.problem = problem
        self.cec = CECProblem(problem, self.settings)
        self.on_rebind()

    def on_rebind(self) -> None:
        """Rebuild the solver for the new :attr:`cec`."""

    def on_reset(self) -> None:
        self._plan = None

    # -- the plan ----------------------------------------------------------------------
    def keep_plan(self, t: int, states: FloatArray, controls: FloatArray) -> None:
        """Keep the plan made at step ``t``, the next step's nominal."""
        self._plan = Plan(t, states, controls)

    def planned_controls(self, t: int) -> FloatArray | None:
        """The kept plan's controls shifted to step ``t`` (its last control repeated), or
        None without a plan that reaches ``t``."""
        plan = self._plan
        if plan is None:
            return None
        shift = t - plan.t
        if shift == 0:
            return plan.controls.copy()
        if 0 < shift < self.settings.horizon:
            return shifted_plan(plan.controls, shift)
        return None

    def nominal(self, t: int, x: FloatArray) -> Nominal:
        """The trajectory to linearise about (or start from) at step ``t``: the kept plan
        shifted to ``t`` and rolled out from ``x``, else the proportional-law guess."""
        controls = self.planned_controls(t)
        if controls is None:
            return self.cec.feasible_guess(t, x)
        return Nominal(self.rollout(x, controls), controls, "shifted-plan")

    def rollout(self, x: FloatArray, controls: FloatArray) -> FloatArray:
        """Noise-free states x_0 .. x_T under ``controls``
        (:meth:`~mpc_zoo.cec.CECProblem.rollout`); a subclass may compute the same
        numbers faster."""
        return self.cec.rollout(x, controls)

    def given_nominal(
        self, x: Any, nominal_states: Any, nominal_controls: Any
    ) -> tuple[FloatArray, Nominal]:
        """A caller's state and nominal trajectory, checked: ``x`` (3,), ``nominal_states``
        (T+1, 3) and ``nominal_controls`` (T, 2), all finite."""
        T = self.settings.horizon
        state = np.asarray(x, dtype=float).reshape(-1)
        states = np.asarray(nominal_states, dtype=float)
        controls = np.asarray(nominal_controls, dtype=float)
        if state.shape != (3,) or not np.all(np.isfinite(state)):
            raise ValueError(f"x must be 3 finite numbers, got {x!r}")
        if states.shape != (T + 1, 3) or not np.all(np.isfinite(states)):
            raise ValueError(
                f"nominal_states must be finite with shape ({T + 1}, 3), got {states.shape}"
            )
        if controls.shape != (T, 2) or not np.all(np.isfinite(controls)):
            raise ValueError(
                f"nominal_controls must be finite with shape ({T}, 2), got {controls.shape}"
            )
        return state, Nominal(states, controls, "given")

    # -- failure -----------------------------------------------------------------------
    def fall_back(
        self,
        t: int,
        x: FloatArray,
        reason: str,
        times: StepTimes,
        *,
        iterations: int = -1,
        solver_status: str = "",
        info: dict[str, float] | None = None,
    ) -> StepResult:
        """The failure policy of every planning controller: apply the kept plan shifted to
        this step (status FALLBACK; it becomes the kept plan, as a solution would), or
        without one the problem's safe control (FAILED; no plan is kept)."""
        controls = self.planned_controls(t)
        common: dict[str, Any] = {
            "iterations": iterations,
            "solver_status": solver_status,
            "info": dict(info or {}),
        }
        if controls is None:
            self._plan = None
            result = StepResult(
                control=self.problem.safe_control,
                status=Status.FAILED,
                message=f"{reason}; no previous plan, safe control applied",
                **common,
            )
        else:
            states = self.rollout(x, controls)
            self.keep_plan(t, states, controls)
            result = StepResult(
                control=controls[0].copy(),
                status=Status.FALLBACK,
                plan_states=states,
                plan_controls=controls,
                message=f"{reason}; shifted previous plan applied",
                **common,
            )
        self.on_fallback(result)
        return times.apply(result)

    def nominal_returned(
        self,
        nominal: Nominal,
        reason: str,
        times: StepTimes,
        *,
        iterations: int = -1,
        solver_status: str = "",
    ) -> StepResult:
        """What a failed solve about a caller's nominal (``solve_linearised``) returns: the
        nominal's own controls, status FALLBACK; the kept plan is left alone."""
        return times.apply(
            StepResult(
                control=nominal.controls[0].copy(),
                status=Status.FALLBACK,
                iterations=iterations,
                plan_controls=nominal.controls.copy(),
                plan_states=nominal.states.copy(),
                solver_status=solver_status,
                message=f"{reason}; nominal controls returned",
            )
        )

    def on_fallback(self, result: StepResult) -> None:
        """Adjust solver state (warm starts) after :meth:`fall_back` chose ``result``."""
