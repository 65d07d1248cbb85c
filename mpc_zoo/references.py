"""Reference trajectories: position and heading at step ``t``, and a period in steps.

Every kind is a frozen dataclass of plain numbers and tuples, so a :class:`~mpc_zoo.Problem`
holding one stays hashable and picklable, and every kind has a dict form (``to_dict``,
:func:`reference_from_dict`) with a ``kind`` key naming it:

``lissajous``
    the course reference of ``docs/problem.md``; its period follows from ``dt`` and the
    two frequencies (100 steps at ``dt = 0.5``).
``waypoints``
    a polyline through given points at a given speed, open or closed; the heading is the
    direction of the current segment. A closed path is periodic: its speed is adjusted
    (by less than half a step per lap) so that a lap takes a whole number of steps.
``circle``
    a circle at a given speed, counter-clockwise unless ``clockwise``; periodic like a
    closed path, with the same adjustment.
``samples``
    a user's table of ``(x, y)`` or ``(x, y, heading)`` per step; without headings the
    direction of motion to the next sample is used. Open tables hold their last sample;
    ``periodic = true`` repeats them.

The interface is small on purpose: :meth:`Reference.evaluate` (vectorised over steps, called
every control step, so it avoids Python loops) and :meth:`Reference.period_steps`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from fractions import Fraction
from functools import cached_property
from typing import Any, ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

_PERIOD_TOLERANCE = 1e-9
"""Relative distance from a whole number of steps below which a period counts as whole."""


def _finite(value: Any, name: str) -> float:
    # float() would read True as 1.0 and "2" as 2.0: neither is a number here.
    if isinstance(value, bool | np.bool_ | str | bytes):
        raise ValueError(f"reference.{name} must be a number, got {type(value).__name__} {value!r}")
    try:
        number = float(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"reference.{name} must be a number, got {value!r}") from exc
    if not math.isfinite(number):
        raise ValueError(f"reference.{name} must be finite, got {value!r}")
    return number


def _positive(value: Any, name: str) -> float:
    number = _finite(value, name)
    if number <= 0.0:
        raise ValueError(f"reference.{name} must be > 0, got {value!r}")
    return number


def _flag(value: Any, name: str) -> bool:
    if not isinstance(value, bool | np.bool_):
        raise ValueError(f"reference.{name} must be true or false, got {value!r}")
    return bool(value)


def _point(value: Any, name: str) -> tuple[float, float]:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"reference.{name} must be two numbers, got {value!r}") from exc
    if arr.shape != (2,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"reference.{name} must be two finite numbers, got {value!r}")
    return float(arr[0]), float(arr[1])


def _table(value: Any, name: str, widths: tuple[int, ...]) -> tuple[tuple[float, ...], ...]:
    """Rows of equal width (one of ``widths``), finite, as a tuple of tuples."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(
            f"reference.{name} must be rows of {' or '.join(map(str, widths))} numbers"
        ) from exc
    if arr.ndim != 2 or arr.shape[1] not in widths:
        raise ValueError(
            f"reference.{name} must be rows of {' or '.join(map(str, widths))} numbers, "
            f"got shape {arr.shape}"
        )
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"reference.{name} must be finite")
    return tuple(tuple(float(v) for v in row) for row in arr)


def _whole_steps(duration: float, dt: float) -> int | None:
    """``duration / dt`` when it is a whole number of steps, else None."""
    steps = duration / dt
    nearest = round(steps)
    if nearest >= 1 and abs(steps - nearest) <= _PERIOD_TOLERANCE * max(1.0, steps):
        return int(nearest)
    return None


def _steps_per_lap(length: float, speed: float, dt: float) -> int:
    """Whole steps a lap of ``length`` takes at about ``speed`` (at least one)."""
    return max(1, round(length / (speed * dt)))


