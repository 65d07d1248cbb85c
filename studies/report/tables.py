"""The report's tables from a study's summary, how a number is written in them (a dash
where a value was not measured, never 0), and each table's files for a write-up.

Every table of every study report is a :class:`ReportTable`: the Markdown the report
shows, and the same cells as a CSV file and a LaTeX ``booktabs`` table. A report's
:class:`TableExports` writes them into the ``tables/`` folder beside the report, one
``<name>.csv`` and ``<name>.tex`` per table, and gives the line under each table that
links them (:func:`table_lines`).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import math
import numbers
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd

from mpc_zoo.fileio import replaced_atomically

NOT_MEASURED = "–"
"""What a table shows where a value was not measured."""


# -- formatting ----------------------------------------------------------------------------
def is_finite(value: Any) -> bool:
    """A real number, neither NaN nor infinite."""
    # numbers.Real: numpy scalars, which a table row holds, are registered as Real too
    return isinstance(value, numbers.Real) and math.isfinite(value)


def format_number(value: Any, digits: int = 3) -> str:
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


def format_positive(value: Any, digits: int = 3) -> str:
    """A quantity that cannot be 0 when measured (peak memory, setup time): 0, as the run
    table records a controller that did not report it, is shown as not measured."""
    return format_number(value, digits) if is_finite(value) and value > 0 else NOT_MEASURED


def format_spread(mean: Any, std: Any, digits: int = 2) -> str:
    """``mean ± std``; the spread a dash where it was not measured (a single seed)."""
    if not is_finite(mean):
        return NOT_MEASURED
    return f"{format_number(mean, digits)} ± {format_number(std, digits)}"


def format_count(value: Any) -> str:
    """A count; a dash where it was not recorded (NA, or a table from before the column)."""
    if value is None or pd.isna(value):
        return NOT_MEASURED
    return str(int(value))


def format_ms(value: Any) -> str:
    """Seconds as milliseconds. A measured span is never exactly 0: 0 is what the step
    table holds for a controller without that part (the baseline has no solver)."""
    return f"{value * 1e3:.3g}" if is_finite(value) and value > 0 else NOT_MEASURED


def format_percent(value: Any, digits: int) -> str:
    return f"{100 * value:.{digits}f} %" if is_finite(value) else NOT_MEASURED


def markdown_table(
    header: Sequence[str], rows: Sequence[Sequence[str]], align: str | None = None
) -> str:
    """A Markdown table; ``align`` holds one ``l`` or ``r`` per column (``r``: right
    aligned), default none."""
    rules = (" --- " if a != "r" else " ---: " for a in (align or "l" * len(header)))
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(rules) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


# -- a report table and its files ----------------------------------------------------------
TABLES_DIR = "tables"
"""The folder beside a report that holds its tables as CSV and LaTeX."""
TABLE_INDEX = "index.csv"
"""The list of the tables in :data:`TABLES_DIR` and the report each belongs to: several
reports may share a study folder (a safety study's report and its frontier)."""

_MARKUP = re.compile(r"(`[^`]*`|\*\*.+?\*\*)")
"""The Markdown a table cell may hold: code spans and bold text."""
_NAME = re.compile(r"[^A-Za-z0-9_.-]+")
_NUMERIC = re.compile(r"[-+]?(\d|\.\d)")
_LATEX_ESCAPES = {
    "\\": r"\textbackslash{}",
    "&": r"\&",
    "%": r"\%",
    "$": r"\$",
    "#": r"\#",
    "_": r"\_",
    "{": r"\{",
    "}": r"\}",
    "~": r"\textasciitilde{}",
    "^": r"\textasciicircum{}",
    "<": r"\textless{}",
    ">": r"\textgreater{}",
    "|": r"\textbar{}",
    # the symbols the tables use, so that the file compiles with pdfLaTeX's default
    # encoding too
    NOT_MEASURED: "--",
    "—": "---",
    "±": r"\ensuremath{\pm}",
    "≤": r"\ensuremath{\leq}",
    "≥": r"\ensuremath{\geq}",
    "×": r"\ensuremath{\times}",
    "·": r"\ensuremath{\cdot}",
    "−": "-",
    "µ": r"\ensuremath{\mu}",
}


def latex_escape(text: str) -> str:
    r"""``text`` as LaTeX prints it: special characters escaped (``_`` as ``\_``), the
    tables' symbols (±, ≤, the dash of a value not measured) as LaTeX writes them."""
    return "".join(_LATEX_ESCAPES.get(char, char) for char in text)


def plain_cell(cell: str) -> str:
    """A Markdown cell without its markup (code ticks, bold), as a CSV holds it."""
    return "".join(
        part[1:-1] if part.startswith("`") else part[2:-2] if part.startswith("**") else part
        for part in _MARKUP.split(cell)
    )


def latex_cell(cell: str) -> str:
    r"""A Markdown cell in LaTeX: code spans in ``\texttt``, bold in ``\textbf``, the rest
    escaped; the numbers as the Markdown writes them."""
    parts = []
    for part in _MARKUP.split(cell):
        if part.startswith("`") and part.endswith("`") and len(part) >= 2:
            parts.append(r"\texttt{" + latex_escape(part[1:-1]) + "}")
        elif part.startswith("**") and part.endswith("**") and len(part) >= 4:
            parts.append(r"\textbf{" + latex_escape(part[2:-2]) + "}")
        else:
            parts.append(latex_escape(part))
    return "".join(parts)


def table_name(text: str) -> str:
    """A table's file stem from ``text``: letters, digits, ``_``, ``.``, ``-``."""
    name = _NAME.sub("-", text.strip()).strip("-.")
    return name or "table"


@dataclass(frozen=True, init=False)
class ReportTable:
    """One table of a report, its cells as the Markdown shows them.

    ``name`` is the stem of its files under :data:`TABLES_DIR`; ``export_header``, where
    given, names the columns of the CSV and LaTeX files in place of ``header`` (a table
    whose Markdown header is blank); ``align``, one ``l`` or ``r`` per column, aligns
    both the Markdown and the LaTeX (default: the Markdown unaligned, the LaTeX's
    columns of numbers right aligned)."""

    name: str
    header: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]
    export_header: tuple[str, ...] | None = None
    align: str | None = None

    def __init__(
        self,
        name: str,
        header: Sequence[str],
        rows: Iterable[Sequence[Any]],
        export_header: Sequence[str] | None = None,
        align: str | None = None,
    ) -> None:
        header = tuple(str(c) for c in header)
        cells = tuple(tuple(str(c) for c in row) for row in rows)
        short = [i for i, row in enumerate(cells) if len(row) != len(header)]
        if short:
            raise ValueError(
                f"table {name!r}: row {short[0]} has {len(cells[short[0]])} cells for "
                f"{len(header)} columns"
            )
        if export_header is not None and len(export_header) != len(header):
            raise ValueError(f"table {name!r}: export_header must name every column")
        if align is not None and (len(align) != len(header) or set(align) - {"l", "r"}):
            raise ValueError(f"table {name!r}: align takes one 'l' or 'r' per column")
        object.__setattr__(self, "name", table_name(name))
        object.__setattr__(self, "header", header)
        object.__setattr__(self, "rows", cells)
        object.__setattr__(
            self, "export_header", None if export_header is None else tuple(export_header)
        )
        object.__setattr__(self, "align", align)

    @property
    def columns(self) -> tuple[str, ...]:
        """The column names of its files."""
        return self.export_header or self.header

    def markdown(self) -> str:
        return markdown_table(self.header, self.rows, self.align)

    def csv(self) -> str:
        """The table as CSV: the header, then one line per row, each cell as the Markdown
        shows it without its markup."""
        buffer = io.StringIO()
        writer = csv.writer(buffer, lineterminator="\n")
        writer.writerow([plain_cell(c) for c in self.columns])
        writer.writerows([plain_cell(c) for c in row] for row in self.rows)
        return buffer.getvalue()

    def _alignment(self) -> str:
        """``align`` where given; else ``l`` for the first column and every column of
        text, ``r`` for a column whose measured cells all start with a number."""
        if self.align is not None:
            return self.align
        spec = ["l"]
        for index in range(1, len(self.header)):
            cells = [plain_cell(row[index]) for row in self.rows]
            measured = [c for c in cells if c not in ("", NOT_MEASURED, "-")]
            numeric = bool(measured) and all(_NUMERIC.match(c) for c in measured)
            spec.append("r" if numeric else "l")
        return "".join(spec)

    def latex(self, source: str = "") -> str:
        r"""The table as a LaTeX ``tabular`` with ``booktabs`` rules (``\toprule``, the
        header, ``\midrule``, one line per row, ``\bottomrule``), to ``\input`` inside a
        ``table`` of one's own; ``source`` names the report in its first comment."""

        def line(cells: Sequence[str]) -> str:
            text = " & ".join(latex_cell(c) for c in cells)
            # "\\" followed by "[" would read the bracket as the row's skip argument
            return ("{}" + text if text.startswith("[") else text) + r" \\"

        origin = f" from {source}" if source else ""
        return "\n".join(
            [
                f"% mpc_zoo report table {self.name}{origin}; needs \\usepackage{{booktabs}}",
                r"\begin{tabular}{" + self._alignment() + "}",
                r"\toprule",
                line(self.columns),
                r"\midrule",
                *(line(row) for row in self.rows),
                r"\bottomrule",
                r"\end{tabular}",
                "",
            ]
        )


