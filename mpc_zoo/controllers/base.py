"""The interface every controller implements.

A controller is built for one :class:`~mpc_zoo.model.Problem`; ``step(t, x)`` returns a
:class:`StepResult`. The base class owns what must hold for every method: the input
is checked, the wall time of the step is measured, a state that cannot occur (inside an
obstacle, outside the map) is flagged, and the returned control is never NaN nor outside
U (it is replaced or clipped, and the result says so).
"""

from __future__ import annotations

import math
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any, ClassVar

import numpy as np

from mpc_zoo.model import (
    CONTROL_DIM,
    STATE_DIM,
    FloatArray,
    Problem,
    in_collision,
    outside_map,
)

CLIP_TOLERANCE = 1e-6
"""Controls this far outside U (solver round-off) are clipped without being flagged."""


class Status(StrEnum):
    """Outcome of one control step."""

    OK = "ok"
    """The solver converged and its first control is applied."""
    FALLBACK = "fallback"
    """The solver failed; the shifted previous plan (or a clipped control) is applied."""
    FAILED = "failed"
    """Nothing usable: the problem's safe control is applied."""


@dataclass
class StepResult:
    """What a controller returns for one step.

    The three times are nested spans of one clock (``time.perf_counter``), in seconds:
    ``step_time`` is the whole ``step`` call as the interface measured it; inside it,
    ``build_time`` spans building or filling the problem in this step (the QP matrices,
    the parameters, or the whole NLP for a rebuild-each-step controller) and
    ``solve_time`` the call of the numerical solver. So ``build_time + solve_time <=
    step_time`` always. A solver's own account of its time, on whatever clock it keeps,
    is ``solver_reported_time`` (NaN where the solver reports none), never mixed in.

    ``state_flag`` says that the measured state cannot occur in the problem: "in_obstacle"
    (inside an obstacle) or "outside_map"; "" for a possible state. The controller still
    returns a control for it.
    """

    control: FloatArray
    status: Status = Status.OK
    solve_time: float = 0.0
    build_time: float = 0.0
    step_time: float = 0.0
    iterations: int = -1
    plan_states: FloatArray | None = None
    plan_controls: FloatArray | None = None
    solver_status: str = ""
    message: str = ""
    clipped: bool = False
    info: dict[str, float] = field(default_factory=dict)
    solver_reported_time: float = math.nan
    state_flag: str = ""


STATE_FLAGS: tuple[str, ...] = ("", "in_obstacle", "outside_map")
"""The values of :attr:`StepResult.state_flag`."""


def state_flag(problem: Problem, x: FloatArray) -> str:
    """ "in_obstacle" or "outside_map" for a state the problem excludes, "" otherwise."""
    if bool(in_collision(problem, x)):
        return "in_obstacle"
    if bool(outside_map(problem, x)):
        return "outside_map"
    return ""


class ControllerError(RuntimeError):
    """A controller could not be built or used (bad settings, missing solver, ...)."""


