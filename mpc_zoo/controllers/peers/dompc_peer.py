"""The CEC problem written in do-mpc, solved by IPOPT.

Written as do-mpc's documentation recommends: a discrete ``do_mpc.model.Model`` (the
Euler step as ``set_rhs``), a ``do_mpc.controller.MPC`` with ``state_discretization=
'discrete'``, the stage and terminal cost as ``set_objective(lterm, mterm)``, the
reference (and every other stage-varying number) as time-varying parameters filled by
``set_tvp_fun``, the control and map limits as ``bounds`` and ``terminal_bounds``, the
obstacles as ``set_nl_cons(..., soft_constraint=True)``, and one ``make_step(x)`` a
step, which warm-starts IPOPT from do-mpc's previous solution and multipliers.

The numbers are those of the shared :class:`~mpc_zoo.cec.CECProblem`. do-mpc
applies ``set_nl_cons`` at nodes 0..T-1 on the stage's state and control, and does not
discount its slack penalty; the problem is still the shared one, because

- each obstacle constraint is written on the *next* state ``f(x_i, u_i) = x_{i+1}``,
  which covers exactly x_1 .. x_T (the discrete model makes it the same variable), with
  the margin of x_{i+1} as a time-varying parameter;
- the constraint row is scaled by ``gamma^i`` (a time-varying parameter), so that
  do-mpc's undiscounted penalty on its slack (``slack_penalty * eps`` with
  ``eps = gamma^i * violation``) is the shared discounted L1 penalty;
- the stage cost ``lterm`` weighs the state at node k with the weight of x_k (0 for the
  fixed x_0) and the control with ``gamma^k``; ``mterm`` is the weight of x_T (the
  terminal term included) times its state cost.

What differs: the map box is the fixed ``bounds`` of do-mpc, not widened to contain a
robot that noise has pushed outside the map (such a step is infeasible and falls back;
inside the map the bounds are the same), and the warm start is do-mpc's own: the
previous solution and multipliers as they are, not shifted by a stage (after a fallback,
the plan the fallback applied).
"""

from __future__ import annotations

import warnings
from typing import Any, ClassVar

import numpy as np

from mpc_zoo import cec
from mpc_zoo.cec import Nominal
from mpc_zoo.controllers.base import StepResult
from mpc_zoo.controllers.peers.common import (
    PEER_DEFAULT_PRESET,
    PEER_TOLERANCE,
    PeerController,
    PeerSolution,
    PeerSolveError,
    obstacle_distances_casadi,
)
from mpc_zoo.controllers.planning import StepTimes
from mpc_zoo.model import CONTROL_DIM, STATE_DIM, FloatArray, Problem, step_casadi


