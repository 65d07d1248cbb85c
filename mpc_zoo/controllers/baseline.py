"""The course's simple baseline: a proportional controller (docs/problem.md)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mpc_zoo.controllers.base import Controller, Status, StepResult
from mpc_zoo.model import FloatArray, Problem
from mpc_zoo.proportional import SPEED_GAIN, TURN_GAIN, proportional_law


@dataclass(frozen=True)
class ProportionalOptions:
    """The gains of :class:`ProportionalController`, checked and held as
    ``controller.options``."""

    k_v: float = SPEED_GAIN
    """Speed per metre of distance to the reference position (> 0)."""
    k_omega: float = TURN_GAIN
    """Turn rate per radian of the wrapped heading error to the reference heading (> 0)."""

    def __post_init__(self) -> None:
        for field_name in ("k_v", "k_omega"):
            gain = getattr(self, field_name)
            if not np.isfinite(gain) or gain <= 0:
                raise ValueError(f"{field_name} must be > 0, got {gain!r}")
            # Frozen: the checked value is stored past the dataclass's __setattr__.
            object.__setattr__(self, field_name, float(gain))


class ProportionalController(Controller):
    """``v = k_v ||r - p||``, ``omega = k_omega wrap(alpha - theta)``, both clipped to U."""

    name = "baseline-p"

    def __init__(
        self, problem: Problem | None = None, k_v: float = SPEED_GAIN, k_omega: float = TURN_GAIN
    ) -> None:
        super().__init__(problem)
        self.options = ProportionalOptions(k_v=k_v, k_omega=k_omega)

    def compute(self, t: int, x: FloatArray) -> StepResult:
        # The baseline saturates by design; it clips itself so the interface doesn't flag it.
        options = self.options
        u = proportional_law(self.problem, t, x, options.k_v, options.k_omega)
        return StepResult(control=u, status=Status.OK, iterations=0)
