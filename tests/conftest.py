"""Shared fixtures: the course problem and the list of controllers to test."""

from __future__ import annotations

import pytest

import mpc_zoo.controllers as controllers
from mpc_zoo.model import Problem

# Settings that keep a controller quick in the contract tests (for example a tiny GPI
# grid); every other controller is tested with its registered defaults.
FAST_SETTINGS: dict[str, dict[str, object]] = {}
# GPI: the tiny grid, not written to the user's cache.
FAST_SETTINGS.update(
    {
        name: {"preset": "tiny", "cache": False, "progress": False}
        for name in ("gpi", "gpi-lookahead", "gpi-fine")
    }
)

ALL_CONTROLLERS = controllers.available(include_benchmark=True)


@pytest.fixture
def problem() -> Problem:
    return Problem()


def make_fast(name: str, problem: Problem | None = None) -> controllers.Controller:
    return controllers.make(name, problem=problem, **FAST_SETTINGS.get(name, {}))
