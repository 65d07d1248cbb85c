"""CEC by successive linearisation: sparse QPs, as the real-time iteration or full SQP.

The optimal control problem is the one of :mod:`mpc_zoo.cec` (the NLP controller solves the
same one). At every control step it is linearised about a nominal trajectory, the previous
plan shifted by one step and rolled out from the measured state (the first step starts
from :func:`mpc_zoo.cec.feasible_guess`), which gives the QP in
``z = (u_0..u_{T-1}, x_1..x_T, s)``:

- dynamics ``x_{i+1} = f(xb_i, ub_i) + A_i (x_i - xb_i) + B_i (u_i - ub_i)`` with ``x_0`` the
  measured state and ``A_i, B_i`` from :func:`mpc_zoo.model.jacobians`;
- Gauss-Newton cost, weight ``c_i = gamma^i`` (plus ``terminal_weight * gamma^T`` on x_T):
  residuals ``sqrt(Q) (p_{i+1} - r_{t+i+1})``, ``sqrt(R) u_i`` and the heading residual
  ``sqrt(q) (1 - cos(theta - alpha))`` linearised at the nominal heading (derivative
  ``sqrt(q) sin(theta - alpha)``), so the angle term ``q (1 - cos)^2`` is exact at the
  nominal point with its exact gradient;
- control bounds ``u_min <= u_i <= u_max``;
- each obstacle constraint as the tangent half-space at the projection of the nominal
  predicted point onto the circle inflated by its margin
  (:func:`mpc_zoo.cec.obstacle_halfspace`), ``n' p_{i+1} + s_{ij} >= b_{ij}``, ``s >= 0``,
  charged ``gamma^i * slack_penalty * s_{ij}`` (the exact L1 penalty of the NLP), so every
  QP is feasible;
- hard map bounds ``lower <= p_{i+1} <= upper``, one row per axis and predicted position,
  with ``(lower, upper) = cec.map_bounds(problem, settings, x)`` at the measured state:
  the map shrunk by ``map_margin``, widened to contain the current position. ``v = 0``
  with the nominal's turn rates keeps every linearised p_{i+1} at the measured position
  (the nominal is rolled out from it), so the QP stays feasible when noise has pushed the
  robot out of the map (or inside the margin).

``mode="rti"`` solves one QP per control step and applies its first control (the real-time
iteration). ``mode="sqp"`` iterates, each QP linearised about the last iterate, with a
backtracking line search on the exact L1 merit function :func:`mpc_zoo.cec.objective`
(nothing for the map: its bounds are hard in every QP) until the step ``max |du|`` falls
below ``tol`` or the model's predicted decrease is negligible, or ``max_sqp_iter`` QPs
have been solved.

The linearisation itself is the shared one, :meth:`mpc_zoo.cec.CECProblem.linearise`;
:class:`mpc_zoo.controllers.qp.fill.QPFill` translates its :class:`~mpc_zoo.cec.LinearisedQP`
into the triplets of the QP. The sparsity pattern is fixed at construction
(:mod:`mpc_zoo.controllers.qp.structure`, the Jacobians' pattern from
:func:`mpc_zoo.cec.jacobian_structure`); a step only writes numbers into preallocated
triplet arrays and hands them to the backend (:mod:`mpc_zoo.controllers.qp.backends`),
which gathers them into its own CSC data arrays. With ``fill="auto"`` (the default) and
the OSQP or Clarabel backend, one compiled C call
(:mod:`mpc_zoo.controllers.qp.compiled_fill`) does the linearisation, the fill and those
gathers in place, with numbers equal to the numpy path's bit for bit (checked when it is
built); the plans' rollouts run in it too.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mpc_zoo.cec import DEFAULT_PRESET, CECSettings, Nominal
from mpc_zoo.controllers.base import ControllerError, Status, StepResult
from mpc_zoo.controllers.planning import PlanningController, StepTimes
from mpc_zoo.controllers.qp.backends import QPBackend, backend_class, make_backend
from mpc_zoo.controllers.qp.compiled_fill import CompiledFill, compiled_fill
from mpc_zoo.controllers.qp.fill import QPFill
from mpc_zoo.controllers.qp.structure import QPResult
from mpc_zoo.controllers.setup import QPSetup
from mpc_zoo.model import FloatArray, Problem
from mpc_zoo.validation import MAX_QP_ITERATIONS, MAX_SOLVER_ITERATIONS, integer, real

MODES: tuple[str, ...] = ("rti", "sqp")
FILLS: tuple[str, ...] = ("auto", "compiled", "numpy")
"""How the QP's numbers are written at each step: ``numpy`` (:class:`QPFill`, then the
backend's own gathers), ``compiled`` (:mod:`mpc_zoo.controllers.qp.compiled_fill`: one C call
into the backend's arrays, the same numbers bit for bit; an error where it is not
available) or ``auto`` (compiled where available, else numpy)."""

ARMIJO = 1e-4
MIN_STEP = 2.0**-12


@dataclass
class _Iterate:
    """Where the step's QP iterations stand."""

    nominal: Nominal
    merit: float = math.nan
    qp_solves: int = 0
    qp_iterations: int = 0
    accepted: int = 0
    outcome: str = ""
    statuses: list[str] = field(default_factory=list)
    last: QPResult | None = None
    failed: bool = False


