"""Trajectories over the CEC horizon: the reference window, the first guess (the
course's proportional law rolled out) and :class:`Nominal`, the trajectory a
linearisation is taken about."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mpc_zoo.cec.settings import CECSettings
from mpc_zoo.model import FloatArray, Problem, reference_window, step
from mpc_zoo.proportional import proportional_law

NOMINAL_SOURCES: tuple[str, ...] = ("shifted-plan", "feasible-guess", "given")
"""Where a :class:`Nominal` comes from."""


@dataclass(frozen=True)
class Nominal:
    """A trajectory to linearise about (or to warm-start from): ``states`` (T+1, 3) are
    the noise-free rollout of ``controls`` (T, 2) from the measured state."""

    states: FloatArray
    controls: FloatArray
    source: str
    """One of :data:`NOMINAL_SOURCES`: the previous plan shifted to this step, the
    proportional-law guess, or given by the caller."""


def horizon_references(problem: Problem, t: int, horizon: int) -> FloatArray:
    """References r_{t} .. r_{t+T}, shape (T+1, 3)."""
    return reference_window(problem, t, horizon + 1)


def feasible_guess(
    problem: Problem, settings: CECSettings, t: int, x: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """A dynamically feasible first guess: the course's proportional law
    (:func:`mpc_zoo.proportional.proportional_law`, the baseline controller's) rolled out
    on the noise-free model. Returns ``(states (T+1, 3), controls (T, 2))``."""
    T = settings.horizon
    states = np.empty((T + 1, 3))
    controls = np.empty((T, 2))
    states[0] = x
    for i in range(T):
        controls[i] = proportional_law(problem, t + i, states[i])
        states[i + 1] = step(problem, states[i], controls[i])
    return states, controls
