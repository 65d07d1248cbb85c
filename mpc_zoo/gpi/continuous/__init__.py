"""Continuous-value GPI: value iteration on an interpolated value, a policy off the grid.

The value ``V_t(e)`` lives on a tanh-concentrated grid of error states (heading and time
periodic) and is read between the points by multilinear interpolation. A backup takes,
for every grid state and every control of a grid over U, the stage cost plus ``gamma``
times the expectation of the interpolated ``V_{t+1}`` at the mean next error state over
the Gaussian noise, by a Gauss-Hermite rule per axis: the noise is diagonal, so the
expectation is a product of 1-D stencils (:mod:`~mpc_zoo.gpi.continuous.quadrature`,
:mod:`~mpc_zoo.gpi.continuous.tables`) that the grid MDP's batched operator contracts
(:class:`mpc_zoo.gpi.bellman.QOperator`). Value iteration runs backward sweeps to a
tolerance (:mod:`~mpc_zoo.gpi.continuous.solver`, which also caches the value on disk).
A collision costs ``collision_cost``: by default times the probability, by the same rule
at the continuous next position, that a step ends in an inflated obstacle or outside the
map (:mod:`~mpc_zoo.gpi.continuous.collision`); or, as under the grid MDP's "cost" rule,
at the grid states there. Under either rule a backup minimises over the admissible
controls only: those whose mean next position lies outside the inflated obstacles and
inside the map, or where none does, those whose mean lies least far inside
(:mod:`~mpc_zoo.gpi.continuous.admissible`), so that no value beyond an obstacle makes
driving into it pay.

At run time the policy minimises the same lookahead over the same admissible controls of
the continuous control box: the best of a grid of candidates, refined by a local lattice
search (:mod:`~mpc_zoo.gpi.continuous.policy`).

The controller is :class:`mpc_zoo.controllers.gpi_continuous.GPIContinuousController`.
"""

from __future__ import annotations

from mpc_zoo.gpi.continuous.policy import ContinuousLookahead, LookaheadResult
from mpc_zoo.gpi.continuous.quadrature import axis_stencil, gauss_hermite, stencil_width
from mpc_zoo.gpi.continuous.settings import (
    COLLISION_RULES,
    CONTINUOUS_PRESETS,
    QUADRATURES,
    ContinuousGPISettings,
    bind_continuous,
    resolve_continuous,
)
from mpc_zoo.gpi.continuous.solver import (
    CONTINUOUS_CACHE_VERSION,
    ContinuousBackup,
    ContinuousSolution,
    LoadedValue,
    bellman_residual_continuous,
    continuous_cache_key,
    load_or_solve_continuous,
    solve_continuous,
)
from mpc_zoo.gpi.continuous.tables import (
    build_continuous_tables,
    collision_table,
    continuous_grids,
)

__all__ = [
    "COLLISION_RULES",
    "CONTINUOUS_CACHE_VERSION",
    "CONTINUOUS_PRESETS",
    "QUADRATURES",
    "ContinuousBackup",
    "ContinuousGPISettings",
    "ContinuousLookahead",
    "ContinuousSolution",
    "LoadedValue",
    "LookaheadResult",
    "axis_stencil",
    "bellman_residual_continuous",
    "bind_continuous",
    "build_continuous_tables",
    "collision_table",
    "continuous_cache_key",
    "continuous_grids",
    "gauss_hermite",
    "load_or_solve_continuous",
    "resolve_continuous",
    "solve_continuous",
    "stencil_width",
]
