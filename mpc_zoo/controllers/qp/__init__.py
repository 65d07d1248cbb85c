"""The sparse QP of the successive-linearisation controllers, and its solvers.

- :mod:`~mpc_zoo.controllers.qp.structure`: the QP's data types (:class:`QPStructure`,
  :class:`QPData`, :class:`QPResult`) and the layout that fixes its sparsity pattern;
- :mod:`~mpc_zoo.controllers.qp.fill`: :class:`QPFill`, the value arrays filled by numpy
  from the shared linearisation;
- :mod:`~mpc_zoo.controllers.qp.compiled_fill`: the same fill in compiled C (``fill.c``),
  writing straight into a backend's own arrays;
- :mod:`~mpc_zoo.controllers.qp.condense`: the QP condensed to its controls and slacks
  (the states solved out through the dynamics), for dense solvers;
- :mod:`~mpc_zoo.controllers.qp.backends`: every QP solver behind one API, one module per
  native backend, looked up by name in one table.
"""

from __future__ import annotations

from mpc_zoo.controllers.qp.backends import (
    Gather,
    QPBackend,
    installed_backends,
    make_backend,
    register_backend,
)
from mpc_zoo.controllers.qp.fill import QPFill
from mpc_zoo.controllers.qp.structure import QPData, QPResult, QPStructure

__all__ = [
    "Gather",
    "QPBackend",
    "QPData",
    "QPFill",
    "QPResult",
    "QPStructure",
    "installed_backends",
    "make_backend",
    "register_backend",
]