@dataclass(frozen=True)
class SQPOptions:
    """The options of :class:`SQPController` beside the CEC settings, checked and held as
    ``controller.options``."""

    mode: str = "rti"
    """One of :data:`MODES`: ``"rti"``, one QP per step (the real-time iteration), or
    ``"sqp"``, QPs with a line search until converged."""
    backend: str = "osqp"
    """The QP backend's name (:mod:`mpc_zoo.controllers.qp.backends`); an unknown or
    uninstalled one is refused, listing those installed."""
    tol: float = 1e-6
    """Full SQP's convergence tolerance on the step ``max |du|`` (> 0)."""
    max_sqp_iter: int = 30
    """Most QPs one full-SQP step solves (in ``1 .. MAX_SOLVER_ITERATIONS``)."""
    qp_tol: float | None = None
    """The QP solver's tolerance (> 0); None takes the backend's default for the mode
    (:attr:`SQPController.qp_tol` is the one in use)."""
    qp_max_iter: int | None = None
    """The QP solver's iteration limit (in ``1 .. MAX_QP_ITERATIONS``); None keeps the
    backend's."""
    fill: str = "auto"
    """How each step's QP is written, one of :data:`FILLS`."""

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        # an unknown or uninstalled backend is a ValueError listing the installed ones
        backend_class(self.backend)
        # Frozen: the checked values are stored past the dataclass's __setattr__.
        checked = object.__setattr__
        checked(self, "tol", real(self.tol, "tol", 0.0, low_open=True))
        # The caps bound one step's time (mpc_zoo.validation); checked before the QP is built.
        max_sqp_iter = integer(self.max_sqp_iter, "max_sqp_iter", 1, MAX_SOLVER_ITERATIONS)
        checked(self, "max_sqp_iter", max_sqp_iter)
        if self.qp_tol is not None:
            checked(self, "qp_tol", real(self.qp_tol, "qp_tol", 0.0, low_open=True))
        if self.qp_max_iter is not None:
            qp_max_iter = integer(self.qp_max_iter, "qp_max_iter", 1, MAX_QP_ITERATIONS)
            checked(self, "qp_max_iter", qp_max_iter)
        if self.fill not in FILLS:
            raise ValueError(f"fill must be one of {FILLS}, got {self.fill!r}")


