"""Named settings presets, shared by every solver family.

The rule (the same for every family): a settings dataclass with presets keeps them in a
table of its own (``mpc_zoo.cec.PRESETS``, ``mpc_zoo.gpi.PRESETS``), because grids and
horizons only mean something to their own family; every controller class that accepts
``preset=`` lists its family's names in ``preset_names``, and a study passes its
``--preset`` only to controllers whose ``preset_names`` contain it. Every family's
default preset is ``"tuned"``, except the peer toolkits', ``"sigma-margin"``
(``mpc_zoo.controllers.peers.common.PEER_DEFAULT_PRESET``): the CEC default has rows no
peer writes. The cost weights behind ``seed`` and ``tuned`` are not
repeated per family: they live once, here, in :data:`COST_WEIGHTS`.

A preset is named by what it is (``sigma-margin``, ``risk-hard``); the names that
committed results, golden records and command lines already use answer too, through the
one table :data:`PRESET_ALIASES`, which every family's resolver
(:func:`resolve_preset`) and every ``preset_names`` (:func:`accepted_names`) read.

Which weights a controller plans with
-------------------------------------
Each cost weight (``Q``, ``R``, ``q``, ``gamma``) that a controller plans with is the
first of these that sets it:

1. an explicit setting: a keyword of ``controllers.make(name, Q=...)`` or of the
   settings' ``replace``, a study's ``--set NAME:Q=...``, a sweep's ``--grid Q=...``;
2. the preset (``tuned``, the default, sets ``Q``, ``R`` and ``q`` and leaves ``gamma``
   to the problem; ``seed`` sets none of them);
3. the problem (:class:`mpc_zoo.model.Problem`, which a scenario's ``[problem]`` table
   fills).

An explicit ``None`` (``--set NAME:Q=None``) takes the problem's value whatever the
preset says. The problem's weights always define the evaluation cost (the ``cost``
metric) of every run, whoever plans with which. A problem weight that differs from the
course's while the preset replaces it is therefore ignored by the controller, and
:func:`warn_ignored_weights` (called by ``controllers.make``) says so with an
:class:`IgnoredWeightsWarning` naming the fields and how to make them count.
"""

from __future__ import annotations

import inspect
import warnings
from collections.abc import Callable, Collection, Iterable, Mapping
from dataclasses import dataclass, fields, replace
from typing import Any, TypeVar

import numpy as np

from mpc_zoo.model import Problem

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
    # Tuned (docs/presets.md): position error weighs 200x the control effort, so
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


PRESET_ALIASES: dict[str, str] = {
    "tuned-sigma": "sigma-margin",
    "tuned-risk": "risk-margin",
    "tuned-safe": "risk-hard",
    "tuned-gradient": "risk-hard-gradient",
}
"""Other names of presets, each to the canonical name it stands for. Committed results,
golden records, docs/safety.md and command lines name the CEC presets by these, so they
resolve to the very same settings (``mpc_zoo.cec.PRESETS``, docs/presets.md)."""


def canonical_preset(name: str) -> str:
    """The canonical name of preset ``name`` (itself unless it is an alias)."""
    return PRESET_ALIASES.get(name, name)


def accepted_names(presets: Iterable[str]) -> tuple[str, ...]:
    """Every name that selects one of ``presets`` (canonical names): the names, then the
    aliases of any of them, for a controller class's ``preset_names``."""
    names = tuple(presets)
    return names + tuple(alias for alias, name in PRESET_ALIASES.items() if name in names)


def describe_presets(names: Iterable[str]) -> str:
    """``names`` for a message: the canonical ones, each with the aliases among ``names``
    or of it (``"risk-hard (alias tuned-safe)"``), and any alias whose preset is absent."""
    names = list(dict.fromkeys(names))
    canonical = [n for n in names if n not in PRESET_ALIASES]
    parts = []
    for name in canonical:
        aliases = [a for a, target in PRESET_ALIASES.items() if target == name]
        parts.append(f"{name} (alias {', '.join(aliases)})" if aliases else name)
    parts += [a for a in names if a in PRESET_ALIASES and PRESET_ALIASES[a] not in canonical]
    return ", ".join(parts)


