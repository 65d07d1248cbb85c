"""The interface every controller implements.

A controller is built for one :class:`~mpc_zoo.model.Problem`; ``step(t, x)`` returns a
:class:`StepResult`. The base class owns what must hold for every method: the input
is checked (``t`` an integer step index, ``x`` a finite state of shape (3,)), the wall
time of the step is measured, an exception raised while computing the step becomes a
``failed`` step that keeps the exception's type and message, a state that cannot occur
(inside an obstacle, outside the map) is flagged, and the returned control is never NaN
nor outside U (it is replaced or clipped, and the result says so).
"""

from __future__ import annotations

import math
import numbers
import time
import traceback
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from mpc_zoo.controllers.setup import Setup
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

MAX_STEP_INDEX = 10_000_000
"""The largest step index ``step`` accepts. Ten million steps (about 58 days at dt = 0.5 s)
are far beyond any episode; a larger ``t`` is taken to be a mistake (a time in seconds
or a timestamp passed as a step) rather than evaluated."""


class Status(StrEnum):
    """Outcome of one control step."""

    OK = "ok"
    """The solver converged and its first control is applied (clipped into U where it lay
    outside: :attr:`StepResult.clipped` says so, the status stays ``ok``)."""
    FALLBACK = "fallback"
    """The solver failed; the shifted previous plan is applied."""
    FAILED = "failed"
    """Nothing usable: the problem's safe control is applied. The step raised an exception
    (:attr:`StepResult.exception` holds it) or returned a non-finite or malformed
    control."""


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

    ``clipped`` says that the interface changed the control: clipped into U (the status is
    kept) or, when non-finite or malformed, replaced by the safe control (status
    ``failed``). ``exception`` is ``"Type: message (at file:line)"`` of an exception
    raised while computing the step ("" when none); such a step is ``failed``.
    ``message`` explains any status other than ``ok`` and any clipping, in words.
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
    exception: str = ""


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


def describe_exception(exc: BaseException) -> str:
    """``"Type: message (at file:line)"``, the line being where the exception was raised."""
    text = f"{type(exc).__name__}: {exc}"
    frames = traceback.extract_tb(exc.__traceback__)
    if frames:
        text += f" (at {Path(frames[-1].filename).name}:{frames[-1].lineno})"
    return text


def check_step_index(t: Any) -> int:
    """``t`` as an int, or a :class:`ValueError` naming ``t``: a step index is an integer
    (a bool, a float, even a whole one, is not) in ``0 .. MAX_STEP_INDEX``."""
    if isinstance(t, bool) or not isinstance(t, numbers.Integral):
        raise ValueError(f"t must be an integer step index >= 0, got {t!r} ({type(t).__name__})")
    index = int(t)
    if not 0 <= index <= MAX_STEP_INDEX:
        raise ValueError(f"t must be in 0 .. {MAX_STEP_INDEX}, got {index}")
    return index


def check_vector(value: Any, field: str) -> FloatArray:
    """``value`` as a finite float array of shape (3,), or a :class:`ValueError` naming
    ``field``. Only that shape is taken: a column (3, 1) or a nested list is refused rather
    than flattened, as is a single number."""
    shape = np.shape(value)
    if shape != (STATE_DIM,):
        raise ValueError(f"{field} must have shape ({STATE_DIM},), got shape {shape}")
    array = np.asarray(value)
    if array.dtype.kind not in "iuf":
        raise ValueError(f"{field} must hold real numbers, got dtype {array.dtype}")
    array = array.astype(float, copy=False)
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{field} must be finite, got {array}")
    return array


class Controller(ABC):
    """Base class of every mpc_zoo controller.

    Subclasses implement :meth:`compute` and may override :meth:`on_reset`. They report
    one-off set-up costs (building an NLP, compiling a cvxpy problem, solving an MDP) in
    :attr:`setup`, a :class:`~mpc_zoo.controllers.setup.Setup` (a family's subclass of it
    for the families that report more than its fields).
    """

    name: ClassVar[str] = "controller"

    def __init__(self, problem: Problem | None = None) -> None:
        if problem is not None and not isinstance(problem, Problem):
            raise TypeError(f"problem must be an mpc_zoo Problem, got {type(problem).__name__}")
        self.problem: Problem = problem if problem is not None else Problem()
        self.setup: Setup = Setup()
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
        """One control step with the guarantees of the interface.

        Bad arguments raise :class:`ValueError` naming ``t`` or ``state``: they are the
        caller's mistake, not the controller's. A :class:`ControllerError` raised inside
        the step propagates (the controller cannot be used); any other exception becomes
        a ``failed`` step applying the safe control, its type and message kept in
        :attr:`StepResult.exception`."""
        step_index = check_step_index(t)
        state = check_vector(x, "state")
        start = time.perf_counter()
        try:
            result = self.compute(step_index, state)
        except ControllerError:
            raise
        except Exception as exc:  # a solver crash in one step must not end the episode
            text = describe_exception(exc)
            result = StepResult(
                control=self.problem.safe_control,
                status=Status.FAILED,
                message=text,
                exception=text,
            )
        result.step_time = time.perf_counter() - start
        # Outside the timed span: the check is the interface's work, not the controller's.
        result.state_flag = state_flag(self.problem, state)
        return self._sanitise(result)

    def __call__(self, t: int, cur_state: Any, cur_ref: Any = None) -> FloatArray:
        """The public course loop's signature: ``control = controller(t, state, ref)``.

        ``cur_ref`` is checked (shape (3,), finite) and otherwise ignored: every controller
        reads the reference (over its whole horizon) from the shared model, which is what
        the course loop passes anyway.
        """
        if cur_ref is not None:
            check_vector(cur_ref, "cur_ref")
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
            # Counted apart (StepResult.clipped): the solver's answer is still applied,
            # so the status it gave stands.
            result.clipped = True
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
