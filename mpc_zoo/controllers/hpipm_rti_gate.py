"""The import gate of ``rti-hpipm-c``, the module its registry entry names: importing it
fails, with the reason, unless the compiled HPIPM step can be built here (a C compiler,
casadi with HPIPM's and BLASFEO's headers and libraries in its folder).

The registry counts a factory whose module fails to import as "not available", so the
row is listed as unavailable, with the reason, on a machine without the toolchain, and
everything else runs. Import :mod:`~mpc_zoo.controllers.hpipm_rti` directly to use the
controller without this check.
"""

from __future__ import annotations

from mpc_zoo.controllers.qp.hpipm_step import toolchain_problem

_REASON = toolchain_problem()
if _REASON is not None:
    raise ImportError(f"unavailable: {_REASON}")

from mpc_zoo.controllers.hpipm_rti import HPIPMRTIController  # noqa: E402

__all__ = ["HPIPMRTIController"]
