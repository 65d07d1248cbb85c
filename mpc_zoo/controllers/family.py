"""The controller families and how a controller is drawn: facts each registry entry
carries, so that listings, figures and studies read them from the registry alone.

A family groups the controllers that solve the problem one way (:class:`Family`); its
line style tells the families apart in every figure, even in greyscale. A controller's
:class:`Look` (colour and marker) is fixed by its registry entry, keyed by its name, so
registering another controller changes no existing figure; an entry without one gets a
look derived from its name alone (:func:`look_from_name`).
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from enum import StrEnum
from typing import Any


class Family(StrEnum):
    """The built-in families. A plugin may name a family of its own (any string); it is
    drawn with :data:`DEFAULT_LINESTYLE`."""

    BASELINE = "baseline"
    NLP = "cec-nlp"
    SQP = "sqp"
    LTV = "cec-ltv"
    GPI = "gpi"
    PEER = "peer"

    @property
    def linestyle(self) -> Any:
        """The family's matplotlib line style."""
        return _LINESTYLES[self]


_LINESTYLES: dict[Family, Any] = {
    Family.BASELINE: (0, (1, 1.5)),
    Family.NLP: "-",
    Family.SQP: (0, (5, 1.5)),
    Family.LTV: (0, (6, 1.5, 1.5, 1.5)),
    Family.GPI: (0, (2, 1.5, 2, 1.5, 6, 1.5)),
    Family.PEER: (0, (3, 1, 1, 1, 1, 1)),
}
DEFAULT_LINESTYLE: Any = "-"
"""The line style of a family that is not built in."""


def linestyle(family: str) -> Any:
    """The line style of ``family``, built in or not."""
    try:
        return Family(family).linestyle
    except ValueError:
        return DEFAULT_LINESTYLE


@dataclass(frozen=True)
class Look:
    """How one controller is drawn in every figure: a colour and a marker."""

    colour: str
    """A matplotlib colour (``"#1f77b4"``)."""
    marker: str
    """A matplotlib marker shape (``"o"``, ``"s"``, ...)."""
    filled: bool = True
    """Filled, or drawn as an outline only."""


NAME_PALETTE: tuple[str, ...] = (
    "#60460f", "#be6400", "#8fb67b", "#0652ff", "#7a9703", "#895b7b", "#287c37", "#069af3",
)  # fmt: skip
"""Colours for controllers whose entry names no look: xkcd colours at least 12 apart in
CIE94 delta E from each other and from every built-in controller's."""
NAME_MARKERS: tuple[str, ...] = (
    *("o", "s", "D", "^", "v", "<", ">", "p"),
    *("h", "P", "X", "*", "d", "8", "H"),
)
"""The marker shapes figures use."""


def look_from_name(name: str) -> Look:
    """A look that depends on ``name`` alone (crc32, not ``hash()``, which Python salts
    per process), for entries without one and for names from elsewhere."""
    code = zlib.crc32(name.encode())
    return Look(
        colour=NAME_PALETTE[code % len(NAME_PALETTE)],
        marker=NAME_MARKERS[(code // len(NAME_PALETTE)) % len(NAME_MARKERS)],
        filled=(code // (len(NAME_PALETTE) * len(NAME_MARKERS))) % 2 == 0,
    )
