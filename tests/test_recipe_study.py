"""CONTRIBUTING.md's "Add a study" as a test: a study of a few lines on the
:class:`~studies.study.Study` base (``baseline-p`` on the course, a few seeds of five
steps) runs through :func:`~studies.study.run_cli` into its own folder, writes its run
table, summary and report, and a second run into that folder resumes, or is refused, as
every study's does. And ``python -m studies`` lists every built-in study from the
catalog."""

from __future__ import annotations

import argparse
import importlib
import subprocess
import sys
from collections.abc import Mapping
from pathlib import Path

import pandas as pd
import pytest

from studies import catalog, cli
from studies.report.tables import TableExports, accuracy_report_table, table_lines
from studies.runner import StudyResult, study_tasks, summarise
from studies.study import Invocation, RunPlan, Study, run_cli

REPO = Path(__file__).resolve().parents[1]


class CourseCheck(Study[RunPlan, StudyResult]):
    """``baseline-p`` on the course, five steps a seed: a whole study."""

    entry = catalog.Entry("course-check", "tests.test_recipe_study", "baseline-p, five steps")

    def add_arguments(self, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--seeds", default="0-2", help="seeds, e.g. 0-2")
        cli.add_folder_arguments(parser, default_name="course-check")

    def plan(self, args: argparse.Namespace) -> RunPlan:
        config = cli.study_config(
            args,
            controllers=("baseline-p",),
            seeds=tuple(cli.seeds_from_arg(args.seeds)),
            n_steps=5,
            name=cli.check_name(args.name or "course-check"),
            kind="course-check",
            write_steps=False,
        )
        return RunPlan(config, tuple(study_tasks(config)))

    def write(self, plan: RunPlan, result: StudyResult, call: Invocation) -> dict[str, Path]:
        summary = summarise(result.runs)
        written = {"summary": call.work / "summary.csv", "report": call.work / "report.md"}
        summary.to_csv(written["summary"])
        exports = TableExports(written["report"])
        lines = ["# Course check", "", *table_lines(accuracy_report_table(summary), exports)]
        exports.write()
        written["report"].write_text("\n".join(lines), encoding="utf-8")
        return written

    def finish(
        self, plan: RunPlan, result: StudyResult, call: Invocation, written: Mapping[str, Path]
    ) -> None:
        print(f"{len(result.runs)} runs ({result.new_runs} new); report {written['report']}")


def test_a_study_on_the_base_writes_its_folder_table_and_report(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert run_cli(CourseCheck(), ["--out", str(tmp_path)]) == 0
    folder = tmp_path / "course-check"
    assert {"manifest.json", "runs.csv", "summary.csv", "report.md", "tables"} <= {
        p.name for p in folder.iterdir()
    }
    assert not (tmp_path / "course-check.partial").exists()  # published
    runs = pd.read_csv(folder / "runs.csv")
    assert list(runs["seed"]) == [0, 1, 2] and set(runs["controller"]) == {"baseline-p"}
    assert (runs["status"] == "ok").all() and (runs["n_steps"] == 5).all()
    assert "`baseline-p`" in (folder / "report.md").read_text(encoding="utf-8")
    assert (folder / "tables" / "accuracy.csv").is_file()
    out = capsys.readouterr().out
    assert f"3 runs (3 new); report {folder / 'report.md'}" in out


def test_a_second_run_resumes_or_is_refused_as_the_runner_does(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["--out", str(tmp_path)]
    assert run_cli(CourseCheck(), argv) == 0
    runs = tmp_path / "course-check" / "runs.csv"
    stored = runs.read_bytes()
    capsys.readouterr()
    assert run_cli(CourseCheck(), [*argv, "--resume"]) == 0  # nothing left to run
    assert "3 runs (0 new)" in capsys.readouterr().out
    assert runs.read_bytes() == stored
    with pytest.raises(SystemExit) as refused:  # another study under the same name
        run_cli(CourseCheck(), [*argv, "--seeds", "0-3"])
    assert refused.value.code == 2
    [line] = capsys.readouterr().err.strip().splitlines()
    assert "holds a different study (differs in seeds)" in line and "--force" in line
    assert runs.read_bytes() == stored
    assert run_cli(CourseCheck(), [*argv, "--seeds", "0-3", "--force"]) == 0
    assert "4 runs (4 new)" in capsys.readouterr().out


def test_bad_input_is_one_line_and_exit_2_with_nothing_written(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as refused:
        run_cli(CourseCheck(), ["--out", str(tmp_path / "out"), "--seeds", "5-2"])
    assert refused.value.code == 2
    [line] = capsys.readouterr().err.strip().splitlines()
    assert "the range 5-2 is reversed" in line
    assert not (tmp_path / "out").exists()


def test_python_m_studies_lists_every_study_of_the_catalog() -> None:
    done = subprocess.run(
        [sys.executable, "-m", "studies"],
        cwd=REPO,
        capture_output=True,
        text=True,
        check=False,
        timeout=60,
    )
    assert done.returncode == 0, done.stderr
    for entry in catalog.CATALOG:
        assert entry.summary in done.stdout and entry.command in done.stdout
        assert callable(importlib.import_module(entry.module).main)
    # each built-in study takes its line and its command from the catalog
    shootout = importlib.import_module("studies.solver_shootout").ShootoutStudy
    assert shootout.entry is catalog.entry("studies.solver_shootout")
    assert shootout().parser().prog == "python -m studies.solver_shootout"
