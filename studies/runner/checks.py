"""Checks made before the first run, so that a bad input stops a study at once.

* :func:`check_settings`: every controller a study changes is built once, here, with
  exactly the settings its runs will get, so that an unknown key or a bad value is the
  controller's own message before anything runs (rather than a failed row per run).
  Building is cheap for every registered controller (at most about 0.1 s: solvers are
  set up, nothing is solved; GPI builds its MDP on ``reset``).
* :func:`check_scheduler`: an existing dask scheduler answers within a few seconds.

A hook a controller class could offer to make the settings check cheaper still: a
``validate_settings(problem=..., **settings)`` classmethod raising the same errors as
its constructor, without setting anything up. None has one today; building is the
check.
"""

from __future__ import annotations

import asyncio
import inspect
import socket
from collections.abc import Sequence
from typing import Any
from urllib.parse import urlsplit

import mpc_zoo.controllers as controllers
from studies.runner.tasks import RunTask

SCHEDULER_PROBE_TIMEOUT_S = 5.0


class SettingsError(ValueError):
    """A controller rejects the settings a study gives it."""


class SchedulerUnreachable(ConnectionError):
    """No dask scheduler answers at the address given."""


def _own_parameters(factory: Any) -> tuple[list[str], bool]:
    """The factory's named keyword parameters, and whether it takes ``**kwargs`` too."""
    try:
        params = inspect.signature(factory).parameters.values()
    except (TypeError, ValueError):
        return [], True
    named = [p.name for p in params if p.kind not in (p.VAR_KEYWORD, p.VAR_POSITIONAL)]
    return [n for n in named if n not in ("self", "problem")], any(
        p.kind is p.VAR_KEYWORD for p in params
    )


def _describe(settings: dict[str, Any]) -> str:
    return ", ".join(f"{k}={v!r}" for k, v in settings.items())


def check_settings(tasks: Sequence[RunTask]) -> None:
    """Build each distinct (controller, settings, problem) of ``tasks`` whose settings
    are not empty; raise :class:`SettingsError` with the first rejection, one line."""
    seen: set[tuple[str, str, int]] = set()
    for task in tasks:
        settings = dict(task.settings)
        if not settings:
            continue  # the registry's own entry: built by every test of the catalog
        marker = (task.controller, repr(task.settings), id(task.problem))
        if marker in seen:
            continue
        seen.add(marker)
        if controllers.spec(task.controller) != task.spec:
            controllers.register(task.spec, overwrite=True)
        try:
            controllers.make(task.controller, problem=task.problem, **settings)
        except Exception as exc:
            raise SettingsError(_rejection(task, settings, exc)) from None


def _rejection(task: RunTask, settings: dict[str, Any], exc: Exception) -> str:
    factory = task.spec.load()
    own, takes_more = _own_parameters(factory)
    prefix = f"{task.controller} rejects {_describe(settings)}"
    if isinstance(exc, TypeError) and "unexpected keyword" in str(exc):
        unknown = [k for k in settings if k not in own]
        return (
            f"{prefix}: no setting named {', '.join(map(repr, unknown))}; "
            f"its settings: {', '.join(sorted(own))}"
        )
    message = " ".join(str(exc).split()) or type(exc).__name__
    if takes_more and "unknown" in message.lower() and any(k not in own for k in settings):
        message += f"; besides those, {task.controller} takes: {', '.join(sorted(own))}"
    return f"{prefix}: {message}"


def scheduler_endpoint(address: str) -> tuple[str, int]:
    """``tcp://host:port`` (or ``host:port``) as ``(host, port)``; ValueError if neither."""
    parts = urlsplit(address if "://" in address else f"tcp://{address}")
    try:
        port = parts.port
    except ValueError:
        port = None
    if not parts.hostname or port is None:
        raise ValueError(f"--dask-scheduler takes tcp://HOST:PORT, got {address!r}")
    return parts.hostname, port


def check_scheduler(address: str, timeout_s: float = SCHEDULER_PROBE_TIMEOUT_S) -> None:
    """Raise :class:`SchedulerUnreachable` unless a dask scheduler answers at ``address``
    within about ``timeout_s``: first a plain TCP connection (a refused port fails at
    once), then dask's own handshake (something else listening there fails too)."""
    host, port = scheduler_endpoint(address)
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            pass
    except OSError as exc:
        why = "timed out" if isinstance(exc, TimeoutError) else (exc.strerror or str(exc))
        raise SchedulerUnreachable(f"--dask-scheduler {address}: nothing answers ({why})") from None
    try:
        from distributed.comm import core as dask_comm
    except ImportError:
        return  # the executor itself reports the missing package

    async def handshake() -> None:
        connect: Any = dask_comm.connect  # untyped in distributed
        comm = await connect(f"tcp://{host}:{port}", timeout=timeout_s)
        await comm.close()

    try:
        asyncio.run(handshake())
    except Exception as exc:  # a timeout, or a reply that is not dask's (any error type)
        raise SchedulerUnreachable(
            f"--dask-scheduler {address}: no dask scheduler answers there "
            f"({type(exc).__name__}; waited at most {timeout_s:g} s)"
        ) from None
