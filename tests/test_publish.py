"""``python -m studies.publish``: bad input is one line and exit 2 with nothing written or
deleted; the tree check, the manifest's seeds as ranges and the settings resolution."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import pytest

import mpc_zoo.controllers as controllers
from mpc_zoo.controllers.peers.common import PEER_DEFAULT_PRESET
from studies import publish
from studies.publish import Context, Entry, ReferenceStudy, cli, folder_problems, stale_folders
from studies.publish.digests import digest
from studies.publish.runs import cli_study
from studies.report.provenance import GENERATED_PATHS, uncommitted_changes
from studies.runner.folder import StudyFolder
from studies.runner.seeds import compact_seeds, expand_seeds, parse_seed_ranges, seed_ranges
from studies.runner.tasks import _controller_settings_record, settings_digest


@pytest.fixture
def no_study(monkeypatch: pytest.MonkeyPatch) -> None:
    """Refused input must never reach a study."""

    def refuse(*_: object) -> list[str]:
        raise AssertionError("a study ran although the input was refused")

    monkeypatch.setattr(cli, "publish", refuse)


@pytest.fixture
def clean_tree(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(cli, "uncommitted_changes", lambda *_: [])


def _refused(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    with pytest.raises(SystemExit) as exit_info:
        publish.main(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err
    return err


def _snapshot(folder: Path) -> list[tuple[str, float]]:
    return sorted((str(p), p.stat().st_mtime) for p in folder.rglob("*"))


def test_an_unknown_study_name_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], no_study: None, clean_tree: None
) -> None:
    out = tmp_path / "out"
    err = _refused(["--only", "shootout-course", "nope", "--out", str(out)], capsys)
    assert "unknown study nope" in err and "suite-standard" in err
    assert not out.exists()


def test_a_dirty_tree_is_refused_and_nothing_is_touched(
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    no_study: None,
) -> None:
    out = tmp_path / "results"
    (out / "shootout-course").mkdir(parents=True)
    (out / "shootout-course" / "manifest.json").write_text("{}\n")
    before = _snapshot(tmp_path)
    monkeypatch.setattr(cli, "uncommitted_changes", lambda *_: ["mpc_zoo/cec.py", "x.py"])
    err = _refused(["--out", str(out)], capsys)
    assert "uncommitted changes (mpc_zoo/cec.py and 1 more)" in err and "--allow-dirty" in err
    assert _snapshot(tmp_path) == before


def test_outside_a_git_checkout_it_needs_allow_dirty(
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    no_study: None,
) -> None:
    monkeypatch.setattr(cli, "uncommitted_changes", lambda *_: None)
    err = _refused(["--out", str(tmp_path / "out")], capsys)
    assert "not a git checkout" in err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("where", ["under-a-file", "proc"])
def test_an_unwritable_output_folder_is_refused(
    where: str,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    no_study: None,
    clean_tree: None,
) -> None:
    if where == "under-a-file":
        (tmp_path / "file").write_text("not a folder\n")
        out = tmp_path / "file" / "results"
    else:
        out = Path("/proc/mpc-zoo-publish")
        if not Path("/proc").is_dir():
            pytest.skip("no /proc here")
    before = _snapshot(tmp_path)
    err = _refused(["--out", str(out)], capsys)
    assert f"--out {out}" in err
    assert _snapshot(tmp_path) == before and not out.exists()


def test_a_bad_executor_is_refused_before_anything_runs(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], no_study: None, clean_tree: None
) -> None:
    _refused(["--jobs", "0", "--out", str(tmp_path / "out")], capsys)
    assert not (tmp_path / "out").exists()


def test_check_lists_missing_folders_and_runs_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], no_study: None
) -> None:
    assert publish.main(["--check", "--only", "benchmarks", "--out", str(tmp_path)]) == 1
    out = capsys.readouterr().out
    assert "benchmarks: missing" in out and "python -m studies.publish --only benchmarks" in out
    assert list(tmp_path.iterdir()) == []


def _git(root: Path, *args: str) -> None:
    subprocess.run(
        ["git", "-C", str(root), "-c", "user.name=t", "-c", "user.email=t@t", *args],
        check=True,
        capture_output=True,
    )


def test_the_tree_check_leaves_out_the_published_outputs(tmp_path: Path) -> None:
    _git(tmp_path, "init", "-q")
    (tmp_path / "results").mkdir()
    (tmp_path / "docs").mkdir()
    for path in ("code.py", "results/runs.csv", "docs/results.md", "docs/other.md"):
        (tmp_path / path).write_text("1\n")
    _git(tmp_path, "add", ".")
    _git(tmp_path, "commit", "-q", "-m", "start")
    assert uncommitted_changes(tmp_path) == []
    (tmp_path / "results" / "runs.csv").write_text("2\n")
    (tmp_path / "results" / "new").mkdir()
    (tmp_path / "results" / "new" / "summary.csv").write_text("2\n")
    (tmp_path / "docs" / "results.md").write_text("2\n")
    assert uncommitted_changes(tmp_path) == []  # a second publication after a first
    assert cli.check_tree(tmp_path, allow_dirty=False) is False
    (tmp_path / "docs" / "other.md").write_text("2\n")
    (tmp_path / "new.py").write_text("2\n")
    assert uncommitted_changes(tmp_path) == ["docs/other.md", "new.py"]
    assert uncommitted_changes(tmp_path, untracked=False) == ["docs/other.md"]
    with pytest.raises(cli.UsageError, match="uncommitted changes"):
        cli.check_tree(tmp_path, allow_dirty=False)
    assert cli.check_tree(tmp_path, allow_dirty=True) is True
    assert uncommitted_changes(tmp_path / "results" / "new", ()) is not None  # inside it


def test_seeds_are_written_as_ranges_and_read_back_as_lists(tmp_path: Path) -> None:
    assert seed_ranges(range(10)) == "0-9"
    assert seed_ranges([0, 1, 2, 5, 7, 8, 3]) == "0-2,5,7-8,3"
    assert parse_seed_ranges("0-2,5,7-8,3") == [0, 1, 2, 5, 7, 8, 3]
    study = {"kind": "safety", "parts": {"a": {"seeds": list(range(10000, 11000))}}}
    assert compact_seeds(study) == {"kind": "safety", "parts": {"a": {"seeds": "10000-10999"}}}
    assert expand_seeds(compact_seeds(study)) == study
    assert expand_seeds({"seeds": "not seeds"}) == {"seeds": "not seeds"}
    folder = StudyFolder(tmp_path, "study")
    folder.open({"kind": "x", "seeds": list(range(10))})
    folder.publish()
    manifest = json.loads((tmp_path / "study" / "manifest.json").read_text())
    assert manifest["study"]["seeds"] == "0-9"
    assert StudyFolder.read_manifest(tmp_path / "study") == {"kind": "x", "seeds": list(range(10))}
    folder.open({"kind": "x", "seeds": list(range(10))}, resume=True)  # the same study
    folder.release()


@pytest.mark.parametrize("name", ["baseline-p", "rti-osqp", "ltv-osqp"])
def test_settings_resolve_as_the_built_controller_holds_them(name: str) -> None:
    for settings in ({}, {"horizon": 9}) if name != "baseline-p" else ({},):
        built = controllers.make(name, **settings)
        assert digest(name, settings) == settings_digest(_controller_settings_record(built))


def test_peers_resolve_without_their_toolkits() -> None:
    toolkits = ("rockit", "do_mpc", "acados_template")
    before = {m for m in sys.modules if m.split(".")[0] in toolkits}
    same_problem = digest("nlp-ipopt", {"preset": PEER_DEFAULT_PRESET})
    for name in controllers.registered():
        if controllers.spec(name).family == "peer":
            assert digest(name) == same_problem  # a peer solves its preset's problem
    assert {m for m in sys.modules if m.split(".")[0] in toolkits} == before


def test_the_outputs_inside_the_checkout_do_not_make_it_dirty(tmp_path: Path) -> None:
    assert cli.outputs(tmp_path, tmp_path / "mine") == (*GENERATED_PATHS, "mine/")
    assert cli.outputs(tmp_path, tmp_path.parent / "elsewhere") == GENERATED_PATHS


def _tiny_study(entries: list[Entry]) -> ReferenceStudy:
    """A shootout of two controllers, three seeds of five steps: a real study, quickly."""
    args = ["--controllers", "baseline-p", "rti-osqp", "--seeds", "0-2", "--steps", "5"]
    return ReferenceStudy(
        "tiny",
        "a tiny shootout",
        lambda: entries,
        cli_study("studies.solver_shootout", full=[*args, "--no-plots"], quick=[]),
    )


def _context(out: Path) -> Context:
    return Context(out, False, "serial", 1, ("python", "-m", "studies.publish"), dirty=True)


def test_a_publication_records_its_making_and_is_current(tmp_path: Path) -> None:
    study = _tiny_study([Entry("baseline-p", "baseline-p"), Entry("rti-osqp", "rti-osqp")])
    assert cli.publish([study], _context(tmp_path)) == []
    manifest = json.loads((tmp_path / "tiny" / "manifest.json").read_text())
    assert manifest["study"]["seeds"] == "0-2" and manifest["profile"] == "full"
    made = manifest["provenance"]
    assert made["dirty"] is True and made["command"] == "python -m studies.publish"
    assert made["study_command"].startswith("python -m studies.solver_shootout --out ")
    assert made["numerics"] and made["libraries"]["numpy"] != "not installed"
    record = manifest["controllers"]["rti-osqp"]
    assert record["rows"] == 3 and record["digest"] == digest("rti-osqp")
    assert stale_folders(tmp_path, [study]) == []


def test_a_digest_the_runs_did_not_record_fails_the_publication(tmp_path: Path) -> None:
    entries = [Entry("baseline-p", "baseline-p"), Entry("rti-osqp", "rti-osqp", {"horizon": 9})]
    [failure] = cli.publish([_tiny_study(entries)], _context(tmp_path))
    assert "rti-osqp: its runs recorded settings digest(s)" in failure


CELL_STUDIES = ("scaling-course", "gpi-refinement-course")
"""The reference studies whose cells give a controller several settings."""


def test_the_quick_profile_publishes_the_cell_studies_and_their_page(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # the studies' own smoke profiles (tens of seconds together): a real publication, so
    # that every run's recorded digest is checked against what the entries resolve
    argv = ["--quick", "--only", *CELL_STUDIES, "--out", str(tmp_path), "--allow-dirty"]
    assert publish.main([*argv, "--executor", "serial", "--jobs", "1"]) == 0
    assert "2 of 2 studies published" in capsys.readouterr().out
    for name in CELL_STUDIES:
        study = publish.by_name(name)
        folder = tmp_path / name
        manifest = json.loads((folder / "manifest.json").read_text())
        assert manifest["profile"] == "quick"
        records = manifest["controllers"]
        assert sorted(records) == sorted(e.label for e in study.profile_entries(quick=True))
        assert all(r["rows"] > 0 for r in records.values())
        quick = dataclasses.replace(study, entries=lambda s=study: s.profile_entries(True))
        assert folder_problems(folder, quick) == ["made with the 'quick' profile, a smoke run"]
    page = (tmp_path / "results.md").read_text(encoding="utf-8")
    assert "| `rti-osqp` | sqp |" in page  # the scaling exponents
    assert "| `continuous` | 9x9x8 |" in page  # the refinement table
    assert "The lowest shared cost of a GPI row is" in page
