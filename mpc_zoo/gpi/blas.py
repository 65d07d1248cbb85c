"""The number of threads of numpy's BLAS, set for the span of a solve.

OpenBLAS runs a large enough product on several threads that wait for each other by
spinning; beside other work on a shared machine those waits, not the arithmetic, take
most of the time (a 663x51 by 51x51 product: 30x slower on two busy cores). The
heading-first solve (:mod:`mpc_zoo.gpi.solver`) runs its products one thread each and
shares the headings among threads of its own instead, so it holds numpy's BLAS at one
thread while it runs (:func:`blas_threads`).

Only the OpenBLAS that numpy's wheels ship is found (by its library in the process's
memory map, Linux); elsewhere :func:`blas_threads` changes nothing.
"""

from __future__ import annotations

import ctypes
import functools
import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import numpy as np

_SETTERS = (
    "scipy_openblas_set_num_threads64_",
    "scipy_openblas_set_num_threads",
    "openblas_set_num_threads64_",
    "openblas_set_num_threads",
)
_GETTERS = (
    "scipy_openblas_get_num_threads64_",
    "scipy_openblas_get_num_threads",
    "openblas_get_num_threads64_",
    "openblas_get_num_threads",
)


@functools.cache
def _numpy_openblas() -> tuple[Callable[[int], None], Callable[[], int]] | None:
    """The set and get functions of numpy's OpenBLAS, or None where it is not found."""
    try:
        with open("/proc/self/maps", encoding="utf-8") as handle:
            paths = {line.split()[-1] for line in handle if "openblas" in line.lower()}
    except OSError:
        return None
    # numpy's own copy: inside the numpy package or its wheel's numpy.libs folder.
    root = os.path.dirname(os.path.dirname(os.path.abspath(np.__file__)))
    own = [
        p for p in sorted(paths) if p.startswith(os.path.join(root, "numpy")) and os.path.isfile(p)
    ]
    for path in own:
        try:
            library = ctypes.CDLL(path)
        except OSError:
            continue
        setter = next((getattr(library, n) for n in _SETTERS if hasattr(library, n)), None)
        getter = next((getattr(library, n) for n in _GETTERS if hasattr(library, n)), None)
        if setter is not None and getter is not None:
            setter.argtypes, setter.restype = [ctypes.c_int], None
            getter.argtypes, getter.restype = [], ctypes.c_int
            return setter, getter
    return None


def blas_thread_count() -> int | None:
    """numpy's BLAS threads now, or None where they cannot be read."""
    functions = _numpy_openblas()
    return None if functions is None else int(functions[1]())


@contextmanager
def blas_threads(count: int) -> Iterator[None]:
    """numpy's BLAS at ``count`` threads inside the block, as it was after it."""
    if count < 1:
        raise ValueError(f"count must be >= 1, got {count!r}")
    functions = _numpy_openblas()
    if functions is None:
        yield
        return
    setter, getter = functions
    before = int(getter())
    setter(count)
    try:
        yield
    finally:
        setter(before)
