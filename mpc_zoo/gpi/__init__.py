"""GPI on the discretised, time-periodic error-state MDP of PROBLEM.md.

The MDP
-------
States are ``(t, e_x, e_y, e_theta)`` on a grid of ``n_t x n_x x n_y x n_theta`` points
(``t`` modulo the reference period, ``e_theta`` wrapped), controls a uniform grid of
``n_v x n_omega`` points over U (:mod:`mpc_zoo.gpi.grid`). The stage cost is the shared
:func:`mpc_zoo.model.stage_cost`; states whose world position (error plus reference) lies
in an obstacle inflated by the collision margin (:func:`collision_margin`) or outside
the map are *unsafe*. The mean next error state is the shared noise-free
:func:`mpc_zoo.model.error_step`; the noise is diagonal, so the transition kernel is a
product of 1-D kernels (:mod:`mpc_zoo.gpi.kernel`), stored separably
(:mod:`mpc_zoo.gpi.tables`).

Collision rule (``collision_rule``)
-----------------------------------
``"cost"`` (default)
    transitions are kept; every step spent in an unsafe state costs ``collision_cost``
    on top of the stage cost.
``"forbid"``
    joint transitions into unsafe grid points are removed and the rest renormalised; if
    no safe point of the stencil carries probability the transition is kept as it is
    (the unsafe state is then charged ``collision_cost`` as under ``"cost"``).

The margin (``margin_rule``) is expressed as for CEC (:mod:`mpc_zoo.risk`):
``"fixed"`` (default) inflates by ``collision_margin`` metres; ``"risk"`` by the chance
constraint's ``Phi^{-1}(1 - collision_risk)`` standard deviations of the position noise
accumulated over ``margin_growth_steps`` steps (:func:`mpc_zoo.risk.stage_margins`).

The modules
-----------
:mod:`~mpc_zoo.gpi.settings`
    :class:`GPISettings`, :data:`PRESETS`, :func:`resolve_settings`, :func:`bind`.
:mod:`~mpc_zoo.gpi.grid`
    the state and control grids (tanh concentration), :func:`nearest_index`.
:mod:`~mpc_zoo.gpi.kernel`
    the 1-D transition kernels (:func:`axis_weights`).
:mod:`~mpc_zoo.gpi.tables`
    the separable MDP tables (:func:`build_tables`).
:mod:`~mpc_zoo.gpi.bellman`
    the batched Bellman operator (:class:`~mpc_zoo.gpi.bellman.QOperator`).
:mod:`~mpc_zoo.gpi.solver`
    policy and value iteration (:func:`solve`), how to solve (``GPISolveOptions``).
:mod:`~mpc_zoo.gpi.blas`
    numpy's BLAS threads for the span of a solve.
:mod:`~mpc_zoo.gpi.cache`
    the on-disk build cache and :func:`load_or_solve`.
:mod:`~mpc_zoo.gpi.memory`
    peak-memory tracing (:class:`MemoryTrace`).
:mod:`~mpc_zoo.gpi.reference_solver`
    the dense reference solver and lookahead that the tests and ``studies.bench_gpi``
    check the fast ones against (not re-exported here).

The controller that uses the solved MDP is :class:`mpc_zoo.controllers.gpi.GPIController`.
"""

from __future__ import annotations

from mpc_zoo.gpi.cache import CACHE_VERSION, TABLE_FIELDS, SolvedMDP, cache_key, load_or_solve
from mpc_zoo.gpi.grid import Grids, make_grids, nearest_index
from mpc_zoo.gpi.kernel import IndexArray, WeightArray, axis_weights, dense_rows
from mpc_zoo.gpi.memory import MemoryTrace
from mpc_zoo.gpi.settings import (
    ALGORITHMS,
    COLLISION_RULES,
    KERNELS,
    MARGIN_RULES,
    MAX_GPI_ITERATIONS,
    MAX_GRID_CONTROLS,
    MAX_GRID_STATES,
    PRESETS,
    SPACINGS,
    GPISettings,
    bind,
    check_grid_size,
    collision_margin,
    position_range,
    resolve_settings,
)
from mpc_zoo.gpi.solver import Solution, bellman_residual, solve
from mpc_zoo.gpi.tables import MDPTables, build_tables, transition_rows

__all__ = [
    "ALGORITHMS",
    "CACHE_VERSION",
    "COLLISION_RULES",
    "KERNELS",
    "MARGIN_RULES",
    "MAX_GPI_ITERATIONS",
    "MAX_GRID_CONTROLS",
    "MAX_GRID_STATES",
    "PRESETS",
    "SPACINGS",
    "TABLE_FIELDS",
    "GPISettings",
    "Grids",
    "IndexArray",
    "MDPTables",
    "MemoryTrace",
    "Solution",
    "SolvedMDP",
    "WeightArray",
    "axis_weights",
    "bellman_residual",
    "bind",
    "build_tables",
    "cache_key",
    "check_grid_size",
    "collision_margin",
    "dense_rows",
    "load_or_solve",
    "make_grids",
    "nearest_index",
    "position_range",
    "resolve_settings",
    "solve",
    "transition_rows",
]
