"""The controller registry: build any controller by name, list what is installed.

Each entry names a factory as ``"module:callable"`` so that importing the registry
imports no solver; a controller whose solver is missing is simply not ``available()``,
and asking for it raises :class:`ControllerNotAvailable` with an install hint.

Controllers of one's own join in two ways, both calling :func:`register`:

* a plugin module, imported by :func:`load_plugin` (the studies' ``--plugin MODULE``);
* an installed package's entry point in the group ``mpc_zoo.controllers``
  (:data:`ENTRY_POINT_GROUP`), loaded the first time the registry is listed or asked
  for a controller. The entry point names a module that registers its controllers when
  imported, or a callable that registers them or returns their :class:`ControllerSpec`
  (or an iterable of them)::

      [project.entry-points."mpc_zoo.controllers"]
      my-controllers = "my_package.controllers"

  An entry point that fails to load is one warning line naming it (logger
  ``mpc_zoo.controllers``); the other controllers stay usable.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import importlib.util
import logging
import multiprocessing
import re
import traceback
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from typing import Any

from mpc_zoo.controllers.base import Controller, ControllerError
from mpc_zoo.controllers.family import Look, look_from_name
from mpc_zoo.model import Problem
from mpc_zoo.presets import warn_ignored_weights


class UnknownControllerError(ControllerError, KeyError):
    """No controller is registered under the name asked for."""

    def __str__(self) -> str:  # KeyError would quote the whole message
        return str(self.args[0])


class ControllerNotAvailable(ControllerError, ImportError):
    """The controller is registered but a package it needs is not installed."""


class PluginError(ControllerError, ImportError):
    """A plugin module that cannot be imported (missing, or raising while imported)."""

    def __init__(self, module: str, reason: str) -> None:
        super().__init__(f"plugin {module!r}: {reason}")
        self.module = module
        self.reason = reason
        """What is wrong, without the module's name (for messages that name it already)."""

    def __reduce__(self) -> tuple[Any, ...]:  # pickles with both arguments (workers)
        return (type(self), (self.module, self.reason))


ENTRY_POINT_GROUP = "mpc_zoo.controllers"
"""The entry-point group through which installed packages register controllers."""

_log = logging.getLogger("mpc_zoo.controllers")


@dataclass(frozen=True)
class ControllerSpec:
    """One registered controller."""

    name: str
    """The registry name :func:`make` and the studies' ``--controllers`` take."""
    factory: str
    """Where the controller is built, as ``"module:callable"``: the module is imported
    when the controller is first made (in each worker process that makes it, so it must
    be importable there) and the callable, usually the :class:`Controller` subclass, is
    called as ``callable(problem=..., **settings)``, ``settings`` being :attr:`settings`
    updated by the keyword arguments of :func:`make`. It returns a :class:`Controller`."""
    description: str
    """One line on what the controller is, for listings and the report."""
    family: str
    """The group it belongs to: a :class:`~mpc_zoo.controllers.family.Family` for the
    built-in ones (``Family.SQP``, ``Family.PEER``, ...), any string for a family of
    one's own. The listings, the figures' line styles and the studies that pick
    controllers by kind go by it."""
    requires: tuple[str, ...] = ()
    """Importable module names the controller needs (checked by :func:`available`)."""
    settings: dict[str, Any] = field(default_factory=dict)
    """Settings this name fixes; keyword arguments to :func:`make` override them."""
    install_hint: str = ""
    """How to install what :attr:`requires` names, shown where the controller is
    unavailable ("" for nothing to say)."""
    benchmark_only: bool = False
    """Registered for benchmarks (for example rebuild-each-step); left out of
    :func:`available` unless asked for."""
    needs_periodic_reference: bool = False
    """Solves a time-periodic problem (GPI's MDP): studies skip it, with the reason, on
    a scenario whose reference does not repeat."""
    look: Look | None = None
    """Its colour and marker in every figure; ``None``: a look derived from the name
    alone (:func:`~mpc_zoo.controllers.family.look_from_name`). Keyed by the name, so
    registering another controller changes no existing figure."""
    test_settings: dict[str, Any] = field(default_factory=dict)
    """Settings under which the test suite's contract tests build it quickly (a small
    grid, no cache writes); the studies never use them."""

    @property
    def drawn_as(self) -> Look:
        """Its look: :attr:`look`, else the one its name gives."""
        return self.look if self.look is not None else look_from_name(self.name)

    def load(self) -> Callable[..., Controller]:
        module_name, _, attr = self.factory.partition(":")
        module = importlib.import_module(module_name)
        return getattr(module, attr)


_REGISTRY: dict[str, ControllerSpec] = {}
_entry_points_loaded = False
_PLUGIN_FAILURES: dict[str, str] = {}
"""Entry points that failed to load: their label and why (one line each)."""


def register(spec: ControllerSpec, *, overwrite: bool = False) -> ControllerSpec:
    """Add a controller to the registry (users may register their own).

    Registering an entry equal to the one already under its name does nothing: a
    plugin module imported again in a worker, which received the entry with its task,
    registers the same entry a second time."""
    held = _REGISTRY.get(spec.name)
    if held is not None and not overwrite:
        if held == spec:
            return held
        raise ValueError(f"a controller named {spec.name!r} is already registered")
    _REGISTRY[spec.name] = spec
    _is_available.cache_clear()
    return spec


