"""Preset names: every alias resolves to its canonical preset, an unknown name is refused
with the known ones, and the core layer (the CEC problem, the model, the presets, the
risk) loads without any controller."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

import mpc_zoo.controllers as controllers
from mpc_zoo import cec
from mpc_zoo.presets import (
    PRESET_ALIASES,
    accepted_names,
    canonical_preset,
    describe_presets,
)

OLD_NAMES = {
    "tuned-sigma": "sigma-margin",
    "tuned-risk": "risk-margin",
    "tuned-safe": "risk-hard",
    "tuned-gradient": "risk-hard-gradient",
}
"""The names committed results and records use, and the presets they stand for."""


def test_the_canonical_presets_and_their_aliases() -> None:
    assert tuple(cec.PRESETS) == (
        "seed",
        "sigma-margin",
        "risk-margin",
        "risk-hard",
        "risk-hard-gradient",
        "tuned",
    )
    assert OLD_NAMES == PRESET_ALIASES
    assert cec.DEFAULT_PRESET == "tuned"
    # an alias never shadows a canonical name, and never points to another alias
    assert not set(PRESET_ALIASES) & set(cec.PRESETS)
    assert set(PRESET_ALIASES.values()) <= set(cec.PRESETS)


@pytest.mark.parametrize(("alias", "name"), sorted(OLD_NAMES.items()))
def test_every_alias_resolves_to_exactly_the_canonical_preset(alias: str, name: str) -> None:
    assert canonical_preset(alias) == name
    assert cec.resolve_settings(alias) == cec.PRESETS[name]
    assert cec.resolve_settings(alias).to_dict() == cec.PRESETS[name].to_dict()
    assert cec.resolve_settings(alias, horizon=9) == cec.PRESETS[name].replace(horizon=9)
    assert alias in cec.PRESET_NAMES and name in cec.PRESET_NAMES


def test_the_presets_build_on_one_another() -> None:
    presets = cec.PRESETS
    assert presets["sigma-margin"].margin_rule == "sigma_multiple"
    assert presets["risk-margin"].margin_rule == "risk" and presets["risk-margin"].heading_room
    assert presets["risk-hard"] == presets["risk-margin"].replace(hard_obstacles=True)
    assert presets["risk-hard-gradient"] == presets["risk-hard"].replace(heading_room_gradient=True)
    assert presets["tuned"] == presets["risk-hard-gradient"].replace(first_stage_entry=True)


def test_the_accepted_names_are_the_canonical_ones_then_their_aliases() -> None:
    assert (*cec.PRESETS, *PRESET_ALIASES) == cec.PRESET_NAMES
    assert accepted_names(["seed", "tuned"]) == ("seed", "tuned")  # GPI's: no alias applies
    assert accepted_names(["sigma-margin"]) == ("sigma-margin", "tuned-sigma")


def test_a_listing_shows_canonical_names_with_their_aliases_noted() -> None:
    assert describe_presets(cec.PRESET_NAMES) == (
        "seed, sigma-margin (alias tuned-sigma), risk-margin (alias tuned-risk), "
        "risk-hard (alias tuned-safe), risk-hard-gradient (alias tuned-gradient), tuned"
    )
    # sorted names, as a CLI collects them from several families
    assert describe_presets(sorted({"tiny", "tuned-safe", "risk-hard"})) == (
        "risk-hard (alias tuned-safe), tiny"
    )
    assert describe_presets(["tuned-safe"]) == "tuned-safe"  # its preset absent: as given


def test_an_unknown_preset_is_refused_with_the_known_names() -> None:
    with pytest.raises(ValueError) as info:
        cec.resolve_settings("tuned-sigmaa")
    message = str(info.value)
    assert message.startswith("unknown preset 'tuned-sigmaa'; CEC presets: seed, ")
    for name in cec.PRESETS:
        assert name in message
    assert "sigma-margin (alias tuned-sigma)" in message
    with pytest.raises(ValueError, match=r"^unknown preset 3; CEC presets: seed"):
        cec.resolve_settings(3)  # type: ignore[arg-type]


def test_a_study_gives_an_alias_to_the_cec_controllers_and_lists_the_names() -> None:
    """A study's ``--preset`` reaches a CEC controller by either name (its
    ``preset_names``); a name no controller knows lists the canonical ones, aliases noted."""
    from mpc_zoo.controllers.planning import PlanningController
    from studies.cli import UsageError, preset_receivers

    assert PlanningController.preset_names == cec.PRESET_NAMES
    assert preset_receivers(["rti-osqp", "gpi"], "tuned-sigma") == ["rti-osqp"]
    with pytest.raises(UsageError) as info:
        preset_receivers(["rti-osqp"], "nosuch")
    assert str(info.value).endswith(describe_presets(sorted(cec.PRESET_NAMES)))
    assert "sigma-margin (alias tuned-sigma)" in str(info.value)


@pytest.mark.skipif("rti-osqp" not in controllers.available(), reason="osqp is not installed")
def test_a_controller_built_with_an_alias_holds_the_canonical_settings() -> None:
    ctrl = controllers.make("rti-osqp", preset="tuned-sigma")
    assert ctrl.settings == cec.PRESETS["sigma-margin"]  # type: ignore[attr-defined]


CORE_MODULES = ("mpc_zoo.cec", "mpc_zoo.model", "mpc_zoo.presets", "mpc_zoo.risk")


@pytest.mark.parametrize("module", CORE_MODULES)
def test_the_core_layer_imports_no_controller_and_no_study(module: str) -> None:
    code = (
        f"import json, sys, {module}; "
        "print(json.dumps(sorted(m for m in sys.modules "
        "if m.startswith(('mpc_zoo.controllers', 'studies')))))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120
    ).stdout
    assert json.loads(out) == []
