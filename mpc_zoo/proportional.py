"""The course's proportional law (docs/problem.md): the baseline controller's control and
the CEC problem's first guess, so it lives beside the model rather than in a controller."""

from __future__ import annotations

import numpy as np

from mpc_zoo.model import FloatArray, Problem, reference, wrap_angle

SPEED_GAIN = 0.55
"""The course's gain k_v of the speed law ``v = k_v ||r - p||``."""
TURN_GAIN = 1.0
"""The course's gain k_omega of the turn law ``omega = k_omega wrap(alpha - theta)``."""


def proportional_law(
    problem: Problem,
    t: int,
    x: FloatArray,
    k_v: float = SPEED_GAIN,
    k_omega: float = TURN_GAIN,
) -> FloatArray:
    """The course's proportional control at step ``t`` from state ``x``, clipped to U."""
    ref = reference(problem, t)
    v = k_v * float(np.hypot(ref[0] - x[0], ref[1] - x[1]))
    omega = k_omega * float(wrap_angle(ref[2] - x[2]))
    return np.clip([v, omega], problem.u_lower, problem.u_upper)
