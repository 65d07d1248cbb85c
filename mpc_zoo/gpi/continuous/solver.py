"""Value iteration of continuous-value GPI, and the solved value's on-disk cache.

The value is time-periodic: ``V_t`` only reads ``V_{t+1}``. A backward sweep updates
``V_t`` from the freshly updated ``V_{t+1}`` for ``t = n_t - 1 .. 0`` with the batched
Bellman operator of the grid MDP (:class:`mpc_zoo.gpi.bellman.QOperator`) on the
quadrature tables (:mod:`mpc_zoo.gpi.continuous.tables`), so each sweep contracts the
error by ``gamma ** n_t``; it stops when the error left after a sweep, bounded by the
sweep's largest change times ``gamma ** n_t / (1 - gamma ** n_t)``, is below ``tol``. The
operator fills its dense kernel blocks one time step at a time and reduces its Q-values
a few headings at a time, so memory stays at the size of the value and the tables. Each
backup minimises over the admissible controls only
(:mod:`~mpc_zoo.gpi.continuous.admissible`).

:func:`load_or_solve_continuous` keys the solved value by the bound settings and
``problem.key()`` in the cache directory (``MPC_ZOO_CACHE``), as :mod:`mpc_zoo.gpi.cache`
does for the grid MDP; a missing, corrupt or foreign entry is rebuilt, never trusted.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mpc_zoo.cache import cache_dir, exclusive
from mpc_zoo.fileio import replaced_atomically
from mpc_zoo.gpi.bellman import QOperator, to_public_layout, to_solver_layout
from mpc_zoo.gpi.continuous.settings import ContinuousGPISettings, bind_continuous
from mpc_zoo.gpi.continuous.tables import build_continuous_tables, collision_table
from mpc_zoo.gpi.grid import Grids
from mpc_zoo.gpi.memory import MemoryTrace
from mpc_zoo.gpi.tables import MDPTables
from mpc_zoo.model import FloatArray, Problem

CONTINUOUS_CACHE_VERSION = "gpi-continuous-7"
"""Bumped whenever the cached value's format or meaning changes."""


@dataclass
class ContinuousSolution:
    """The solved value on its grid, with what building and solving cost."""

    grids: Grids
    value: NDArray[np.float64]
    """(n_t, n_x, n_y, n_theta): ``V_t`` at the grid points."""
    residuals: list[float] = field(default_factory=list)
    """Largest change of V per backward sweep."""
    converged: bool = False
    build_time: float = 0.0
    """Seconds the tables took."""
    solve_time: float = 0.0
    """Seconds value iteration took."""
    peak_memory: float = 0.0
    """Peak traced memory (bytes) of building and solving."""
    table_bytes: int = 0
    """Bytes the backup tables held."""

    @property
    def sweeps(self) -> int:
        return len(self.residuals)


class ContinuousBackup:
    """The Bellman backup of one time step: the grid MDP's batched operator on the
    quadrature tables, over the admissible controls only, plus the expected collision
    cost of the step under the rule "next"
    (:func:`~mpc_zoo.gpi.continuous.tables.collision_table`); both depend on the speed
    and not on the turn rate."""

    def __init__(self, tables: MDPTables, collision: NDArray[np.float32] | None) -> None:
        self.op = QOperator(tables)
        self.collision = collision
        """(n_t, n_theta, n_v, n_y n_x): ``inf`` on the controls that are not admissible
        plus the collision charge; None: every control admissible, nothing added."""

    def best(self, t: int, v_next: FloatArray) -> FloatArray:
        """``min_u Q(t, ., u)`` at every grid state, solver layout ``(n_theta, n_y, n_x)``."""
        op = self.op
        best = np.empty((op.n_theta, op.n_y * op.n_x))
        for headings, q in op.q_chunks(t, v_next):
            if self.collision is not None:
                by_control = q.reshape(q.shape[0], op.n_v, op.n_omega, -1)
                by_control += self.collision[t, headings][:, :, None, :]
            q.min(axis=1, out=best[headings])
        return best.reshape(op.n_theta, op.n_y, op.n_x) + op.state_cost[t]


def value_sweep(backup: ContinuousBackup, value: FloatArray) -> float:
    """One backward (Gauss-Seidel in time) sweep on ``value`` (solver layout), in place;
    the largest change."""
    change = 0.0
    n_t = backup.op.n_t
    for t in range(n_t - 1, -1, -1):
        updated = backup.best(t, value[(t + 1) % n_t])
        change = max(change, float(np.max(np.abs(updated - value[t]))))
        value[t] = updated
    return change


def bellman_residual_continuous(backup: ContinuousBackup, value: FloatArray) -> float:
    """``max |T V - V|`` of one Jacobi backup of every time step (``value`` in the public
    layout ``(n_t, n_x, n_y, n_theta)``)."""
    solver_value = to_solver_layout(value)
    n_t = backup.op.n_t
    residual = 0.0
    for t in range(n_t):
        updated = backup.best(t, solver_value[(t + 1) % n_t])
        residual = max(residual, float(np.max(np.abs(updated - solver_value[t]))))
    return residual