class TableExports:
    """The tables of one report, written as CSV and LaTeX into :data:`TABLES_DIR` beside
    it.

    :meth:`add` takes each table as the report shows it and gives the line linking its
    files; :meth:`write` writes them, once the report's tables are known. A name taken
    already, in this report or by another report in the same folder
    (:data:`TABLE_INDEX` says whose each table is), gets ``-2``, ``-3``, ... A table
    that an earlier version of the same report wrote and this one does not (a
    failed-runs table gone after a rerun) is removed, so the folder never holds a stale
    table; the other reports' tables stay."""

    def __init__(self, report_path: Path) -> None:
        self.report_path = Path(report_path)
        self.folder = self.report_path.parent / TABLES_DIR
        self.tables: dict[str, ReportTable] = {}
        self._listed = self._index()
        self._others = {name for owner, name in self._listed if owner != self.report_path.name}

    def add(self, table: ReportTable) -> str:
        """Keep ``table`` for :meth:`write`; the Markdown line linking its files."""
        name, count = table.name, 1
        while name in self.tables or name in self._others:
            count += 1
            name = f"{table.name}-{count}"
        if name != table.name:
            table = dataclasses.replace(table, name=name)
        self.tables[name] = table
        return (
            f"Table `{name}` as [CSV]({TABLES_DIR}/{name}.csv) and "
            f"[LaTeX]({TABLES_DIR}/{name}.tex)."
        )

    def _index(self) -> list[tuple[str, str]]:
        """(report, table) for every table the folder's index lists."""
        try:
            with (self.folder / TABLE_INDEX).open(encoding="utf-8", newline="") as handle:
                return [(r["report"], r["table"]) for r in csv.DictReader(handle)]
        except (OSError, KeyError, csv.Error):
            return []

    def write(self) -> list[Path]:
        """Write every table added (both files), update the index and remove this
        report's tables that are no longer in it; the files written."""
        report = self.report_path.name
        listed = self._index()  # again: another report may have written since
        for owner, name in listed:
            if owner == report and name not in self.tables and name not in self._others:
                for suffix in (".csv", ".tex"):
                    (self.folder / f"{name}{suffix}").unlink(missing_ok=True)
        written: list[Path] = []
        for name, table in self.tables.items():
            for suffix, text in ((".csv", table.csv()), (".tex", table.latex(report))):
                path = self.folder / f"{name}{suffix}"
                with replaced_atomically(path) as tmp:
                    tmp.write_text(text, encoding="utf-8")
                written.append(path)
        others = [(owner, name) for owner, name in listed if owner != report]
        rows = [*others, *((report, name) for name in self.tables)]
        if rows:
            buffer = io.StringIO()
            writer = csv.writer(buffer, lineterminator="\n")
            writer.writerow(["report", "table"])
            writer.writerows(rows)
            with replaced_atomically(self.folder / TABLE_INDEX) as tmp:
                tmp.write_text(buffer.getvalue(), encoding="utf-8")
        elif (self.folder / TABLE_INDEX).exists():
            (self.folder / TABLE_INDEX).unlink()
        return written


