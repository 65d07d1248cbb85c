"""Controllers that go wrong in the ways a user's own controller can, for the tests of
how a study records failures. Importable by worker processes, like
:mod:`tests.helpers_controllers`."""

from __future__ import annotations

import numpy as np

from mpc_zoo.controllers.base import Controller, StepResult
from mpc_zoo.controllers.baseline import ProportionalController
from mpc_zoo.model import FloatArray, Problem


class MissingAttributeController(Controller):
    """A user's controller with a bug: every step reads an attribute it never set."""

    name = "test-attribute-error"

    def compute(self, t: int, x: FloatArray) -> StepResult:
        gain = self.gain  # type: ignore[attr-defined]  # the bug under test
        return StepResult(control=np.array([gain, 0.0]))


class SometimesRaisingController(ProportionalController):
    """The baseline, but the steps in ``raise_at`` raise a ValueError."""

    name = "test-sometimes-raises"

    def __init__(self, problem: Problem | None = None, raise_at: tuple[int, ...] = (2, 5)) -> None:
        super().__init__(problem)
        self.raise_at = tuple(int(t) for t in raise_at)

    def compute(self, t: int, x: FloatArray) -> StepResult:
        if t in self.raise_at:
            raise ValueError(f"deliberate slip at step {t}")
        return super().compute(t, x)


class OverreachingController(Controller):
    """Asks for more than U allows every step: every control is clipped, none fails."""

    name = "test-overreaching"

    def compute(self, t: int, x: FloatArray) -> StepResult:
        return StepResult(control=np.array([5.0, -4.0]), iterations=0)