def solve_continuous(
    problem: Problem, settings: ContinuousGPISettings
) -> tuple[ContinuousSolution, ContinuousBackup]:
    """Build the tables and run value iteration (module docstring); ``problem`` is the
    cost problem, ``settings`` bound. Returns the solution and the backup it used."""
    trace = MemoryTrace()
    try:
        build_start = time.perf_counter()
        tables = build_continuous_tables(problem, settings)
        collision = collision_table(problem, settings, tables.grids)
        tables.build_time = time.perf_counter() - build_start
        start = time.perf_counter()
        backup = ContinuousBackup(tables, collision)
        value = np.zeros(backup.op.state_shape)
        residuals: list[float] = []
        converged = False
        rate = problem.gamma**backup.op.n_t
        for sweep in range(settings.max_sweeps):
            residuals.append(value_sweep(backup, value))
            # From the second sweep on (the first starts from zero) each sweep shrinks
            # the error by about gamma ** n_t: the change bounds what is left.
            if sweep > 0 and residuals[-1] * rate / (1.0 - rate) < settings.tol:
                converged = True
                break
        solve_time = time.perf_counter() - start
        peak = trace.phase_peak()
    finally:
        trace.close()
    table_bytes = tables.nbytes + (0 if collision is None else collision.nbytes)
    solution = ContinuousSolution(
        grids=tables.grids,
        value=to_public_layout(value),
        residuals=residuals,
        converged=converged,
        build_time=tables.build_time,
        solve_time=solve_time,
        peak_memory=peak,
        table_bytes=table_bytes,
    )
    return solution, backup


def continuous_cache_key(problem: Problem, settings: ContinuousGPISettings) -> str:
    """Hash of ``problem.key()`` and every (bound) setting."""
    blob = json.dumps(
        {
            "version": CONTINUOUS_CACHE_VERSION,
            "problem": problem.key(),
            "settings": asdict(settings),
        },
        sort_keys=True,
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


@dataclass
class LoadedValue:
    """A solved value for a problem, and whether it came from the cache."""

    problem: Problem
    """The cost problem (weights from the settings)."""
    settings: ContinuousGPISettings
    """The bound settings."""
    solution: ContinuousSolution
    cached: bool
    load_time: float
    """Seconds spent reading the cache (0 without it)."""


def load_or_solve_continuous(
    problem: Problem, settings: ContinuousGPISettings, cache: bool = True
) -> LoadedValue:
    """The solved value, from the cache when its key matches, else solved (and stored)."""
    cost_problem, bound = bind_continuous(problem, settings)
    if not cache:
        solution, _ = solve_continuous(cost_problem, bound)
        return LoadedValue(cost_problem, bound, solution, False, 0.0)
    key = continuous_cache_key(problem, bound)
    path = cache_dir() / f"gpi-continuous-{key}.npz"
    with exclusive(cache_dir() / f"gpi-continuous-{key}.lock"):
        start = time.perf_counter()
        loaded = _read(path, key)
        load_time = time.perf_counter() - start
        if loaded is not None:
            return LoadedValue(cost_problem, bound, loaded, True, load_time)
        solution, _ = solve_continuous(cost_problem, bound)
        _write(path, key, solution)
    return LoadedValue(cost_problem, bound, solution, False, load_time)


def _write(path: Path, key: str, solution: ContinuousSolution) -> None:
    g = solution.grids
    arrays: dict[str, NDArray[Any]] = {
        "key": np.array(key),
        "grid_x": g.x,
        "grid_y": g.y,
        "grid_theta": g.theta,
        "grid_v": g.v,
        "grid_omega": g.omega,
        "value": solution.value,
        "residuals": np.array(solution.residuals, dtype=float),
        "figures": np.array(
            [
                float(solution.converged),
                solution.build_time,
                solution.solve_time,
                solution.peak_memory,
                float(solution.table_bytes),
            ]
        ),
    }
    with replaced_atomically(path) as tmp, open(tmp, "wb") as handle:
        np.savez(handle, **arrays)  # type: ignore[arg-type]


def _read(path: Path, key: str) -> ContinuousSolution | None:
    if not path.exists():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            a = {name: data[name] for name in data.files}
        if str(a["key"]) != key:
            return None
        converged, build_time, solve_time, peak, table_bytes = (float(v) for v in a["figures"])
        return ContinuousSolution(
            grids=Grids(a["grid_x"], a["grid_y"], a["grid_theta"], a["grid_v"], a["grid_omega"]),
            value=a["value"],
            residuals=[float(r) for r in a["residuals"]],
            converged=bool(converged),
            build_time=build_time,
            solve_time=solve_time,
            peak_memory=peak,
            table_bytes=int(table_bytes),
        )
    except (OSError, ValueError, EOFError, KeyError, TypeError):
        return None  # a corrupt or foreign file is rebuilt, never trusted
