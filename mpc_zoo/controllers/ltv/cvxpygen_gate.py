"""The import gate of ``ltv-cvxpygen``, the module its registry entry names: importing it
fails, with the reason, unless the generated solver can be built here (the Python
packages of the ``codegen`` extra, a C and a C++ compiler, cmake).

The registry counts a factory whose module fails to import as "not available", so the
row is listed as unavailable, with the reason, on a machine without the toolchain, and
everything else runs. Import :mod:`~mpc_zoo.controllers.ltv.cvxpygen` directly to use
the controller without this check.
"""

from __future__ import annotations

from mpc_zoo.controllers.ltv.codegen import toolchain_problem

_REASON = toolchain_problem()
if _REASON is not None:
    raise ImportError(f"unavailable: {_REASON}")

from mpc_zoo.controllers.ltv.cvxpygen import LTVCvxpygenController  # noqa: E402

__all__ = ["LTVCvxpygenController"]
