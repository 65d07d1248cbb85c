"""What a controller reports about its one-off set-up: one typed record per family.

Every controller holds a :class:`Setup` (``controller.setup``): the fields every
controller reports, and in a family's subclass what that family reports besides (the
QP's size, whether the NLP is compiled, where the GPI's tables came from ...). A field
means one thing in every record that has it; where two families measure different
things, the fields have different names (the QP's :attr:`QPSetup.n_rows` counts the
variable bounds as rows, the NLP's :attr:`NLPSetup.n_g` does not).

The records are frozen: a controller that measures a figure later (the cvxpy LTV
controller at its first solve) replaces its record. :meth:`Setup.as_row` gives the
figures as numbers for tables, a field that was not measured (None) left out. Times are
in seconds of ``time.perf_counter``, memory in bytes.

This module imports the standard library only.
"""

from __future__ import annotations

from dataclasses import dataclass, fields


@dataclass(frozen=True, kw_only=True)
class Setup:
    """The set-up figures every controller reports; a family's subclass adds its own."""

    setup_time: float = 0.0
    """The one-off set-up: the work done once for the controller's problem rather than at
    every step (building and compiling its solver, solving or loading an MDP), the run
    table's ``setup_time``. Every family does it in its constructor (and again when
    rebound to another problem) except the cvxpy LTV controller, which compiles at its
    first solve: there it is that compile, which the first step's ``build_time`` counts
    too (:class:`LTVSetup`). 0 where nothing is set up."""
    peak_memory: float | None = None
    """Peak traced memory of the set-up, in bytes; None where it is not measured."""

    def as_row(self) -> dict[str, float]:
        """The measured figures by field name, as floats (a flag as 1.0 or 0.0), in the
        order of the fields; those that are None left out."""
        row: dict[str, float] = {}
        for item in fields(self):
            value = getattr(self, item.name)
            if value is not None:
                row[item.name] = float(value)
        return row


@dataclass(frozen=True, kw_only=True)
class QPSetup(Setup):
    """The sparse QP of the linearising controllers (:mod:`mpc_zoo.controllers.sqp`)."""

    n_variables: int
    """Decision variables of the problem solved at each step (the QP's ``z``)."""
    n_rows: int
    """Rows of ``A`` in ``l <= A z <= u``: the variable bounds are rows too."""
    nnz_P: int
    """Stored entries of the QP's upper-triangular cost matrix ``P``."""
    nnz_A: int
    """Stored entries of the QP's constraint matrix ``A``."""
    compiled_fill: bool
    """Each step's QP is written by the compiled C fill rather than by numpy."""


@dataclass(frozen=True, kw_only=True)
class NLPSetup(Setup):
    """The CasADi NLP (:mod:`mpc_zoo.controllers.nlp`). A rebuild-each-step controller
    reports its last build."""

    n_variables: int
    """Decision variables of the problem solved at each step (the NLP's ``w``)."""
    n_g: int
    """Rows of the constraint function ``g`` in ``lbg <= g(w, p) <= ubg``; the variable
    bounds ``lbx <= w <= ubx`` are not among them (unlike :attr:`QPSetup.n_rows`)."""
    compiled: bool
    """The NLP's functions run as compiled C rather than in CasADi's SX virtual machine."""
    compile_time: float
    """Seconds of this set-up spent generating and compiling C code (part of
    :attr:`setup_time`); 0 when a cached build was loaded or nothing was compiled."""


@dataclass(frozen=True, kw_only=True)
class LTVSetup(Setup):
    """The cvxpy LTV controller (:mod:`mpc_zoo.controllers.ltv`): its :attr:`setup_time`
    is cvxpy's compile of the problem at the first solve, 0 until then."""

    construct_time: float
    """Seconds the constructor spent writing the cvxpy problem (before, and apart from,
    :attr:`setup_time`)."""


@dataclass(frozen=True, kw_only=True)
class GPISetup(Setup):
    """The GPI controller (:mod:`mpc_zoo.controllers.gpi`): its MDP, built and solved now
    or loaded from the cache. :attr:`setup_time` is the whole of it, this run's
    :attr:`peak_memory` its traced peak; the ``cold_`` figures are those of building and
    solving, whether that happened now or when the cache entry was written."""

    build_time: float
    """Seconds spent building the MDP's tables now (0 when they were loaded)."""
    solve_time: float
    """Seconds spent solving the MDP now (0 when the solution was loaded)."""
    load_time: float
    """Seconds spent loading tables and solution from the cache."""
    cold_build_time: float
    """Seconds the tables took when they were built, now or for the cache."""
    cold_solve_time: float
    """Seconds the solution took when it was computed, now or for the cache."""
    cold_setup_time: float
    """Seconds building and solving take without the cache (the two above together)."""
    cold_peak_memory: float
    """Peak traced memory (bytes) of building and solving without the cache."""
    loaded_from_cache: bool
    """Both the tables and the solution were loaded from the cache."""
    iterations: int
    """Policy iterations of the MDP's solution."""
    eval_sweeps: int
    """Policy-evaluation sweeps of the MDP's solution."""
    value_sweeps: int
    """Value-iteration sweeps of the MDP's solution."""
    bellman_residual: float
    """The solution's last Bellman residual."""
    tables_cached: bool
    """The tables were loaded from the cache."""
    solution_cached: bool
    """The solution was loaded from the cache."""
    table_bytes: int
    """Bytes the MDP's tables hold."""
    n_states: int
    """Grid points of the MDP (stages times error-state grid points)."""


@dataclass(frozen=True, kw_only=True)
class PeerSetup(Setup):
    """A peer toolkit (:mod:`mpc_zoo.controllers.peers`): :attr:`setup_time` is everything
    up to the first step, building the toolkit's problem and solver."""

    compile_time: float | None = None
    """Seconds of this set-up spent generating and compiling C code (part of
    :attr:`setup_time`); 0 when a cached build was loaded; None for a toolkit that
    compiles nothing."""
