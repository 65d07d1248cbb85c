"""The options of the NLP controller beside the CEC settings: which CasADi solver, its
plugin options and iteration limit, compiled or interpreted functions, rebuilding each
step. Checked when built; :class:`~mpc_zoo.controllers.nlp.controller.NLPController`
holds them as ``options``."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from mpc_zoo.controllers.nlp.solver import SOLVERS
from mpc_zoo.validation import MAX_SOLVER_ITERATIONS, flag, integer


@dataclass(frozen=True)
class NLPOptions:
    """How the NLP controller solves the shared CEC problem."""

    solver: str = "ipopt"
    """``"ipopt"`` or ``"fatrop"`` (both CasADi plugins)."""
    rebuild_each_step: bool = False
    """Rebuild the symbolic problem and the ``nlpsol`` every step and start from zeros, as
    the public course solutions did; for benchmarks only."""
    solver_options: dict[str, Any] = field(default_factory=dict, hash=False)
    """Plugin options passed through (``{"tol": 1e-8}`` for IPOPT's ``ipopt.tol`` ...);
    they override the defaults of :mod:`mpc_zoo.controllers.nlp.solver`. A ``max_iter``
    among them is held to the bound of :attr:`max_iter`."""
    max_iter: int = 100
    """The solver's iteration limit (in ``1 .. MAX_SOLVER_ITERATIONS``); reaching it
    counts as a failure (fallback)."""
    jit: bool | str = "auto"
    """Evaluate the NLP's functions as compiled C (:mod:`~mpc_zoo.controllers.nlp_codegen`:
    compiled once per machine, about 2 s, then loaded from the cache): 15-20 % less time
    per step. ``"auto"`` compiles when a C compiler is found (``$CC``, ``gcc``, ``cc``)
    and otherwise, or if compiling fails, keeps CasADi's SX virtual machine (with a
    warning on failure); ``True`` requires the compiler; ``False`` never compiles. The
    rebuild-each-step controller compiles only with ``True``."""

    def __post_init__(self) -> None:
        if self.solver not in SOLVERS:
            raise ValueError(f"solver must be one of {', '.join(SOLVERS)}, got {self.solver!r}")
        # Frozen: the checked values are stored past the dataclass's __setattr__.
        checked = object.__setattr__
        # The iteration cap bounds one step's time (mpc_zoo.validation); the solver's own
        # max_iter option, which overrides it, is held to the same bound.
        checked(self, "max_iter", integer(self.max_iter, "max_iter", 1, MAX_SOLVER_ITERATIONS))
        options: Any = self.solver_options
        if options is not None and not isinstance(options, dict):
            raise ValueError(f"solver_options must be a dict, got {type(options).__name__}")
        if options is not None and "max_iter" in options:
            integer(options["max_iter"], "solver_options['max_iter']", 1, MAX_SOLVER_ITERATIONS)
        if not (isinstance(self.jit, bool) or self.jit == "auto"):
            raise ValueError(f"jit must be True, False or 'auto', got {self.jit!r}")
        checked(self, "rebuild_each_step", flag(self.rebuild_each_step, "rebuild_each_step"))
        checked(self, "solver_options", dict(options or {}))
