"""Write-up exports: every table of every study report is also a CSV file and a LaTeX
``booktabs`` table under ``tables/``, one pair per table, linked from the report, with the
cells the Markdown shows; the figures are PNG and PDF."""

from __future__ import annotations

import csv
import re
from pathlib import Path
from typing import Any

import pandas as pd
import pytest

from mpc_zoo.model import Problem
from studies import frontier, report, suite
from studies.report.tables import (
    TABLE_INDEX,
    TABLES_DIR,
    ReportTable,
    latex_escape,
    plain_cell,
)
from studies.runner.summary import SUMMARY_COLUMNS
from studies.safety import main as safety_main
from tests.test_report import ENV

MADE_BY = report.Provenance(version="9.9.9", commit="a" * 40, dirty=False, command="x --y")
LINK = re.compile(r"^Table `([^`]+)` as \[CSV\]\(([^)]+)\) and \[LaTeX\]\(([^)]+)\)\.$")
UNESCAPED = re.compile(r"(?<!\\)[_%#$]")
"""A character LaTeX reads as markup where a table means it as text."""


# -- reading a report back -------------------------------------------------------------------
def markdown_tables(text: str) -> list[tuple[list[list[str]], str | None]]:
    """Each Markdown table of a report (header and rows, cells stripped) and the name of
    the export its link line gives (None where no link follows)."""
    lines = text.splitlines()
    found: list[tuple[list[list[str]], str | None]] = []
    index = 0
    while index < len(lines):
        if lines[index].startswith("|") and index + 1 < len(lines) and "---" in lines[index + 1]:
            block = []
            while index < len(lines) and lines[index].startswith("|"):
                block.append(lines[index])
                index += 1
            cells = [[c.strip() for c in line.strip()[1:-1].split("|")] for line in block]
            rows = [cells[0], *cells[2:]]  # without the rule
            follow = lines[index + 1] if index + 1 < len(lines) else ""
            match = LINK.match(follow)
            found.append((rows, match.group(1) if match else None))
        index += 1
    return found


def tex_rows(tex: str) -> list[str]:
    """The lines of a tabular between ``\\midrule`` and ``\\bottomrule``."""
    lines = tex.splitlines()
    return lines[lines.index(r"\midrule") + 1 : lines.index(r"\bottomrule")]


def check_exports(report_path: Path) -> dict[str, list[list[str]]]:
    """Every table of the report has its CSV and LaTeX files, linked under it, with the
    Markdown's cells (without markup) and the same number of rows; the LaTeX is a
    ``booktabs`` tabular with escaped underscores. Returns each table's CSV rows."""
    text = report_path.read_text(encoding="utf-8")
    folder = report_path.parent / TABLES_DIR
    tables = markdown_tables(text)
    assert tables, "the report has no table"
    exported: dict[str, list[list[str]]] = {}
    for rows, name in tables:
        assert name is not None, f"a table without its files: {rows[0]}"
        csv_path, tex_path = folder / f"{name}.csv", folder / f"{name}.tex"
        assert f"]({TABLES_DIR}/{name}.csv)" in text and f"]({TABLES_DIR}/{name}.tex)" in text
        with csv_path.open(encoding="utf-8", newline="") as handle:
            written = list(csv.reader(handle))
        # the header may be named for the files (a blank Markdown header); the rows are
        # the Markdown's cells as shown, numbers formatted alike
        assert len(written[0]) == len(rows[0]), name
        assert written[1:] == [[plain_cell(c) for c in row] for row in rows[1:]], name
        tex = tex_path.read_text(encoding="utf-8")
        assert re.search(r"^\\begin\{tabular\}\{[lr]+\}$", tex, re.MULTILINE), name
        spec = re.search(r"\\begin\{tabular\}\{([lr]+)\}", tex)
        assert spec is not None and len(spec.group(1)) == len(rows[0]), name
        body = [line for line in tex.splitlines() if not line.startswith("%")]
        assert body[1] == r"\toprule" and body[3] == r"\midrule", name
        assert body[-2:] == [r"\bottomrule", r"\end{tabular}"], name
        assert len(tex_rows(tex)) == len(written) - 1, name
        for line in [body[2], *tex_rows(tex)]:  # the header, then every row
            assert line.endswith(r" \\"), (name, line)
            assert len(re.findall(r"(?<!\\)&", line)) == len(rows[0]) - 1, (name, line)
            assert not UNESCAPED.search(line), (name, line)  # "_" written as "\_"
        exported[name] = written
    # nothing else: each file belongs to a table of this report or of another report
    index = pd.read_csv(folder / TABLE_INDEX)
    mine = set(index.loc[index["report"] == report_path.name, "table"])
    assert mine == set(exported)
    return exported