def _where(exc: BaseException) -> str:
    """`` (at file.py:12)``: the innermost frame of ``exc``, for a one-line message."""
    if isinstance(exc, SyntaxError):  # its message names the file and line already
        return ""
    # importlib's own frames ("<frozen ...>", importlib/) say nothing about the user's code
    frames = [
        f
        for f in traceback.extract_tb(exc.__traceback__)
        if not f.filename.startswith("<") and "importlib" not in Path(f.filename).parts
    ]
    return f" (at {Path(frames[-1].filename).name}:{frames[-1].lineno})" if frames else ""


def load_plugin(module: str) -> list[str]:
    """Import the plugin module ``module`` (dotted, as for ``import``), which registers
    controllers; the names it registered (none when it was imported before).

    Raises :class:`PluginError` in one line naming the module: not found on the Python
    path, or what it raised while being imported."""
    # a file given where the module's name belongs
    hint = (
        f" (give the module's name, {Path(module).stem!r}, with its folder on PYTHONPATH)"
        if module.endswith(".py")
        else ""
    )
    if not re.fullmatch(r"[A-Za-z_]\w*(\.[A-Za-z_]\w*)*", module):
        raise PluginError(module, f"not a module name{hint}")
    before = set(_REGISTRY)
    try:
        importlib.import_module(module)
    except Exception as exc:  # whatever a user's module raises, one line naming it
        parts = module.split(".")
        missing = getattr(exc, "name", None) if isinstance(exc, ModuleNotFoundError) else None
        # Only the plugin itself (or a package above it) missing is "not found"; a
        # module the plugin imports that is missing is the plugin's own failure.
        if missing in {".".join(parts[: i + 1]) for i in range(len(parts))}:
            reason = f"no module named {missing!r} on the Python path" + (
                hint or " (add its folder to PYTHONPATH)"
            )
            raise PluginError(module, reason) from None
        reason = f"failed to import: {type(exc).__name__}: {exc}{_where(exc)}"
        raise PluginError(module, reason) from exc
    return [name for name in _REGISTRY if name not in before]


def _register_returned(value: Any) -> None:
    """Register what an entry point's callable returned: an entry, entries or nothing."""
    if value is None:
        return
    entries: Iterable[Any] = [value] if isinstance(value, ControllerSpec) else value
    for entry in entries:
        if not isinstance(entry, ControllerSpec):
            raise TypeError(f"returned {type(entry).__name__}, not a ControllerSpec")
        register(entry)


def load_entry_points() -> None:
    """Load the controllers of the :data:`ENTRY_POINT_GROUP` entry points, once per
    process; one that fails is one warning line naming it, and is left out."""
    global _entry_points_loaded
    if _entry_points_loaded:
        return
    # Set first: an entry point that lists the registry while loading must not recurse.
    _entry_points_loaded = True
    try:
        found = list(importlib.metadata.entry_points(group=ENTRY_POINT_GROUP))
    except Exception as exc:  # damaged package metadata must not cost the built-ins
        _log.warning("could not list the %s entry points: %s", ENTRY_POINT_GROUP, exc)
        return
    for point in found:
        dist = getattr(point, "dist", None)
        label = f"{point.name} = {point.value}" + (f" (package {dist.name})" if dist else "")
        try:
            loaded = point.load()
            if callable(loaded):
                _register_returned(loaded())
        except Exception as exc:  # a broken third-party package: say so, keep the rest
            reason = f"{type(exc).__name__}: {exc}{_where(exc)}"
            _PLUGIN_FAILURES[label] = reason
            # Said once, by the main process: each worker loads the entry points again,
            # and would repeat the line on the same terminal.
            in_worker = multiprocessing.parent_process() is not None
            _log.log(
                logging.DEBUG if in_worker else logging.WARNING,
                "controller plugin %s (entry point group %s) failed to load, its "
                "controllers are left out: %s",
                label,
                ENTRY_POINT_GROUP,
                reason,
            )


def plugin_failures() -> dict[str, str]:
    """The entry points that failed to load: their label and why."""
    load_entry_points()
    return dict(_PLUGIN_FAILURES)


def _failures_note() -> str:
    if not _PLUGIN_FAILURES:
        return ""
    return "; plugin(s) that failed to load: " + "; ".join(
        f"{label}: {reason}" for label, reason in _PLUGIN_FAILURES.items()
    )


def unregister(name: str, *, missing_ok: bool = False) -> None:
    """Remove a registered controller (a user's, or one a test registered); an unknown
    name raises :class:`UnknownControllerError` unless ``missing_ok``."""
    load_entry_points()  # else a later first listing would bring the name back
    if name not in _REGISTRY:
        if missing_ok:
            return
        spec(name)  # raises, listing the registered names
    del _REGISTRY[name]
    _is_available.cache_clear()


def registered(include_benchmark: bool = True) -> list[str]:
    """Every registered name, installed or not, in registration order."""
    load_entry_points()
    return [n for n, s in _REGISTRY.items() if include_benchmark or not s.benchmark_only]


def spec(name: str) -> ControllerSpec:
    load_entry_points()
    try:
        return _REGISTRY[name]
    except KeyError:
        raise UnknownControllerError(
            f"unknown controller {name!r}; registered: {', '.join(registered())}; "
            f"installed: {', '.join(available(include_benchmark=True))}" + _failures_note()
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
    factory = entry.load()
    controller = factory(problem=problem, **merged)
    controller.registry_name = name
    # A problem weight that the preset replaces would otherwise be ignored without a word.
    warn_ignored_weights(name, problem, getattr(controller, "settings", None), merged, factory)
    return controller