def table_lines(table: ReportTable, exports: TableExports | None = None) -> list[str]:
    """A table as a report shows it: its Markdown and, in a report that exports its
    tables, the line linking its CSV and LaTeX files."""
    if exports is None:
        return [table.markdown()]
    return [table.markdown(), "", exports.add(table)]


# -- the three summary tables --------------------------------------------------------------
ACCURACY_HEADER = (
    "controller",
    "aligned trans [m]",
    "aligned rot [rad]",
    "shared disc. cost",
    "shared disc. cost, start avg",
    "course trans [m]",
    "course rot [rad]",
    "RMS pos [m]",
    "disc. cost, problem weights",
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
    "steps that raised",
    "clipped steps",
    "wall [s]",
)


def _mean_std(row: Any, metric: str) -> tuple[Any, Any]:
    """A metric's mean and spread in a summary row; None where the row has neither."""
    return getattr(row, f"{metric}_mean", None), getattr(row, f"{metric}_std", None)


def _accuracy_row(name: str, row: Any) -> list[str]:
    return [
        f"`{name}`",
        format_spread(row.aligned_error_trans_mean, row.aligned_error_trans_std),
        format_spread(row.aligned_error_rot_mean, row.aligned_error_rot_std),
        # a summary read from a file made before the shared cost has no such column
        format_spread(*_mean_std(row, "shared_discounted_cost")),
        format_spread(*_mean_std(row, "shared_discounted_cost_avg")),
        format_spread(row.course_error_trans_mean, row.course_error_trans_std),
        format_spread(row.course_error_rot_mean, row.course_error_rot_std),
        format_spread(row.rms_pos_error_mean, row.rms_pos_error_std, 3),
        format_spread(row.discounted_cost_mean, row.discounted_cost_std),
        str(int(row.collision_steps_total)),
        format_number(row.min_clearance, 3),
        str(int(row.outside_map_steps_total)),
        format_count(getattr(row, "impossible_state_steps_total", None)),
    ]


