"""CEC as the full nonlinear program, solved by IPOPT or FATROP through CasADi.

This is the reference CEC controller: it solves exactly the finite-horizon problem of
:mod:`mpc_zoo.cec` (same cost, discounting, terminal term, noise-aware margins, exact-L1
slacks on the obstacle constraints, hard map bounds) without any linearisation.

Transcription: multiple shooting, the decision variables ordered stage by stage::

    w = [x_0, u_0 | x_1, u_1, s_1 | ... | x_{T-1}, u_{T-1}, s_{T-1} | x_T, s_T]

where ``s_k`` holds one slack per obstacle for ``x_k``. The stage ordering is what
FATROP's structure detection needs (every constraint touches one stage, or two
neighbouring ones for the dynamics), and it costs IPOPT nothing. The current state and
the reference window ``r_{t+1} .. r_{t+T}`` are parameters, so the solver is built once
(``nlpsol`` on an SX expansion) and only re-evaluated each step.

The map bounds are hard bounds on the positions of ``x_1 .. x_T``, given as simple
variable bounds (``lbx``/``ubx``, no constraint rows and no slack): they depend on the
current state (:func:`mpc_zoo.cec.map_bounds` widens the map to contain the current
position), and being solver inputs rather than parameters they are filled in each step
without rebuilding anything.

The costs and constraints are the symbolic ones of
:class:`mpc_zoo.cec_problem.CECProblem`; this module only lays them out as one NLP. Each
step is warm-started from the previous solution shifted by one stage (primal for both
solvers, multipliers for IPOPT too); the first step starts from
:func:`mpc_zoo.cec.feasible_guess`.

Per step, the solver is evaluated through a ``FunctionBuffer`` bound once to numpy
arrays (:class:`_BufferedSolver`), and by default on the NLP's functions compiled to C
once per machine (:mod:`mpc_zoo.controllers.nlp_codegen`).
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from mpc_zoo import cec
from mpc_zoo.cec_problem import CECProblem
from mpc_zoo.controllers import nlp_codegen
from mpc_zoo.controllers.base import Status, StepResult, stage_shift_index
from mpc_zoo.controllers.planning import PlanningController, StepTimes
from mpc_zoo.model import CONTROL_DIM, STATE_DIM, FloatArray, Problem
from mpc_zoo.validation import MAX_SOLVER_ITERATIONS, flag, integer

SOLVERS: tuple[str, ...] = ("ipopt", "fatrop")

# Tolerances: 1e-5 on the KKT error is far below what matters for the applied control
# (the motion noise is 0.04 m a step) and saves an iteration or two over 1e-6.
_IPOPT_DEFAULTS: dict[str, Any] = {
    "print_level": 0,
    "sb": "yes",
    "tol": 1e-5,
    "acceptable_tol": 1e-4,
    "acceptable_iter": 5,
    "mu_strategy": "adaptive",
    # MUMPS re-analyses the KKT matrix at every call; its scaling passes are the largest
    # part of that on a problem this small and this well scaled (-0.2 ms a step).
    "mumps_permuting_scaling": 0,
    "mumps_scaling": 0,
}
# A warm-started interior-point method should start close to the boundary instead of
# pushing the previous (already good) iterate back into the interior.
_IPOPT_WARM: dict[str, Any] = {
    "warm_start_init_point": "yes",
    "warm_start_bound_push": 1e-6,
    "warm_start_bound_frac": 1e-6,
    "warm_start_slack_bound_push": 1e-6,
    "warm_start_slack_bound_frac": 1e-6,
    "warm_start_mult_bound_push": 1e-6,
    "mu_init": 1e-3,
}
_FATROP_DEFAULTS: dict[str, Any] = {
    "print_level": 0,
    "tol": 1e-5,
}
# FATROP 1.1.8 (CasADi 3.8) takes no multipliers and no warm_start_* options: a warm
# start is the primal guess with a small initial barrier and bound push.
_FATROP_WARM: dict[str, Any] = {
    "bound_push": 1e-8,
    "mu_init": 1e-4,
}


# nlpsol's signature, bound in this order by _BufferedSolver.
_NLPSOL_IN = ["x0", "p", "lbx", "ubx", "lbg", "ubg", "lam_x0", "lam_g0"]
_NLPSOL_OUT = ["x", "f", "g", "lam_x", "lam_g", "lam_p"]

# lam_p (the sensitivity of the optimum to the parameters) costs an extra derivative
# evaluation per call and nobody reads it.
_CASADI_OPTIONS: dict[str, Any] = {
    "print_time": False,
    "expand": True,
    "error_on_fail": False,
    "calc_lam_p": False,
}


@dataclass(frozen=True)
class _Layout:
    """Where each stage's variables and constraints sit in the flat NLP vectors."""

    horizon: int
    n_slack: int
    x_index: np.ndarray  # (T+1, 3) indices of x_k in w
    u_index: np.ndarray  # (T, 2) indices of u_k in w
    s_index: np.ndarray  # (T, n_slack) indices of s_k (k = 1..T) in w
    pos_index: np.ndarray  # (T, 2) indices of the positions of x_1 .. x_T in w
    n_w: int
    n_g: int
    dyn_g_index: np.ndarray  # (T+1, 3) rows of g: x_0 = x (row 0), x_{k+1} = f(x_k, u_k)
    path_g_index: np.ndarray  # (T, n_path) rows of the path constraints of x_1 .. x_T
    core_g_index: np.ndarray  # (T, n_obs) rows ||p - c_j|| - r_j (hard_obstacles), else (T, 0)
    w_shift: np.ndarray  # (n_w,) w[w_shift] is w moved one stage earlier, the last repeated
    g_shift: np.ndarray  # (n_g,) the same for the constraint rows (their multipliers)


