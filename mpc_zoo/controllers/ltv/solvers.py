"""The cvxpy solvers that fit the LTV CEC QP, and the options the controller hands them.

Any installed cvxpy solver that accepts a convex QP (cvxpy's QP solvers and the conic
solvers that take second-order cones) fits; the names are cvxpy's, checked
case-insensitively. :func:`solver_options` holds the per-solver defaults under the user's
options and bounds the iteration caps.
"""

from __future__ import annotations

from typing import Any

import cvxpy as cp
from cvxpy.reductions.solvers import defines as cvxpy_solvers

from mpc_zoo.validation import MAX_QP_ITERATIONS, integer

# Solvers cvxpy can hand this QP to but that are not meant for it: ECOS_BB is the
# branch-and-bound wrapper of ECOS for integer programs.
_EXCLUDED_SOLVERS = frozenset({"ECOS_BB"})

# Defaults per backend (user solver_options override them). OSQP: a fixed rho-adaptation
# interval, because OSQP 1.x's default (0) adapts rho on a timer, which makes iteration
# counts and solutions depend on machine load; eps 1e-4 without polishing tracks as well
# as cvxpy's eps 1e-5 with polishing on seed 10 (aligned error 20.25 both) and is faster
# (studies.bench_cvxpy --tricks).
DEFAULT_SOLVER_OPTIONS: dict[str, dict[str, Any]] = {
    "OSQP": {"eps_abs": 1e-4, "eps_rel": 1e-4, "polishing": False, "adaptive_rho_interval": 25},
}

# Solvers whose cvxpy interface reuses the previous solution as a starting point.
WARM_STARTABLE = frozenset({"OSQP", "SCS", "PIQP", "PROXQP", "DAQP", "HIGHS"})


def fitting_solvers() -> list[str]:
    """Installed cvxpy solvers that can solve this QP (QP solvers and SOC-capable conic
    solvers for continuous problems)."""
    fits = []
    for name in cvxpy_solvers.INSTALLED_SOLVERS:
        if name in _EXCLUDED_SOLVERS:
            continue
        if name in cvxpy_solvers.QP_SOLVERS:
            fits.append(name)
            continue
        conic = cvxpy_solvers.SOLVER_MAP_CONIC.get(name)
        if conic is not None and any(c.__name__ == "SOC" for c in conic.SUPPORTED_CONSTRAINTS):
            fits.append(name)
    return fits


def check_solver(solver: str) -> str:
    """The canonical (upper-case) cvxpy name of ``solver``; ValueError if it does not fit."""
    fits = fitting_solvers()
    name = solver.upper() if isinstance(solver, str) else None
    if name not in fits:
        raise ValueError(
            f"solver {solver!r} is not an installed cvxpy solver that fits this QP; "
            f"installed solvers that fit: {', '.join(fits)} "
            f"(all installed: {', '.join(cp.installed_solvers())})"
        )
    return name


def solver_options(solver: str, options: dict[str, Any] | None) -> dict[str, Any]:
    """The options handed to ``solver`` (a canonical name): its defaults in
    :data:`DEFAULT_SOLVER_OPTIONS` under ``options``; ValueError if ``options`` is not a
    dict or an iteration cap is out of bounds."""
    if options is not None and not isinstance(options, dict):
        raise ValueError(f"solver_options must be a dict or None, got {options!r}")
    # The solvers' iteration caps (OSQP's max_iter, SCS's and ECOS' max_iters) bound one
    # step's time: held to the QP controllers' bound (mpc_zoo.validation).
    for key in ("max_iter", "max_iters"):
        if options is not None and key in options:
            integer(options[key], f"solver_options[{key!r}]", 1, MAX_QP_ITERATIONS)
    return {**DEFAULT_SOLVER_OPTIONS.get(solver, {}), **(options or {})}
