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
    ENTRY_POINT_GROUP,
    ControllerNotAvailable,
    ControllerSpec,
    PluginError,
    UnknownControllerError,
    available,
    load_plugin,
    make,
    plugin_failures,
    register,
    registered,
    spec,
    unregister,
)

register_builtin()

__all__ = [
    "ENTRY_POINT_GROUP",
    "Controller",
    "ControllerError",
    "ControllerNotAvailable",
    "ControllerSpec",
    "PluginError",
    "Status",
    "StepResult",
    "UnknownControllerError",
    "available",
    "load_plugin",
    "make",
    "plugin_failures",
    "register",
    "registered",
    "shifted_plan",
    "spec",
    "unregister",
]
