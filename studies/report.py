"""The Markdown report of a study, built from its tables (in the manner of qpbenchmark).

The header states where the numbers come from (date, machine, Python, every solver
library's version, the settings used); the body is the summary table, the noise floor of
PROBLEM.md as a reference line, the baseline's course-error reproduction check and the
figures.
"""

from __future__ import annotations

import datetime as _dt
import importlib.metadata
import json
import math
import os
import platform
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import pandas as pd

from mpc_zoo.fileio import replaced_atomically
from mpc_zoo.model import Problem, noise_floor

LIBRARIES: tuple[str, ...] = (
    "casadi",
    "cvxpy",
    "osqp",
    "clarabel",
    "qpsolvers",
    "daqp",
    "piqp",
    "proxsuite",
    "highspy",
    "quadprog",
    "ecos",
    "scs",
    "numpy",
    "scipy",
    "pandas",
    "matplotlib",
    "dask",
    "distributed",
)
"""Packages whose versions every report states (solvers first)."""

COURSE_REFERENCE = (144.41, 45.18)
"""PROBLEM.md: baseline-p in the course loop with seed 10 (error_trans, error_rot)."""


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as handle:
            for line in handle:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def library_versions(names: Sequence[str] = LIBRARIES) -> dict[str, str]:
    versions = {}
    for name in names:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def qpsolvers_backends() -> list[str]:
    try:
        import qpsolvers

        return sorted(qpsolvers.available_solvers)
    except ImportError:
        return []


def environment() -> dict[str, Any]:
    """Where and with what the study ran."""
    try:
        affinity = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        affinity = os.cpu_count() or 0
    return {
        "date": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M:%S UTC"),
        "cpu": cpu_model(),
        "cores": os.cpu_count() or 0,
        "usable_cores": affinity,
        "platform": platform.platform(),
        "python": sys.version.split()[0],
        "libraries": library_versions(),
        "qpsolvers_backends": qpsolvers_backends(),
    }


def course_reproduction(problem: Problem | None = None) -> tuple[float, float]:
    """Run baseline-p in the public course loop, seed 10: PROBLEM.md's check figure."""
    import mpc_zoo.controllers as controllers
    from mpc_zoo.simulate import course_loop

    return course_loop(controllers.make("baseline-p", problem=problem), problem=problem, seed=10)


def _fmt(value: Any, digits: int = 3) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        if math.isnan(value):
            return "n/a"
        if value != 0 and (abs(value) >= 1e4 or abs(value) < 1e-3):
            return f"{value:.{digits}g}"
        return f"{value:.{digits}f}" if abs(value) < 10 else f"{value:.{max(digits - 1, 1)}f}"
    return str(value)


