"""Named settings presets, shared by every solver family.

The rule (the same for every family): a settings dataclass with presets keeps them in a
table of its own (``mpc_zoo.cec.PRESETS``, ``mpc_zoo.gpi.PRESETS``), because grids and
horizons only mean something to their own family; every controller class that accepts
``preset=`` lists its family's names in ``preset_names``, and a study passes its
``--preset`` only to controllers whose ``preset_names`` contain it. Every family's
default preset is ``"tuned"``, except the peer toolkits', ``"tuned-sigma"``
(``mpc_zoo.controllers.peers.common.PEER_DEFAULT_PRESET``): the CEC default has rows no
peer writes. The cost weights behind ``seed`` and ``tuned`` are not
repeated per family: they live once, here, in :data:`COST_WEIGHTS`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from typing import Any, TypeVar

SettingsT = TypeVar("SettingsT")

Matrix2 = tuple[tuple[float, float], tuple[float, float]]

DEFAULT_PRESET = "tuned"
"""The default preset of every family."""


@dataclass(frozen=True)
class CostWeights:
    """A named set of cost weights; ``None`` takes the problem's own value."""

    Q: Matrix2 | None = None
    """Position-error weight (2x2)."""
    R: Matrix2 | None = None
    """Control weight (2x2)."""
    q: float | None = None
    """Heading-error weight of ``q (1 - cos th~)^2``."""
    gamma: float | None = None
    """Discount factor."""
    terminal_weight: float = 0.0
    """Extra weight on the last predicted state (finite-horizon families only)."""

    def stage_fields(self) -> dict[str, Any]:
        """``Q``, ``R``, ``q`` and ``gamma``, for settings without a terminal term."""
        return {"Q": self.Q, "R": self.R, "q": self.q, "gamma": self.gamma}

    def all_fields(self) -> dict[str, Any]:
        """Every weight, the terminal weight included."""
        return {**self.stage_fields(), "terminal_weight": self.terminal_weight}


COST_WEIGHTS: dict[str, CostWeights] = {
    # The seed report's values: the problem's Q = R = I, q = 1, gamma = 0.95, no terminal
    # cost.
    "seed": CostWeights(),
    # Tuned (README, "Tuned weights"): position error weighs 200x the control effort, so
    # the robot keeps pace with the reference instead of trading lag for speed cost; the
    # terminal weight stands in for the cost-to-go beyond a finite horizon. Chosen with
    # nlp-fatrop on held-out seeds 100-139 in both noise modes.
    "tuned": CostWeights(
        Q=((10.0, 0.0), (0.0, 10.0)),
        R=((0.05, 0.0), (0.0, 0.05)),
        q=5.0,
        terminal_weight=5.0,
    ),
}


def resolve_preset(
    kind: type[SettingsT],
    presets: Mapping[str, SettingsT],
    preset: str | SettingsT,
    overrides: Mapping[str, Any],
    label: str,
) -> SettingsT:
    """``preset`` (a name in ``presets`` or an instance of ``kind``) with the field
    ``overrides`` applied; an unknown preset or field is a ValueError naming it."""
    if isinstance(preset, kind):
        base = preset
    else:
        try:
            base = presets[preset]  # type: ignore[index]
        except (KeyError, TypeError):
            raise ValueError(f"unknown preset {preset!r}; presets: {', '.join(presets)}") from None
    known = {f.name for f in fields(kind)}  # type: ignore[arg-type]
    unknown = set(overrides) - known
    if unknown:
        raise ValueError(
            f"unknown {label} setting(s) {sorted(unknown)}; settings: {', '.join(sorted(known))}"
        )
    return replace(base, **overrides) if overrides else base  # type: ignore[type-var]
