"""GPI's on-disk build cache and :func:`load_or_solve`, the entry point that uses it.

Tables and solutions are cached on disk (``MPC_ZOO_CACHE``, default
``~/.cache/mpc_zoo``), keyed by a hash of the settings that determine them and
``problem.key()`` (:func:`cache_key`). A missing, corrupt or foreign entry is rebuilt,
never trusted; concurrent callers of one solution wait for each other on a lock file.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
from numpy.typing import NDArray

from mpc_zoo.cache import cache_dir, exclusive
from mpc_zoo.fileio import replaced_atomically
from mpc_zoo.gpi.grid import Grids
from mpc_zoo.gpi.memory import MemoryTrace
from mpc_zoo.gpi.settings import GPISettings, bind, collision_margin
from mpc_zoo.gpi.solver import GPISolveOptions, Solution, options_key, solve
from mpc_zoo.gpi.tables import MDPTables, build_tables
from mpc_zoo.model import Problem

CACHE_VERSION = "gpi-2"
"""Bumped whenever the table or solution format or meaning changes."""

T = TypeVar("T")

TABLE_FIELDS = (
    "n_t",
    "n_x",
    "n_y",
    "n_theta",
    "n_v",
    "n_omega",
    "position_range",
    "spacing",
    "position_concentration",
    "theta_concentration",
    "kernel",
    "stencil",
    "collision_rule",
    "collision_margin",
    "collision_cost",
    "gamma",
    "Q",
    "R",
    "q",
)
"""The settings that determine the tables; the solution is keyed by every setting."""


def cache_key(problem: Problem, settings: GPISettings, what: str) -> str:
    """Hash of ``problem.key()`` and the settings behind ``what`` ("tables"/"solution")."""
    data = asdict(settings)
    # The tables see the margin rule only through the margin it gives: key by that value
    # (so the default's keys, and caches, are those of before the rule existed).
    data["collision_margin"] = collision_margin(problem, settings)
    for name in ("margin_rule", "collision_risk", "margin_growth_steps"):
        del data[name]
    if what == "tables":
        data = {name: data[name] for name in TABLE_FIELDS}
    elif what != "solution":
        raise ValueError(f"what must be 'tables' or 'solution', got {what!r}")
    blob = json.dumps(
        {"version": CACHE_VERSION, "what": what, "problem": problem.key(), "settings": data},
        sort_keys=True,
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


def _save(path: Path, arrays: dict[str, NDArray[Any]]) -> None:
    with replaced_atomically(path) as tmp, open(tmp, "wb") as handle:
        # numpy's stubs read **arrays as possibly filling allow_pickle (numpy >= 2.1);
        # passing it would store an array of that name on numpy 1.26.
        np.savez(handle, **arrays)  # type: ignore[arg-type]


def _load(path: Path, key: str) -> dict[str, NDArray[Any]] | None:
    if not path.exists():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {name: data[name] for name in data.files}
    except (OSError, ValueError, EOFError):
        return None  # a corrupt or foreign file is rebuilt, never trusted
    if str(arrays.get("key", "")) != key:
        return None
    return arrays


def _tables_to_arrays(tables: MDPTables, key: str) -> dict[str, NDArray[Any]]:
    g = tables.grids
    return {
        "key": np.array(key),
        "grid_x": g.x,
        "grid_y": g.y,
        "grid_theta": g.theta,
        "grid_v": g.v,
        "grid_omega": g.omega,
        "x_index": tables.x_index,
        "x_weight": tables.x_weight,
        "y_index": tables.y_index,
        "y_weight": tables.y_weight,
        "theta_index": tables.theta_index,
        "theta_weight": tables.theta_weight,
        "state_cost": tables.state_cost,
        "control_cost": tables.control_cost,
        "unsafe": tables.unsafe,
        "scalars": np.array([tables.gamma, tables.collision_cost, float(tables.forbid)]),
        "build_time": np.array(tables.build_time),
        "build_peak_memory": np.array(tables.build_peak_memory),
    }


def _tables_from_arrays(a: dict[str, NDArray[Any]]) -> MDPTables:
    gamma, collision_cost, forbid = (float(v) for v in a["scalars"])
    return MDPTables(
        grids=Grids(a["grid_x"], a["grid_y"], a["grid_theta"], a["grid_v"], a["grid_omega"]),
        x_index=a["x_index"],
        x_weight=a["x_weight"],
        y_index=a["y_index"],
        y_weight=a["y_weight"],
        theta_index=a["theta_index"],
        theta_weight=a["theta_weight"],
        state_cost=a["state_cost"],
        control_cost=a["control_cost"],
        unsafe=a["unsafe"],
        gamma=gamma,
        collision_cost=collision_cost,
        forbid=bool(forbid),
        build_time=float(a["build_time"]),
        build_peak_memory=float(a["build_peak_memory"]),
    )


def _solution_to_arrays(solution: Solution, key: str) -> dict[str, NDArray[Any]]:
    return {
        "key": np.array(key),
        "policy_v": solution.policy_v,
        "policy_w": solution.policy_w,
        "value": solution.value,
        "residuals": np.array(solution.residuals, dtype=float),
        "counts": np.array(
            [
                solution.iterations,
                solution.eval_sweeps,
                solution.value_sweeps,
                int(solution.converged),
            ]
        ),
        "solve_time": np.array(solution.solve_time),
        "solve_peak_memory": np.array(solution.solve_peak_memory),
    }


def _solution_from_arrays(a: dict[str, NDArray[Any]]) -> Solution:
    iterations, eval_sweeps, value_sweeps, converged = (int(c) for c in a["counts"])
    return Solution(
        policy_v=a["policy_v"],
        policy_w=a["policy_w"],
        value=a["value"],
        residuals=[float(r) for r in a["residuals"]],
        iterations=iterations,
        eval_sweeps=eval_sweeps,
        value_sweeps=value_sweeps,
        converged=bool(converged),
        solve_time=float(a["solve_time"]),
        solve_peak_memory=float(a["solve_peak_memory"]),
    )


def _read_entry(path: Path, key: str, convert: Callable[[dict[str, NDArray[Any]]], T]) -> T | None:
    """The cache entry at ``path``, or None when it is missing, corrupt or foreign."""
    arrays = _load(path, key)
    if arrays is None:
        return None
    try:
        return convert(arrays)
    except (KeyError, TypeError, ValueError):
        return None  # an entry without the fields this version writes is rebuilt


@dataclass
class SolvedMDP:
    """Tables and solution, with where they came from and what they cost."""

    problem: Problem
    """The cost problem (weights from the settings)."""
    settings: GPISettings
    tables: MDPTables
    solution: Solution
    tables_cached: bool
    solution_cached: bool
    build_time: float
    """Seconds spent building the tables in this call (0 when loaded)."""
    solve_time: float
    """Seconds spent solving in this call (0 when loaded)."""
    load_time: float
    peak_memory: float
    """Peak traced memory of this call (bytes): loading, building and solving."""

    @property
    def cold_build_time(self) -> float:
        """Seconds the tables took when they were built, here or for the cache."""
        return self.tables.build_time

    @property
    def cold_solve_time(self) -> float:
        """Seconds the solution took when it was computed, here or for the cache."""
        return self.solution.solve_time

    @property
    def cold_setup_time(self) -> float:
        """Seconds a call without the cache takes to build and solve (the cold figures)."""
        return self.tables.build_time + self.solution.solve_time

    @property
    def cold_peak_memory(self) -> float:
        """Peak traced memory (bytes) of building and solving without the cache: the
        larger phase, each measured when it ran and stored with its cache entry."""
        return max(self.tables.build_peak_memory, self.solution.solve_peak_memory)


def load_or_solve(
    problem: Problem,
    settings: GPISettings,
    cache: bool = True,
    progress: bool | None = None,
    options: GPISolveOptions | None = None,
) -> SolvedMDP:
    """The solved MDP, from the cache when both keys match, else built and stored;
    ``options`` choose how it is solved (:func:`~mpc_zoo.gpi.solver.solve`)."""
    if not cache:
        return _load_or_solve(problem, settings, cache, progress, options)
    solution_key = cache_key(problem, bind(problem, settings)[1], "solution")
    with exclusive(cache_dir() / f"gpi-{options_key(solution_key, options)}.lock"):
        return _load_or_solve(problem, settings, cache, progress, options)


def _load_or_solve(
    problem: Problem,
    settings: GPISettings,
    cache: bool,
    progress: bool | None,
    options: GPISolveOptions | None = None,
) -> SolvedMDP:
    cost_problem, bound = bind(problem, settings)
    directory = cache_dir()
    tables_key = cache_key(problem, bound, "tables")
    solution_key = options_key(cache_key(problem, bound, "solution"), options)
    tables_path = directory / f"gpi-tables-{tables_key}.npz"
    solution_path = directory / f"gpi-solution-{solution_key}.npz"
    trace = MemoryTrace()
    try:
        load_start = time.perf_counter()
        tables = solution = None
        if cache:
            tables = _read_entry(tables_path, tables_key, _tables_from_arrays)
            if tables is not None:
                solution = _read_entry(solution_path, solution_key, _solution_from_arrays)
        load_time = time.perf_counter() - load_start
        peak = trace.phase_peak()
        tables_cached = tables is not None
        solution_cached = solution is not None
        build_time = solve_time = 0.0
        if tables is None:
            tables = build_tables(cost_problem, bound, progress)
            tables.build_peak_memory = trace.phase_peak()
            peak = max(peak, tables.build_peak_memory)
            build_time = tables.build_time
            if cache:
                _save(tables_path, _tables_to_arrays(tables, tables_key))
        if solution is None:
            solution = solve(tables, bound, progress, options)
            solution.solve_peak_memory = trace.phase_peak()
            peak = max(peak, solution.solve_peak_memory)
            solve_time = solution.solve_time
            if cache:
                _save(solution_path, _solution_to_arrays(solution, solution_key))
    finally:
        trace.close()
    return SolvedMDP(
        problem=cost_problem,
        settings=bound,
        tables=tables,
        solution=solution,
        tables_cached=tables_cached,
        solution_cached=solution_cached,
        build_time=build_time,
        solve_time=solve_time,
        load_time=load_time,
        peak_memory=peak,
    )