def _ms(value: float) -> str:
    return "n/a" if not math.isfinite(value) else f"{value * 1e3:.3g}"


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(" --- " for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def summary_tables(summary: pd.DataFrame) -> tuple[str, str, str]:
    """Accuracy and safety; compute; reliability: the three tables of the report."""
    accuracy = []
    compute = []
    reliability = []
    for name, row in summary.iterrows():
        accuracy.append(
            [
                f"`{name}`",
                f"{_fmt(row.aligned_error_trans_mean, 2)} ± {_fmt(row.aligned_error_trans_std, 2)}",
                f"{_fmt(row.aligned_error_rot_mean, 2)} ± {_fmt(row.aligned_error_rot_std, 2)}",
                f"{_fmt(row.course_error_trans_mean, 2)} ± {_fmt(row.course_error_trans_std, 2)}",
                _fmt(row.course_error_rot_mean, 2),
                _fmt(row.rms_pos_error_mean, 3),
                _fmt(row.discounted_cost_mean, 2),
                str(int(row.collision_steps_total)),
                _fmt(row.min_clearance, 3),
                str(int(row.outside_map_steps_total)),
            ]
        )
        compute.append(
            [
                f"`{name}`",
                _ms(row.step_time_median),
                _ms(row.step_time_p95),
                _ms(row.step_time_max),
                _ms(row.step_time_first_median),
                _ms(row.solve_time_median),
                _ms(row.solve_time_p95),
                _ms(row.build_time_median),
                _fmt(row.iterations_mean, 2),
                _fmt(row.setup_time_mean, 3),
                _fmt(row.peak_memory_mb_max, 1),
            ]
        )
        reliability.append(
            [
                f"`{name}`",
                str(int(row.runs)),
                str(int(row.failed_runs)),
                f"{100 * row.failure_rate:.1f} %",
                f"{100 * row.step_failure_rate:.2f} %"
                if math.isfinite(row.step_failure_rate)
                else "n/a",
                _fmt(row.wall_time_mean, 2),
            ]
        )
    acc = markdown_table(
        [
            "controller",
            "aligned trans [m]",
            "aligned rot [rad]",
            "course trans [m]",
            "course rot [rad]",
            "RMS pos [m]",
            "disc. cost",
            "collision steps",
            "min clearance [m]",
            "outside map",
        ],
        accuracy,
    )
    comp = markdown_table(
        [
            "controller",
            "step median [ms]",
            "step p95 [ms]",
            "step max [ms]",
            "first step [ms]",
            "solve median [ms]",
            "solve p95 [ms]",
            "build median [ms]",
            "iterations",
            "setup [s]",
            "peak memory [MB]",
        ],
        compute,
    )
    rel = markdown_table(
        ["controller", "runs", "failed runs", "failure rate", "fallback/failed steps", "wall [s]"],
        reliability,
    )
    return acc, comp, rel


def _settings_rows(
    controller_info: Mapping[str, Mapping[str, Any]],
) -> tuple[list[list[str]], list[str]]:
    """One row per controller; the resolved settings, long and shared by whole families,
    are named once (S1, S2, ...) and listed below the table."""
    rows = []
    labels: dict[str, str] = {}
    for name, info in controller_info.items():
        passed = {**dict(info.get("registered_settings", {})), **dict(info.get("settings", {}))}
        resolved = info.get("controller_settings") or {}
        label = ""
        if resolved:
            text = json.dumps(resolved, default=repr)
            label = labels.setdefault(text, f"S{len(labels) + 1}")
        rows.append(
            [
                f"`{name}`",
                str(info.get("family", "")),
                str(info.get("description", "")).replace("|", "/"),
                "`" + json.dumps(passed, default=repr) + "`" if passed else "defaults",
                label,
            ]
        )
    legend = [f"- **{label}**: `{text}`" for text, label in labels.items()]
    return rows, legend


def _setup_section(controller_info: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """What controllers reported about their one-off setup (GPI: MDP build and solve)."""
    rows = []
    for name, info in controller_info.items():
        setup = {k: v for k, v in dict(info.get("setup_info") or {}).items() if v}
        if setup:
            items = ", ".join(
                f"{k} = {v / 2**20:.1f} MB" if "memory" in k else f"{k} = {_fmt(float(v), 3)}"
                for k, v in setup.items()
            )
            rows.append([f"`{name}`", items])
    if not rows:
        return []
    return [
        "### Setup details (first run of each controller, as it reported them; times in s)",
        "",
        markdown_table(["controller", "setup_info"], rows),
        "",
    ]


def write_report(
    path: Path,
    title: str,
    summary: pd.DataFrame,
    runs: pd.DataFrame,
    config_lines: Sequence[str],
    controller_info: Mapping[str, Mapping[str, Any]],
    figures: Mapping[str, Path],
    problem: Problem,
    noise_scale: float = 1.0,
    noise_off: bool = False,
    env: Mapping[str, Any] | None = None,
    reproduction: tuple[float, float] | None = None,
    elapsed_s: float | None = None,
) -> Path:
    """Write the Markdown report; figures are linked relative to the report's folder."""
    env = dict(env or environment())
    floor = 0.0 if noise_off else noise_floor(problem) * noise_scale
    libraries = env["libraries"]
    lines: list[str] = [f"# {title}", ""]
    lines += [
        "| | |",
        "| --- | --- |",
        f"| Date | {env['date']} |",
        f"| CPU | {env['cpu']} |",
        f"| Cores | {env['cores']} ({env['usable_cores']} usable) |",
        f"| Platform | {env['platform']} |",
        f"| Python | {env['python']} |",
        *(f"| {name} | {version} |" for name, version in libraries.items()),
        f"| qpsolvers backends | {', '.join(env['qpsolvers_backends']) or 'none'} |",
    ]
    if elapsed_s is not None:
        lines.append(f"| Study wall time | {elapsed_s:.1f} s |")
    lines += ["", "## Settings", "", *(f"- {line}" for line in config_lines), ""]
    settings_rows, settings_legend = _settings_rows(controller_info)
    lines += [
        markdown_table(
            ["controller", "family", "description", "settings passed", "resolved settings"],
            settings_rows,
        ),
        "",
    ]
    if settings_legend:
        lines += ["Resolved settings:", "", *settings_legend, ""]
    acc, comp, rel = summary_tables(summary)
    lines += [
        "## Accuracy and safety",
        "",
        "Means ± standard deviations over seeds of the successful runs; the *aligned* error "
        "(x_{t+1} against r_{t+1}) is the honest tracking error, the *course* error "
        "(x_{t+1} against r_t) is the figure public write-ups of this problem quote "
        "(PROBLEM.md). Collision and outside-map steps are totals over all seeds, the "
        "clearance the smallest over all seeds (negative: inside an obstacle).",
        "",
        acc,
        "",
    ]
    if floor > 0:
        lines += [
            f"**Reference line: noise floor {floor:.2f} m** of aligned translational error over "
            f"{problem.n_steps} steps (PROBLEM.md: one step of noise alone moves the robot by "
            f"sigma·sqrt(pi/2) = {floor / problem.n_steps:.3f} m on average). Episodes shorter "
            "than the full 240 steps scale it down in proportion.",
            "",
        ]
    else:
        lines += ["No motion noise in this scenario: the noise floor is 0.", ""]
    if reproduction is not None:
        trans, rot = reproduction
        ok = abs(trans - COURSE_REFERENCE[0]) < 0.01 and abs(rot - COURSE_REFERENCE[1]) < 0.01
        lines += [
            "**Reproduction check** (`baseline-p` in the public course loop, seed 10): "
            f"error_trans = {trans:.2f}, error_rot = {rot:.2f}; PROBLEM.md gives "
            f"{COURSE_REFERENCE[0]:.2f} / {COURSE_REFERENCE[1]:.2f} "
            f"({'reproduced' if ok else 'NOT reproduced'}).",
            "",
        ]
    lines += [
        "## Compute",
        "",
        "Step time is the wall time of the controller's whole `step` call; solve time the "
        "time inside the numerical solver; build time the per-step problem build or fill. "
        "Percentiles pool every warm step (t >= 1) of every successful run; the first "
        "(cold) step is its median over seeds. Setup is the one-off build (for GPI: "
        "building and solving the MDP) and its peak memory.",
        "",
        comp,
        "",
        *_setup_section(controller_info),
        "## Reliability",
        "",
        rel,
        "",
    ]
    failed = runs[runs["status"] == "failed"]
    if not failed.empty:
        lines += ["### Failed runs", ""]
        lines += [
            markdown_table(
                ["controller", "seed", "error"],
                [
                    [f"`{r.controller}`", str(r.seed), str(r.error).replace("|", "/")[:300]]
                    for r in failed.itertuples()
                ],
            ),
            "",
        ]
    if figures:
        lines += ["## Figures", ""]
        for caption, figure in figures.items():
            rel_path = os.path.relpath(figure, path.parent)
            pdf = Path(figure).with_suffix(".pdf")
            extra = f" ([PDF]({os.path.relpath(pdf, path.parent)}))" if pdf.exists() else ""
            lines += [f"### {caption}{extra}", "", f"![{caption}]({rel_path})", ""]
    with replaced_atomically(path) as tmp:
        tmp.write_text("\n".join(lines), encoding="utf-8")
    return path
