"""The report's sections, one function each: header, settings, accuracy, reliability and
figures; the compute section is :mod:`studies.report.compute`'s, the peer toolkits'
:mod:`studies.report.peers`'.

Each section that shows a table takes the report's
:class:`~studies.report.tables.TableExports` (``exports``), which also writes the table
as CSV and LaTeX and links those files under it; without one the section is Markdown
only."""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import pandas as pd

from mpc_zoo.metrics import SHARED_PRESET, shared_weights_text
from mpc_zoo.model import Problem
from studies.report.provenance import Provenance
from studies.report.tables import (
    NOT_MEASURED,
    ReportTable,
    TableExports,
    accuracy_report_table,
    reliability_report_table,
    table_lines,
)

COURSE_REFERENCE = (144.41, 45.18)
"""docs/problem.md: baseline-p in the course loop with seed 10 (error_trans, error_rot)."""

PROBLEM_DOC = "docs/problem.md"
"""Where the problem statement and its scoring live, in the repository."""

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


def noise_mode_sentence(mode: str) -> str:
    """The settings line for a noise mode: ``noise mode `crn` (common random numbers...)``."""
    try:
        meaning = NOISE_MODE_SENTENCES[mode]
    except KeyError:
        raise ValueError(
            f"unknown noise mode {mode!r}; known: {', '.join(NOISE_MODE_SENTENCES)}"
        ) from None
    return f"noise mode `{mode}`: {meaning}"


# -- sections ------------------------------------------------------------------------------
def header_section(
    title: str,
    env: Mapping[str, Any],
    made_by: Provenance,
    elapsed_s: float | None = None,
    exports: TableExports | None = None,
) -> list[str]:
    """The title and the table of what made the study and where it ran."""
    if made_by.commit is None:
        commit = "not a git checkout"
    else:
        state = {True: "tracked files modified", False: "clean", None: "state unknown"}
        commit = f"`{made_by.commit}` ({state[made_by.dirty]})"
    command = f"`{made_by.command}`" if made_by.command else NOT_MEASURED
    rows = [
        ["mpc_zoo", made_by.version],
        ["Git commit", commit],
        ["Command", command.replace("|", "/")],
        ["Date", env["date"]],
        ["CPU", env["cpu"]],
        ["Numerics platform", env.get("numerics", NOT_MEASURED)],
        ["Cores", f"{env['cores']} ({env['usable_cores']} usable)"],
        ["Platform", env["platform"]],
        ["Python", env["python"]],
        *([name, version] for name, version in env["libraries"].items()),
        ["qpsolvers backends", ", ".join(env["qpsolvers_backends"]) or "none"],
    ]
    if elapsed_s is not None:
        rows.append(["Study wall time", f"{elapsed_s:.1f} s"])
    # the Markdown header is blank (a list of facts); the files name their two columns
    table = ReportTable("provenance", ("", ""), rows, export_header=("item", "value"))
    return [f"# {title}", "", *table_lines(table, exports), ""]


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
    exports: TableExports | None = None,
) -> list[str]:
    """The study's configuration, the noise mode in words and each controller's settings."""
    lines = ["## Settings", ""]
    if noise_mode is not None:
        lines.append(f"- {noise_mode_sentence(noise_mode)}")
    lines += [*(f"- {line}" for line in config_lines), ""]
    rows, legend = _settings_rows(controller_info)
    header = ["controller", "family", "description", "settings passed", "resolved settings"]
    lines += [*table_lines(ReportTable("settings", header, rows), exports), ""]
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
    exports: TableExports | None = None,
) -> list[str]:
    """Tracking error and safety per controller, the noise floor and the course check."""
    return [
        "## Accuracy and safety",
        "",
        "Mean ± sample standard deviation (ddof 1) over the seeds of the successful runs "
        f"({NOT_MEASURED}: not measured, e.g. the spread of a single seed). The *aligned* "
        "error (x_{t+1} against r_{t+1}) is the honest tracking error, the *course* error "
        "(x_{t+1} against r_t) is the figure public write-ups of this problem quote "
        f"({PROBLEM_DOC}). The *shared* discounted cost is the objective the default "
        "controllers minimise: the realised sum of gamma^t times the stage cost under the "
        f"`{SHARED_PRESET}` preset's weights ({shared_weights_text()}), from t = 0; its "
        "*start avg* is the same sum started at every step with a full discounted horizon "
        "ahead, averaged over those starts. The cost under the *problem weights* is the "
        "same sum from t = 0 under the problem's own weights, which no default controller "
        "plans with (docs/columns.md says each column exactly). Collision and outside-map "
        "steps are totals over all seeds, the "
        "clearance the smallest over all seeds (negative: inside an obstacle). "
        "Impossible-state steps are steps whose current state was already inside an "
        "obstacle or outside the map, flagged by the controller.",
        "",
        *table_lines(accuracy_report_table(summary), exports),
        "",
        *_noise_floor_lines(problem, floor),
        *_reproduction_lines(reproduction),
    ]