class _BufferedSolver:
    """An ``nlpsol`` evaluated through CasADi's ``FunctionBuffer``.

    Its inputs and outputs are numpy arrays bound to the solver once, by address: a step
    writes the new data into the input arrays in place and reads the solution from the
    output arrays. A plain ``Function.call`` converts every input from numpy to ``DM`` and
    every output back, about 0.13 ms a step, which is a fifth of a FATROP solve here.

    The arrays must never be rebound (``a = ...``), only written (``a[...] = ...``).
    """

    def __init__(self, function: Any, n_w: int, n_p: int, n_g: int) -> None:
        self.function = function
        self.x0 = np.zeros(n_w)
        self.p = np.zeros(n_p)
        self.lbx = np.zeros(n_w)
        self.ubx = np.zeros(n_w)
        self.lbg = np.zeros(n_g)
        self.ubg = np.zeros(n_g)
        self.lam_x0 = np.zeros(n_w)
        self.lam_g0 = np.zeros(n_g)
        self.x = np.zeros(n_w)
        self.f = np.zeros(1)
        self.g = np.zeros(n_g)
        self.lam_x = np.zeros(n_w)
        self.lam_g = np.zeros(n_g)
        self.lam_p = np.zeros(n_p)
        inputs = [self.x0, self.p, self.lbx, self.ubx, self.lbg, self.ubg, self.lam_x0, self.lam_g0]
        outputs = [self.x, self.f, self.g, self.lam_x, self.lam_g, self.lam_p]
        for i, array in enumerate(inputs):
            if function.nnz_in(i) != array.size:
                raise RuntimeError(f"nlpsol input {_NLPSOL_IN[i]} has {function.nnz_in(i)} entries")
        self._buffer, self._evaluate = function.buffer()
        for i, array in enumerate(inputs):
            self._buffer.set_arg(i, memoryview(array))  # type: ignore[arg-type]  # numpy stubs lack __buffer__
        for i, array in enumerate(outputs):
            # Outputs CasADi leaves empty (lam_p without calc_lam_p) are not bound.
            if function.nnz_out(i) == array.size:
                self._buffer.set_res(i, memoryview(array))  # type: ignore[arg-type]
        # CasADi holds raw pointers: keep the bound arrays alive even if an attribute is
        # rebound by mistake.
        self._keep = (inputs, outputs)

    def solve(self) -> dict[str, Any]:
        """Run the solver on the current inputs; the solver's stats."""
        self._evaluate()
        return self._buffer.stats()


