"""Checks of setting values, shared by every settings dataclass and controller.

Each check names the field, the bound and the value it refuses, in one form:
``"horizon must be an integer in [1, 200], got 100000"``. Booleans are not numbers here
(``True`` is refused where an integer or a real number is asked for, although Python
counts it as 1), a string is refused with its type (``"horizon must be an integer, got
str 'ten'"``), and NaN and infinity are named as such (``"qp_tol must be finite, got
nan"``) rather than failing a comparison.

The upper bounds below keep a typing slip from hanging or exhausting the machine: each
lies far above every value a study here uses, and far below the value at which one
build or one step would run for minutes.

This module imports numpy and the standard library only, so that the model and every
settings dataclass can use it.
"""

from __future__ import annotations

import math
from collections.abc import Collection
from typing import Any

import numpy as np

MAX_HORIZON = 200
"""Prediction horizon in steps (100 s at the course's dt): the NLP and the QPs grow
linearly with it, and a CasADi build at 100000 steps takes many minutes."""
MAX_SOLVER_ITERATIONS = 10_000
"""Newton-type iterations of one solve (IPOPT's and FATROP's ``max_iter``, the SQP's
``max_sqp_iter``): each is a factorisation, so the cap bounds one step's time."""
MAX_QP_ITERATIONS = 1_000_000
"""Iterations of one QP solve: first-order solvers (ADMM) need far more than
interior-point ones, so their cap is higher."""
MAX_EPISODE_STEPS = 100_000
"""Steps of one episode (the course's is 240): a rollout keeps every step in memory."""
MAX_EPISODES = 100_000
"""Episodes (seeds) of one study: the safety studies' largest run 2000 per controller."""


def describe(value: Any) -> str:
    """A value as a message shows it: its type with it where the type is the fault."""
    return f"{type(value).__name__} {value!r}"


def _show(value: Any) -> str:
    """A number as a message shows it: ``nan``, ``inf``, ``100000`` (no numpy wrapper)."""
    if isinstance(value, float | np.floating):
        return repr(float(value))
    if isinstance(value, int | np.integer):
        return repr(int(value))
    return repr(value)


def _interval(
    low: float | None, high: float | None, low_open: bool = False, high_open: bool = False
) -> str:
    """``in [1, 200]``, ``in (0, 1]``, ``>= 0``, ``> 0`` or ``<= 200``."""
    if low is not None and high is not None:
        left, right = "(" if low_open else "[", ")" if high_open else "]"
        return f"in {left}{_show(low)}, {_show(high)}{right}"
    if low is not None:
        return f"{'>' if low_open else '>='} {_show(low)}"
    if high is not None:
        return f"{'<' if high_open else '<='} {_show(high)}"
    return ""


def integer(value: Any, name: str, low: int | None = None, high: int | None = None) -> int:
    """``value`` as an ``int`` within ``[low, high]`` (either end open when None); a
    whole float (``5.0``) is accepted, a bool, a string or a fraction is not."""
    if isinstance(value, bool | np.bool_):
        raise ValueError(f"{name} must be an integer, got {describe(value)}")
    if isinstance(value, int | np.integer):
        number = int(value)
    elif isinstance(value, float | np.floating):
        if not math.isfinite(value):
            raise ValueError(f"{name} must be finite, got {_show(value)}")
        if not float(value).is_integer():
            raise ValueError(f"{name} must be an integer, got float {_show(value)}")
        number = int(value)
    else:
        raise ValueError(f"{name} must be an integer, got {describe(value)}")
    if (low is not None and number < low) or (high is not None and number > high):
        raise ValueError(f"{name} must be an integer {_interval(low, high)}, got {_show(value)}")
    return number


def real(
    value: Any,
    name: str,
    low: float | None = None,
    high: float | None = None,
    *,
    low_open: bool = False,
    high_open: bool = False,
) -> float:
    """``value`` as a finite ``float`` within the interval (``low_open``/``high_open``
    exclude that end); a bool or a string is refused, NaN and infinity are named."""
    if isinstance(value, bool | np.bool_) or not isinstance(value, int | float | np.number):
        raise ValueError(f"{name} must be a number, got {describe(value)}")
    if isinstance(value, complex | np.complexfloating):
        raise ValueError(f"{name} must be a real number, got {describe(value)}")
    number = float(value)
    if not math.isfinite(number):
        raise ValueError(f"{name} must be finite, got {_show(number)}")
    below = low is not None and (number <= low if low_open else number < low)
    above = high is not None and (number >= high if high_open else number > high)
    if below or above:
        raise ValueError(
            f"{name} must be {_interval(low, high, low_open, high_open)}, got {_show(value)}"
        )
    return number


def flag(value: Any, name: str) -> bool:
    """``value`` as a ``bool``; anything but True or False (1, "yes") is refused."""
    if not isinstance(value, bool | np.bool_):
        raise ValueError(f"{name} must be True or False, got {describe(value)}")
    return bool(value)


def choice(value: Any, name: str, choices: Collection[str]) -> str:
    """``value`` when it is one of ``choices``."""
    if not isinstance(value, str) or value not in choices:
        raise ValueError(f"{name} must be one of {', '.join(choices)}, got {value!r}")
    return value


__all__ = [
    "MAX_EPISODES",
    "MAX_EPISODE_STEPS",
    "MAX_HORIZON",
    "MAX_QP_ITERATIONS",
    "MAX_SOLVER_ITERATIONS",
    "choice",
    "describe",
    "flag",
    "integer",
    "real",
]
