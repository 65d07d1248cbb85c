"""What every peer controller shares: the plan bookkeeping of a receding-horizon peer on
the project's one CEC problem, and the conventions its numbers follow.

A peer reads every number of the problem from :class:`mpc_zoo.cec.CECProblem`
(``self.cec``), never from copied formulas, so that a change to the shared problem
reaches the peers too. Indexing follows :mod:`mpc_zoo.cec`: stage ``i = 0 .. T-1``
charges the control ``u_i`` and the predicted state ``x_{i+1}``, both discounted by
``gamma^i``; ``cec.state_weights[i]``, ``cec.slack_weights[i]`` and ``cec.margins[i]``
belong to ``x_{i+1}``, the terminal term folded into the last state weight.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from mpc_zoo import cec
from mpc_zoo.cec import Nominal
from mpc_zoo.controllers.base import ControllerError, Status, StepResult
from mpc_zoo.controllers.planning import PlanningController, StepTimes
from mpc_zoo.controllers.setup import PeerSetup
from mpc_zoo.model import CONTROL_DIM, STATE_DIM, FloatArray, Problem

PEERS_INSTALL_HINT = 'pip install -e ".[peers]"'
"""How to install the pip-installable peers (rockit, do-mpc)."""

PEER_TOLERANCE = 1e-5
"""Convergence tolerance given to every peer's NLP solver: the project NLP's (1e-5 on the
KKT error), so that the timings compare solves of equal accuracy."""

PEER_DEFAULT_PRESET = "sigma-margin"
"""The peers' default CEC preset. The project's default ("tuned") has a heading-aware margin
and hard obstacle rows, which no peer writes (:meth:`PeerController._check_supported`), so a
peer row of a study solves the problem of "sigma-margin": the same weights, horizon and
slack, with the fixed two-step margin. Compare a peer with a project controller built with
the same preset (``studies.peers.versus`` does)."""


@dataclass
class PeerSolution:
    """A toolkit's plan for one step."""

    states: FloatArray
    """x_0 .. x_T as the toolkit predicts them, (T+1, 3)."""
    controls: FloatArray
    """u_0 .. u_{T-1}, (T, 2)."""
    status: str
    iterations: int = -1
    cost: float | None = None
    """The toolkit's own objective value (its formulation, not the shared one)."""
    info: dict[str, float] = field(default_factory=dict)
    """Further figures for the step's ``info``."""


class PeerSolveError(RuntimeError):
    """The toolkit returned no usable plan for this step."""

    def __init__(self, message: str, status: str = "", iterations: int = -1) -> None:
        super().__init__(message)
        self.status = status or message
        self.iterations = iterations


class PeerController(PlanningController):
    """A receding-horizon peer: the shared problem, plan and failure policy
    (:class:`~mpc_zoo.controllers.planning.PlanningController`) around a toolkit.

    Subclasses build their toolkit's solver in :meth:`build` (timed into the set-up's
    ``setup_time``, apart from step time) and solve one step in
    :meth:`solve`, timing their own spans with the :class:`StepTimes` they are given and
    returning the plan or raising :class:`PeerSolveError`.
    """

    name: ClassVar[str] = "peer"
    setup: PeerSetup

    def __init__(
        self,
        problem: Problem | None = None,
        preset: str | cec.CECSettings = PEER_DEFAULT_PRESET,
        **cec_overrides: Any,
    ) -> None:
        super().__init__(problem, preset, cec_overrides)
        self._check_supported()
        self._timed_build()

    def _check_supported(self) -> None:
        """The peers take one margin per predicted state (``cec.margins``); a margin that
        depends on the heading (a settings option of the shared problem) is not written
        in any toolkit here, so it is refused rather than silently dropped."""
        margin_model = getattr(self.cec, "margin_model", None)
        if margin_model is not None and getattr(margin_model, "heading_aware", False):
            raise ControllerError(
                f"{self.name} supports stage margins only, not a heading-aware margin"
            )
        if self.cec.settings.hard_obstacles:
            raise ControllerError(
                f"{self.name} softens its obstacle constraints as the shared problem does, "
                "but does not write the hard obstacle rows of hard_obstacles=True"
            )

    # -- to implement ------------------------------------------------------------------
    def build(self) -> float | None:
        """Build the toolkit's solver for ``self.cec``; the seconds it spent generating and
        compiling C code (:attr:`PeerSetup.compile_time
        <mpc_zoo.controllers.setup.PeerSetup.compile_time>`), None if it compiles none."""
        raise NotImplementedError

    def solve(self, t: int, x: FloatArray, nominal: Nominal, times: StepTimes) -> PeerSolution:
        """Solve step ``t`` from ``x``, starting from ``nominal``."""
        raise NotImplementedError

    def forget_warm_start(self) -> None:
        """Drop whatever warm start the toolkit keeps of its own."""

    # -- the shared machinery ----------------------------------------------------------
    def _timed_build(self) -> None:
        start = time.perf_counter()
        compile_time = self.build()
        self.setup = PeerSetup(setup_time=time.perf_counter() - start, compile_time=compile_time)

    def on_rebind(self) -> None:
        self._check_supported()
        self._timed_build()

    def on_reset(self) -> None:
        super().on_reset()
        self.forget_warm_start()

    def on_fallback(self, result: StepResult) -> None:
        self.forget_warm_start()

    def compute(self, t: int, x: FloatArray) -> StepResult:
        times = StepTimes()
        nominal = self.nominal(t, x)
        try:
            solution = self.solve(t, x, nominal, times)
        except PeerSolveError as exc:
            return self.fall_back(
                t,
                x,
                f"{self.name} failed ({exc})",
                times,
                iterations=exc.iterations,
                solver_status=exc.status,
            )
        T = self.settings.horizon
        toolkit_states = np.asarray(solution.states, dtype=float).reshape(T + 1, STATE_DIM)
        controls = np.asarray(solution.controls, dtype=float).reshape(T, CONTROL_DIM)
        if not (np.all(np.isfinite(toolkit_states)) and np.all(np.isfinite(controls))):
            return self.fall_back(
                t,
                x,
                f"{self.name} returned a non-finite plan",
                times,
                iterations=solution.iterations,
                solver_status=solution.status,
            )
        # The plan is the shared model's rollout of the toolkit's controls, as for the
        # project's own controllers: one RTI iteration leaves gaps between the toolkit's
        # states and its dynamics, which the rollout closes. The gap is reported: for a
        # converged solve it shows that the toolkit's model is the project's.
        states = self.cec.rollout(x, controls)
        info = {**solution.info, "dynamics_gap": float(np.max(np.abs(toolkit_states - states)))}
        if solution.cost is not None:
            info["cost"] = solution.cost
        self.keep_plan(t, states, controls)
        result = StepResult(
            control=controls[0].copy(),
            status=Status.OK,
            iterations=solution.iterations,
            plan_states=states,
            plan_controls=controls,
            solver_status=solution.status,
            info=info,
        )
        return times.apply(result)


def obstacle_distances_casadi(centers: FloatArray, x: Any) -> list[Any]:
    """Distance from the position of ``x`` to each obstacle centre, as CasADi expressions
    (the shared constraint is ``distance + slack >= radius + margin``)."""
    import casadi as ca

    return [ca.sqrt((x[0] - cx) ** 2 + (x[1] - cy) ** 2) for cx, cy in centers.tolist()]
