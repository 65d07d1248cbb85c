"""The course's simple baseline: a proportional controller (docs/problem.md)."""

from __future__ import annotations

import numpy as np

from mpc_zoo.controllers.base import Controller, Status, StepResult
from mpc_zoo.model import FloatArray, Problem
from mpc_zoo.proportional import SPEED_GAIN, TURN_GAIN, proportional_law


class ProportionalController(Controller):
    """``v = k_v ||r - p||``, ``omega = k_omega wrap(alpha - theta)``, both clipped to U."""

    name = "baseline-p"

    def __init__(
        self, problem: Problem | None = None, k_v: float = SPEED_GAIN, k_omega: float = TURN_GAIN
    ) -> None:
        super().__init__(problem)
        for field_name, gain in (("k_v", k_v), ("k_omega", k_omega)):
            if not np.isfinite(gain) or gain <= 0:
                raise ValueError(f"{field_name} must be > 0, got {gain!r}")
        self.k_v = float(k_v)
        self.k_omega = float(k_omega)

    def compute(self, t: int, x: FloatArray) -> StepResult:
        # The baseline saturates by design; it clips itself so the interface doesn't flag it.
        u = proportional_law(self.problem, t, x, self.k_v, self.k_omega)
        return StepResult(control=u, status=Status.OK, iterations=0)