@dataclass
class _BuiltNLP:
    layout: _Layout
    call: _BufferedSolver  # the nlpsol and its bound inputs (the fixed bounds set once)
    build_time: float
    compiled: bool = False  # the NLP's functions run as compiled C (nlp_codegen)
    compile_time: float = 0.0  # seconds spent in the C compiler in this build (0 if cached)


def _layout(horizon: int, n_obs: int, hard_obstacles: bool = False) -> _Layout:
    n_slack = n_obs  # one slack per obstacle constraint
    # One row per obstacle (the map bounds are variable bounds), and with hard_obstacles
    # a second, unslackened one per obstacle after them: ||p - c_j|| - r_j.
    n_path = 2 * n_obs if hard_obstacles else n_obs
    x_index = np.zeros((horizon + 1, STATE_DIM), dtype=np.int64)
    u_index = np.zeros((horizon, CONTROL_DIM), dtype=np.int64)
    s_index = np.zeros((horizon, n_slack), dtype=np.int64)
    w = 0
    for k in range(horizon + 1):
        x_index[k] = np.arange(w, w + STATE_DIM)
        w += STATE_DIM
        if k < horizon:
            u_index[k] = np.arange(w, w + CONTROL_DIM)
            w += CONTROL_DIM
        if k >= 1:
            s_index[k - 1] = np.arange(w, w + n_slack)
            w += n_slack
    # Constraints, stage by stage, the dynamics first: for k = 0..T the gap
    # x_{k+1} - f(x_k, u_k) (k < T), then the path constraints of stage k (x_0 - x for
    # k = 0, the obstacles for k >= 1). FATROP's structure detection rejects the
    # problem when a stage's path constraints come before its dynamics.
    dyn = np.zeros((horizon + 1, STATE_DIM), dtype=np.int64)
    path = np.zeros((horizon, n_path), dtype=np.int64)
    g = 0
    for k in range(horizon + 1):
        if k < horizon:
            dyn[k + 1] = np.arange(g, g + STATE_DIM)
            g += STATE_DIM
        if k == 0:
            dyn[0] = np.arange(g, g + STATE_DIM)
            g += STATE_DIM
        else:
            path[k - 1] = np.arange(g, g + n_path)
            g += n_path
    pos_index = x_index[1:, :2].copy()
    return _Layout(
        horizon,
        n_slack,
        x_index,
        u_index,
        s_index,
        pos_index,
        w,
        g,
        dyn,
        path,
        core_g_index=path[:, n_obs:].copy(),
        w_shift=stage_shift_index(w, [x_index, u_index, s_index]),
        g_shift=stage_shift_index(g, [dyn, path]),
    )


@dataclass
class _SymbolicNLP:
    """The NLP in CasADi's terms: variables ``w``, parameters ``p`` (the state and the
    reference window r_{t+1} .. r_{t+T}), objective and constraints."""

    w: Any
    p: Any
    cost: Any
    g: Any


def _symbolic_nlp(problem: CECProblem, lay: _Layout) -> _SymbolicNLP:
    """Lay the shared problem's symbolic costs and constraints out over the stages of
    ``lay``: for k = 0..T the dynamics gap x_{k+1} - f(x_k, u_k) (k < T), then stage k's
    path rows (x_0 - x for k = 0, the obstacles for k >= 1)."""
    import casadi as ca

    T = lay.horizon
    w = ca.SX.sym("w", lay.n_w)
    p = ca.SX.sym("p", STATE_DIM + STATE_DIM * T)
    x_now = p[:STATE_DIM]
    refs = ca.reshape(p[STATE_DIM:], STATE_DIM, T)  # column i is r_{t+i+1}

    def x(k: int) -> Any:
        return w[int(lay.x_index[k, 0]) : int(lay.x_index[k, 0]) + STATE_DIM]

    def u(k: int) -> Any:
        return w[int(lay.u_index[k, 0]) : int(lay.u_index[k, 0]) + CONTROL_DIM]

    def s(k: int) -> Any:  # slacks of x_k, k = 1..T
        if lay.n_slack == 0:  # an obstacle-free problem has no slacks
            return w[0:0]
        return w[int(lay.s_index[k - 1, 0]) : int(lay.s_index[k - 1, 0]) + lay.n_slack]

    cost: Any = 0
    g_parts: list[Any] = []
    for k in range(T + 1):
        if k < T:
            cost += problem.control_cost_symbolic(k, u(k))
            g_parts.append(problem.dynamics_gap_symbolic(x(k), u(k), x(k + 1)))
        if k == 0:
            g_parts.append(x(0) - x_now)
            continue
        r_k = refs[:, k - 1]
        cost += problem.stage_state_cost_symbolic(k - 1, x(k), s(k), r_k)
        terminal = problem.terminal_cost_symbolic(x(k), r_k) if k == T else None
        if terminal is not None:
            cost += terminal
        path = problem.obstacle_constraints_symbolic(k - 1, x(k), s(k))
        if lay.core_g_index.shape[1]:
            path += problem.obstacle_core_symbolic(x(k))
        if path:  # the map bounds of x_k are variable bounds, set per step
            g_parts.append(ca.vertcat(*path))
    g = ca.vertcat(*g_parts)
    if g.shape[0] != lay.n_g:
        raise RuntimeError(f"the NLP has {g.shape[0]} constraint rows, its layout {lay.n_g}")
    return _SymbolicNLP(w=w, p=p, cost=cost, g=g)