class Reference:
    """The interface every reference kind implements."""

    kind: ClassVar[str]
    required: ClassVar[dict[str, str]] = {}
    """The fields without a default, each with what to give (for the message that says
    it is missing)."""

    def evaluate(self, t: NDArray[np.integer[Any]], dt: float) -> FloatArray:
        """``(r_x, r_y, alpha)`` at integer steps ``t`` (any shape); shape ``t.shape + (3,)``."""
        raise NotImplementedError

    def period_steps(self, dt: float) -> int | None:
        """The period in steps, or None for a reference that never repeats."""
        raise NotImplementedError

    def to_dict(self) -> dict[str, Any]:
        """The JSON/TOML form: ``kind`` plus every field, tuples as lists."""
        data: dict[str, Any] = {"kind": self.kind}
        for f in fields(self):  # type: ignore[arg-type]
            data[f.name] = _plain(getattr(self, f.name))
        return data


def _plain(value: Any) -> Any:
    if isinstance(value, tuple):
        return [_plain(v) for v in value]
    return value


@dataclass(frozen=True)
class Lissajous(Reference):
    """``r = (A sin(a tau + delta_x) + c_x, B sin(b tau + delta_y) + c_y)``, ``tau = t dt``.

    Frequencies are in rad/s. The defaults are the course reference. The period is the
    least common multiple of ``2 pi / a`` and ``2 pi / b`` (the ratio ``b / a`` must be a
    fraction with a small denominator), in steps when that is a whole number of them.
    """

    kind: ClassVar[str] = "lissajous"

    amplitude_x: float = 2.0
    amplitude_y: float = 2.0
    freq_x: float = 2.0 * math.pi / 50.0
    freq_y: float = 3.0 * 2.0 * math.pi / 50.0
    phase_x: float = math.pi / 2.0
    phase_y: float = 0.0
    center: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        for name in ("amplitude_x", "amplitude_y", "freq_x", "freq_y", "phase_x", "phase_y"):
            object.__setattr__(self, name, _finite(getattr(self, name), name))
        object.__setattr__(self, "center", _point(self.center, "center"))

    @cached_property
    def period_seconds(self) -> float | None:
        """The common period of both axes in seconds; None if the frequencies are
        incommensurate (no fraction with denominator up to 1000 matches their ratio)."""
        a, b = abs(self.freq_x), abs(self.freq_y)
        if a == 0.0 and b == 0.0:
            return None  # a constant point: any period; treated as aperiodic
        if a == 0.0 or b == 0.0:
            return 2.0 * math.pi / max(a, b)
        ratio = Fraction(b / a).limit_denominator(1000)
        if abs(float(ratio) - b / a) > _PERIOD_TOLERANCE * (b / a):
            return None
        return 2.0 * math.pi * ratio.denominator / a

    def period_steps(self, dt: float) -> int | None:
        seconds = self.period_seconds
        return None if seconds is None else _whole_steps(seconds, dt)

    def evaluate(self, t: NDArray[np.integer[Any]], dt: float) -> FloatArray:
        period = self.period_steps(dt)
        # Reducing t modulo the period first keeps the course numbers bit-identical to the
        # original implementation (and the phase exact for long episodes).
        k = (np.mod(t, period) if period is not None else t).astype(float)
        tau = k * dt
        arg_x = self.freq_x * tau + self.phase_x
        arg_y = self.freq_y * tau + self.phase_y
        rx = self.amplitude_x * np.sin(arg_x) + self.center[0]
        ry = self.amplitude_y * np.sin(arg_y) + self.center[1]
        vx = self.amplitude_x * self.freq_x * np.cos(arg_x)
        vy = self.amplitude_y * self.freq_y * np.cos(arg_y)
        return np.stack([rx, ry, np.arctan2(vy, vx)], axis=-1)


