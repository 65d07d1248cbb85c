"""The Markdown report of a study, built from its tables (in the manner of qpbenchmark).

The header states what made the numbers (mpc_zoo version, git commit, the command line)
and where (date, machine, Python, every solver library's version); then the settings, the
accuracy table with the noise floor of ``docs/problem.md`` as a reference line and the
baseline's course-error reproduction check, compute (with each controller's one-off setup),
reliability and the figures. Each section is one function; :func:`write_report` joins them.

A value that was not measured (no peak memory recorded, no solver iterations, a single
seed's spread) is a dash, never 0.
"""

from __future__ import annotations

import datetime as _dt
import importlib.metadata
import json
import math
import numbers
import os
import platform
import shlex
import subprocess
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd

import mpc_zoo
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
"""docs/problem.md: baseline-p in the course loop with seed 10 (error_trans, error_rot)."""

PROBLEM_DOC = "docs/problem.md"
"""Where the problem statement and its scoring live, in the repository."""

NOT_MEASURED = "–"
"""What a table shows where a value was not measured."""

NOISE_MODE_SENTENCES: dict[str, str] = {
    "crn": "common random numbers: each seed's whole noise sequence is drawn up front from "
    "`numpy.random.default_rng(seed)`, so every controller meets the same noise per seed",
    "course": "the public course loop's draws: `np.random.seed(seed)`, then `normal(0, "
    "sigma_xy, 2)` and `normal(0, sigma_theta, 1)` each step (from a private legacy "
    "`RandomState`, the same stream), so every controller meets the same noise per seed, "
    "the noise public write-ups of this problem saw",
    "off": "no motion noise",
}
"""What each noise mode of ``mpc_zoo.simulate`` means, in the report's words."""


# -- what made the study -------------------------------------------------------------------
@dataclass(frozen=True)
class Provenance:
    """The code that produced a study and how it was started."""

    version: str
    commit: str | None
    """The git commit of the checkout holding ``mpc_zoo``; None outside a git checkout."""
    dirty: bool | None
    """Whether tracked files differed from that commit; None when unknown."""
    command: str | None
    """The command line, as it could be typed again; None when not given."""


def command_text(argv: Sequence[str]) -> str:
    """``sys.argv`` as a command to type again: a ``studies`` module run as a script
    (``python -m studies.x`` makes argv[0] the module's file) is written back as ``-m``."""
    if not argv:
        return ""
    first = Path(argv[0])
    if first.suffix == ".py" and first.parent.name == "studies":
        head = ["python", "-m", f"studies.{first.stem}"]
    else:
        head = [argv[0]]
    return shlex.join([*head, *argv[1:]])


