"""Controllers: one module per method behind one interface, built by name.

>>> import mpc_zoo.controllers as c
>>> ctrl = c.make("baseline-p")
>>> ctrl(0, (1.5, 0.0, 1.57), None)  # the public course loop's signature
"""

from __future__ import annotations

from mpc_zoo.controllers.base import (
    Controller,
    ControllerError,
    Status,
    StepResult,
    shifted_plan,
)
from mpc_zoo.controllers.catalog import register_builtin
from mpc_zoo.controllers.registry import (
    ControllerNotAvailable,
    ControllerSpec,
    UnknownControllerError,
    available,
    make,
    register,
    registered,
    spec,
    unregister,
)

register_builtin()

__all__ = [
    "Controller",
    "ControllerError",
    "ControllerNotAvailable",
    "ControllerSpec",
    "Status",
    "StepResult",
    "UnknownControllerError",
    "available",
    "make",
    "register",
    "registered",
    "shifted_plan",
    "spec",
    "unregister",
]