def import_do_mpc() -> Any:
    """``do_mpc``, without the warnings it prints at import about optional features
    (ONNX, OPC UA, PyTorch) this controller does not use."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        import do_mpc

    return do_mpc


class DoMPCController(PeerController):
    """Receding-horizon CEC written in do-mpc (``Model`` + ``MPC``), IPOPT.

    Parameters
    ----------
    problem, preset, **cec_overrides:
        As for :class:`~mpc_zoo.controllers.nlp.NLPController`.
    max_iter:
        IPOPT's iteration limit; a solve that does not succeed falls back.
    """

    name: ClassVar[str] = "peer-dompc"

    def __init__(
        self,
        problem: Problem | None = None,
        preset: str | cec.CECSettings = PEER_DEFAULT_PRESET,
        max_iter: int = 100,
        **cec_overrides: Any,
    ) -> None:
        if isinstance(max_iter, bool) or int(max_iter) != max_iter or max_iter < 1:
            raise ValueError(f"max_iter must be a positive integer, got {max_iter!r}")
        self.max_iter = int(max_iter)
        self._mpc: Any = None
        self._tvp: Any = None
        super().__init__(problem, preset, **cec_overrides)

    def build(self) -> float | None:
        import casadi as ca

        do_mpc = import_do_mpc()
        problem = self.cec
        T = self.settings.horizon
        model = do_mpc.model.Model("discrete", "SX")
        x = model.set_variable("_x", "x", shape=(STATE_DIM, 1))
        u = model.set_variable("_u", "u", shape=(CONTROL_DIM, 1))
        reference = model.set_variable("_tvp", "reference", shape=(STATE_DIM, 1))
        state_weight = model.set_variable("_tvp", "state_weight")
        control_weight = model.set_variable("_tvp", "control_weight")
        next_margin = model.set_variable("_tvp", "next_margin")
        next_discount = model.set_variable("_tvp", "next_discount")
        model.set_rhs("x", step_casadi(self.problem, x, u))
        model.setup()

        mpc = do_mpc.controller.MPC(model)
        mpc.settings.n_horizon = T
        mpc.settings.t_step = self.problem.dt
        mpc.settings.state_discretization = "discrete"
        mpc.settings.store_full_solution = False
        mpc.settings.use_terminal_bounds = True
        mpc.settings.supress_ipopt_output()
        mpc.settings.nlpsol_opts.update(
            {"ipopt.tol": PEER_TOLERANCE, "ipopt.max_iter": self.max_iter}
        )

        state_cost = problem.state_cost_symbolic(x, reference)
        R = ca.DM(problem.weights.R)
        mpc.set_objective(
            lterm=state_weight * state_cost + control_weight * ca.bilin(R, u, u),
            mterm=state_weight * state_cost,
        )
        mpc.set_rterm(u=0.0)  # the shared problem charges no control changes
        mpc.bounds["lower", "_u", "u"] = problem.u_lower
        mpc.bounds["upper", "_u", "u"] = problem.u_upper
        lower, upper = problem.map_bounds(self.problem.x0_array)
        box_lower = np.r_[lower, -np.inf]  # the heading is free
        box_upper = np.r_[upper, np.inf]
        mpc.bounds["lower", "_x", "x"] = box_lower
        mpc.bounds["upper", "_x", "x"] = box_upper
        mpc.terminal_bounds["lower", "x"] = box_lower
        mpc.terminal_bounds["upper", "x"] = box_upper
        x_next = step_casadi(self.problem, x, u)
        radii = problem.obstacle_radii
        for j, distance in enumerate(obstacle_distances_casadi(problem.obstacle_centers, x_next)):
            mpc.set_nl_cons(
                f"obstacle_{j}",
                next_discount * (radii[j] + next_margin - distance),
                ub=0.0,
                soft_constraint=True,
                penalty_term_cons=float(problem.weights.slack_penalty),
            )

        tvp = mpc.get_tvp_template()
        # Node k's state is x_k: weight 0 at k = 0 (fixed), the weight of x_k after; the
        # terminal node T (mterm) has the last weight, the terminal term included.
        state_weights = np.r_[0.0, problem.state_weights]
        for k in range(T + 1):
            tvp["_tvp", k, "state_weight"] = state_weights[k]
            tvp["_tvp", k, "control_weight"] = problem.discounts[min(k, T - 1)]
            # Node k's constraint is on x_{k+1}, with its margin and discount.
            tvp["_tvp", k, "next_margin"] = problem.margins[min(k, T - 1)]
            tvp["_tvp", k, "next_discount"] = problem.discounts[min(k, T - 1)]
        self._tvp = tvp
        mpc.set_tvp_fun(lambda _t_now: self._tvp)
        with warnings.catch_warnings():
            # do-mpc's own bound check calls numpy on casadi values (a FutureWarning of
            # casadi 3.8 about do-mpc's code, not about this problem).
            warnings.filterwarnings("ignore", message=".*numpy function was called on a casadi")
            mpc.setup()
        self._mpc = mpc
        self.forget_warm_start()
        return None

    def forget_warm_start(self) -> None:
        """do-mpc's own start: its initial guess (the state everywhere, ``set_initial_guess``)
        and an empty history."""
        if self._mpc is None:
            return
        self._mpc.reset_history()
        self._mpc.x0 = self.problem.x0_array
        self._mpc.set_initial_guess()

    def on_fallback(self, result: StepResult) -> None:
        """After a failed solve, do-mpc would start again from its failed iterate; it
        starts from the plan the shared fallback policy applied instead (the previous
        plan shifted), or from its own initial guess when there is none."""
        if result.plan_states is not None and result.plan_controls is not None:
            self.start_from(result.plan_states, result.plan_controls)
        else:
            self.forget_warm_start()

    def start_from(self, states: FloatArray, controls: FloatArray) -> None:
        """Make a plan (states (T+1, 3), controls (T, 2)) do-mpc's next initial guess, with
        zero multipliers and the slacks the plan needs: do-mpc's ``opt_x_num`` as its
        documentation describes it ("the initial guess"), written instead of left as the
        last solution. For checks that the formulation is the shared one."""
        mpc, T = self._mpc, self.settings.horizon
        guess = mpc.opt_x_num
        for k in range(T + 1):
            guess["_x", k, 0, 0] = states[k]
        for k in range(T):
            guess["_u", k, 0] = controls[k]
        violation = self.cec.constraint_violation(states)  # of x_1 .. x_T, (T, n_obs)
        for k in range(T):
            for j in range(self.cec.n_obstacles):
                guess["_eps", k, 0, f"obstacle_{j}"] = self.cec.discounts[k] * violation[k, j]
        # do-mpc passes its last multipliers once it has solved (none before).
        for name in ("lam_x_num", "lam_g_num"):
            if hasattr(mpc, name):
                setattr(mpc, name, getattr(mpc, name) * 0.0)

    def solve(self, t: int, x: FloatArray, nominal: Nominal, times: StepTimes) -> PeerSolution:
        T = self.settings.horizon
        mpc = self._mpc
        with times.building():
            window = cec.horizon_references(self.problem, t, T)  # r_t .. r_{t+T}
            for k in range(T + 1):
                self._tvp["_tvp", k, "reference"] = window[k]
        with times.solving():
            try:
                mpc.make_step(np.asarray(x, dtype=float).reshape(STATE_DIM, 1))
            except RuntimeError as exc:  # an evaluation error inside the solver
                raise PeerSolveError(f"exception: {exc}", "exception") from exc
        stats = mpc.solver_stats
        status = str(stats.get("return_status", ""))
        iterations = int(stats.get("iter_count", -1))
        if not bool(stats.get("success", False)):
            raise PeerSolveError(status, status, iterations)
        solution = mpc.opt_x_num_unscaled
        states = np.array([np.asarray(solution["_x", k, 0, -1]).ravel() for k in range(T + 1)])
        controls = np.array([np.asarray(solution["_u", k, 0]).ravel() for k in range(T)])
        return PeerSolution(
            states=states,
            controls=controls,
            status=status,
            iterations=iterations,
        )