class SQPController(PlanningController):
    """Successive-linearisation CEC on sparse QPs (RTI or full SQP)."""

    name = "sqp"
    setup: QPSetup

    def __init__(
        self,
        problem: Problem | None = None,
        preset: str | CECSettings = DEFAULT_PRESET,
        *,
        mode: str = "rti",
        backend: str = "osqp",
        tol: float = 1e-6,
        max_sqp_iter: int = 30,
        qp_tol: float | None = None,
        qp_max_iter: int | None = None,
        fill: str = "auto",
        **cec_overrides: Any,
    ) -> None:
        super().__init__(problem, preset, cec_overrides)
        self.options = SQPOptions(
            mode=mode,
            backend=backend,
            tol=tol,
            max_sqp_iter=max_sqp_iter,
            qp_tol=qp_tol,
            qp_max_iter=qp_max_iter,
            fill=fill,
        )
        options = self.options
        # The backend's own default for the mode where none is given: loose enough for
        # real time in RTI, tight in SQP so that the step norm can converge below ``tol``.
        qp_tol = options.qp_tol
        if qp_tol is None:
            qp_tol = backend_class(options.backend).default_tol[options.mode]
        self.qp_tol = float(qp_tol)
        """The QP solver's tolerance in use."""
        self._build()

    # -- construction ------------------------------------------------------------------
    def _build(self) -> None:
        start = time.perf_counter()
        self._qp = QPFill(self.cec)
        self.structure = self._qp.structure
        self._layout = self._qp.layout
        self._backend: QPBackend = make_backend(
            self.options.backend, self.structure, tol=self.qp_tol, max_iter=self.options.qp_max_iter
        )
        # Solver set-up (OSQP's setup and factorisation, Clarabel's solver object) on a
        # representative instance, so that it is a one-off cost and not the first step's.
        x0 = self.problem.x0_array
        self._backend.prepare(
            self._qp.fill(self.cec.linearise(0, x0, self.cec.feasible_guess(0, x0)))
        )
        self._compiled = self._compiled_fill()
        self._u_lower, self._u_upper = self.problem.u_lower, self.problem.u_upper
        self._last_z: FloatArray | None = None
        self.setup = QPSetup(
            setup_time=time.perf_counter() - start,
            n_variables=self.structure.n,
            n_rows=self.structure.m,
            nnz_P=self.structure.nnz_P,
            nnz_A=self.structure.nnz_A,
            compiled_fill=self._compiled is not None,
        )

    def _compiled_fill(self) -> CompiledFill | None:
        """The compiled fill bound to the backend's arrays, per :data:`FILLS`."""
        if self.options.fill == "numpy":
            return None
        gathers = self._backend.bind()
        compiled = None if gathers is None else compiled_fill(self._qp, self.cec, gathers)
        if compiled is None and self.options.fill == "compiled":
            raise ControllerError(
                f"fill='compiled' is not available for backend {self.options.backend!r} here "
                "(it needs a native backend that binds its arrays, a C compiler, the obstacle rows "
                "of fixed margins or of the default preset, and numbers equal to the numpy "
                "fill's)"
            )
        return compiled

    def on_rebind(self) -> None:
        self._build()

    def rollout(self, x: FloatArray, controls: FloatArray) -> FloatArray:
        if self._compiled is not None:
            return self._compiled.rollout(x, controls)
        return self.cec.rollout(x, controls)

    def on_reset(self) -> None:
        super().on_reset()
        self._last_z = None
        # Cold start, so that an episode does not depend on the one before.
        self._backend.reset()

    # -- one QP ------------------------------------------------------------------------
    def _solve_about(self, t: int, x: FloatArray, nominal: Nominal, times: StepTimes) -> QPResult:
        """Fill the QP linearised about ``nominal`` and solve it."""
        if self._compiled is not None:
            with times.building():
                self._compiled.fill(t, x, nominal.states, nominal.controls)
            result = self._backend.solve_bound(self._qp.q)
        else:
            with times.building():
                data = self._qp.fill(self.cec.linearise(t, x, nominal))
            result = self._backend.solve(data)
        # The backend's own spans (perf_counter): converting the data, calling the solver.
        times.build += result.prep_time
        times.solve += result.solve_time
        if not math.isnan(result.reported_time):
            times.add_reported(result.reported_time)
        return result

    def _controls_of(self, z: FloatArray) -> FloatArray:
        # The QP meets the bounds to its tolerance only; the plan must lie inside U.
        # np.clip's numbers (max, then min) without its Python-level dispatch.
        return np.minimum(np.maximum(z[self._layout.U], self._u_lower), self._u_upper)

    def merit(self, t: int, x: FloatArray, controls: FloatArray) -> float:
        """The exact L1 merit, :func:`mpc_zoo.cec.objective`. The map bounds add nothing:
        they are hard bounds of every QP, so no QP step leaves them."""
        return self.cec.objective(t, x, controls)

    def solve_linearised(
        self, t: int, x: Any, nominal_states: Any, nominal_controls: Any
    ) -> StepResult:
        """Build and solve the QP linearised about the given nominal trajectory.

        ``nominal_states`` (T+1, 3) gives the linearisation points ``xb_0 .. xb_T``
        (``xb_0`` linearises the first step, ``xb_1 .. xb_T`` the cost, the heading
        residual and the obstacle half-spaces), ``nominal_controls`` (T, 2) ``ub_i``.
        ``x`` is the initial state. The result's ``plan_states`` are the QP's own
        (linearised) predictions, which keep to the hard map bounds
        :func:`mpc_zoo.cec.map_bounds` at ``x`` (to the QP's tolerance); a failed QP
        returns the nominal controls (FALLBACK).
        The controller's plan and warm start across steps are left untouched.
        """
        x, nominal = self.given_nominal(x, nominal_states, nominal_controls)
        times = StepTimes()
        res = self._solve_about(int(t), x, nominal, times)
        if not res.ok or res.x is None:
            return self.nominal_returned(
                nominal,
                f"QP failed ({res.status})",
                times,
                iterations=res.iterations,
                solver_status=res.status,
            )
        z = res.x
        plan = self._controls_of(z)
        return times.apply(
            StepResult(
                control=plan[0].copy(),
                status=Status.OK,
                iterations=res.iterations,
                plan_controls=plan,
                plan_states=np.vstack([x, z[self._layout.X]]),
                solver_status=res.status,
                info={
                    "qp_objective": self._qp.objective(z),
                    "max_slack": float(np.max(z[self._layout.S], initial=0.0)),
                },
            )
        )

    # -- one control step --------------------------------------------------------------
    def compute(self, t: int, x: FloatArray) -> StepResult:
        times = StepTimes()
        with times.building():
            start = self.nominal(t, x)
            if self._last_z is not None:
                # Primal only: a shifted dual start measured slower (OSQP took ~3x the
                # iterations of a primal-only warm start over an episode).
                self._backend.set_warm_start(self._last_z[self._layout.var_shift], None)
        mode = self.options.mode
        it = _Iterate(nominal=start, outcome="max_sqp_iter" if mode == "sqp" else "rti")
        while it.qp_solves < self.options.max_sqp_iter:
            it.qp_solves += 1
            res = self._solve_about(t, x, it.nominal, times)
            it.qp_iterations += max(res.iterations, 0)
            it.statuses.append(res.status)
            if not res.ok or res.x is None:
                it.failed, it.outcome = True, "qp_failed"
                break
            it.last = res
            if mode == "rti":
                self._accept(x, it, self._controls_of(res.x))
                break
            if self._sqp_iteration(t, x, it, res):
                break
        if it.last is not None:
            self._last_z = it.last.x
        return self._step_result(t, x, start, it, times)

    def _accept(self, x: FloatArray, it: _Iterate, controls: FloatArray) -> None:
        it.nominal = Nominal(self.rollout(x, controls), controls, "given")
        it.accepted += 1

    def _sqp_iteration(self, t: int, x: FloatArray, it: _Iterate, res: QPResult) -> bool:
        """One full-SQP iteration after a solved QP: the convergence test, then a
        backtracking line search on the L1 merit. True when the iteration is over."""
        assert res.x is not None
        controls = it.nominal.controls
        new_controls = self._controls_of(res.x)
        if math.isnan(it.merit):
            it.merit = self.merit(t, x, controls)
        qp_value = self._qp.objective(res.x)
        predicted = self._qp.objective(self._qp.point(it.nominal)) - qp_value
        du = new_controls - controls
        step_norm = float(np.max(np.abs(du)))
        # Below the QP's own accuracy the predicted decrease is noise: the model cannot
        # improve the nominal any further, which is convergence to that accuracy.
        if step_norm <= self.options.tol or predicted <= self.qp_tol * (1.0 + abs(qp_value)):
            it.outcome = "converged"
            if step_norm > 0:
                self._accept(x, it, new_controls)
                it.merit = self.merit(t, x, new_controls)
            return True
        alpha = 1.0
        trial_merit = math.inf
        while alpha >= MIN_STEP:
            trial_merit = self.merit(t, x, controls + alpha * du)
            if trial_merit <= it.merit - ARMIJO * alpha * max(predicted, 0.0):
                break
            alpha *= 0.5
        if alpha < MIN_STEP:
            it.outcome = "line_search_stalled"
            return True
        self._accept(x, it, controls + alpha * du)
        it.merit = trial_merit
        self._backend.set_warm_start(res.x, res.y)
        if alpha * step_norm <= self.options.tol:
            it.outcome = "converged"
            return True
        return False

    def _step_result(
        self, t: int, x: FloatArray, start: Nominal, it: _Iterate, times: StepTimes
    ) -> StepResult:
        status_text = f"{self.options.backend}: {it.statuses[-1] if it.statuses else 'not solved'}"
        if self.options.mode == "sqp":
            status_text += f"; sqp: {it.outcome}"
        info: dict[str, float] = {
            "sqp_iterations": float(it.qp_solves),
            "accepted_steps": float(it.accepted),
        }
        if it.last is not None and it.last.x is not None:
            slacks = it.last.x[self._layout.S]
            if slacks.size:
                info["max_slack"] = max(float(slacks.max()), 0.0)
                info["first_stage_slack"] = max(float(slacks[0].max()), 0.0)
            else:
                info["max_slack"] = info["first_stage_slack"] = 0.0
        if it.failed and it.accepted == 0:
            return self.fall_back(
                t,
                x,
                "QP failed",
                times,
                iterations=it.qp_iterations,
                solver_status=status_text,
                info=info,
            )
        plan = it.nominal
        self.keep_plan(t, plan.states, plan.controls)
        if self.options.mode == "sqp":
            info["merit"] = (
                it.merit if not math.isnan(it.merit) else self.merit(t, x, plan.controls)
            )
        message = ""
        if it.failed:
            message = "a later SQP iteration's QP failed: last accepted iterate applied"
        return times.apply(
            StepResult(
                control=plan.controls[0].copy(),
                status=Status.FALLBACK if it.failed else Status.OK,
                iterations=it.qp_iterations,
                plan_states=plan.states,
                plan_controls=plan.controls.copy(),
                solver_status=status_text,
                message=message,
                info=info,
            )
        )
