"""Checks made before the first run, so that a bad input stops a study at once.

* :func:`check_settings`: every controller a study changes is built once, here, with
  exactly the settings its runs will get, so that an unknown key or a bad value is the
  controller's own message before anything runs (rather than a failed row per run).
  Building is cheap for every registered controller within its settings' bounds (at
  most about 0.1 s: solvers are set up, nothing is solved; GPI builds its MDP on
  ``reset``), and a compiled NLP it needs lands in the cache for the runs.
* :func:`check_scheduler`: an existing dask scheduler answers within a few seconds.

Every check answers Ctrl-C at once and shows progress. A check still going after
:data:`PROGRESS_AFTER_S` prints a line naming what it checks (to stderr), and so does
every later one of the same study. On Linux each build runs in a forked child process
that the parent waits for: a build inside one long C call (a solver's set-up of a huge
problem) cannot hold Ctrl-C back, since the parent kills the child and raises
``KeyboardInterrupt`` as soon as it arrives, and a build that crashes its process is a
one-line :class:`SettingsError`, not a dead study. What the build prints or warns is
replayed in the parent, as if it had run there.

A hook a controller class could offer to make the settings check cheaper still: a
``validate_settings(problem=..., **settings)`` classmethod raising the same errors as
its constructor, without setting anything up. None has one today; building is the
check.
"""

from __future__ import annotations

import asyncio
import contextlib
import faulthandler
import inspect
import io
import os
import pickle
import signal
import socket
import sys
import threading
import warnings
from collections.abc import Iterator, Sequence
from typing import Any, TextIO
from urllib.parse import urlsplit

import mpc_zoo.controllers as controllers
from studies.runner.tasks import RunTask

SCHEDULER_PROBE_TIMEOUT_S = 5.0

PROGRESS_AFTER_S = 1.0
"""How long a check runs quietly before it says what it is doing."""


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


class Progress:
    """The progress lines of one series of checks (to ``stream``, stderr by default).

    Quiet while checks are quick; a check still going after ``after_s`` prints its line,
    and from then on every check of the series prints its own as it starts."""

    def __init__(self, after_s: float = PROGRESS_AFTER_S, stream: TextIO | None = None) -> None:
        self.after_s = after_s
        self.stream = stream
        self.loud = False

    def _say(self, line: str) -> None:
        print(line, file=self.stream or sys.stderr, flush=True)

    @contextlib.contextmanager
    def step(self, line: str) -> Iterator[None]:
        """Say ``line`` now if the series has been slow, else once ``after_s`` passed."""
        if self.loud:
            self._say(line)
            yield
            return
        said = threading.Event()

        def say() -> None:
            said.set()
            self._say(line)

        # A timer thread, because the check itself may be one call that does not return
        # for a while (a wait on a child process or a socket, which release the GIL).
        timer = threading.Timer(self.after_s, say)
        timer.daemon = True
        timer.start()
        try:
            yield
        finally:
            timer.cancel()
            timer.join()
            self.loud = self.loud or said.is_set()


def _build(task: RunTask, settings: dict[str, Any]) -> str | None:
    """Build the controller; its rejection as one line, or ``None`` if it builds."""
    try:
        controllers.make(task.controller, problem=task.problem, **settings)
    except Exception as exc:
        return _rejection(task, settings, exc)
    return None


def _build_here(
    task: RunTask, settings: dict[str, Any], progress: Progress, line: str
) -> str | None:
    with progress.step(line):
        return _build(task, settings)


def _can_fork() -> bool:
    # Linux only (fork elsewhere is unsafe or missing), and from the main thread, the one
    # Ctrl-C reaches. Other threads (a progress bar's monitor) do not follow into the
    # child, which only builds, writes its result and exits; were one to hold a lock
    # the build needs, the child would wait for ever, and Ctrl-C still ends the wait.
    return (
        sys.platform.startswith("linux") and threading.current_thread() is threading.main_thread()
    )