# -- the table type ------------------------------------------------------------------------
def test_latex_escapes_special_characters_and_writes_the_tables_symbols() -> None:
    assert latex_escape("a_b & 5 % #1 $x") == r"a\_b \& 5 \% \#1 \$x"
    assert latex_escape("1.00 ± 0.20 (≤ 3 %) –") == (
        r"1.00 \ensuremath{\pm} 0.20 (\ensuremath{\leq} 3 \%) --"
    )
    table = ReportTable(
        "a table!", ["name", "value"], [["`my_ctrl`", "**2.0** (bug)"], ["[x]", "–"]]
    )
    assert table.name == "a-table"
    tex = table.latex()
    assert r"\texttt{my\_ctrl} & \textbf{2.0} (bug) \\" in tex
    assert r"{}[x] & -- \\" in tex  # a bracket opening a row is not the row skip's
    assert table.csv().splitlines() == ["name,value", "my_ctrl,2.0 (bug)", "[x],–"]


def test_a_row_of_the_wrong_length_is_refused() -> None:
    with pytest.raises(ValueError, match="row 0 has 1 cells for 2 columns"):
        ReportTable("t", ["a", "b"], [["only"]])


# -- the shootout's report -----------------------------------------------------------------
def _summary(names: list[str]) -> pd.DataFrame:
    rows = {}
    for name in names:
        row: dict[str, Any] = {}
        for column, dtype in SUMMARY_COLUMNS.items():
            row[column] = 1 if dtype.lower().startswith("int") else 0.0125
        rows[name] = row
    frame = pd.DataFrame.from_dict(rows, orient="index")
    frame.index.name = "controller"
    return frame


def _runs(names: list[str], failed: bool) -> pd.DataFrame:
    status = ["failed" if failed and i == 0 else "ok" for i in range(len(names))]
    return pd.DataFrame(
        {
            "controller": names,
            "seed": [0] * len(names),
            "status": status,
            "error": ["it broke" if s == "failed" else "" for s in status],
            "exception_steps": [2] * len(names),
            "first_exception": ["step 3: ValueError: x_y"] * len(names),
            "n_steps": [40] * len(names),
            "aligned_error_trans": [1.0] * len(names),
        }
    )


def _write(path: Path, names: list[str], failed: bool) -> Path:
    info = {
        name: {
            "family": "test",
            "description": "a | test",
            "settings": {"horizon_steps": 5},
            "controller_settings": {"margin_rule": "sigma"},
            "setup": {"setup_time": 0.5, "cold_build_time": 1.0},
        }
        for name in names
    }
    return report.write_report(
        path,
        title="test study",
        summary=_summary(names),
        runs=_runs(names, failed),
        config_lines=["seeds 0"],
        controller_info=info,
        figures={},
        problem=Problem(n_steps=40),
        env=ENV,
        made_by=MADE_BY,
    )


def test_every_table_of_the_report_has_its_csv_and_latex(tmp_path: Path) -> None:
    path = _write(tmp_path / "report.md", ["my_ctrl", "rti-osqp"], failed=True)
    exported = check_exports(path)
    assert {
        "provenance",
        "settings",
        "accuracy",
        "compute",
        "reliability",
        "cold_setup",
        "setup_details",
        "failed_runs",
        "raised_steps",
    } <= set(exported)
    assert exported["provenance"][0] == ["item", "value"]
    accuracy = exported["accuracy"]
    assert [row[0] for row in accuracy[1:]] == ["my_ctrl", "rti-osqp"]
    # numbers as the Markdown writes them, the dash of a value not measured included
    text = path.read_text(encoding="utf-8")
    assert "| `my_ctrl` | 0.01 ± 0.01 |" in text and accuracy[1][1] == "0.01 ± 0.01"
    tex = (tmp_path / TABLES_DIR / "accuracy.tex").read_text(encoding="utf-8")
    assert r"\texttt{my\_ctrl} & 0.01 \ensuremath{\pm} 0.01 &" in tex


