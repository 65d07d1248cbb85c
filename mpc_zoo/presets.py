"""Named settings presets: one lookup shared by every settings dataclass that has them."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import fields, replace
from typing import Any, TypeVar

SettingsT = TypeVar("SettingsT")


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