def _git(root: Path, *args: str) -> str | None:
    try:
        done = subprocess.run(
            ["git", "-C", str(root), *args],
            capture_output=True,
            text=True,
            timeout=10,
            check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return done.stdout if done.returncode == 0 else None


def provenance(command_line: Sequence[str] | None = None, root: Path | None = None) -> Provenance:
    """mpc_zoo's version, the git commit of the checkout it was imported from (``root``),
    whether tracked files were modified, and the command line."""
    root = Path(mpc_zoo.__file__).resolve().parents[1] if root is None else root
    commit = _git(root, "rev-parse", "HEAD")
    # Untracked files are left out: a study writing its outputs inside the checkout would
    # otherwise make every report say "dirty".
    status = _git(root, "status", "--porcelain", "--untracked-files=no") if commit else None
    return Provenance(
        version=mpc_zoo.__version__,
        commit=commit.strip() if commit else None,
        dirty=None if status is None else bool(status.strip()),
        command=command_text(command_line) if command_line is not None else None,
    )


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
    """Run baseline-p in the public course loop, seed 10: docs/problem.md's check figure."""
    import mpc_zoo.controllers as controllers
    from mpc_zoo.simulate import course_loop

    return course_loop(controllers.make("baseline-p", problem=problem), problem=problem, seed=10)


def noise_mode_sentence(mode: str) -> str:
    """The settings line for a noise mode: ``noise mode `crn` (common random numbers...)``."""
    try:
        meaning = NOISE_MODE_SENTENCES[mode]
    except KeyError:
        raise ValueError(
            f"unknown noise mode {mode!r}; known: {', '.join(NOISE_MODE_SENTENCES)}"
        ) from None
    return f"noise mode `{mode}`: {meaning}"


# -- formatting ----------------------------------------------------------------------------
def _finite(value: Any) -> bool:
    # numbers.Real: numpy scalars, which a table row holds, are registered as Real too
    return isinstance(value, numbers.Real) and math.isfinite(value)


def _fmt(value: Any, digits: int = 3) -> str:
    """A number for a table: a dash where it was not measured (None, NaN)."""
    if value is None or value is pd.NA:
        return NOT_MEASURED
    if isinstance(value, float):
        if not math.isfinite(value):
            return NOT_MEASURED
        if value != 0 and (abs(value) >= 1e4 or abs(value) < 1e-3):
            return f"{value:.{digits}g}"
        return f"{value:.{digits}f}" if abs(value) < 10 else f"{value:.{max(digits - 1, 1)}f}"
    return str(value)


def _positive(value: Any, digits: int = 3) -> str:
    """A quantity that cannot be 0 when measured (peak memory, setup time): 0, as the run
    table records a controller that did not report it, is shown as not measured."""
    return _fmt(value, digits) if _finite(value) and value > 0 else NOT_MEASURED


def _spread(mean: Any, std: Any, digits: int = 2) -> str:
    """``mean ± std``; the spread a dash where it was not measured (a single seed)."""
    if not _finite(mean):
        return NOT_MEASURED
    return f"{_fmt(mean, digits)} ± {_fmt(std, digits)}"


def _count(value: Any) -> str:
    """A count; a dash where it was not recorded (NA, or a table from before the column)."""
    if value is None or pd.isna(value):
        return NOT_MEASURED
    return str(int(value))


def _ms(value: Any) -> str:
    """Seconds as milliseconds. A measured span is never exactly 0: 0 is what the step
    table holds for a controller without that part (the baseline has no solver)."""
    return f"{value * 1e3:.3g}" if _finite(value) and value > 0 else NOT_MEASURED


def _percent(value: Any, digits: int) -> str:
    return f"{100 * value:.{digits}f} %" if _finite(value) else NOT_MEASURED


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(" --- " for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


# -- the three summary tables --------------------------------------------------------------
ACCURACY_HEADER = (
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
    "impossible-state steps",
)
COMPUTE_HEADER = (
    "controller",
    "step median [ms]",
    "step p95 [ms]",
    "step max [ms]",
    "first step [ms]",
    "solve median [ms]",
    "solve p95 [ms]",
    "solver-reported median [ms]",
    "build median [ms]",
    "iterations",
    "setup [s]",
    "peak memory [MB]",
)
RELIABILITY_HEADER = (
    "controller",
    "runs",
    "failed runs",
    "failure rate",
    "fallback/failed steps",
    "wall [s]",
)


def _accuracy_row(name: str, row: Any) -> list[str]:
    return [
        f"`{name}`",
        _spread(row.aligned_error_trans_mean, row.aligned_error_trans_std),
        _spread(row.aligned_error_rot_mean, row.aligned_error_rot_std),
        _spread(row.course_error_trans_mean, row.course_error_trans_std),
        _spread(row.course_error_rot_mean, row.course_error_rot_std),
        _spread(row.rms_pos_error_mean, row.rms_pos_error_std, 3),
        _spread(row.discounted_cost_mean, row.discounted_cost_std),
        str(int(row.collision_steps_total)),
        _fmt(row.min_clearance, 3),
        str(int(row.outside_map_steps_total)),
        _count(getattr(row, "impossible_state_steps_total", None)),
    ]


def _compute_row(name: str, row: Any) -> list[str]:
    setup = (
        _spread(row.setup_time_mean, row.setup_time_std, 3)
        if _finite(row.setup_time_mean) and row.setup_time_mean > 0
        else NOT_MEASURED
    )
    return [
        f"`{name}`",
        _ms(row.step_time_median),
        _ms(row.step_time_p95),
        _ms(row.step_time_max),
        _ms(row.step_time_first_median),
        _ms(row.solve_time_median),
        _ms(row.solve_time_p95),
        _ms(getattr(row, "solver_reported_time_median", None)),
        _ms(row.build_time_median),
        # a controller without an iterative solver (baseline, GPI) records 0 iterations
        _spread(row.iterations_mean, row.iterations_std)
        if _finite(row.iterations_mean) and row.iterations_mean > 0
        else NOT_MEASURED,
        setup,
        _positive(row.peak_memory_mb_max, 1),
    ]


def _reliability_row(name: str, row: Any) -> list[str]:
    return [
        f"`{name}`",
        str(int(row.runs)),
        str(int(row.failed_runs)),
        _percent(row.failure_rate, 1),
        _percent(row.step_failure_rate, 2),
        _spread(row.wall_time_mean, row.wall_time_std),
    ]


def accuracy_table(summary: pd.DataFrame) -> str:
    rows = [_accuracy_row(str(name), row) for name, row in summary.iterrows()]
    return markdown_table(ACCURACY_HEADER, rows)


def compute_table(summary: pd.DataFrame) -> str:
    rows = [_compute_row(str(name), row) for name, row in summary.iterrows()]
    return markdown_table(COMPUTE_HEADER, rows)


def reliability_table(summary: pd.DataFrame) -> str:
    rows = [_reliability_row(str(name), row) for name, row in summary.iterrows()]
    return markdown_table(RELIABILITY_HEADER, rows)


# -- sections ------------------------------------------------------------------------------
def header_section(
    title: str,
    env: Mapping[str, Any],
    made_by: Provenance,
    elapsed_s: float | None = None,
) -> list[str]:
    """The title and the table of what made the study and where it ran."""
    if made_by.commit is None:
        commit = "not a git checkout"
    else:
        state = {True: "tracked files modified", False: "clean", None: "state unknown"}
        commit = f"`{made_by.commit}` ({state[made_by.dirty]})"
    command = f"`{made_by.command}`" if made_by.command else NOT_MEASURED
    lines = [
        f"# {title}",
        "",
        "| | |",
        "| --- | --- |",
        f"| mpc_zoo | {made_by.version} |",
        f"| Git commit | {commit} |",
        f"| Command | {command.replace('|', '/')} |",
        f"| Date | {env['date']} |",
        f"| CPU | {env['cpu']} |",
        f"| Cores | {env['cores']} ({env['usable_cores']} usable) |",
        f"| Platform | {env['platform']} |",
        f"| Python | {env['python']} |",
        *(f"| {name} | {version} |" for name, version in env["libraries"].items()),
        f"| qpsolvers backends | {', '.join(env['qpsolvers_backends']) or 'none'} |",
    ]
    if elapsed_s is not None:
        lines.append(f"| Study wall time | {elapsed_s:.1f} s |")
    return [*lines, ""]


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


def settings_section(
    config_lines: Sequence[str],
    controller_info: Mapping[str, Mapping[str, Any]],
    noise_mode: str | None = None,
) -> list[str]:
    """The study's configuration, the noise mode in words and each controller's settings."""
    lines = ["## Settings", ""]
    if noise_mode is not None:
        lines.append(f"- {noise_mode_sentence(noise_mode)}")
    lines += [*(f"- {line}" for line in config_lines), ""]
    rows, legend = _settings_rows(controller_info)
    lines += [
        markdown_table(
            ["controller", "family", "description", "settings passed", "resolved settings"],
            rows,
        ),
        "",
    ]
    if legend:
        lines += ["Resolved settings:", "", *legend, ""]
    return lines


def _noise_floor_lines(problem: Problem, floor: float) -> list[str]:
    if floor <= 0:
        return ["No motion noise in this scenario: the noise floor is 0.", ""]
    return [
        f"**Reference line: noise floor {floor:.2f} m** of aligned translational error over "
        f"{problem.n_steps} steps ({PROBLEM_DOC}: one step of noise alone moves the robot by "
        f"sigma·sqrt(pi/2) = {floor / problem.n_steps:.3f} m on average, so the floor grows "
        "with the episode's length).",
        "",
    ]


def _reproduction_lines(reproduction: tuple[float, float] | None) -> list[str]:
    if reproduction is None:
        return []
    trans, rot = reproduction
    ok = abs(trans - COURSE_REFERENCE[0]) < 0.01 and abs(rot - COURSE_REFERENCE[1]) < 0.01
    return [
        "**Reproduction check** (`baseline-p` in the public course loop, seed 10): "
        f"error_trans = {trans:.2f}, error_rot = {rot:.2f}; {PROBLEM_DOC} gives "
        f"{COURSE_REFERENCE[0]:.2f} / {COURSE_REFERENCE[1]:.2f} "
        f"({'reproduced' if ok else 'NOT reproduced'}).",
        "",
    ]


def accuracy_section(
    summary: pd.DataFrame,
    problem: Problem,
    floor: float,
    reproduction: tuple[float, float] | None = None,
) -> list[str]:
    """Tracking error and safety per controller, the noise floor and the course check."""
    return [
        "## Accuracy and safety",
        "",
        "Mean ± sample standard deviation (ddof 1) over the seeds of the successful runs "
        f"({NOT_MEASURED}: not measured, e.g. the spread of a single seed). The *aligned* "
        "error (x_{t+1} against r_{t+1}) is the honest tracking error, the *course* error "
        "(x_{t+1} against r_t) is the figure public write-ups of this problem quote "
        f"({PROBLEM_DOC}). Collision and outside-map steps are totals over all seeds, the "
        "clearance the smallest over all seeds (negative: inside an obstacle). "
        "Impossible-state steps are steps whose current state was already inside an "
        "obstacle or outside the map, flagged by the controller.",
        "",
        accuracy_table(summary),
        "",
        *_noise_floor_lines(problem, floor),
        *_reproduction_lines(reproduction),
    ]


def _cold_setup_rows(controller_info: Mapping[str, Mapping[str, Any]]) -> list[list[str]]:
    """Controllers that cache their one-off build (GPI): this run's setup beside the cold
    build's, so that a run that loaded the cache reports the same cold figures as one that
    built it."""
    rows = []
    for name, info in controller_info.items():
        setup = dict(info.get("setup_info") or {})
        if not any(key.startswith("cold_") for key in setup):
            continue
        tables, solution = setup.get("tables_cached"), setup.get("solution_cached")
        if tables is None and solution is None:
            origin = NOT_MEASURED
        elif tables and solution:
            origin = "loaded from cache"
        elif tables:
            origin = "tables loaded, solved now"
        else:
            origin = "built now"
        memory = setup.get("peak_memory")
        cold_memory = setup.get("cold_peak_memory")
        rows.append(
            [
                f"`{name}`",
                origin,
                _positive(setup.get("setup_time")),
                _positive(memory / 2**20 if memory is not None else None, 1),
                _positive(setup.get("cold_build_time")),
                _positive(setup.get("cold_solve_time")),
                _positive(setup.get("cold_setup_time")),
                _positive(cold_memory / 2**20 if cold_memory is not None else None, 1),
            ]
        )
    return rows


COLD_SETUP_HEADER = (
    "controller",
    "this run",
    "setup this run [s]",
    "peak memory this run [MB]",
    "cold build [s]",
    "cold solve [s]",
    "cold setup [s]",
    "cold peak memory [MB]",
)


def _setup_details(controller_info: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """What controllers reported about their one-off setup, as reported (non-zero keys)."""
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


def compute_section(
    summary: pd.DataFrame, controller_info: Mapping[str, Mapping[str, Any]]
) -> list[str]:
    """Step, solve and build times, iterations, setup and memory; the one-off setup."""
    lines = [
        "## Compute",
        "",
        "Step time is the wall time of the controller's whole `step` call; solve time the "
        "time inside the numerical solver and build time the per-step problem build or "
        "fill, both measured on the same clock as spans inside the step. *Solver-reported* "
        "is the solver's own figure for its solve, a different clock, shown apart "
        f"({NOT_MEASURED}: the solver reports none). "
        "Percentiles pool every warm step (t >= 1) of every successful run; the first "
        "(cold) step is its median over seeds. Iterations and setup are mean ± std over "
        "seeds; setup is the one-off build (for GPI: building and solving the MDP, or "
        "loading it from the cache) and peak memory its largest over seeds "
        f"({NOT_MEASURED}: the controller does not report it).",
        "",
        compute_table(summary),
        "",
    ]
    cold = _cold_setup_rows(controller_info)
    if cold:
        lines += [
            "### One-off setup, cold and this run",
            "",
            "A cached build is timed when it is first made; *cold* is that build, the same "
            "whether this run built it or loaded it.",
            "",
            markdown_table(COLD_SETUP_HEADER, cold),
            "",
        ]
    return lines + _setup_details(controller_info)


def reliability_section(summary: pd.DataFrame, runs: pd.DataFrame) -> list[str]:
    """Failed runs and fallback steps per controller, and every failed run's message."""
    lines = ["## Reliability", "", reliability_table(summary), ""]
    failed = runs[runs["status"] == "failed"]
    if not failed.empty:
        rows = [
            [f"`{r.controller}`", str(r.seed), str(r.error).replace("|", "/")[:300]]
            for r in failed.itertuples()
        ]
        lines += ["### Failed runs", "", markdown_table(["controller", "seed", "error"], rows), ""]
    return lines


def figures_section(figures: Mapping[str, Path], report_dir: Path) -> list[str]:
    """Every figure, linked relative to the report's folder, with its PDF where written."""
    if not figures:
        return []
    lines = ["## Figures", ""]
    for caption, figure in figures.items():
        rel_path = os.path.relpath(figure, report_dir)
        pdf = Path(figure).with_suffix(".pdf")
        extra = f" ([PDF]({os.path.relpath(pdf, report_dir)}))" if pdf.exists() else ""
        lines += [f"### {caption}{extra}", "", f"![{caption}]({rel_path})", ""]
    return lines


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
    command_line: Sequence[str] | None = None,
    noise_mode: str | None = None,
    made_by: Provenance | None = None,
) -> Path:
    """Write the Markdown report; figures are linked relative to the report's folder.

    ``command_line`` is the ``sys.argv`` that started the study; ``noise_mode`` the mode
    the runs used (its meaning becomes the first settings line); ``made_by`` overrides the
    provenance found from ``command_line`` and the checkout (tests pass a fixed one)."""
    env = dict(env or environment())
    made_by = made_by or provenance(command_line)
    floor = 0.0 if noise_off or noise_mode == "off" else noise_floor(problem) * noise_scale
    lines = [
        *header_section(title, env, made_by, elapsed_s),
        *settings_section(config_lines, controller_info, noise_mode),
        *accuracy_section(summary, problem, floor, reproduction),
        *compute_section(summary, controller_info),
        *reliability_section(summary, runs),
        *figures_section(figures, path.parent),
    ]
    with replaced_atomically(path) as tmp:
        tmp.write_text("\n".join(lines), encoding="utf-8")
    return path