def _solver_options(solver: str, lay: _Layout, plugin_options: dict[str, Any]) -> dict[str, Any]:
    """nlpsol's options: FATROP is told which rows are equalities (its structure
    detection needs them)."""
    opts: dict[str, Any] = {**_CASADI_OPTIONS}
    if solver == "ipopt":
        opts["ipopt"] = plugin_options
        return opts
    equality = [True] * lay.n_g
    for row in lay.path_g_index.ravel():
        equality[int(row)] = False
    opts.update({"structure_detection": "auto", "debug": False, "equality": equality})
    opts["fatrop"] = plugin_options
    return opts


def _nlpsol(
    nlp: _SymbolicNLP, solver: str, opts: dict[str, Any], compiler: str | None
) -> tuple[Any, float]:
    """The ``nlpsol``, on the NLP's functions compiled with ``compiler`` (loaded from the
    cache when compiled before) or in CasADi's SX virtual machine; and the seconds spent
    in the compiler in this call."""
    import casadi as ca

    function = ca.nlpsol(
        f"cec_{solver}", solver, {"x": nlp.w, "p": nlp.p, "f": nlp.cost, "g": nlp.g}, opts
    )
    compile_time = 0.0
    if compiler is not None:
        compile_start = time.perf_counter()
        library, fresh = nlp_codegen.compiled_library(function, compiler)
        compile_time = time.perf_counter() - compile_start if fresh else 0.0
        # The same solver and options, with the NLP's functions from the library (already
        # compiled from the SX expansion: "expand" would ask the library for derivatives).
        library_opts = {key: value for key, value in opts.items() if key != "expand"}
        try:
            function = ca.nlpsol(f"cec_{solver}", solver, str(library), library_opts)
        except RuntimeError as exc:  # the options passed above: the library is at fault
            raise nlp_codegen.CompileError(f"cannot load {library}: {exc}") from exc
    if function.name_in() != _NLPSOL_IN or function.name_out() != _NLPSOL_OUT:
        raise RuntimeError(f"unexpected nlpsol signature {function.name_in()}")
    return function, compile_time


def _set_fixed_bounds(problem: CECProblem, lay: _Layout, call: _BufferedSolver) -> None:
    """The bounds that never change: U on the controls, s >= 0, dynamics rows = 0 and
    obstacle rows >= 0 (the map bounds on the positions are written every step)."""
    call.lbx[:] = -np.inf
    call.ubx[:] = np.inf
    call.lbx[lay.u_index] = problem.u_lower
    call.ubx[lay.u_index] = problem.u_upper
    call.lbx[lay.s_index] = 0.0
    call.lbg[:] = 0.0
    call.ubg[:] = 0.0
    call.ubg[lay.path_g_index] = np.inf


