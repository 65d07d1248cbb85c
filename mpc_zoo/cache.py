"""The on-disk cache shared by everything mpc_zoo computes once and reuses: GPI's tables
and solutions, and the compiled C code of the CasADi NLPs.

Entries are written atomically (:func:`mpc_zoo.fileio.replaced_atomically`) and keyed by a hash
of everything they depend on, so a stale entry can never be read; deleting the folder
only costs the time to rebuild.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path


def cache_dir() -> Path:
    """``$MPC_ZOO_CACHE`` or ``~/.cache/mpc_zoo``."""
    return Path(os.environ.get("MPC_ZOO_CACHE", Path.home() / ".cache" / "mpc_zoo"))


@contextlib.contextmanager
def exclusive(lock_path: Path) -> Iterator[None]:
    """An inter-process lock, so that workers that start together build an entry once:
    the first builds and stores it, the others wait and then read it from the cache."""
    try:
        import fcntl
    except ImportError:  # not POSIX: concurrent builders merely duplicate the work
        yield
        return
    lock_path.parent.mkdir(parents=True, exist_ok=True)
    with open(lock_path, "a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)
