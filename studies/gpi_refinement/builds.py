"""The builds of the refinement study: each (method, grid) value solved once, before the
runs, in the study's own process.

The runs then load the solved value from the cache (every worker would otherwise solve
it again), and this table keeps what the solve cost when it was done, here or when its
cache entry was written: the ``cold_*`` figures of the controller's set-up record
(:class:`~mpc_zoo.controllers.setup.GPISetup`). A build that fails is a row with its
error; its runs then fail too, each a recorded row.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import pandas as pd

import mpc_zoo.controllers as controllers
from studies.gpi_refinement.plan import Build, RefinementPlan

BUILD_COLUMNS: dict[str, str] = {
    "method": "how the grid becomes a controller",
    "grid": "the state grid n_x x n_y x n_theta",
    "n_states": "states of the grid, time included",
    "status": "ok, or failed (error says why)",
    "error": "the build's error, one line",
    "build_s": "building the MDP's tables (or the value's), when it was done, in seconds",
    "solve_s": "solving for the value (and policy), when it was done, in seconds",
    "peak_memory_gib": "peak traced memory of building and solving, in GiB",
    "table_bytes": "bytes of the stored tables",
    "iterations": "the solver's iterations (policy improvements or value sweeps)",
    "bellman_residual": "max |T V - V| at the end",
    "from_cache": "whether this study loaded it from the cache (the figures are the entry's)",
}
GIB = float(2**30)


def _number(setup: object, name: str, fallback: str | None = None) -> float:
    value = getattr(setup, name, None)
    if value is None and fallback is not None:
        value = getattr(setup, fallback, None)
    return float("nan") if value is None else float(value)


def build_one(plan: RefinementPlan, build: Build) -> dict[str, Any]:
    """One build's row: the controller made once (cache on), its set-up's cold figures."""
    row: dict[str, Any] = {
        "method": build.method.label,
        "grid": build.size.label,
        "n_states": build.size.n_states(plan.n_t),
    }
    try:
        controller = controllers.make(
            build.method.controller, problem=plan.problem, **dict(build.settings)
        )
    except Exception as exc:  # a refused grid, memory, a solver error: recorded, not raised
        message = " ".join(str(exc).split()) or type(exc).__name__
        return {**row, "status": "failed", "error": f"{type(exc).__name__}: {message}"}
    setup = controller.setup
    return {
        **row,
        "status": "ok",
        "error": "",
        "build_s": _number(setup, "cold_build_time", "build_time"),
        "solve_s": _number(setup, "cold_solve_time", "solve_time"),
        "peak_memory_gib": _number(setup, "cold_peak_memory", "peak_memory") / GIB,
        "table_bytes": _number(setup, "table_bytes"),
        "iterations": _number(setup, "iterations"),
        "bellman_residual": _number(setup, "bellman_residual"),
        "from_cache": bool(getattr(setup, "loaded_from_cache", False)),
    }


def build_all(plan: RefinementPlan, report: Callable[[str], None] | None = None) -> pd.DataFrame:
    """Every build of the plan, in order, as the table of :data:`BUILD_COLUMNS`."""
    rows = []
    for build in plan.builds:
        row = build_one(plan, build)
        if report is not None:
            figures = (
                f"build {row['build_s']:.1f} s, solve {row['solve_s']:.1f} s, "
                f"peak {row['peak_memory_gib']:.2f} GiB"
                + (" (cached)" if row["from_cache"] else "")
                if row["status"] == "ok"
                else row["error"]
            )
            report(f"{build.method.label} {build.size.label}: {figures}")
        rows.append(row)
    return pd.DataFrame(rows, columns=list(BUILD_COLUMNS))
