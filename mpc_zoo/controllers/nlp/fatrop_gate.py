"""The import gate of ``nlp-fatrop-c``, the module its registry entry names: importing it
fails, with the reason, unless FATROP's generated solver can be built here (casadi with
the fatrop plugin, FATROP's C header and libraries in the casadi folder, a C compiler).

The registry counts a factory whose module fails to import as "not available", so the
row is listed as unavailable, with the reason, on a machine without the toolchain, and
everything else runs. Import :mod:`~mpc_zoo.controllers.nlp.fatrop_generated` directly
to use the controller without this check.
"""

from __future__ import annotations

from mpc_zoo.controllers.nlp.fatrop_codegen import toolchain_problem

_REASON = toolchain_problem()
if _REASON is not None:
    raise ImportError(f"unavailable: {_REASON}")

from mpc_zoo.controllers.nlp.fatrop_generated import GeneratedFatropController  # noqa: E402

__all__ = ["GeneratedFatropController"]
