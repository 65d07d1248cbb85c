"""The options of the cvxpy LTV controller beside the CEC settings: which cvxpy solver and
its options, the canonicalisation backend, the fast re-solve path. Checked when built;
:class:`~mpc_zoo.controllers.ltv.controller.LTVController` holds them as ``options``."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from mpc_zoo.controllers.ltv.solvers import check_solver, solver_options

CANON_BACKENDS: tuple[str, ...] = ("SCIPY", "CPP", "COO", "NUMPY")
"""cvxpy's canonicalisation backends the controller takes (or None, cvxpy's choice)."""


@dataclass(frozen=True)
class LTVOptions:
    """How the LTV controller solves its cvxpy QP."""

    solver: str = "OSQP"
    """Any installed cvxpy solver that fits (``fitting_solvers()`` of
    :mod:`mpc_zoo.controllers.ltv.solvers`), case-insensitive; held as cvxpy's
    (upper-case) name."""
    solver_options: dict[str, Any] = field(default_factory=dict, hash=False)
    """Keyword options passed to the solver through ``problem.solve``, over the solver's
    defaults (:data:`~mpc_zoo.controllers.ltv.solvers.DEFAULT_SOLVER_OPTIONS`); its
    iteration caps are bounded."""
    canon_backend: str | None = "COO"
    """cvxpy's canonicalisation backend, one of :data:`CANON_BACKENDS`, or None for
    cvxpy's choice; it only affects the one-off compile. "COO" compiled this QP fastest
    (median 48 ms against 67 ms for cvxpy's default on a loaded 2-core machine)."""
    fast_path: bool = True
    """After the first solve (``problem.solve``, which compiles), re-solve through the
    compiled problem (:class:`~mpc_zoo.controllers.ltv.bypass.FastPath`): the same
    solver calls on the same data, without ``problem.solve``'s per-call checks and its
    full unpacking. False keeps ``problem.solve`` at every step (the benchmark's
    comparison row)."""

    def __post_init__(self) -> None:
        if not isinstance(self.fast_path, bool):
            raise ValueError(f"fast_path must be True or False, got {self.fast_path!r}")
        # Frozen: the checked values are stored past the dataclass's __setattr__.
        checked = object.__setattr__
        checked(self, "solver", check_solver(self.solver))
        # Checked here; the controller hands the solver these over its defaults.
        solver_options(self.solver, self.solver_options)
        checked(self, "solver_options", dict(self.solver_options or {}))
        backend = self.canon_backend
        if backend is not None and backend not in CANON_BACKENDS:
            raise ValueError(
                f"canon_backend must be None, 'SCIPY', 'CPP', 'COO' or 'NUMPY', got {backend!r}"
            )
