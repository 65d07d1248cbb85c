"""The cost of the CEC problem: its weights resolved against a problem
(:class:`CECWeights`) and the exact objective of a control sequence, the L1 obstacle
penalty included (:func:`objective`, the SQP's merit and the peers' yardstick)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mpc_zoo.cec.geometry import constraint_violation
from mpc_zoo.cec.settings import CECSettings
from mpc_zoo.model import FloatArray, Problem, error_state, rollout_nominal


@dataclass(frozen=True)
class CECWeights:
    """Numeric weights resolved against a problem."""

    Q: FloatArray
    R: FloatArray
    q: float
    gamma: float
    horizon: int
    terminal_weight: float
    slack_penalty: float

    @property
    def discounts(self) -> FloatArray:
        """gamma^i for i = 0 .. T-1 (weights of stage i: u_i and x_{i+1})."""
        return np.asarray(self.gamma ** np.arange(self.horizon), dtype=float)

    @property
    def terminal_discount(self) -> float:
        return float(self.terminal_weight * self.gamma**self.horizon)


def weights(problem: Problem, settings: CECSettings) -> CECWeights:
    return CECWeights(
        Q=np.array(settings.Q if settings.Q is not None else problem.Q, dtype=float),
        R=np.array(settings.R if settings.R is not None else problem.R, dtype=float),
        q=float(settings.q if settings.q is not None else problem.q),
        gamma=float(settings.gamma if settings.gamma is not None else problem.gamma),
        horizon=settings.horizon,
        terminal_weight=settings.terminal_weight,
        slack_penalty=settings.slack_penalty,
    )


def weighted_state_cost(w: CECWeights, errors: FloatArray) -> FloatArray:
    """``p~' Q p~ + q (1 - cos th~)^2`` with the CEC weights, vectorised."""
    p = errors[..., :2]
    return np.einsum("...i,ij,...j->...", p, w.Q, p) + w.q * (1.0 - np.cos(errors[..., 2])) ** 2


def objective(
    problem: Problem,
    settings: CECSettings,
    t: int,
    x: FloatArray,
    controls: FloatArray,
    include_penalty: bool = True,
) -> float:
    """The CEC objective of :mod:`mpc_zoo.cec` for a control sequence (noise-free
    rollout from ``x``); with ``include_penalty`` the L1 obstacle penalty is added at the
    least slack that makes the obstacle constraints hold."""
    w = weights(problem, settings)
    controls = np.asarray(controls, dtype=float).reshape(settings.horizon, 2)
    states = rollout_nominal(problem, x, controls)
    errors = error_state(problem, np.arange(t + 1, t + settings.horizon + 1), states[1:])
    state_terms = weighted_state_cost(w, errors)
    stage = state_terms + np.einsum("ti,ij,tj->t", controls, w.R, controls)
    total = float(np.sum(w.discounts * stage) + w.terminal_discount * state_terms[-1])
    if include_penalty:
        viol = constraint_violation(problem, settings, states).sum(axis=1)
        total += float(w.slack_penalty * np.sum(w.discounts * viol))
    return total
