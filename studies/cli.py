"""What every study command line shares: the argument readers and the usage error.

A user's mistake is a :class:`UsageError`: the CLIs print it as one line and exit 2,
before any run starts.
"""

from __future__ import annotations

import argparse
import ast
import os
from collections.abc import Sequence
from typing import Any

import mpc_zoo.controllers as controllers
from studies.runner import DASK_INSTALL_HINT, EXECUTORS, dask_available

DEFAULT_RUN_TIMEOUT_S = 1800.0


class UsageError(ValueError):
    """Bad command-line input: reported with exit code 2."""


def parse_seeds(text: str) -> list[int]:
    """``"0-19"``, ``"3,5,8"`` or ``"10"`` to a list of seeds."""
    seeds: list[int] = []
    for part in text.split(","):
        if "-" in part.strip()[1:]:
            lo, hi = part.split("-", 1)
            seeds.extend(range(int(lo), int(hi) + 1))
        else:
            seeds.append(int(part))
    return seeds


def seeds_from_arg(text: str) -> list[int]:
    """``--seeds`` (``0-9``, ``3,5,8``) as a list, or a :class:`UsageError`."""
    try:
        return parse_seeds(text)
    except ValueError as exc:
        raise UsageError(f"--seeds: cannot read {text!r} ({exc})") from exc


def parse_value(text: str) -> Any:
    """A command-line setting's value: a Python literal (``10``, ``0.5``, ``[1, 2]``,
    ``True``) where it reads as one, else the text itself (``osqp``)."""
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def parse_settings(pairs: Sequence[str]) -> dict[str, Any]:
    """``["horizon=10", "preset=seed"]`` to ``{"horizon": 10, "preset": "seed"}``."""
    settings: dict[str, Any] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep:
            raise ValueError(f"--set takes key=value, got {pair!r}")
        settings[key] = parse_value(value)
    return settings


def parse_controller_settings(
    pairs: Sequence[str], allowed: Sequence[str] | None = None, scope: str = "study"
) -> dict[str, dict[str, Any]]:
    """``["rti-osqp:horizon=10", ...]`` to ``{"rti-osqp": {"horizon": 10}}``; with
    ``allowed``, a setting for a controller outside it is a :class:`UsageError`."""
    settings: dict[str, dict[str, Any]] = {}
    for pair in pairs:
        target, colon, assignment = pair.partition(":")
        key, equals, value = assignment.partition("=")
        if not colon or not equals or not target or not key:
            raise UsageError(f"--set takes CONTROLLER:KEY=VALUE, got {pair!r}")
        settings.setdefault(target, {})[key] = parse_value(value)
    stray = [n for n in settings if allowed is not None and n not in allowed]
    if stray:
        raise UsageError(f"--set names controller(s) not in this {scope}: {', '.join(stray)}")
    return settings


def split_names(values: Sequence[str] | None) -> list[str] | None:
    """``--controllers a b,c`` to ``["a", "b", "c"]``; ``None`` when none was given."""
    if values is None:
        return None
    names = [n.strip() for value in values for n in value.split(",") if n.strip()]
    return names or None


def check_controllers(names: Sequence[str]) -> None:
    """A :class:`UsageError` unless every name is registered and installed here."""
    known = controllers.registered()
    installed = controllers.available(include_benchmark=True)
    unknown = [n for n in names if n not in known]
    if unknown:
        raise UsageError(
            f"unknown controller(s): {', '.join(unknown)}; available: {', '.join(installed)}"
        )
    missing = [n for n in names if n not in installed]
    if missing:
        hints = [
            f"{n} ({controllers.spec(n).install_hint or 'a required package is missing'})"
            for n in missing
        ]
        raise UsageError(f"controller(s) not installed here: {'; '.join(hints)}")


def resolve_executor(executor: str, jobs: int) -> str:
    """The executor ``--executor`` and ``--jobs`` ask for ("auto": process pool when there
    is more than one job), checked: a bad combination is a :class:`UsageError`."""
    if jobs < 1:
        raise UsageError(f"--jobs must be >= 1, got {jobs}")
    if executor == "auto":
        executor = "process" if jobs > 1 else "serial"
    if executor == "dask" and not dask_available():
        raise UsageError(f"--executor dask needs dask.distributed: `{DASK_INSTALL_HINT}`")
    return executor


def add_execution_arguments(parser: argparse.ArgumentParser) -> None:
    """The options every study CLI shares: how many runs at once, and where."""
    parser.add_argument(
        "--jobs", type=int, default=os.cpu_count() or 1, help="parallel runs (default: cores)"
    )
    parser.add_argument(
        "--executor",
        default="auto",
        choices=("auto", *EXECUTORS),
        help="auto: process when --jobs > 1, else serial; dask needs " + DASK_INSTALL_HINT,
    )
    parser.add_argument(
        "--dask-scheduler",
        default=None,
        metavar="ADDRESS",
        help="existing dask scheduler, e.g. tcp://host:8786 (default: a LocalCluster)",
    )
    parser.add_argument(
        "--run-timeout",
        type=float,
        default=DEFAULT_RUN_TIMEOUT_S,
        help="seconds after which a dask run is recorded failed (default %(default)g)",
    )
