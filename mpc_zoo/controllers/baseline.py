"""The course's simple baseline: a proportional controller (PROBLEM.md)."""

from __future__ import annotations

import numpy as np

from mpc_zoo.controllers.base import Controller, Status, StepResult
from mpc_zoo.model import FloatArray, Problem, reference, wrap_angle


class ProportionalController(Controller):
    """``v = k_v ||r - p||``, ``omega = k_omega wrap(alpha - theta)``, both clipped to U."""

    name = "baseline-p"

    def __init__(
        self, problem: Problem | None = None, k_v: float = 0.55, k_omega: float = 1.0
    ) -> None:
        super().__init__(problem)
        for field_name, gain in (("k_v", k_v), ("k_omega", k_omega)):
            if not np.isfinite(gain) or gain <= 0:
                raise ValueError(f"{field_name} must be > 0, got {gain!r}")
        self.k_v = float(k_v)
        self.k_omega = float(k_omega)

    def compute(self, t: int, x: FloatArray) -> StepResult:
        ref = reference(self.problem, t)
        v = self.k_v * float(np.hypot(ref[0] - x[0], ref[1] - x[1]))
        omega = self.k_omega * float(wrap_angle(ref[2] - x[2]))
        # The baseline saturates by design; clip here so the interface doesn't flag it.
        u = np.clip([v, omega], self.problem.u_lower, self.problem.u_upper)
        return StepResult(control=u, status=Status.OK, iterations=0)
