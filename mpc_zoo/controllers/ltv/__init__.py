"""CEC as a linear time-varying MPC in cvxpy: one DPP-compiled convex QP per step.

- :mod:`~mpc_zoo.controllers.ltv.formulation`: the cvxpy problem (parameters, variables,
  objective, constraints) and the map of a linearisation onto its parameters;
- :mod:`~mpc_zoo.controllers.ltv.bypass`: the re-solve that skips cvxpy's per-call
  machinery, on cvxpy internals, with its fallbacks;
- :mod:`~mpc_zoo.controllers.ltv.solvers`: the cvxpy solvers that fit and their options;
- :mod:`~mpc_zoo.controllers.ltv.controller`: :class:`LTVController`.
"""

from __future__ import annotations

from mpc_zoo.controllers.ltv.controller import LTVController
from mpc_zoo.controllers.ltv.solvers import check_solver, fitting_solvers

__all__ = ["LTVController", "check_solver", "fitting_solvers"]