def _build_in_child(
    task: RunTask, settings: dict[str, Any], progress: Progress, line: str
) -> str | None:
    """:func:`_build` in a forked child, waited for here, where Ctrl-C is answered at
    once (the child is killed). What the child printed and warned is replayed here.
    The progress timer starts after the fork: the child inherits no thread."""
    for stream in (sys.stdout, sys.stderr):
        stream.flush()  # else the child would write the parent's pending text again
    read_end, write_end = os.pipe()
    # Ctrl-C held back over the fork and until the parent waits in its try block, so
    # that no interrupt can leave the child running unwatched.
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        with warnings.catch_warnings():
            # Python's warning about forking a process with threads (see _can_fork)
            warnings.filterwarnings("ignore", "This process", DeprecationWarning)
            pid = os.fork()
    except OSError:  # no room for a child: build here instead
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
        os.close(read_end)
        os.close(write_end)
        return _build_here(task, settings, progress, line)
    if pid == 0:  # the child: never returns, never runs the parent's exit handlers
        try:
            os.close(read_end)
            signal.signal(signal.SIGINT, signal.SIG_DFL)  # Ctrl-C ends it at once
            signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
            faulthandler.disable()  # a crash is the parent's one line, not a dump
            out, err = io.StringIO(), io.StringIO()
            with (
                contextlib.redirect_stdout(out),
                contextlib.redirect_stderr(err),
                warnings.catch_warnings(record=True) as caught,
            ):
                warnings.simplefilter("always")
                rejection = _build(task, settings)
            shown = [(w.message, w.category, w.filename, w.lineno) for w in caught]
            try:
                data = pickle.dumps((rejection, out.getvalue(), err.getvalue(), shown))
            except Exception:  # a warning that does not pickle travels as its text
                shown = [(str(m), UserWarning, f, n) for m, _, f, n in shown]
                data = pickle.dumps((rejection, out.getvalue(), err.getvalue(), shown))
            with os.fdopen(write_end, "wb") as pipe:
                pipe.write(data)
        except BaseException:
            os._exit(1)  # no result: the parent reports the build as having ended it
        os._exit(0)
    os.close(write_end)
    try:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
        with progress.step(line), os.fdopen(read_end, "rb") as pipe:
            data = pipe.read()
        _, status = os.waitpid(pid, 0)
    except BaseException:  # KeyboardInterrupt: the child goes at once, and so do we
        with contextlib.suppress(OSError):
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
        raise
    if not data:
        why = (
            f"killed by {_signal_name(os.WTERMSIG(status))}"
            if os.WIFSIGNALED(status)
            else f"exit status {os.waitstatus_to_exitcode(status)}"
        )
        return (
            f"{task.controller} with {_describe(settings)}: building it ended its process ({why})"
        )
    rejection, out_text, err_text, shown = pickle.loads(data)
    sys.stdout.write(out_text)
    sys.stderr.write(err_text)
    for message, category, filename, lineno in shown:
        warnings.warn_explicit(message, category, filename, lineno, registry=_REPLAYED)
    return rejection


_REPLAYED: dict[Any, Any] = {}
"""The warnings registry of replayed warnings: a "default" filter shows each once, as it
would in the process that raised them."""


def _signal_name(number: int) -> str:
    try:
        return signal.Signals(number).name
    except ValueError:
        return f"signal {number}"


def check_settings(tasks: Sequence[RunTask], progress: Progress | None = None) -> None:
    """Build each distinct (controller, settings, problem) of ``tasks`` whose settings
    are not empty; raise :class:`SettingsError` with the first rejection, one line."""
    progress = progress or Progress()
    seen: set[tuple[str, str, int]] = set()
    todo: list[RunTask] = []
    for task in tasks:
        if not task.settings:
            continue  # the registry's own entry: built by every test of the catalog
        marker = (task.controller, repr(task.settings), id(task.problem))
        if marker not in seen:
            seen.add(marker)
            todo.append(task)
    for number, task in enumerate(todo, start=1):
        settings = dict(task.settings)
        if controllers.spec(task.controller) != task.spec:
            controllers.register(task.spec, overwrite=True)
        line = f"checking {task.controller} with {_describe(settings)} ({number} of {len(todo)})"
        build = _build_in_child if _can_fork() else _build_here
        rejection = build(task, settings, progress, line)
        if rejection is not None:
            raise SettingsError(rejection)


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
    with Progress().step(f"checking the dask scheduler at {address}"):
        _probe_scheduler(address, host, port, timeout_s)


def _probe_scheduler(address: str, host: str, port: int, timeout_s: float) -> None:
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
