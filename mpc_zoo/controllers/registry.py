"""The controller registry: build any controller by name, list what is installed.

Each entry names a factory as ``"module:callable"`` so that importing the registry
imports no solver; a controller whose solver is missing is simply not ``available()``,
and asking for it raises :class:`ControllerNotAvailable` with an install hint.
"""

from __future__ import annotations

import importlib
import importlib.util
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cache
from typing import Any

from mpc_zoo.controllers.base import Controller, ControllerError
from mpc_zoo.model import Problem


class UnknownControllerError(ControllerError, KeyError):
    """No controller is registered under the name asked for."""

    def __str__(self) -> str:  # KeyError would quote the whole message
        return str(self.args[0])


class ControllerNotAvailable(ControllerError, ImportError):
    """The controller is registered but a package it needs is not installed."""


@dataclass(frozen=True)
class ControllerSpec:
    """One registered controller."""

    name: str
    factory: str
    """``"module:callable"``; called as ``factory(problem=..., **settings)``."""
    description: str
    family: str
    requires: tuple[str, ...] = ()
    """Importable module names the controller needs (checked by :func:`available`)."""
    settings: dict[str, Any] = field(default_factory=dict)
    """Settings this name fixes; keyword arguments to :func:`make` override them."""
    install_hint: str = ""
    benchmark_only: bool = False
    """Registered for benchmarks (for example rebuild-each-step); left out of
    :func:`available` unless asked for."""

    def load(self) -> Callable[..., Controller]:
        module_name, _, attr = self.factory.partition(":")
        module = importlib.import_module(module_name)
        return getattr(module, attr)


_REGISTRY: dict[str, ControllerSpec] = {}


def register(spec: ControllerSpec, *, overwrite: bool = False) -> ControllerSpec:
    """Add a controller to the registry (users may register their own)."""
    if spec.name in _REGISTRY and not overwrite:
        raise ValueError(f"a controller named {spec.name!r} is already registered")
    _REGISTRY[spec.name] = spec
    _is_available.cache_clear()
    return spec


def unregister(name: str, *, missing_ok: bool = False) -> None:
    """Remove a registered controller (a user's, or one a test registered); an unknown
    name raises :class:`UnknownControllerError` unless ``missing_ok``."""
    if name not in _REGISTRY:
        if missing_ok:
            return
        spec(name)  # raises, listing the registered names
    del _REGISTRY[name]
    _is_available.cache_clear()


def registered(include_benchmark: bool = True) -> list[str]:
    """Every registered name, installed or not, in registration order."""
    return [n for n, s in _REGISTRY.items() if include_benchmark or not s.benchmark_only]


def spec(name: str) -> ControllerSpec:
    try:
        return _REGISTRY[name]
    except KeyError:
        raise UnknownControllerError(
            f"unknown controller {name!r}; registered: {', '.join(registered())}; "
            f"installed: {', '.join(available(include_benchmark=True))}"
        ) from None


@cache
def _is_available(name: str) -> bool:
    entry = _REGISTRY[name]
    for module in entry.requires:
        try:
            if importlib.util.find_spec(module) is None:
                return False
        except (ImportError, ValueError):
            return False
    try:
        entry.load()
    except Exception:  # any import-time failure means "not usable here"
        return False
    return True


def available(include_benchmark: bool = False) -> list[str]:
    """Names of the controllers whose packages are installed and importable."""
    return [n for n in registered(include_benchmark) if _is_available(n)]


def make(name: str, problem: Problem | None = None, **settings: Any) -> Controller:
    """Build the controller registered as ``name`` for ``problem`` (default: the course)."""
    entry = spec(name)
    if not _is_available(name):
        missing = [m for m in entry.requires if importlib.util.find_spec(m) is None]
        if not missing:
            try:
                entry.load()
            except Exception as exc:
                raise ControllerNotAvailable(
                    f"controller {name!r} failed to import: {type(exc).__name__}: {exc}"
                ) from exc
        hint = entry.install_hint or (f"pip install {' '.join(missing)}" if missing else "")
        raise ControllerNotAvailable(
            f"controller {name!r} is not available here"
            + (f": missing {', '.join(missing)}" if missing else "")
            + (f"; install with `{hint}`" if hint else "")
        )
    merged = {**entry.settings, **settings}
    controller = entry.load()(problem=problem, **merged)
    controller.registry_name = name
    return controller
