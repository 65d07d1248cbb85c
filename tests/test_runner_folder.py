"""Each study in its own folder: nothing overwrites another study, nothing is published
before a study has finished (issue 12, point 1)."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

from studies import solver_shootout, sweep
from studies.runner import DEFAULT_OUT_ROOT, RunStore, StudyFolder, StudyFolderError

REPO = Path(__file__).resolve().parents[1]
TINY = ["--controllers", "baseline-p", "--seeds", "0-1", "--steps", "20", "--jobs", "1"]
TINY += ["--no-plots"]


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


def _interrupt_after(monkeypatch: pytest.MonkeyPatch, n_rows: int) -> None:
    original = RunStore.append
    calls = {"n": 0}

    def append(self: RunStore, outcome: object) -> None:
        if calls["n"] == n_rows:
            raise KeyboardInterrupt
        calls["n"] += 1
        original(self, outcome)  # type: ignore[arg-type]

    monkeypatch.setattr(RunStore, "append", append)


def test_studies_of_different_scenarios_get_their_own_folders(tmp_path: Path) -> None:
    assert solver_shootout.main([*TINY, "--out", str(tmp_path)]) == 0
    main_study = tmp_path / "solver_shootout-course"
    before = _snapshot(main_study)
    # the README's second example: another scenario and noise mode, resumed
    argv = [*TINY, "--out", str(tmp_path), "--scenario", "noise-x2", "--noise", "course"]
    assert solver_shootout.main([*argv, "--resume"]) == 0
    assert _snapshot(main_study) == before  # the main study is byte for byte untouched
    other = tmp_path / "solver_shootout-noise-x2-course-noise"
    manifest = json.loads((other / "manifest.json").read_text())
    assert manifest["study"]["scenario"] == "noise-x2"
    assert manifest["study"]["noise_mode"] == "course"
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([main_study.name, other.name])


def test_a_folder_holding_another_study_is_refused_unless_forced(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = [*TINY, "--out", str(tmp_path), "--name", "mine"]
    assert solver_shootout.main(argv) == 0
    before = _snapshot(tmp_path / "mine")
    capsys.readouterr()
    other = [*argv, "--seeds", "0-2"]  # the same name, another study
    for extra in ([], ["--resume"]):
        with pytest.raises(SystemExit) as excinfo:
            solver_shootout.main([*other, *extra])
        assert excinfo.value.code == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1
        assert "holds a different study (differs in seeds)" in err and "--force" in err
        assert _snapshot(tmp_path / "mine") == before
    assert solver_shootout.main([*other, "--force"]) == 0
    runs = RunStore(tmp_path / "mine").load_runs()
    assert list(runs["seed"]) == [0, 1, 2]


def test_a_folder_of_other_files_is_not_taken_over(tmp_path: Path) -> None:
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "thesis.tex").write_text("precious")
    with pytest.raises(StudyFolderError, match="not a study"):
        StudyFolder(tmp_path, "notes").open({"kind": "x"})
    assert (tmp_path / "notes" / "thesis.tex").read_text() == "precious"


def test_an_interrupted_rerun_leaves_the_previous_results_whole(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    argv = [*TINY, "--seeds", "0-2", "--out", str(tmp_path)]
    assert solver_shootout.main(argv) == 0
    study = tmp_path / "solver_shootout-course"
    before = _snapshot(study)
    with monkeypatch.context() as patch:
        _interrupt_after(patch, 1)
        assert solver_shootout.main(argv) == 130  # a fresh run of the same study, cut short
    assert _snapshot(study) == before  # report and tables as they were, not a 1-row table
    partial = tmp_path / "solver_shootout-course.partial"
    assert len(RunStore(partial).load_runs()) == 1
    # --resume continues the interrupted run, and publishes it when it has finished
    assert solver_shootout.main([*argv, "--resume"]) == 0
    assert not partial.exists()
    assert "2 run(s) computed now, 1 kept" in (study / "report.md").read_text()


def test_resume_of_a_finished_study_runs_nothing_and_keeps_its_tables(tmp_path: Path) -> None:
    argv = [*TINY, "--out", str(tmp_path)]
    assert solver_shootout.main(argv) == 0
    study = tmp_path / "solver_shootout-course"
    runs = (study / "runs.csv").read_bytes()
    assert solver_shootout.main([*argv, "--resume"]) == 0
    assert (study / "runs.csv").read_bytes() == runs
    assert "0 run(s) computed now, 2 kept" in (study / "report.md").read_text()


def test_a_sweep_has_its_own_folder_too(tmp_path: Path) -> None:
    argv = ["--controllers", "baseline-p", "--grid", "k_v=0.3,0.55", "--seeds", "0"]
    argv += ["--steps", "10", "--jobs", "1", "--out", str(tmp_path), "--no-plots"]
    assert sweep.main(argv) == 0
    folder = tmp_path / "sweep-baseline-p_k_v-course"
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["study"]["kind"] == "sweep"
    assert manifest["study"]["grid"] == {"k_v": [0.3, 0.55]}
    with pytest.raises(SystemExit) as excinfo:  # another grid under the same name
        sweep.main([*argv, "--grid", "k_omega=1,2", "--name", folder.name])
    assert excinfo.value.code == 2


def test_user_runs_default_to_a_git_ignored_folder() -> None:
    parser = solver_shootout.build_parser()
    assert parser.parse_args([]).out == Path(DEFAULT_OUT_ROOT)
    assert sweep.build_parser().parse_args(["--controllers", "x"]).out == Path(DEFAULT_OUT_ROOT)
    ignored = subprocess.run(
        ["git", "check-ignore", "-q", f"{DEFAULT_OUT_ROOT}/solver_shootout-course/runs.csv"],
        cwd=REPO,
        check=False,
    )
    assert ignored.returncode == 0  # git status stays clean after the README's main command
    not_ignored = subprocess.run(
        ["git", "check-ignore", "-q", "results/solver_shootout-course/runs.csv"],
        cwd=REPO,
        check=False,
    )
    assert not_ignored.returncode == 1  # the committed reference results are tracked
