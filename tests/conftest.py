"""Shared fixtures: the course problem and the list of controllers to test."""

from __future__ import annotations

import os

import pytest

import mpc_zoo.controllers as controllers
from mpc_zoo.controllers.provisional import register_provisional
from mpc_zoo.model import Problem

MAX_WORKERS = 4
"""The most test workers ``-n auto`` starts (pyproject.toml's addopts): the golden replays
run two processes each, and every worker holds its own CasADi and compiled solvers."""


@pytest.hookimpl(optionalhook=True)  # an xdist hook: no error where xdist is not loaded
def pytest_xdist_auto_num_workers(config: pytest.Config) -> int:
    """One worker per core this process may run on, at most :data:`MAX_WORKERS`."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return max(1, min(cores or 1, MAX_WORKERS))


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