MESSAGE_CHARS = 300
"""How much of an error message a report table shows (the run table keeps all of it)."""


def _message_cell(text: Any) -> str:
    return str(text).replace("|", "/").replace("\n", " ")[:MESSAGE_CHARS]


def raised_steps_lines(
    runs: pd.DataFrame, exports: TableExports | None = None, name: str = "raised_steps"
) -> list[str]:
    """The successful runs in which some steps raised inside the controller: how many,
    and the first one's message (failed runs are listed with theirs apart)."""
    if "exception_steps" not in runs or "first_exception" not in runs:
        return []  # a run table from before the counts were recorded
    counts = pd.to_numeric(runs["exception_steps"], errors="coerce").fillna(0)
    raised = runs[(counts > 0).to_numpy() & (runs["status"] != "failed").to_numpy()]
    if raised.empty:
        return []
    rows = [
        [
            f"`{r.controller}`",
            str(r.seed),
            f"{int(r.exception_steps)} of {int(r.n_steps)}",
            _message_cell(r.first_exception),
        ]
        for r in raised.itertuples()
    ]
    return [
        "### Runs with steps that raised",
        "",
        "Each such step is a failed step that applied the safe control; the run went on.",
        "",
        *table_lines(
            ReportTable(name, ["controller", "seed", "steps that raised", "first exception"], rows),
            exports,
        ),
        "",
    ]


def failed_runs_lines(
    runs: pd.DataFrame, exports: TableExports | None = None, name: str = "failed_runs"
) -> list[str]:
    """Every failed run with its message."""
    failed = runs[runs["status"] == "failed"]
    if failed.empty:
        return []
    rows = [[f"`{r.controller}`", str(r.seed), _message_cell(r.error)] for r in failed.itertuples()]
    table = ReportTable(name, ["controller", "seed", "error"], rows)
    return ["### Failed runs", "", *table_lines(table, exports), ""]


def reliability_section(
    summary: pd.DataFrame, runs: pd.DataFrame, exports: TableExports | None = None
) -> list[str]:
    """Failed runs, fallback, raising and clipped steps per controller; every failed run's
    message, and the first exception of each run in which some steps raised."""
    lines = [
        "## Reliability",
        "",
        "Fallback/failed steps are the share of the successful runs' steps whose solver "
        "failed (the previous plan applied) or that failed outright (the safe control "
        "applied: the step raised, or returned a non-finite control). Steps that raised and "
        "clipped steps are totals over the successful runs; a clipped step applied the "
        "solver's control clipped into U and is neither a fallback nor a failure. A run is "
        "failed when it ended with an exception outside a step, or when every step failed.",
        "",
        *table_lines(reliability_report_table(summary), exports),
        "",
    ]
    return lines + failed_runs_lines(runs, exports) + raised_steps_lines(runs, exports)


def figures_section(figures: Mapping[str, Path], report_dir: Path) -> list[str]:
    """Every figure, linked relative to the report's folder, with its PDF where written."""
    if not figures:
        return []
    lines = ["## Figures", ""]
    for caption, figure in figures.items():
        lines += figure_lines(caption, figure, report_dir)
    return lines


def figure_lines(
    caption: str, figure: Path, report_dir: Path, heading: str | None = None
) -> list[str]:
    """A figure's heading (default ``### caption``; with its PDF where written) and image,
    linked relative to the report."""
    rel_path = os.path.relpath(figure, report_dir)
    pdf = Path(figure).with_suffix(".pdf")
    extra = f" ([PDF]({os.path.relpath(pdf, report_dir)}))" if pdf.exists() else ""
    return [f"{heading or '### ' + caption}{extra}", "", f"![{caption}]({rel_path})", ""]