def build_nlp(
    problem: CECProblem,
    solver: str,
    plugin_options: dict[str, Any],
    compiler: str | None = None,
) -> _BuiltNLP:
    """Build the parametric CEC NLP and its ``nlpsol`` (the one-off, expensive part).

    With a C ``compiler``, the solver evaluates the NLP's functions as compiled C from
    :mod:`mpc_zoo.controllers.nlp_codegen` (compiled once, then loaded from the cache);
    without, in CasADi's SX virtual machine."""
    start = time.perf_counter()
    lay = _layout(problem.horizon, problem.n_obstacles, problem.settings.hard_obstacles)
    nlp = _symbolic_nlp(problem, lay)
    opts = _solver_options(solver, lay, plugin_options)
    function, compile_time = _nlpsol(nlp, solver, opts, compiler)
    call = _BufferedSolver(function, lay.n_w, int(nlp.p.shape[0]), lay.n_g)
    _set_fixed_bounds(problem, lay, call)
    return _BuiltNLP(
        layout=lay,
        call=call,
        build_time=time.perf_counter() - start,
        compiled=compiler is not None,
        compile_time=compile_time,
    )


class NLPController(PlanningController):
    """Receding-horizon CEC as the full NLP (multiple shooting) with IPOPT or FATROP.

    Parameters
    ----------
    problem:
        The tracking problem (default: the course).
    preset:
        A :data:`mpc_zoo.cec.PRESETS` name or a :class:`~mpc_zoo.cec.CECSettings`.
    solver:
        ``"ipopt"`` or ``"fatrop"`` (both CasADi plugins).
    rebuild_each_step:
        Rebuild the symbolic problem and the ``nlpsol`` every step and start from zeros,
        as the public course solutions did; for benchmarks only.
    solver_options:
        Plugin options passed through (``{"tol": 1e-8}`` for IPOPT's ``ipopt.tol`` ...);
        they override this module's defaults.
    max_iter:
        The solver's iteration limit; reaching it counts as a failure (fallback).
    jit:
        Evaluate the NLP's functions as compiled C (:mod:`~mpc_zoo.controllers.nlp_codegen`:
        compiled once per machine, about 2 s, then loaded from the cache): 15-20 % less
        time per step. ``"auto"`` (default) compiles when a C compiler is found (``$CC``,
        ``gcc``, ``cc``) and otherwise, or if compiling fails, keeps CasADi's SX virtual
        machine (with a warning on failure); ``True`` requires the compiler; ``False``
        never compiles. The rebuild-each-step entry compiles only with ``True``.
    **cec_overrides:
        :class:`~mpc_zoo.cec.CECSettings` fields (horizon, Q, R, q, margin, ...).
    """

    name: ClassVar[str] = "nlp"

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
        if solver not in SOLVERS:
            raise ValueError(f"solver must be one of {', '.join(SOLVERS)}, got {solver!r}")
        # The iteration cap bounds one step's time (mpc_zoo.validation); the solver's own
        # max_iter option, which overrides it, is held to the same bound.
        max_iter = integer(max_iter, "max_iter", 1, MAX_SOLVER_ITERATIONS)
        if solver_options is not None and not isinstance(solver_options, dict):
            raise ValueError(f"solver_options must be a dict, got {type(solver_options).__name__}")
        if solver_options is not None and "max_iter" in solver_options:
            integer(
                solver_options["max_iter"], "solver_options['max_iter']", 1, MAX_SOLVER_ITERATIONS
            )
        if not (isinstance(jit, bool) or jit == "auto"):
            raise ValueError(f"jit must be True, False or 'auto', got {jit!r}")
        self.solver_name = solver
        self.rebuild_each_step = flag(rebuild_each_step, "rebuild_each_step")
        self.max_iter = max_iter
        self.jit = jit
        self._compiler = self._choose_compiler()
        self.solver_options = dict(solver_options or {})
        # The name says which solver this instance runs (one class serves three entries).
        self.name = f"nlp-{solver}" + ("-rebuild" if self.rebuild_each_step else "")  # type: ignore[misc]
        self.registry_name = self.name
        self._built: _BuiltNLP | None = None
        self._forget_warm_start()
        self._build()
        if self.solver_options:
            self._probe_options()

    # -- building ----------------------------------------------------------------------
    def _plugin_options(self, warm: bool) -> dict[str, Any]:
        if self.solver_name == "ipopt":
            base = {**_IPOPT_DEFAULTS, **(_IPOPT_WARM if warm else {})}
        else:
            base = {**_FATROP_DEFAULTS, **(_FATROP_WARM if warm else {})}
        return {**base, "max_iter": self.max_iter, **self.solver_options}

    def _choose_compiler(self) -> str | None:
        if self.jit is False or (self.jit == "auto" and self.rebuild_each_step):
            return None
        compiler = nlp_codegen.find_compiler()
        if compiler is None and self.jit is True:
            raise ValueError(
                "jit=True needs a C compiler ($CC, gcc or cc on the PATH) and none was found; "
                "pass jit='auto' or jit=False to use CasADi's SX virtual machine"
            )
        return compiler

    def _build(self) -> None:
        options = self._plugin_options(warm=not self.rebuild_each_step)
        try:
            try:
                built = build_nlp(self.cec, self.solver_name, options, self._compiler)
            except nlp_codegen.CompileError as exc:
                if self.jit is True:
                    raise ValueError(f"jit=True: compiling the NLP failed: {exc}") from exc
                warnings.warn(
                    f"compiling the {self.solver_name} NLP failed, using CasADi's SX virtual "
                    f"machine instead (slower; jit=False silences this): {exc}",
                    RuntimeWarning,
                    stacklevel=3,
                )
                self._compiler = None
                built = build_nlp(self.cec, self.solver_name, options, None)
        except RuntimeError as exc:  # CasADi rejects an unknown plugin option here
            raise ValueError(
                f"could not build the {self.solver_name} NLP with solver_options="
                f"{self.solver_options} and jit={self.jit}: {exc}"
            ) from exc
        self._built = built
        self.setup_info["setup_time"] = built.build_time
        self.setup_info["n_variables"] = float(built.layout.n_w)
        self.setup_info["n_constraints"] = float(built.layout.n_g)
        self.setup_info["compiled"] = float(built.compiled)
        self.setup_info["compile_time"] = built.compile_time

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
            raise ValueError(f"solver_options rejected by {self.solver_name}: {exc}") from exc
        status = str(stats.get("return_status", ""))
        if status == "Invalid_Option":
            raise ValueError(
                f"solver_options rejected by {self.solver_name} ({status}): {self.solver_options}"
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
        call.p[STATE_DIM:] = self.cec.reference_parameters(t)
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

    def _shifted_primal(self, values: FloatArray, lay: _Layout) -> FloatArray:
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
        if self.rebuild_each_step:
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

    def _prepare(self, t: int, x: FloatArray) -> _BuiltNLP:
        """Rebuild if asked to, then write the step's inputs and warm start."""
        if self.rebuild_each_step:
            self._build()
        built = self._built
        assert built is not None
        self._fill_inputs(t, x, self._initial_guess(t, x))
        warm_duals = self._prev_lam_w is not None and self._prev_lam_g is not None
        if self.solver_name == "ipopt" and not self.rebuild_each_step and warm_duals:
            # lam_x holds the multipliers of the control, slack and map (position) bounds;
            # each sits at its variable's index, so the stage shift moves them all.
            assert self._prev_lam_w is not None and self._prev_lam_g is not None
            built.call.lam_x0[:] = self._prev_lam_w[built.layout.w_shift]
            built.call.lam_g0[:] = self._prev_lam_g[built.layout.g_shift]
        return built

    # -- one step ----------------------------------------------------------------------
    def _solve_once(self, call: _BufferedSolver, times: StepTimes) -> tuple[bool, int, str]:
        """One solve on the current inputs: (success, iterations, the solver's status)."""
        try:
            with times.solving():
                stats = call.solve()
        except RuntimeError as exc:  # an evaluation error inside the solver is a failure too
            return False, -1, f"exception: {exc}"
        iterations = int(stats.get("iter_count", -1))
        solver_status = str(stats.get("return_status", ""))
        if self.solver_name == "fatrop":  # FATROP's own status is a bare integer flag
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
        if not success and self.cec.settings.hard_obstacles and not self.rebuild_each_step:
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
                f"{self.solver_name} failed ({solver_status})",
                times,
                iterations=iterations,
                solver_status=solver_status,
            )
        self._prev_w = w_opt
        if self.solver_name == "ipopt":  # FATROP takes no multiplier warm start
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
