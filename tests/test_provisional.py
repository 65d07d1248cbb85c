"""The provisional rows: complete specs, registered on request only, kept out of the
catalog until they are recorded on every machine kind (pinned meanwhile by their
single-kind golden records)."""

from __future__ import annotations

import subprocess
import sys

import pytest

import mpc_zoo.controllers as controllers
from mpc_zoo.controllers import catalog
from mpc_zoo.controllers.provisional import PROVISIONAL, register_provisional
from tests.golden.closed_loop import PENDING_RECORD
from tests.golden.open_loop import pinned_controllers


@pytest.mark.parametrize("name", sorted(PROVISIONAL))
def test_each_provisional_spec_is_complete_and_not_in_the_catalog(name: str) -> None:
    spec = PROVISIONAL[name]
    assert spec.benchmark_only
    assert spec.look is not None and spec.install_hint and spec.requires
    assert spec.description
    assert name not in catalog.LOOKS  # its look travels with the spec; the catalog
    # does not hold it: a fresh interpreter registers it only with the plugin (below)


def test_registered_for_the_tests_and_pinned_by_the_golden_records_unless_pending() -> None:
    registered = controllers.registered(include_benchmark=True)
    assert set(PROVISIONAL) <= set(registered)
    pinned = set(pinned_controllers())
    installed = set(PROVISIONAL) & set(controllers.available(include_benchmark=True))
    assert installed - set(PENDING_RECORD) <= pinned
    assert not set(PENDING_RECORD) & pinned
    assert not set(PROVISIONAL) & set(controllers.available())  # benchmark only


def test_an_unknown_name_is_refused_with_the_known_ones() -> None:
    with pytest.raises(ValueError, match=r"unknown provisional rows.*gpi-continuous"):
        register_provisional(["rti-nothing"])


def test_the_plugin_module_registers_every_row_in_a_fresh_interpreter() -> None:
    code = (
        "import mpc_zoo.controllers as c\n"
        "before = set(c.registered(include_benchmark=True))\n"
        "import mpc_zoo.controllers.provisional_rows as rows\n"
        "after = set(c.registered(include_benchmark=True))\n"
        "print(sorted(after - before) == sorted(rows.REGISTERED))\n"
        "print(','.join(sorted(rows.REGISTERED)))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout.split()
    assert out[0] == "True"
    assert out[1].split(",") == sorted(PROVISIONAL)
