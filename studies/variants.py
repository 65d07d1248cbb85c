"""Variants: a registered controller run under extra settings as ``NAME@LABEL``.

A safety study's ``--variant LABEL:KEY=VALUE,...`` runs every controller a second time
as ``CONTROLLER@LABEL``; the shootout runs a peer's project counterpart on the peer's
preset as ``NAME@PRESET``. A variant is the controller's own registry entry under the
new name; its settings travel in the study's config, so the manifest and the run table
hold them.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import mpc_zoo.controllers as controllers
from studies.cli import UsageError, parse_value

VARIANT_SEPARATOR = "@"


@dataclasses.dataclass(frozen=True)
class Variant:
    """Extra settings every controller of the study also runs with, as ``NAME@label``."""

    label: str
    settings: Mapping[str, Any]

    def name_for(self, controller: str) -> str:
        return f"{controller}{VARIANT_SEPARATOR}{self.label}"


def parse_variant(text: str) -> Variant:
    """``"risk:margin_rule=risk,collision_risk=0.001"`` to a :class:`Variant`."""
    label, colon, assignments = text.partition(":")
    if not colon or not label or not assignments:
        raise UsageError(f"--variant takes LABEL:KEY=VALUE[,KEY=VALUE...], got {text!r}")
    if not label.replace("_", "").replace("-", "").isalnum():
        raise UsageError(f"--variant {text!r}: the label may hold letters, digits, '_', '-'")
    settings: dict[str, Any] = {}
    for assignment in assignments.split(","):
        key, equals, value = assignment.partition("=")
        if not equals or not key.strip():
            raise UsageError(f"--variant {text!r}: {assignment!r} is not KEY=VALUE")
        settings[key.strip()] = parse_value(value.strip())
    return Variant(label=label, settings=settings)


def register_variant(controller: str, variant: Variant) -> str:
    """Register ``controller@label``: the controller's own entry under a new name (its
    settings travel in the study config, so the manifest and the run table hold them)."""
    base = controllers.spec(controller)
    name = variant.name_for(controller)
    described = ", ".join(f"{k}={v!r}" for k, v in variant.settings.items())
    controllers.register(
        dataclasses.replace(
            base,
            name=name,
            description=f"{base.description} [variant {variant.label}: {described}]",
        ),
        overwrite=True,
    )
    return name


def variant_of(name: str) -> str:
    """The variant label of a name (``nlp-fatrop@risk`` -> ``risk``; "" for a base)."""
    return name.partition(VARIANT_SEPARATOR)[2]


def base_of(name: str) -> str:
    """The controller a (possibly variant) name runs: ``nlp-fatrop@risk`` -> ``nlp-fatrop``."""
    return name.split(VARIANT_SEPARATOR, 1)[0]
