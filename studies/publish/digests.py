"""A controller's resolved settings, found without building it, and their digest.

A study's run table records, per run, ``settings_digest``: a fingerprint of the settings
dataclass the built controller holds (:func:`studies.runner.tasks.settings_digest`).
The currency check compares it with what today's code resolves for the same
controller and settings, so it must resolve them without building the controller (an
NLP compiles C code, GPI solves an MDP, a peer needs its toolkit):

* a CEC controller (a :class:`~mpc_zoo.controllers.planning.PlanningController`, the
  peers included) resolves ``cec.resolve_settings(preset, **cec_overrides)``;
* a GPI controller resolves ``gpi.resolve_settings(preset, **settings)``;
* the continuous-value GPI controller resolves ``resolve_continuous(preset, **settings)``
  (:mod:`mpc_zoo.gpi.continuous`; its own options are not its settings);

``preset`` being the one given, else the factory's default, and the overrides every
setting the factory does not take by name. A controller of another kind is built (the
course baseline costs nothing to build). Publishing compares the result
with the digests the runs recorded, so a family whose constructor resolves its settings
otherwise is caught when its study is published.
"""

from __future__ import annotations

import dataclasses
import importlib
import inspect
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import mpc_zoo.controllers as controllers
from mpc_zoo import cec, gpi
from mpc_zoo.controllers.gpi import GPIController
from mpc_zoo.controllers.gpi_continuous import GPIContinuousController
from mpc_zoo.controllers.planning import PlanningController
from mpc_zoo.gpi.continuous import resolve_continuous
from studies.runner.tasks import settings_digest

GATED_FACTORIES: dict[str, str] = {
    "mpc_zoo.controllers.peers.acados_gate": "mpc_zoo.controllers.peers.acados_peer",
    "mpc_zoo.controllers.hpipm_rti_gate": "mpc_zoo.controllers.hpipm_rti",
    "mpc_zoo.controllers.condensed_rti_gate": "mpc_zoo.controllers.condensed_rti",
    "mpc_zoo.controllers.nlp.fatrop_gate": "mpc_zoo.controllers.nlp.fatrop_generated",
    "mpc_zoo.controllers.ltv.cvxpygen_gate": "mpc_zoo.controllers.ltv.cvxpygen",
}
"""Factory modules that refuse to import where their toolkit or toolchain is missing (the
registry's way of listing such a controller as unavailable), and the module the class
lives in, which imports without it: its settings resolve there too, so a published row
stays checkable on a machine that cannot run it."""


@dataclass(frozen=True)
class Entry:
    """One controller row of a published study: its label in the study's tables, the
    registered controller and the settings the study gives it (on top of the entry's)."""

    label: str
    controller: str
    settings: Mapping[str, Any] = field(default_factory=dict)


def factory_class(name: str) -> Callable[..., Any]:
    """The factory of controller ``name``, imported without its toolkit where the
    registry's factory module is a gate (:data:`GATED_FACTORIES`)."""
    module_name, _, attr = controllers.spec(name).factory.partition(":")
    module = importlib.import_module(GATED_FACTORIES.get(module_name, module_name))
    factory: Callable[..., Any] = getattr(module, attr)
    return factory


def _preset_and_overrides(
    factory: Callable[..., Any], merged: dict[str, Any]
) -> tuple[Any, dict[str, Any]]:
    """The preset a factory gets (given, else its default) and the settings that reach
    its ``**overrides`` (those it does not take by name)."""
    params = inspect.signature(factory).parameters
    preset = merged.pop("preset", params["preset"].default)
    named = {n for n, p in params.items() if p.kind is not p.VAR_KEYWORD}
    return preset, {k: v for k, v in merged.items() if k not in named}


def resolved_settings(name: str, settings: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The settings dataclass (as a dict) that controller ``name`` built with
    ``settings`` holds; ``{}`` for a controller that holds none."""
    merged = {**controllers.spec(name).settings, **dict(settings or {})}
    factory = factory_class(name)
    resolver: Callable[..., Any] | None = None
    if isinstance(factory, type) and issubclass(factory, PlanningController):
        resolver = cec.resolve_settings
    elif isinstance(factory, type) and issubclass(factory, GPIController):
        resolver = gpi.resolve_settings
    elif isinstance(factory, type) and issubclass(factory, GPIContinuousController):
        resolver = resolve_continuous
    if resolver is None:
        value = getattr(controllers.make(name, **merged), "settings", None)
        is_record = dataclasses.is_dataclass(value) and not isinstance(value, type)
        return dataclasses.asdict(value) if is_record else {}  # type: ignore[arg-type]
    preset, overrides = _preset_and_overrides(factory, merged)
    return dataclasses.asdict(resolver(preset, **overrides))


def digest(name: str, settings: Mapping[str, Any] | None = None) -> str:
    """The ``settings_digest`` a run of controller ``name`` with ``settings`` records."""
    return settings_digest(resolved_settings(name, settings))


def entry_digest(entry: Entry) -> str:
    return digest(entry.controller, entry.settings)
