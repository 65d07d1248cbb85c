"""Seeds written as ranges: ``[0, 1, ..., 9]`` as ``"0-9"``, ``[0, 1, 2, 5, 7, 8]`` as
``"0-2,5,7-8"``.

A study's manifest holds its seeds in this form (a safety study has thousands of them),
and reads them back as the list the study's config compares with.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

SEEDS_KEY = "seeds"
"""The key under which a manifest's study (and each part of one) holds its seeds."""


def seed_ranges(seeds: Iterable[int]) -> str:
    """The seeds, in their order, as comma-separated runs of consecutive ones."""
    runs: list[list[int]] = []
    for seed in (int(s) for s in seeds):
        if runs and seed == runs[-1][-1] + 1:
            runs[-1].append(seed)
        else:
            runs.append([seed])
    return ",".join(f"{r[0]}-{r[-1]}" if len(r) > 1 else str(r[0]) for r in runs)


def parse_seed_ranges(text: str) -> list[int]:
    """The inverse of :func:`seed_ranges`: ``"0-2,5"`` to ``[0, 1, 2, 5]``; a ValueError
    for text that is not seed ranges."""
    seeds: list[int] = []
    for part in text.split(","):
        low, dash, high = part.strip().partition("-")
        if dash:
            seeds.extend(range(int(low), int(high) + 1))
        else:
            seeds.append(int(low))
    return seeds


def _is_seed_list(value: Any) -> bool:
    return (
        isinstance(value, Sequence)
        and not isinstance(value, str)
        and all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in value)
        and len(value) > 0
    )


def compact_seeds(value: Any) -> Any:
    """``value`` (a manifest's study, as JSON) with every list of seeds written as ranges."""
    if isinstance(value, dict):
        return {
            k: seed_ranges(v) if k == SEEDS_KEY and _is_seed_list(v) else compact_seeds(v)
            for k, v in value.items()
        }
    if isinstance(value, list):
        return [compact_seeds(v) for v in value]
    return value


def expand_seeds(value: Any) -> Any:
    """The inverse of :func:`compact_seeds`: every seed range read back as a list (text
    that is not seed ranges stays as it is)."""
    if isinstance(value, dict):
        out = {}
        for k, v in value.items():
            if k == SEEDS_KEY and isinstance(v, str):
                try:
                    out[k] = parse_seed_ranges(v)
                    continue
                except ValueError:
                    pass
            out[k] = expand_seeds(v)
        return out
    if isinstance(value, list):
        return [expand_seeds(v) for v in value]
    return value
