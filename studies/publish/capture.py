"""Taking a script's numbers as it computes them, and its printed log as it prints it.

The benchmark scripts and ``peers.versus`` print their tables; publishing keeps that log
as it is and writes the same numbers as CSV. Rather than parse the printout, it records
what the scripts' own functions return while ``main`` runs (:func:`recording`), so the
CSV holds the values the log was printed from.
"""

from __future__ import annotations

import contextlib
import io
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from types import ModuleType
from typing import Any, TextIO


@dataclass
class Call:
    """One call of a recorded function: its arguments and what it returned."""

    args: tuple[Any, ...]
    kwargs: dict[str, Any]
    result: Any


@dataclass
class Recorder:
    """The calls of the functions :func:`recording` wraps, by function name."""

    calls: dict[str, list[Call]] = field(default_factory=dict)

    def results(self, name: str) -> list[Any]:
        return [c.result for c in self.calls.get(name, [])]


@contextlib.contextmanager
def recording(module: ModuleType, *names: str) -> Iterator[Recorder]:
    """Within the block, every call of ``module.NAME`` (looked up through the module,
    as the module's own code does) is recorded; the functions are restored afterwards.
    A name the module lacks is an AttributeError: the script changed, and what it
    computes must be looked at again."""
    recorder = Recorder()
    originals = {name: getattr(module, name) for name in names}

    def wrapped(name: str, function: Callable[..., Any]) -> Callable[..., Any]:
        def call(*args: Any, **kwargs: Any) -> Any:
            result = function(*args, **kwargs)
            recorder.calls.setdefault(name, []).append(Call(args, kwargs, result))
            return result

        return call

    try:
        for name, function in originals.items():
            setattr(module, name, wrapped(name, function))
        yield recorder
    finally:
        for name, function in originals.items():
            setattr(module, name, function)


class _Tee(io.TextIOBase):
    """Writes to the terminal and keeps a copy."""

    def __init__(self, terminal: TextIO) -> None:
        self.terminal = terminal
        self.copy = io.StringIO()

    def write(self, text: str) -> int:
        self.terminal.write(text)
        return self.copy.write(text)

    def flush(self) -> None:
        self.terminal.flush()


@contextlib.contextmanager
def printed() -> Iterator[io.StringIO]:
    """Within the block, what is printed to stdout still shows and is also kept in the
    returned buffer (read it after the block)."""
    tee = _Tee(sys.stdout)
    with contextlib.redirect_stdout(tee):
        yield tee.copy
