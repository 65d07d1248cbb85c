"""The ``nlpsol`` of the transcribed NLP: its options, its build and its buffered call.

:func:`build_nlp` is the one-off, expensive part: the symbolic NLP
(:mod:`mpc_zoo.controllers.nlp.transcription`), the ``nlpsol`` on its SX expansion, by
default on the NLP's functions compiled to C once per machine
(:mod:`mpc_zoo.controllers.nlp_codegen`), and the bounds that never change. Per step,
the solver is evaluated through a ``FunctionBuffer`` bound once to numpy arrays
(:class:`BufferedSolver`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from mpc_zoo.cec import CECProblem
from mpc_zoo.controllers import nlp_codegen
from mpc_zoo.controllers.nlp.transcription import (
    Layout,
    SymbolicNLP,
    TerminalTerm,
    layout,
    symbolic_nlp,
)

SOLVERS: tuple[str, ...] = ("ipopt", "fatrop")
"""The CasADi plugins an :class:`~mpc_zoo.controllers.nlp.NLPController` runs."""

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


# nlpsol's signature, bound in this order by BufferedSolver.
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


def resolve_plugin_options(
    solver: str, warm: bool, max_iter: int, overrides: dict[str, Any]
) -> dict[str, Any]:
    """The solver plugin's options: this module's defaults (with the warm-start ones when
    ``warm``), the iteration limit, then the user's ``overrides``."""
    if solver == "ipopt":
        base = {**_IPOPT_DEFAULTS, **(_IPOPT_WARM if warm else {})}
    else:
        base = {**_FATROP_DEFAULTS, **(_FATROP_WARM if warm else {})}
    return {**base, "max_iter": max_iter, **overrides}


class BufferedSolver:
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
class BuiltNLP:
    """A built NLP: its layout, its buffered ``nlpsol`` and what building it cost."""

    layout: Layout
    call: BufferedSolver  # the nlpsol and its bound inputs (the fixed bounds set once)
    build_time: float
    compiled: bool = False  # the NLP's functions run as compiled C (nlp_codegen)
    compile_time: float = 0.0  # seconds spent in the C compiler in this build (0 if cached)


def _solver_options(solver: str, lay: Layout, plugin_options: dict[str, Any]) -> dict[str, Any]:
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
    nlp: SymbolicNLP, solver: str, opts: dict[str, Any], compiler: str | None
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


def _set_fixed_bounds(problem: CECProblem, lay: Layout, call: BufferedSolver) -> None:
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


REUSED_LIMIT = 4
"""How many ``nlpsol`` Functions :func:`build_nlp` keeps for reuse in one process (each
with the tables its extra term carries, tens of MB for a value spline)."""
_REUSED: dict[str, Any] = {}
"""The ``nlpsol`` Functions built in this process under a reuse key, oldest first."""


def _reused_nlpsol(
    nlp: SymbolicNLP, solver: str, opts: dict[str, Any], compiler: str | None, key: str | None
) -> tuple[Any, float]:
    """:func:`_nlpsol`, or the Function an earlier build under the same ``key`` made
    (and no compile time). Each controller evaluates it through its own buffer (its own
    memory), so sharing the Function shares no state between controllers."""
    if key is None:
        return _nlpsol(nlp, solver, opts, compiler)
    function = _REUSED.get(key)
    if function is not None:
        return function, 0.0
    function, compile_time = _nlpsol(nlp, solver, opts, compiler)
    _REUSED[key] = function
    while len(_REUSED) > REUSED_LIMIT:
        del _REUSED[next(iter(_REUSED))]
    return function, compile_time


def build_nlp(
    problem: CECProblem,
    solver: str,
    plugin_options: dict[str, Any],
    compiler: str | None = None,
    extra: TerminalTerm | None = None,
    reuse_key: str | None = None,
) -> BuiltNLP:
    """Build the parametric CEC NLP and its ``nlpsol`` (the one-off, expensive part).

    With a C ``compiler``, the solver evaluates the NLP's functions as compiled C from
    :mod:`mpc_zoo.controllers.nlp_codegen` (compiled once, then loaded from the cache);
    without, in CasADi's SX virtual machine. An ``extra`` terminal term joins the cost of
    x_T (:func:`~mpc_zoo.controllers.nlp.transcription.symbolic_nlp`)."""
    start = time.perf_counter()
    lay = layout(problem.horizon, problem.n_obstacles, problem.settings.hard_obstacles)
    nlp = symbolic_nlp(problem, lay, extra)
    opts = _solver_options(solver, lay, plugin_options)
    function, compile_time = _reused_nlpsol(nlp, solver, opts, compiler, reuse_key)
    call = BufferedSolver(function, lay.n_w, int(nlp.p.shape[0]), lay.n_g)
    _set_fixed_bounds(problem, lay, call)
    return BuiltNLP(
        layout=lay,
        call=call,
        build_time=time.perf_counter() - start,
        compiled=compiler is not None,
        compile_time=compile_time,
    )