class Controller(ABC):
    """Base class of every mpc_zoo controller.

    Subclasses implement :meth:`compute` and may override :meth:`on_reset`. They report
    one-off set-up costs (building an NLP, compiling a cvxpy problem, solving an MDP) in
    ``setup_info`` with keys such as ``setup_time`` (s) and ``peak_memory`` (bytes).
    """

    name: ClassVar[str] = "controller"

    def __init__(self, problem: Problem | None = None) -> None:
        if problem is not None and not isinstance(problem, Problem):
            raise TypeError(f"problem must be an mpc_zoo Problem, got {type(problem).__name__}")
        self.problem: Problem = problem if problem is not None else Problem()
        self.setup_info: dict[str, float] = {}
        self.registry_name: str = self.name

    # -- to implement ------------------------------------------------------------------
    @abstractmethod
    def compute(self, t: int, x: FloatArray) -> StepResult:
        """Compute the control at step ``t`` from state ``x`` (shape (3,))."""

    def on_reset(self) -> None:  # noqa: B027 - an optional hook, empty by design
        """Forget warm starts and plans; called by :meth:`reset`."""

    # -- public API --------------------------------------------------------------------
    def reset(self, seed: int | None = None, problem: Problem | None = None) -> None:
        """Start a new episode. Controllers are deterministic; ``seed`` is accepted for the
        Gymnasium convention. A new ``problem`` must keep the structure the controller was
        built for; controllers that cannot adapt raise :class:`ControllerError`."""
        if problem is not None:
            if not isinstance(problem, Problem):
                raise TypeError(f"problem must be an mpc_zoo Problem, got {type(problem)}")
            if problem != self.problem:
                self.rebind(problem)
        self.on_reset()

    def rebind(self, problem: Problem) -> None:
        """Switch to another problem. The default accepts any problem that differs only in
        fields the controller reads at every step; override to rebuild."""
        self.problem = problem

    def step(self, t: int, x: Any) -> StepResult:
        """One control step with the guarantees of the interface."""
        state = np.asarray(x, dtype=float).reshape(-1)
        if state.shape != (STATE_DIM,):
            raise ValueError(f"state must have shape (3,), got {np.shape(x)}")
        if not np.all(np.isfinite(state)):
            raise ValueError(f"state must be finite, got {state}")
        start = time.perf_counter()
        try:
            result = self.compute(int(t), state)
        except ControllerError:
            raise
        except Exception as exc:  # a solver crash in one step must not end the episode
            result = StepResult(
                control=self.problem.safe_control,
                status=Status.FAILED,
                message=f"{type(exc).__name__}: {exc}",
            )
        result.step_time = time.perf_counter() - start
        # Outside the timed span: the check is the interface's work, not the controller's.
        result.state_flag = state_flag(self.problem, state)
        return self._sanitise(result)

    def __call__(self, t: int, cur_state: Any, cur_ref: Any = None) -> FloatArray:
        """The public course loop's signature: ``control = controller(t, state, ref)``.

        ``cur_ref`` is accepted and ignored: every controller reads the reference (over its
        whole horizon) from the shared model, which is what the course loop passes anyway.
        """
        return self.step(t, cur_state).control

    # -- helpers -----------------------------------------------------------------------
    def _sanitise(self, result: StepResult) -> StepResult:
        lo, hi = self.problem.u_lower, self.problem.u_upper
        u = np.asarray(result.control, dtype=float).reshape(-1)
        if u.shape != (CONTROL_DIM,) or not np.all(np.isfinite(u)):
            result.control = self.problem.safe_control
            result.status = Status.FAILED
            result.clipped = True
            result.message = (result.message + "; " if result.message else "") + (
                f"non-finite or malformed control {u} replaced by the safe control"
            )
            return result
        clipped = np.clip(u, lo, hi)
        if np.any(np.abs(clipped - u) > CLIP_TOLERANCE):
            result.clipped = True
            if result.status == Status.OK:
                result.status = Status.FALLBACK
            result.message = (result.message + "; " if result.message else "") + (
                f"control {u} outside U clipped to {clipped}"
            )
        result.control = clipped
        return result


def stage_shift_index(size: int, blocks: list[np.ndarray]) -> np.ndarray:
    """The gather index that moves a flat solver vector one stage earlier for a warm start.

    Each block holds, row by row, the indices of one kind of entry per stage (shape
    (stages, k) or (stages,)); ``vector[index]`` gives stage i the entries of stage i+1
    and repeats the last stage. Entries in no block stay where they are."""
    index = np.arange(size)
    for block in blocks:
        index[block[:-1]] = block[1:]
    return index


def shifted_plan(plan_controls: FloatArray | None, shift: int = 1) -> FloatArray | None:
    """The previous plan's controls shifted by ``shift`` steps, the last one repeated."""
    if plan_controls is None or plan_controls.shape[0] <= shift:
        return None
    return np.concatenate([plan_controls[shift:], np.repeat(plan_controls[-1:], shift, axis=0)])
