"""The acados peers' import gate, the module their registry entries name: importing it
fails, with the reason and the set-up command, unless the acados environment works here.

The registry counts a factory whose module fails to import as "not available", so the
acados rows are listed as unavailable (with their install hint) on a machine without the
environment, and everything else runs. Import
:mod:`~mpc_zoo.controllers.peers.acados_peer` directly to use the controller without
this check.
"""

from __future__ import annotations

from mpc_zoo.controllers.peers import acados_env

_REASON = acados_env.unavailable_reason()
if _REASON is not None:
    raise ImportError(f"unavailable: {_REASON}; set it up with `{acados_env.SETUP_COMMAND}`")

from mpc_zoo.controllers.peers.acados_peer import AcadosController  # noqa: E402

__all__ = ["AcadosController"]
