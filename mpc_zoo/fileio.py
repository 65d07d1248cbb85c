"""Files written so that a reader sees the old file or the whole new one, never a part:
the cache's entries, a study's tables and its report."""

from __future__ import annotations

import contextlib
import os
import threading
from collections.abc import Iterator
from pathlib import Path


@contextlib.contextmanager
def replaced_atomically(path: Path) -> Iterator[Path]:
    """A temporary path beside ``path`` for the block to write; when the block ends it
    replaces ``path`` in one rename. If the block raises, the temporary file is removed
    and ``path`` is left as it was.

    The temporary name ends in ``.tmp`` and is unique to the process and thread, so that
    concurrent writers of the same file never write into each other's."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.{os.getpid()}-{threading.get_ident()}.tmp")
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
