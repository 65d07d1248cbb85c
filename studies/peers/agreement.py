"""Proof that a peer solves the project's problem: its plans, scored by the shared
objective, against the project NLP's optima on the same states.

The states are those of one closed-loop rollout of the reference controller
(``nlp-ipopt`` by default). At each of them the reference's optimum ``J*`` is the shared
objective (:func:`mpc_zoo.cec.objective`, the exact L1 penalty included) of its plan, and
the peer, stepped through the same states in order (so that it warm-starts as it would
in closed loop), gives a plan scored by the same function. A step agrees when
``|J_peer - J*| <= tolerance * max(1, |J*|)``. Different local minima (passing an
obstacle on its other side) are expected and counted apart, as "peer lower" or "peer
higher", never hidden.

Run it: ``python -m studies.peers.agreement peer-rockit-ipopt peer-dompc``.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

import numpy as np

import mpc_zoo.controllers as controllers
from mpc_zoo import cec
from mpc_zoo.controllers.peers.common import PEER_DEFAULT_PRESET
from mpc_zoo.model import FloatArray, Problem
from mpc_zoo.simulate import simulate
from studies import catalog

REFERENCE_CONTROLLER = "nlp-ipopt"
TOLERANCE = 1e-3


@dataclass(frozen=True)
class ReferencePlans:
    """The reference controller's rollout: its states and the objective of each plan."""

    controller: str
    seed: int
    states: FloatArray
    """x_0 .. x_{n-1}, the states the plans were made at, (n, 3)."""
    objectives: FloatArray
    """The shared objective of the reference's plan at each state, (n,) (NaN where the
    reference had no plan of its own: a fallback or failure)."""
    plan_controls: FloatArray
    """The reference's planned controls at each state, (n, T, 2) (NaN as above)."""


@dataclass(frozen=True)
class Agreement:
    """How a peer's plans compare with the reference's on the same states."""

    peer: str
    steps: int
    agree: int
    """Steps whose objectives agree to the tolerance."""
    peer_lower: int
    """Steps where the peer's plan is better by more than the tolerance (another, lower
    local minimum, or a reference that had not converged)."""
    peer_higher: int
    """Steps where the peer's plan is worse by more than the tolerance."""
    peer_failed: int
    """Steps where the peer returned no plan of its own (fallback or failure)."""
    relative_gaps: FloatArray
    """``(J_peer - J*) / max(1, |J*|)`` per step, NaN where either had no plan."""
    tolerance: float

    @property
    def share(self) -> float:
        """The share of the compared steps that agree."""
        return self.agree / self.steps if self.steps else float("nan")

    def summary(self) -> str:
        finite = self.relative_gaps[np.isfinite(self.relative_gaps)]
        median = float(np.median(np.abs(finite))) if finite.size else float("nan")
        return (
            f"{self.peer}: {self.agree}/{self.steps} agree to {self.tolerance:g} "
            f"({100 * self.share:.1f} %); peer lower {self.peer_lower}, higher "
            f"{self.peer_higher}, failed {self.peer_failed}; median |gap| {median:.2e}"
        )


def reference_plans(
    seed: int = 0,
    controller: str = REFERENCE_CONTROLLER,
    problem: Problem | None = None,
    n_steps: int | None = None,
) -> ReferencePlans:
    """Roll the reference controller out and score its plan at every state, on the peers'
    problem (:data:`~mpc_zoo.controllers.peers.common.PEER_DEFAULT_PRESET`)."""
    ctrl = controllers.make(controller, problem=problem, preset=PEER_DEFAULT_PRESET)
    rollout = simulate(ctrl, seed=seed, n_steps=n_steps)
    settings = _settings_of(ctrl)
    n = len(rollout.results)
    objectives = np.full(n, np.nan)
    plans = np.full((n, settings.horizon, 2), np.nan)
    for t, result in enumerate(rollout.results):
        if result.status == "ok" and result.plan_controls is not None:
            plans[t] = result.plan_controls
            objectives[t] = cec.objective(
                ctrl.problem, settings, t, rollout.states[t], result.plan_controls
            )
    return ReferencePlans(controller, seed, np.asarray(rollout.states[:n]), objectives, plans)


def agreement(
    peer: str,
    reference: ReferencePlans,
    tolerance: float = TOLERANCE,
    problem: Problem | None = None,
) -> Agreement:
    """Step ``peer`` through the reference's states and compare the objectives."""
    ctrl = controllers.make(peer, problem=problem)
    settings = _settings_of(ctrl)
    n = reference.states.shape[0]
    gaps = np.full(n, np.nan)
    failed = 0
    for t in range(n):
        result = ctrl.step(t, reference.states[t])
        if result.status != "ok" or result.plan_controls is None:
            failed += 1
            continue
        value = cec.objective(ctrl.problem, settings, t, reference.states[t], result.plan_controls)
        optimum = reference.objectives[t]
        gaps[t] = (value - optimum) / max(1.0, abs(optimum))
    compared = np.isfinite(gaps)
    agree = int(np.sum(np.abs(gaps[compared]) <= tolerance))
    lower = int(np.sum(gaps[compared] < -tolerance))
    higher = int(np.sum(gaps[compared] > tolerance))
    close = getattr(ctrl, "close", None)
    if callable(close):  # the acados peer's worker process
        close()
    return Agreement(
        peer=peer,
        steps=int(np.sum(np.isfinite(reference.objectives))),
        agree=agree,
        peer_lower=lower,
        peer_higher=higher,
        peer_failed=failed,
        relative_gaps=gaps,
        tolerance=tolerance,
    )


def _settings_of(ctrl: controllers.Controller) -> cec.CECSettings:
    settings = getattr(ctrl, "settings", None)
    if not isinstance(settings, cec.CECSettings):
        raise TypeError(f"{ctrl.registry_name} is not a CEC controller (no CECSettings)")
    return settings


def main(argv: list[str] | None = None) -> int:
    entry = catalog.entry("studies.peers.agreement")
    parser = argparse.ArgumentParser(prog=entry.command, description=entry.summary)
    parser.add_argument("peers", nargs="*", help="default: every available peer")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--reference", default=REFERENCE_CONTROLLER)
    parser.add_argument("--tolerance", type=float, default=TOLERANCE)
    args = parser.parse_args(argv)
    peers = args.peers or [
        n for n in controllers.available() if controllers.spec(n).family == "peer"
    ]
    reference = reference_plans(args.seed, args.reference)
    print(f"reference {args.reference}, seed {args.seed}, {reference.states.shape[0]} states")
    for peer in peers:
        print(agreement(peer, reference, args.tolerance).summary(), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
