"""The progress bars of the GPI table build and solve."""

from __future__ import annotations

from typing import Any

from tqdm.auto import tqdm


def progress_bar(progress: bool | None, **options: Any) -> tqdm[Any]:
    """A transient tqdm bar: shown when ``progress`` is True, hidden when False, and
    when None only on a terminal (tqdm's ``disable=None``)."""
    return tqdm(disable=None if progress is None else not progress, leave=False, **options)