def _compute_row(name: str, row: Any) -> list[str]:
    setup = (
        format_spread(row.setup_time_mean, row.setup_time_std, 3)
        if is_finite(row.setup_time_mean) and row.setup_time_mean > 0
        else NOT_MEASURED
    )
    return [
        f"`{name}`",
        format_ms(row.step_time_median),
        format_ms(row.step_time_p95),
        format_ms(row.step_time_max),
        format_ms(row.step_time_first_median),
        format_ms(row.solve_time_median),
        format_ms(row.solve_time_p95),
        format_ms(getattr(row, "solver_reported_time_median", None)),
        format_ms(row.build_time_median),
        # a controller without an iterative solver (baseline, GPI) records 0 iterations
        format_spread(row.iterations_mean, row.iterations_std)
        if is_finite(row.iterations_mean) and row.iterations_mean > 0
        else NOT_MEASURED,
        setup,
        format_positive(row.peak_memory_mb_max, 1),
    ]


def _reliability_row(name: str, row: Any) -> list[str]:
    return [
        f"`{name}`",
        str(int(row.runs)),
        str(int(row.failed_runs)),
        format_percent(row.failure_rate, 1),
        format_percent(row.step_failure_rate, 2),
        # NA: a summary of run tables from before these counts were recorded
        format_count(getattr(row, "exception_steps_total", None)),
        format_count(getattr(row, "controls_outside_u_total", None)),
        format_spread(row.wall_time_mean, row.wall_time_std),
    ]


def accuracy_report_table(summary: pd.DataFrame, name: str = "accuracy") -> ReportTable:
    """Tracking error and safety, one row per controller of ``summary``."""
    rows = [_accuracy_row(str(label), row) for label, row in summary.iterrows()]
    return ReportTable(name, ACCURACY_HEADER, rows)


def compute_report_table(summary: pd.DataFrame, name: str = "compute") -> ReportTable:
    """Step, solve and build times, iterations, setup and memory, one row per controller."""
    rows = [_compute_row(str(label), row) for label, row in summary.iterrows()]
    return ReportTable(name, COMPUTE_HEADER, rows)


def reliability_report_table(summary: pd.DataFrame, name: str = "reliability") -> ReportTable:
    """Failed runs, fallback, raising and clipped steps, one row per controller."""
    rows = [_reliability_row(str(label), row) for label, row in summary.iterrows()]
    return ReportTable(name, RELIABILITY_HEADER, rows)


def accuracy_table(summary: pd.DataFrame) -> str:
    return accuracy_report_table(summary).markdown()


def compute_table(summary: pd.DataFrame) -> str:
    return compute_report_table(summary).markdown()


def reliability_table(summary: pd.DataFrame) -> str:
    return reliability_report_table(summary).markdown()
