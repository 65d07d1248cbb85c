"""Shared fixtures: the course problem and the list of controllers to test."""

from __future__ import annotations

import pytest

import mpc_zoo.controllers as controllers
from mpc_zoo.controllers.provisional import register_provisional
from mpc_zoo.model import Problem

# The provisional rows keep the contract too: registered for every test, and pinned by
# their single-kind golden records (tests/golden/closed_loop.py).
register_provisional()
ALL_CONTROLLERS = controllers.available(include_benchmark=True)


@pytest.fixture
def problem() -> Problem:
    return Problem()


def make_fast(name: str, problem: Problem | None = None) -> controllers.Controller:
    """The controller under the settings its registry entry gives the tests (a tiny GPI
    grid, ...); its registered defaults otherwise."""
    return controllers.make(name, problem=problem, **fast_settings(name))


def fast_settings(name: str) -> dict[str, object]:
    return dict(controllers.spec(name).test_settings)
