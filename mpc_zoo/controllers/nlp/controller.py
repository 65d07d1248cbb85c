"""CEC as the full nonlinear program, solved by IPOPT or FATROP through CasADi: the controller.

This is the reference CEC controller: it solves exactly the finite-horizon problem of
:mod:`mpc_zoo.cec` (same cost, discounting, terminal term, noise-aware margins, exact-L1
slacks on the obstacle constraints, hard map bounds) without any linearisation, as the
multiple-shooting NLP of :mod:`mpc_zoo.controllers.nlp.transcription`, built once
(:func:`mpc_zoo.controllers.nlp.solver.build_nlp`) and re-evaluated each step.

Each step is warm-started from the previous solution shifted by one stage (primal for
both solvers, multipliers for IPOPT too); the first step starts from
:func:`mpc_zoo.cec.feasible_guess`.
"""

from __future__ import annotations

import warnings
from typing import Any, ClassVar

import numpy as np

from mpc_zoo import cec
from mpc_zoo.controllers import nlp_codegen
from mpc_zoo.controllers.base import Status, StepResult
from mpc_zoo.controllers.nlp.options import NLPOptions
from mpc_zoo.controllers.nlp.solver import (
    BufferedSolver,
    BuiltNLP,
    build_nlp,
    resolve_plugin_options,
)
from mpc_zoo.controllers.nlp.transcription import Layout, TerminalTerm
from mpc_zoo.controllers.planning import PlanningController, StepTimes
from mpc_zoo.controllers.setup import NLPSetup
from mpc_zoo.model import CONTROL_DIM, STATE_DIM, FloatArray, Problem