def resolve_preset(
    kind: type[SettingsT],
    presets: Mapping[str, SettingsT],
    preset: str | SettingsT,
    overrides: Mapping[str, Any],
    label: str,
) -> SettingsT:
    """``preset`` (a name in ``presets``, an alias of one, or an instance of ``kind``) with
    the field ``overrides`` applied; an unknown preset or field is a ValueError naming it
    and the known ones."""
    if isinstance(preset, kind):
        base = preset
    elif isinstance(preset, str) and canonical_preset(preset) in presets:
        base = presets[canonical_preset(preset)]
    else:
        raise ValueError(f"unknown preset {preset!r}; {label} presets: {describe_presets(presets)}")
    known = {f.name for f in fields(kind)}  # type: ignore[arg-type]
    unknown = set(overrides) - known
    if unknown:
        raise ValueError(
            f"unknown {label} setting(s) {sorted(unknown)}; settings: {', '.join(sorted(known))}"
        )
    return replace(base, **overrides) if overrides else base  # type: ignore[type-var]


WEIGHT_FIELDS: tuple[str, ...] = ("Q", "R", "q", "gamma")
"""The cost weights that a problem and a family's settings both hold."""


class IgnoredWeightsWarning(UserWarning):
    """A problem's cost weight differs from the course's, and the controller plans with
    its preset's value instead (see "Which weights a controller plans with")."""


def ignored_problem_weights(
    problem: Problem, settings: Any, explicit: Collection[str] = ()
) -> tuple[str, ...]:
    """The weights of ``problem`` that a controller with ``settings`` ignores because its
    preset replaces them: those the problem sets away from the course's value, that the
    settings replace by another value, and that were not set explicitly (an explicit
    value is the user's own choice, not a silent one)."""
    course = {f.name: f.default for f in fields(Problem)}
    ignored = []
    for name in WEIGHT_FIELDS:
        own = getattr(problem, name)
        planned = getattr(settings, name, None)
        if name in explicit or planned is None or _same(own, course[name]):
            continue
        if not _same(planned, own):
            ignored.append(name)
    return tuple(ignored)


def _same(a: Any, b: Any) -> bool:
    """Whether two weights (numbers or 2x2 matrices, as tuples or arrays) are equal."""
    try:
        return bool(np.array_equal(np.asarray(a, dtype=float), np.asarray(b, dtype=float)))
    except (TypeError, ValueError):
        return bool(a == b)


def warn_ignored_weights(
    controller: str,
    problem: Problem | None,
    settings: Any,
    given: Mapping[str, Any] | None = None,
    factory: Callable[..., Any] | None = None,
) -> tuple[str, ...]:
    """Warn (:class:`IgnoredWeightsWarning`) when ``controller``, built with the keyword
    arguments ``given`` into ``settings``, ignores weights of ``problem``
    (:func:`ignored_problem_weights`); the fields warned about. The preset the message
    names is ``given``'s, else the default of ``factory``'s ``preset`` parameter."""
    if problem is None or settings is None:
        return ()
    given = dict(given or {})
    ignored = ignored_problem_weights(problem, settings, given)
    if not ignored:
        return ()
    preset = given.get("preset")
    if preset is None and factory is not None:
        try:
            parameter = inspect.signature(factory).parameters.get("preset")
        except (TypeError, ValueError):  # a callable without a signature
            parameter = None
        preset = None if parameter is None else parameter.default
    names = ", ".join(ignored)
    source = f"its preset {preset!r}" if isinstance(preset, str) else "its preset"
    nones = ", ".join(f"{name}=None" for name in ignored)
    warnings.warn(
        f"{controller} ignores the problem's {names}: {source} sets its own, and a "
        "preset's weights come before the problem's (an explicit setting before both; "
        "the problem's still define the evaluation cost). To plan with the problem's, "
        f"pass {nones} (--set {controller}:{ignored[0]}=None); to keep the preset's and "
        "silence this, pass them explicitly",
        IgnoredWeightsWarning,
        stacklevel=3,
    )
    return ignored
