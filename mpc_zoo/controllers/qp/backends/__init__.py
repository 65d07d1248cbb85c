"""The QP backends by name: one table of native adapters, one bridge for the rest.

:data:`BACKENDS` maps each native backend's name to its class (one module per backend in
this package: :mod:`~mpc_zoo.controllers.qp.backends.osqp`,
:mod:`~mpc_zoo.controllers.qp.backends.clarabel`). Every other solver that
:mod:`qpsolvers` can call here runs through the bridge,
:class:`~mpc_zoo.controllers.qp.backends.qpsolvers.QPSolversBackend`. :func:`make_backend`
and :func:`installed_backends` look names up there; code outside the package adds a
backend with :func:`register_backend`.
"""

from __future__ import annotations

from mpc_zoo.controllers.qp.backends.base import Gather, QPBackend
from mpc_zoo.controllers.qp.backends.clarabel import ClarabelBackend
from mpc_zoo.controllers.qp.backends.condensed_daqp import CondensedDAQPBackend
from mpc_zoo.controllers.qp.backends.hpipm import HPIPMBackend
from mpc_zoo.controllers.qp.backends.osqp import OSQPBackend
from mpc_zoo.controllers.qp.backends.qpsolvers import QPSolversBackend
from mpc_zoo.controllers.qp.structure import QPStructure

__all__ = [
    "BACKENDS",
    "BRIDGE",
    "Gather",
    "QPBackend",
    "backend_class",
    "default_qp_tol",
    "installed_backends",
    "make_backend",
    "register_backend",
]

BACKENDS: dict[str, type[QPBackend]] = {
    backend.name: backend
    for backend in (
        OSQPBackend,
        ClarabelBackend,
        CondensedDAQPBackend,
        HPIPMBackend,
    )
}
"""The native backends, by name, in the order :func:`installed_backends` lists them."""

BRIDGE: type[QPSolversBackend] = QPSolversBackend
"""The backend of every name :data:`BACKENDS` does not hold that qpsolvers can call."""


def register_backend(backend: type[QPBackend], *, overwrite: bool = False) -> type[QPBackend]:
    """Add ``backend`` (a :class:`QPBackend` subclass with its ``name``, ``requires``,
    ``install_hint`` and ``default_tol``) to :data:`BACKENDS`; returns it, so that it
    serves as a class decorator. A name taken already is an error unless ``overwrite``."""
    if not (isinstance(backend, type) and issubclass(backend, QPBackend)):
        raise TypeError(f"a QP backend must be a QPBackend subclass, got {backend!r}")
    name = backend.name
    if not isinstance(name, str) or not name or name == QPBackend.name:
        raise ValueError(f"the backend class {backend.__name__} must set its own name")
    if not backend.default_tol or not all(tol > 0 for tol in backend.default_tol.values()):
        raise ValueError(f"the backend {name!r} needs a positive default_tol per mode")
    if name in BACKENDS and BACKENDS[name] is not backend and not overwrite:
        raise ValueError(f"a QP backend named {name!r} is registered already")
    BACKENDS[name] = backend
    return backend


def installed_backends() -> list[str]:
    """Every backend name usable here: the native backends whose modules are installed,
    then every solver the qpsolvers bridge can call."""
    names = [name for name, backend in BACKENDS.items() if backend.installed()]
    names.extend(n for n in BRIDGE.solvers() if n not in names)
    return names


def backend_class(name: str) -> type[QPBackend]:
    """The class that serves the backend ``name``; unknown or uninstalled names raise
    :class:`ValueError` listing the installed ones."""
    installed = installed_backends()
    if not isinstance(name, str) or name not in installed:
        raise ValueError(
            f"unknown or uninstalled QP backend {name!r}; installed: {', '.join(installed)}"
        )
    return BACKENDS.get(name, BRIDGE)


def default_qp_tol(name: str, mode: str) -> float:
    """The QP tolerance of the backend ``name`` in the controller mode ``mode`` ("rti" or
    "sqp") where the controller sets none."""
    return backend_class(name).default_tol[mode]


def make_backend(
    name: str, structure: QPStructure, tol: float | None = None, max_iter: int | None = None
) -> QPBackend:
    """The backend called ``name`` for ``structure``; unknown or uninstalled names raise
    :class:`ValueError` listing the installed ones."""
    backend = backend_class(name)
    kwargs: dict[str, float | int] = {}
    if tol is not None:
        kwargs["tol"] = tol
    if max_iter is not None:
        kwargs["max_iter"] = max_iter
    return backend.create(name, structure, **kwargs)
