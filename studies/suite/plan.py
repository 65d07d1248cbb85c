"""What a suite study runs: the runs of every (scenario, controller, seed) and the pairs
skipped by design (GPI's time-periodic MDP on a reference that never repeats)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import mpc_zoo.controllers as controllers
from mpc_zoo.scenarios import Scenario
from studies.cli import UsageError
from studies.runner import RunTask, StudyConfig, freeze_settings


@dataclass(frozen=True)
class Skip:
    """A (controller, scenario) pair not run, and why."""

    controller: str
    scenario: str
    reason: str


@dataclass(frozen=True)
class SuitePlan:
    """What a suite study runs: its scenarios, the runs, and the pairs it skips."""

    config: StudyConfig
    suite: str
    scenarios: tuple[Scenario, ...]
    tasks: tuple[RunTask, ...]
    skipped: tuple[Skip, ...]

    def identity(self) -> dict[str, Any]:
        """What makes two suite studies the same (for the folder's manifest)."""
        return {
            "suite": self.suite,
            "scenarios": {s.name: s.to_dict() for s in self.scenarios},
            "skipped": [(s.controller, s.scenario) for s in self.skipped],
        }


def skip_reason(controller: str, scenario: Scenario) -> str:
    """Why ``controller`` cannot take ``scenario`` by design; "" when it can."""
    spec = controllers.spec(controller)
    if spec.needs_periodic_reference and not scenario.periodic:
        return (
            f"{spec.family} solves a time-periodic problem and this reference never "
            "repeats (no period in steps)"
        )
    return ""


def plan_suite(config: StudyConfig, scenarios: Sequence[Scenario], suite: str) -> SuitePlan:
    """Every run: scenarios outermost (in order), then controllers, then seeds."""
    names = config.controller_names()
    tasks: list[RunTask] = []
    skipped: list[Skip] = []
    seen: set[str] = set()
    for scen in scenarios:
        if scen.name in seen:
            raise UsageError(f"scenario name {scen.name!r} appears twice in this suite")
        seen.add(scen.name)
        for name in names:
            reason = skip_reason(name, scen)
            if reason:
                skipped.append(Skip(name, scen.name, reason))
                continue
            settings = freeze_settings(config.controller_settings(name))
            tasks += [
                RunTask(
                    spec=controllers.spec(name),
                    settings=settings,
                    scenario=scen.name,
                    problem=scen.problem,
                    noise_mode=scen.noise_for(config.noise_mode),
                    noise_scale=scen.noise_scale,
                    seed=seed,
                    n_steps=config.n_steps,
                    with_steps=config.write_steps,
                )
                for seed in config.seeds
            ]
    return SuitePlan(config, suite, tuple(scenarios), tuple(tasks), tuple(skipped))