def test_a_table_gone_from_a_rewritten_report_is_removed_and_others_stay(
    tmp_path: Path,
) -> None:
    _write(tmp_path / "report.md", ["a"], failed=True)
    _write(tmp_path / "other.md", ["b"], failed=True)  # a second report in the folder
    tables = tmp_path / TABLES_DIR
    # a name the first report holds is taken: the second's table gets its own file
    assert list(pd.read_csv(tables / "failed_runs.csv")["controller"]) == ["a"]
    assert list(pd.read_csv(tables / "failed_runs-2.csv")["controller"]) == ["b"]
    _write(tmp_path / "report.md", ["a"], failed=False)  # now without a failed run
    assert not (tables / "failed_runs.csv").exists()
    assert not (tables / "failed_runs.tex").exists()
    assert (tables / "failed_runs-2.csv").is_file() and (tables / "failed_runs-2.tex").is_file()
    index = pd.read_csv(tables / TABLE_INDEX)
    assert "failed_runs-2" in set(index.loc[index["report"] == "other.md", "table"])
    check_exports(tmp_path / "report.md")
    check_exports(tmp_path / "other.md")


def test_a_name_taken_twice_in_one_report_gets_a_suffix(tmp_path: Path) -> None:
    exports = report.TableExports(tmp_path / "r.md")
    first = exports.add(ReportTable("t", ["a"], [["1"]]))
    second = exports.add(ReportTable("t", ["a"], [["2"]]))
    assert "tables/t.csv" in first and "tables/t-2.csv" in second
    exports.write()
    assert (tmp_path / TABLES_DIR / "t-2.csv").read_text(encoding="utf-8") == "a\n2\n"


# -- the suite, the safety study and its frontier --------------------------------------------
def test_the_suite_report_exports_its_tables_and_figures_are_png_and_pdf(
    tmp_path: Path,
) -> None:
    argv = ["--scenarios", "course", "obstacles-none", "--controllers", "baseline-p"]
    argv += ["--steps", "6", "--seeds", "0", "--jobs", "1", "--out", str(tmp_path)]
    assert suite.main([*argv, "--name", "mini"]) == 0
    folder = tmp_path / "mini"
    exported = check_exports(folder / "suite.md")
    assert set(exported) == {"aggregate", "scenario-course", "scenario-obstacles-none"}
    for stem in ("heatmap", "thumbnails"):
        assert (folder / f"{stem}.png").is_file() and (folder / f"{stem}.pdf").is_file()
        assert f"[PDF]({stem}.pdf)" in (folder / "suite.md").read_text(encoding="utf-8")


def test_the_safety_and_frontier_reports_export_their_tables_side_by_side(
    tmp_path: Path,
) -> None:
    import mpc_zoo.controllers as controllers

    argv = ["--controllers", "baseline-p", "--episodes", "2", "--noise", "crn"]
    argv += ["--variant", "slow:k_v=0.3", "--jobs", "1", "--out", str(tmp_path)]
    try:
        assert safety_main(argv) == 0
    finally:
        controllers.unregister("baseline-p@slow", missing_ok=True)
    folder = tmp_path / "safety"
    assert (folder / "clearance.png").is_file() and (folder / "clearance.pdf").is_file()
    safety = check_exports(folder / "safety.md")
    assert set(safety) == {"safety-course-crn-noise"}
    assert [row[0] for row in safety["safety-course-crn-noise"][1:]] == [
        "baseline-p",
        "baseline-p@slow",
    ]
    assert frontier.main([str(folder), "--reference", "slow"]) == 0
    assert set(check_exports(folder / "frontier.md")) == {"frontier-course-crn-noise"}
    assert set(check_exports(folder / "safety.md")) == set(safety)  # still there
