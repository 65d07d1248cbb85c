"""The Markdown report of a study, built from its tables (in the manner of qpbenchmark).

The header states what made the numbers (mpc_zoo version, git commit, the command line)
and where (date, machine, Python, every solver library's version); then the settings, the
accuracy table with the noise floor of ``docs/problem.md`` as a reference line and the
baseline's course-error reproduction check, compute (with where each step's time goes and
each controller's one-off setup), reliability, the peer toolkits each beside its project
counterpart on the same preset (in a section of their own, never in the main tables)
and the figures. Each section is one function; :func:`write_report` joins them.

Every table is also written as CSV and as a LaTeX ``booktabs`` table into ``tables/``
beside the report (``<name>.csv``, ``<name>.tex``), linked under the table.

A value that was not measured (no peak memory recorded, no solver iterations, a single
seed's spread) is a dash, never 0.

- :mod:`studies.report.provenance`: what made the study and where it ran;
- :mod:`studies.report.tables`: the summary tables, how numbers are written, and each
  table's CSV and LaTeX files;
- :mod:`studies.report.sections`: one function per section (header, settings, accuracy,
  reliability, figures);
- :mod:`studies.report.compute`: the compute section and where each step's time goes;
- :mod:`studies.report.peers`: the peer toolkits beside their project counterparts;
- :mod:`studies.report.results_page` (with :mod:`studies.report.results_tables`): the
  results page and the README's headline, from the committed result files.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import pandas as pd

from mpc_zoo.fileio import replaced_atomically
from mpc_zoo.model import Problem, noise_floor
from studies.report.compute import (
    BREAKDOWN_FIGURE,
    breakdown_lines,
    breakdown_table,
    compute_section,
)
from studies.report.peers import VERSUS_HEADING, PeerPair, Versus, versus_section
from studies.report.provenance import (
    LIBRARIES,
    Provenance,
    command_text,
    course_reproduction,
    cpu_model,
    environment,
    library_versions,
    numerics_platform,
    provenance,
    qpsolvers_backends,
)
from studies.report.sections import (
    COURSE_REFERENCE,
    NOISE_MODE_SENTENCES,
    PROBLEM_DOC,
    accuracy_section,
    figures_section,
    header_section,
    noise_mode_sentence,
    reliability_section,
    settings_section,
)
from studies.report.tables import (
    NOT_MEASURED,
    TABLES_DIR,
    ReportTable,
    TableExports,
    accuracy_table,
    compute_table,
    markdown_table,
    reliability_table,
    table_lines,
)

__all__ = [
    "BREAKDOWN_FIGURE",
    "COURSE_REFERENCE",
    "LIBRARIES",
    "NOISE_MODE_SENTENCES",
    "NOT_MEASURED",
    "PROBLEM_DOC",
    "TABLES_DIR",
    "VERSUS_HEADING",
    "PeerPair",
    "Provenance",
    "ReportTable",
    "TableExports",
    "Versus",
    "accuracy_section",
    "accuracy_table",
    "breakdown_lines",
    "breakdown_table",
    "command_text",
    "compute_section",
    "compute_table",
    "course_reproduction",
    "cpu_model",
    "environment",
    "figures_section",
    "header_section",
    "library_versions",
    "markdown_table",
    "noise_mode_sentence",
    "numerics_platform",
    "provenance",
    "qpsolvers_backends",
    "reliability_section",
    "reliability_table",
    "settings_section",
    "table_lines",
    "versus_section",
    "write_report",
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
    command_line: Sequence[str] | None = None,
    noise_mode: str | None = None,
    made_by: Provenance | None = None,
    versus: Versus | None = None,
) -> Path:
    """Write the Markdown report and its tables' CSV and LaTeX files (``tables/``);
    figures are linked relative to the report's folder.

    ``summary`` and ``runs`` are the main tables' rows; ``versus`` the peer toolkits and
    their counterparts, shown in a section of their own. ``command_line`` is the
    ``sys.argv`` that started the study; ``noise_mode`` the mode the runs used (its
    meaning becomes the first settings line); ``made_by`` overrides the provenance found
    from ``command_line`` and the checkout (tests pass a fixed one). A figure captioned
    :data:`BREAKDOWN_FIGURE` is shown in the compute section, beside the time
    breakdown's table; the others under Figures."""
    env = dict(env or environment())
    made_by = made_by or provenance(command_line)
    floor = 0.0 if noise_off or noise_mode == "off" else noise_floor(problem) * noise_scale
    exports = TableExports(path)
    breakdown = figures.get(BREAKDOWN_FIGURE)
    # the settings list every controller that ran; the results' tables the main rows only
    main_info = {k: v for k, v in controller_info.items() if k in summary.index}
    lines = [
        *header_section(title, env, made_by, elapsed_s, exports),
        *settings_section(config_lines, controller_info, noise_mode, exports),
        *accuracy_section(summary, problem, floor, reproduction, exports),
        *compute_section(summary, main_info, breakdown, path.parent, runs, exports),
        *reliability_section(summary, runs, exports),
        *versus_section(versus, exports),
        *figures_section({k: v for k, v in figures.items() if k != BREAKDOWN_FIGURE}, path.parent),
    ]
    exports.write()  # first: the report links these files
    with replaced_atomically(path) as tmp:
        tmp.write_text("\n".join(lines), encoding="utf-8")
    return path
