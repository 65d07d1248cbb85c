"""The CEC problem written in rockit (``rockit-meco``), solved by IPOPT or FATROP.

Written as rockit's documentation and examples recommend for MPC: an ``Ocp`` with
discrete dynamics (``ocp.set_next``), ``MultipleShooting(N=T)``, the data that changes
every step as parameters (the current state, the reference window on the control grid,
the map bounds), the objective as ``ocp.sum`` over the control grid, and the whole
problem turned once into a parametric CasADi Function with ``ocp.to_function`` that is
called each step with the new parameters and the previous plan as initial guess
(rockit's ``repeated_solve`` and ``car_example_parametric`` examples).

Same problem as :mod:`mpc_zoo.cec`: every weight, margin and bound comes from the shared
:class:`~mpc_zoo.cec.CECProblem`. The per-sample weights
(discounts, the terminal term, the slack weights, the margins) are grid parameters set
once with ``ocp.set_value``; sample 0 (the fixed current state) gets weight 0 and no
obstacle or map constraint, exactly as the shared problem charges nothing on ``x_0``.

Differences from the project NLP, none in the problem: rockit orders and scales the NLP
its own way, starts IPOPT from the primal guess only (rockit's Function takes no
multipliers, and IPOPT runs with its default barrier strategy and no warm-start
options), and builds the NLP from MX expressions (``expand`` turns them into SX for the
solver). FATROP runs through CasADi's ``fatrop`` plugin (``ocp.solver('fatrop')``):
rockit's own ``external_method('fatrop')`` imports ``fatropy``, which PyPI does not have.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np

from mpc_zoo import cec
from mpc_zoo.cec import Nominal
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

SOLVERS: tuple[str, ...] = ("ipopt", "fatrop")


class RockitController(PeerController):
    """Receding-horizon CEC written in rockit, called through ``ocp.to_function``.

    Parameters
    ----------
    problem, preset, **cec_overrides:
        As for :class:`~mpc_zoo.controllers.nlp.NLPController`.
    solver:
        ``"ipopt"`` or ``"fatrop"`` (CasADi's plugins, through ``ocp.solver``).
    max_iter:
        The solver's iteration limit; a solve that does not succeed falls back.
    """

    name: ClassVar[str] = "peer-rockit"

    def __init__(
        self,
        problem: Problem | None = None,
        preset: str | cec.CECSettings = PEER_DEFAULT_PRESET,
        solver: str = "ipopt",
        max_iter: int = 100,
        **cec_overrides: Any,
    ) -> None:
        if solver not in SOLVERS:
            raise ValueError(f"solver must be one of {', '.join(SOLVERS)}, got {solver!r}")
        if isinstance(max_iter, bool) or int(max_iter) != max_iter or max_iter < 1:
            raise ValueError(f"max_iter must be a positive integer, got {max_iter!r}")
        self.solver_name = solver
        self.max_iter = int(max_iter)
        self.name = f"peer-rockit-{solver}"  # type: ignore[misc]
        self._function: Any = None
        self._slack_guess: FloatArray | None = None
        super().__init__(problem, preset, **cec_overrides)
        self.registry_name = self.name

    def build(self) -> float | None:
        import casadi as ca
        from rockit import MultipleShooting, Ocp

        problem = self.cec
        T, n_obs = self.settings.horizon, problem.n_obstacles
        # The dynamics are discrete, so the horizon's length only sets rockit's time grid.
        ocp = Ocp(T=T * self.problem.dt)
        x = ocp.state(STATE_DIM)
        u = ocp.control(CONTROL_DIM)
        # One slack per obstacle and sample (sample 0 is unused: x_0 is fixed).
        slack = ocp.variable(n_obs, grid="control", include_last=True)
        ocp.set_next(x, step_casadi(self.problem, x, u))

        x_now = ocp.parameter(STATE_DIM)
        reference = ocp.parameter(STATE_DIM, grid="control", include_last=True)
        map_lower = ocp.parameter(2)
        map_upper = ocp.parameter(2)
        state_weight = ocp.parameter(1, grid="control", include_last=True)
        control_weight = ocp.parameter(1, grid="control")
        slack_weight = ocp.parameter(1, grid="control", include_last=True)
        margin = ocp.parameter(1, grid="control", include_last=True)

        ocp.add_objective(
            ocp.sum(
                state_weight * problem.state_cost_symbolic(x, reference)
                + slack_weight * ca.sum1(slack),
                include_last=True,
            )
        )
        R = ca.DM(problem.weights.R)
        ocp.add_objective(ocp.sum(control_weight * ca.bilin(R, u, u)))
        ocp.subject_to(ocp.at_t0(x) == x_now)
        ocp.subject_to(problem.u_lower <= (u <= problem.u_upper))
        # Sample 0's slacks have no cost and no constraint of their own: bounded at 0
        # too, so that they are not a free direction for the solver.
        ocp.subject_to(slack >= 0)
        radii = problem.obstacle_radii
        for j, distance in enumerate(obstacle_distances_casadi(problem.obstacle_centers, x)):
            ocp.subject_to(distance + slack[j] >= radii[j] + margin, include_first=False)
        ocp.subject_to(map_lower <= (x[:2] <= map_upper), include_first=False)
        ocp.method(MultipleShooting(N=T))
        ocp.solver(self.solver_name, self._solver_options())

        # Sample k of a grid parameter belongs to x_k (and u_k); the shared weights of
        # x_{i+1} sit at sample i + 1.
        ocp.set_value(state_weight, np.r_[0.0, problem.state_weights])
        ocp.set_value(control_weight, problem.discounts)
        ocp.set_value(slack_weight, np.r_[0.0, problem.slack_weights])
        ocp.set_value(margin, np.r_[0.0, problem.margins])
        # Placeholders: rockit wants a value for every parameter, even those the Function
        # takes as inputs.
        ocp.set_value(x_now, self.problem.x0_array)
        ocp.set_value(reference, np.zeros((STATE_DIM, T + 1)))
        lower, upper = problem.map_bounds(self.problem.x0_array)
        ocp.set_value(map_lower, lower)
        ocp.set_value(map_upper, upper)

        states = ocp.sample(x, grid="control")[1]
        controls = ocp.sample(u, grid="control-")[1]
        slacks = ocp.sample(slack, grid="control")[1]
        self._function = ocp.to_function(
            f"cec_rockit_{self.solver_name}",
            [
                ocp.value(x_now),
                ocp.sample(reference, grid="control")[1],
                ocp.value(map_lower),
                ocp.value(map_upper),
                states,
                controls,
                slacks,
            ],
            [states, controls, slacks, ocp.value(ocp.objective)],
        )
        return None

    def _solver_options(self) -> dict[str, Any]:
        common = {"expand": True, "print_time": False, "error_on_fail": False}
        plugin = {"print_level": 0, "tol": PEER_TOLERANCE, "max_iter": self.max_iter}
        if self.solver_name == "ipopt":
            return {**common, "ipopt": {**plugin, "sb": "yes"}}
        return {**common, "structure_detection": "auto", "debug": False, "fatrop": plugin}

    def forget_warm_start(self) -> None:
        self._slack_guess = None

    def solve(self, t: int, x: FloatArray, nominal: Nominal, times: StepTimes) -> PeerSolution:
        T = self.settings.horizon
        with times.building():
            if self._slack_guess is None:
                slack_guess = np.zeros((self.cec.n_obstacles, T + 1))
            else:  # the previous slacks, shifted one sample like the plan
                slack_guess = np.concatenate(
                    [self._slack_guess[:, 1:], self._slack_guess[:, -1:]], axis=1
                )
            # Sample 0 of the reference is weighted 0 (x_0 is fixed); any finite value does.
            references = np.empty((STATE_DIM, T + 1))
            references[:, 1:] = self.cec.reference_parameters(t).reshape(T, STATE_DIM).T
            references[:, 0] = references[:, 1]
            lower, upper = self.cec.map_bounds(x)
            args = (x, references, lower, upper, nominal.states.T, nominal.controls.T, slack_guess)
        with times.solving():
            try:
                states, controls, slacks, cost = self._function(*args)
            except RuntimeError as exc:  # an evaluation error inside the solver
                raise PeerSolveError(f"exception: {exc}", "exception") from exc
        stats = self._function.stats()
        status = str(stats.get("return_status", ""))
        if self.solver_name == "fatrop":  # FATROP's own status is a bare integer flag
            status = f"fatrop flag {status} ({stats.get('unified_return_status')})"
        iterations = int(stats.get("iter_count", -1))
        if not bool(stats.get("success", False)):
            raise PeerSolveError(status, status, iterations)
        self._slack_guess = np.array(slacks)
        return PeerSolution(
            states=np.array(states).T,
            controls=np.array(controls).T,
            status=status,
            iterations=iterations,
            cost=float(cost),
        )