@dataclass(frozen=True)
class Waypoints(Reference):
    """A polyline through ``points`` at ``speed`` m/s, starting at the first point.

    ``closed`` adds the segment back to the first point and makes the path periodic; an
    open path stops at its last point (and keeps the last segment's heading).
    """

    kind: ClassVar[str] = "waypoints"
    required: ClassVar[dict[str, str]] = {"points": "the path's rows of [x, y]"}

    # No default path: one taken silently would track a path the user never gave.
    points: tuple[tuple[float, float], ...]
    speed: float = 0.4
    closed: bool = True

    def __post_init__(self) -> None:
        points = _table(self.points, "points", (2,))
        if len(points) < 2:
            raise ValueError(f"reference.points must hold at least 2 points, got {len(points)}")
        arr = np.asarray(points)
        ring = np.vstack([arr, arr[:1]]) if self.closed else arr
        lengths = np.linalg.norm(np.diff(ring, axis=0), axis=1)
        if np.any(lengths == 0.0):
            index = int(np.argmax(lengths == 0.0))
            raise ValueError(
                f"reference.points has a zero-length segment at point {index} "
                f"({points[index]} repeated)"
            )
        object.__setattr__(self, "points", points)
        object.__setattr__(self, "speed", _positive(self.speed, "speed"))
        object.__setattr__(self, "closed", _flag(self.closed, "closed"))

    @cached_property
    def _path(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Vertices (closing point included), cumulative arc length, segment headings."""
        arr = np.asarray(self.points, dtype=float)
        vertices = np.vstack([arr, arr[:1]]) if self.closed else arr
        deltas = np.diff(vertices, axis=0)
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(deltas, axis=1))])
        headings = np.arctan2(deltas[:, 1], deltas[:, 0])
        return vertices, arc, headings

    @property
    def length(self) -> float:
        """Length of the path in metres (the closing segment included when closed)."""
        return float(self._path[1][-1])

    def period_steps(self, dt: float) -> int | None:
        return _steps_per_lap(self.length, self.speed, dt) if self.closed else None

    def evaluate(self, t: NDArray[np.integer[Any]], dt: float) -> FloatArray:
        vertices, arc, headings = self._path
        if self.closed:
            lap = _steps_per_lap(self.length, self.speed, dt)
            s = np.mod(t, lap).astype(float) * (self.length / lap)
        else:
            s = np.clip(t.astype(float) * (self.speed * dt), 0.0, self.length)
        segment = np.clip(np.searchsorted(arc, s, side="right") - 1, 0, headings.size - 1)
        rx = np.interp(s, arc, vertices[:, 0])
        ry = np.interp(s, arc, vertices[:, 1])
        return np.stack([rx, ry, headings[segment]], axis=-1)


@dataclass(frozen=True)
class Circle(Reference):
    """A circle of ``radius`` about ``center`` at about ``speed`` m/s, starting at angle
    ``phase`` (rad, from the +x axis); a lap takes a whole number of steps."""

    kind: ClassVar[str] = "circle"

    center: tuple[float, float] = (0.0, 0.0)
    radius: float = 2.0
    speed: float = 0.5
    clockwise: bool = False
    phase: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "center", _point(self.center, "center"))
        object.__setattr__(self, "radius", _positive(self.radius, "radius"))
        object.__setattr__(self, "speed", _positive(self.speed, "speed"))
        object.__setattr__(self, "clockwise", _flag(self.clockwise, "clockwise"))
        object.__setattr__(self, "phase", _finite(self.phase, "phase"))

    def period_steps(self, dt: float) -> int | None:
        return _steps_per_lap(2.0 * math.pi * self.radius, self.speed, dt)

    def evaluate(self, t: NDArray[np.integer[Any]], dt: float) -> FloatArray:
        lap = _steps_per_lap(2.0 * math.pi * self.radius, self.speed, dt)
        direction = -1.0 if self.clockwise else 1.0
        angle = self.phase + direction * (2.0 * math.pi / lap) * np.mod(t, lap).astype(float)
        rx = self.center[0] + self.radius * np.cos(angle)
        ry = self.center[1] + self.radius * np.sin(angle)
        tangent = angle + direction * (math.pi / 2.0)
        return np.stack([rx, ry, np.arctan2(np.sin(tangent), np.cos(tangent))], axis=-1)


@dataclass(frozen=True)
class Samples(Reference):
    """A table of ``(x, y)`` or ``(x, y, heading)`` rows, one per step from ``t = 0``.

    Without headings, step ``t``'s heading is the direction to sample ``t + 1`` (the
    previous direction where two samples coincide, the last direction at the end of an
    open table). ``periodic`` repeats the table; otherwise it holds its last row.
    """

    kind: ClassVar[str] = "samples"
    required: ClassVar[dict[str, str]] = {
        "points": "rows of [x, y] or [x, y, heading], one per step"
    }

    points: tuple[tuple[float, ...], ...]
    periodic: bool = False

    def __post_init__(self) -> None:
        points = _table(self.points, "points", (2, 3))
        if len(points) < 2:
            raise ValueError(f"reference.points must hold at least 2 samples, got {len(points)}")
        # Without a heading column the heading is the direction of motion, which a table
        # that never moves does not have: refused here, not at the first step.
        arr = np.asarray(points)
        if arr.shape[1] == 2 and np.all(arr == arr[0]):
            raise ValueError(
                f"reference.points are all one point {points[0]}; give a heading column "
                "(rows of [x, y, heading])"
            )
        object.__setattr__(self, "points", points)
        object.__setattr__(self, "periodic", _flag(self.periodic, "periodic"))

    @cached_property
    def _rows(self) -> FloatArray:
        """The samples as an ``(n, 3)`` array with a heading in every row."""
        arr = np.asarray(self.points, dtype=float)
        if arr.shape[1] == 3:
            return arr
        following = np.roll(arr, -1, axis=0) if self.periodic else np.vstack([arr[1:], arr[-1:]])
        deltas = following - arr
        moving = np.linalg.norm(deltas, axis=1) > 0.0
        if not np.any(moving):
            raise ValueError("reference.points are all one point; give a heading column")
        headings = np.arctan2(deltas[:, 1], deltas[:, 0])
        # Where the reference stands still, keep the heading it last moved in (the first
        # movement's heading before it has moved at all).
        last = np.maximum.accumulate(np.where(moving, np.arange(arr.shape[0]), -1))
        last = np.where(last < 0, int(np.argmax(moving)), last)
        return np.column_stack([arr, headings[last]])

    def period_steps(self, dt: float) -> int | None:
        return len(self.points) if self.periodic else None

    def evaluate(self, t: NDArray[np.integer[Any]], dt: float) -> FloatArray:
        table = self._rows
        n = table.shape[0]
        index = np.mod(t, n) if self.periodic else np.clip(t, 0, n - 1)
        return table[index]


REFERENCE_KINDS: dict[str, type[Reference]] = {
    cls.kind: cls for cls in (Lissajous, Waypoints, Circle, Samples)
}
"""Every reference kind by its ``kind`` name."""


def reference_from_dict(data: Mapping[str, Any]) -> Reference:
    """A reference from its dict form; a dict without ``kind`` is a Lissajous (the form
    studies stored before there were other kinds)."""
    if not isinstance(data, Mapping):
        raise ValueError(f"reference must be a table with a 'kind' key, got {data!r}")
    values = dict(data)
    kind = values.pop("kind", Lissajous.kind)
    cls = REFERENCE_KINDS.get(kind) if isinstance(kind, str) else None
    if cls is None:
        kinds = ", ".join(REFERENCE_KINDS)
        raise ValueError(f"reference.kind must be one of {kinds}, got {kind!r}")
    known = {f.name for f in fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(values) - known)
    if unknown:
        raise ValueError(
            f"unknown reference field(s) {unknown} for kind {kind!r}; fields: {sorted(known)}"
        )
    for name, what in cls.required.items():
        if name not in values:
            raise ValueError(f"reference.{name} is required for kind {kind!r}: give {what}")
    return cls(**values)


def as_reference(value: Reference | Mapping[str, Any]) -> Reference:
    """A :class:`Reference` from an instance or its dict form."""
    if isinstance(value, Reference):
        return value
    if isinstance(value, Mapping):
        return reference_from_dict(value)
    raise ValueError(
        f"reference must be one of {', '.join(REFERENCE_KINDS)} or its dict form, got {value!r}"
    )


def steps_array(t: ArrayLike) -> NDArray[np.int64]:
    """Integer steps as an int64 array (a float that is not a whole number is an error)."""
    arr = np.asarray(t)
    if arr.dtype.kind in "iu":
        return arr.astype(np.int64, copy=False)
    rounded = np.rint(arr.astype(float))
    if not np.array_equal(rounded, arr):
        raise ValueError(f"reference steps must be integers, got {t!r}")
    return rounded.astype(np.int64)


__all__ = [
    "REFERENCE_KINDS",
    "Circle",
    "Lissajous",
    "Reference",
    "Samples",
    "Waypoints",
    "as_reference",
    "reference_from_dict",
    "steps_array",
]