class NLPController(PlanningController):
    """Receding-horizon CEC as the full NLP (multiple shooting) with IPOPT or FATROP.

    Parameters
    ----------
    problem:
        The tracking problem (default: the course).
    preset:
        A :data:`mpc_zoo.cec.PRESETS` name or a :class:`~mpc_zoo.cec.CECSettings`.
    solver, rebuild_each_step, solver_options, max_iter, jit:
        The :class:`~mpc_zoo.controllers.nlp.options.NLPOptions` fields, checked and
        held as :attr:`options`.
    **cec_overrides:
        :class:`~mpc_zoo.cec.CECSettings` fields (horizon, Q, R, q, margin, ...).
    """

    name: ClassVar[str] = "nlp"
    setup: NLPSetup

    def __init__(
        self,
        problem: Problem | None = None,
        preset: str | cec.CECSettings = cec.DEFAULT_PRESET,
        solver: str = "ipopt",
        rebuild_each_step: bool = False,
        solver_options: dict[str, Any] | None = None,
        max_iter: int = 100,
        jit: bool | str = "auto",
        **cec_overrides: Any,
    ) -> None:
        super().__init__(problem, preset, cec_overrides)
        self.options = NLPOptions(
            solver=solver,
            rebuild_each_step=rebuild_each_step,
            solver_options={} if solver_options is None else solver_options,
            max_iter=max_iter,
            jit=jit,
        )
        self._compiler = self._choose_compiler()
        # The name says which solver this instance runs (one class serves three entries).
        self.name = f"nlp-{solver}" + ("-rebuild" if self.options.rebuild_each_step else "")  # type: ignore[misc]
        self.registry_name = self.name
        self._built: BuiltNLP | None = None
        self._forget_warm_start()
        self._build()
        if self.options.solver_options:
            self._probe_options()

    # -- building ----------------------------------------------------------------------
    def _plugin_options(self, warm: bool) -> dict[str, Any]:
        options = self.options
        return resolve_plugin_options(
            options.solver, warm, options.max_iter, options.solver_options
        )

    def _choose_compiler(self) -> str | None:
        jit = self.options.jit
        if jit is False or (jit == "auto" and self.options.rebuild_each_step):
            return None
        compiler = nlp_codegen.find_compiler()
        if compiler is None and jit is True:
            raise ValueError(
                "jit=True needs a C compiler ($CC, gcc or cc on the PATH) and none was found; "
                "pass jit='auto' or jit=False to use CasADi's SX virtual machine"
            )
        return compiler

    def extra_terminal_term(self) -> TerminalTerm | None:
        """A cost on x_T beside the shared problem's (None here: the problem's own terms
        only); a subclass that returns one also writes its parameters in
        :meth:`_fill_inputs`."""
        return None

    def nlp_reuse_key(self, plugin_options: dict[str, Any]) -> str | None:
        """A hash of everything this controller's NLP is built from, under which
        :func:`~mpc_zoo.controllers.nlp.solver.build_nlp` reuses an ``nlpsol`` built
        earlier in the process; None (here) builds afresh: these NLPs build in a second."""
        return None

    def _build(self) -> None:
        solver, jit = self.options.solver, self.options.jit
        options = self._plugin_options(warm=not self.options.rebuild_each_step)
        extra = self.extra_terminal_term()
        reuse = self.nlp_reuse_key(options)
        try:
            try:
                built = build_nlp(self.cec, solver, options, self._compiler, extra, reuse)
            except nlp_codegen.CompileError as exc:
                if jit is True:
                    raise ValueError(f"jit=True: compiling the NLP failed: {exc}") from exc
                warnings.warn(
                    f"compiling the {solver} NLP failed, using CasADi's SX virtual "
                    f"machine instead (slower; jit=False silences this): {exc}",
                    RuntimeWarning,
                    stacklevel=3,
                )
                self._compiler = None
                built = build_nlp(self.cec, solver, options, None, extra)
        except RuntimeError as exc:  # CasADi rejects an unknown plugin option here
            raise ValueError(
                f"could not build the {solver} NLP with solver_options="
                f"{self.options.solver_options} and jit={jit}: {exc}"
            ) from exc
        self._built = built
        self.setup = NLPSetup(
            setup_time=built.build_time,
            n_variables=built.layout.n_w,
            n_g=built.layout.n_g,
            compiled=built.compiled,
            compile_time=built.compile_time,
        )

    def _probe_options(self) -> None:
        """FATROP checks its options only when called, and IPOPT checks option values
        (say an HSL linear solver that is not installed) only then too: solve once so that
        a bad option fails here, as a settings error, rather than as failed steps later."""
        assert self._built is not None
        x = self.problem.x0_array
        self._fill_inputs(0, x, self._initial_guess(0, x))
        try:
            stats = self._built.call.solve()
        except RuntimeError as exc:
            raise ValueError(f"solver_options rejected by {self.options.solver}: {exc}") from exc
        status = str(stats.get("return_status", ""))
        if status == "Invalid_Option":
            raise ValueError(
                f"solver_options rejected by {self.options.solver} ({status}): "
                f"{self.options.solver_options}"
            )

    def _fill_inputs(self, t: int, x: FloatArray, guess: FloatArray) -> None:
        """Write the step's data into the solver's bound input arrays: the initial guess,
        the parameters (state and reference window) and the hard map bounds of
        :func:`mpc_zoo.cec.map_bounds` on the positions of x_1 .. x_T (the other variable
        bounds never change). The multipliers' initial guess is zero."""
        assert self._built is not None
        built = self._built
        call = built.call
        call.x0[:] = guess
        call.p[:STATE_DIM] = x
        window = slice(STATE_DIM, STATE_DIM * (built.layout.horizon + 1))
        call.p[window] = self.cec.reference_parameters(t)
        lower, upper = self.cec.map_bounds(x)
        call.lbx[built.layout.pos_index] = lower
        call.ubx[built.layout.pos_index] = upper
        if built.layout.core_g_index.size:
            call.lbg[built.layout.core_g_index] = -self.cec.core_allowance(x)
        call.lam_x0[:] = 0.0
        call.lam_g0[:] = 0.0

    @property
    def solver_function(self) -> Any:
        """The CasADi ``nlpsol`` Function in use (built once unless rebuilding)."""
        assert self._built is not None
        return self._built.call.function

    def on_rebind(self) -> None:
        self._build()

    def on_reset(self) -> None:
        super().on_reset()
        self._forget_warm_start()

    # -- warm start --------------------------------------------------------------------
    def _forget_warm_start(self) -> None:
        self._prev_w: FloatArray | None = None
        self._prev_lam_w: FloatArray | None = None
        self._prev_lam_g: FloatArray | None = None

    def _shifted_primal(self, values: FloatArray, lay: Layout) -> FloatArray:
        """The primal vector one stage on, the last control repeated and the last state
        rolled forward under it, so the guess stays dynamically consistent to its end."""
        out = values[lay.w_shift]
        T = lay.horizon
        x_last = values[lay.x_index[T]]
        u_last = values[lay.u_index[T - 1]]
        out[lay.x_index[T]] = self.cec.rollout(x_last, u_last[None, :])[1]
        return out

    def _initial_guess(self, t: int, x: FloatArray) -> FloatArray:
        assert self._built is not None
        lay = self._built.layout
        if self.options.rebuild_each_step:
            return np.zeros(lay.n_w)
        if self._prev_w is not None:
            guess = self._shifted_primal(self._prev_w, lay)
            guess[lay.x_index[0]] = x
            return guess
        start = self.cec.feasible_guess(t, x)
        return self._guess_from_plan(start.states, start.controls)

    def _guess_from_plan(self, states: FloatArray, controls: FloatArray) -> FloatArray:
        assert self._built is not None
        lay = self._built.layout
        guess = np.zeros(lay.n_w)
        guess[lay.x_index] = states
        guess[lay.u_index] = controls
        guess[lay.s_index] = self.cec.constraint_violation(states)
        return guess

    def _prepare(self, t: int, x: FloatArray) -> BuiltNLP:
        """Rebuild if asked to, then write the step's inputs and warm start."""
        if self.options.rebuild_each_step:
            self._build()
        built = self._built
        assert built is not None
        self._fill_inputs(t, x, self._initial_guess(t, x))
        warm_duals = self._prev_lam_w is not None and self._prev_lam_g is not None
        ipopt = self.options.solver == "ipopt"
        if ipopt and not self.options.rebuild_each_step and warm_duals:
            # lam_x holds the multipliers of the control, slack and map (position) bounds;
            # each sits at its variable's index, so the stage shift moves them all.
            assert self._prev_lam_w is not None and self._prev_lam_g is not None
            built.call.lam_x0[:] = self._prev_lam_w[built.layout.w_shift]
            built.call.lam_g0[:] = self._prev_lam_g[built.layout.g_shift]
        return built

    # -- one step ----------------------------------------------------------------------
    def _solve_once(self, call: BufferedSolver, times: StepTimes) -> tuple[bool, int, str]:
        """One solve on the current inputs: (success, iterations, the solver's status)."""
        try:
            with times.solving():
                stats = call.solve()
        except RuntimeError as exc:  # an evaluation error inside the solver is a failure too
            return False, -1, f"exception: {exc}"
        iterations = int(stats.get("iter_count", -1))
        solver_status = str(stats.get("return_status", ""))
        if self.options.solver == "fatrop":  # FATROP's own status is a bare integer flag
            solver_status = f"fatrop flag {solver_status} ({stats.get('unified_return_status')})"
        success = bool(stats.get("success", False)) and bool(np.all(np.isfinite(call.x)))
        return success, iterations, solver_status

    def _standstill_guess(self, x: FloatArray) -> FloatArray:
        """Standing at ``x`` for the whole horizon: with ``hard_obstacles`` a point that
        meets every hard row (the soft margins take their slack)."""
        assert self._built is not None
        T = self._built.layout.horizon
        states = np.repeat(np.asarray(x, dtype=float)[None, :], T + 1, axis=0)
        return self._guess_from_plan(states, np.zeros((T, CONTROL_DIM)))

    def compute(self, t: int, x: FloatArray) -> StepResult:
        times = StepTimes()
        with times.building():
            built = self._prepare(t, x)
        call, lay = built.call, built.layout
        success, iterations, solver_status = self._solve_once(call, times)
        rebuilding = self.options.rebuild_each_step
        if not success and self.cec.settings.hard_obstacles and not rebuilding:
            # A warm start that cuts through an obstacle can leave the solver at a point of
            # local infeasibility of the hard rows; standing still is always feasible, so
            # one retry from there, without multipliers, before falling back.
            with times.building():
                self._fill_inputs(t, x, self._standstill_guess(x))
            retried = self._solve_once(call, times)
            success, iterations = retried[0], iterations + max(retried[1], 0)
            solver_status = f"{solver_status}; retried standing still: {retried[2]}"
        w_opt = call.x.copy()  # the next solve overwrites call.x
        if not success:
            return self.fall_back(
                t,
                x,
                f"{self.options.solver} failed ({solver_status})",
                times,
                iterations=iterations,
                solver_status=solver_status,
            )
        self._prev_w = w_opt
        if self.options.solver == "ipopt":  # FATROP takes no multiplier warm start
            self._prev_lam_w = call.lam_x.copy()
            self._prev_lam_g = call.lam_g.copy()
        plan_states, plan_controls = w_opt[lay.x_index], w_opt[lay.u_index]
        self.keep_plan(t, plan_states, plan_controls)
        return times.apply(
            StepResult(
                control=plan_controls[0].copy(),
                status=Status.OK,
                iterations=iterations,
                plan_states=plan_states,
                plan_controls=plan_controls,
                solver_status=solver_status,
                info={
                    "cost": float(call.f[0]),
                    "max_slack": float(np.max(w_opt[lay.s_index], initial=0.0)),
                },
            )
        )

    def on_fallback(self, result: StepResult) -> None:
        # Forget the warm start: a failed solve's iterate is no better than the shifted
        # plan, which the next step starts from (shifted once more, as a solution would be).
        self._forget_warm_start()
        if result.plan_states is not None and result.plan_controls is not None:
            self._prev_w = self._guess_from_plan(result.plan_states, result.plan_controls)
