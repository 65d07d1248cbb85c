"""One writer per study folder: a second study into the same folder is refused in one
line naming the holder, and a lock left by a killed process is taken over."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

from studies import solver_shootout
from studies.runner import StudyFolder, StudyFolderError
from studies.runner.folder import StudyFolderBusy

REPO = Path(__file__).resolve().parents[1]
QUICK = ["--quick", "--controllers", "rti-osqp", "--seeds", "0-3", "--no-plots"]
"""Four short runs: the lock is held for several seconds, longer than a second study
takes to start and reach it."""
FOLDER = "solver_shootout-course-quick"

# A process that holds a study's lock the way a study does, until it is told to stop.
HOLDER = """
import fcntl, json, os, sys
fd = os.open(sys.argv[1], os.O_RDWR | os.O_CREAT, 0o644)
fcntl.flock(fd, fcntl.LOCK_EX)
os.write(fd, json.dumps({"pid": os.getpid(), "host": "elsewhere", "started": "noon"}).encode())
print("locked", flush=True)
sys.stdin.read()
"""


def _shootout(out: Path) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "studies.solver_shootout", *QUICK, "--out", str(out)],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


MEASURED = ("time", "breakdown", "memory")
"""Column names with these measure the machine (times, their shares, memory), not the
study: a rerun never reproduces them."""


def _reproducible(frame: pd.DataFrame) -> pd.DataFrame:
    """The columns a rerun reproduces: not what was measured, nor how runs executed."""
    kept = [
        c
        for c in frame.columns
        if not any(word in c for word in MEASURED) and c not in ("attempts", "cold")
    ]
    return frame[kept]


def _tables(folder: Path) -> dict[str, pd.DataFrame]:
    return {
        "runs": _reproducible(pd.read_csv(folder / "runs.csv")),
        "summary": _reproducible(pd.read_csv(folder / "summary.csv")),
        "steps": _reproducible(pd.read_parquet(folder / "steps.parquet")),
    }


def test_two_concurrent_identical_studies_one_runs_one_is_refused(tmp_path: Path) -> None:
    shared, alone = tmp_path / "shared", tmp_path / "alone"
    single = _shootout(alone)  # the reference: the same study, on its own
    first = _shootout(shared)
    lock = shared / f".{FOLDER}.lock"
    deadline = time.monotonic() + 300
    while not lock.exists():  # the second starts once the first holds the folder
        assert first.poll() is None and time.monotonic() < deadline, "the first never locked"
        time.sleep(0.02)
    second = _shootout(shared)
    results = {}
    for name, child in (("first", first), ("second", second), ("single", single)):
        out, err = child.communicate(timeout=600)
        results[name] = (child.returncode, out, err, child.pid)
    for _, _, err, _ in results.values():
        assert "Traceback" not in err, err
    codes = sorted(results[name][0] for name in ("first", "second"))
    assert codes == [0, 2], results
    winner, loser = ("first", "second") if results["first"][0] == 0 else ("second", "first")
    refusal = results[loser][2].strip().splitlines()
    assert len(refusal) == 1, refusal
    assert "is being written by another study" in refusal[0]
    assert f"pid {results[winner][3]} on " in refusal[0]  # it names the holder
    assert results["single"][0] == 0, results["single"][2]

    published, reference = _tables(shared / FOLDER), _tables(alone / FOLDER)
    for name, table in published.items():
        pd.testing.assert_frame_equal(table, reference[name], obj=name)
    # the folder's lock is gone with the study that held it; nothing else was left
    assert sorted(p.name for p in shared.iterdir()) == [FOLDER]


def _hold(folder: StudyFolder) -> subprocess.Popen[str]:
    """Another process holding ``folder``'s lock, once this returns; it lets go when its
    stdin is closed (``holder.communicate("")``)."""
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLDER, str(folder.lock_path)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert holder.stdout is not None and holder.stdout.readline().strip() == "locked"
    return holder


def test_a_folder_locked_by_another_process_is_refused_naming_it(tmp_path: Path) -> None:
    folder = StudyFolder(tmp_path, "study")
    holder = _hold(folder)
    try:
        with pytest.raises(StudyFolderBusy) as info:
            folder.open({"kind": "x"})
        message = str(info.value)
        assert "\n" not in message
        assert f"pid {holder.pid} on elsewhere, started noon" in message
        assert isinstance(info.value, StudyFolderError)  # the CLIs' exit 2
        assert not folder.partial.exists()  # refused before touching anything
    finally:
        holder.communicate("", timeout=30)
    # the holder is gone: its lock went with it, so the folder opens now
    assert folder.open({"kind": "x"}) == folder.partial
    folder.release()


def test_a_stale_lock_file_is_taken_over_and_publish_removes_it(tmp_path: Path) -> None:
    folder = StudyFolder(tmp_path, "study")
    # what a study killed with kill -9 leaves: the file, with no process locking it
    dead = {"pid": 999999, "host": "here", "started": "yesterday"}
    folder.lock_path.write_text(json.dumps(dead))
    folder.open({"kind": "x"})
    record = json.loads(folder.lock_path.read_text())
    assert record["pid"] == os.getpid()
    assert {"host", "started", "command"} <= set(record)
    folder.open({"kind": "x"}, resume=True)  # the same process again: not refused
    (folder.partial / "runs.csv").write_text("")
    folder.publish()
    assert not folder.lock_path.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["study"]


def test_a_refused_open_releases_the_lock(tmp_path: Path) -> None:
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "thesis.tex").write_text("precious")
    folder = StudyFolder(tmp_path, "notes")
    with pytest.raises(StudyFolderError, match="not a study"):
        folder.open({"kind": "x"})
    assert not folder.lock_path.exists()


def test_the_cli_refuses_a_busy_folder_with_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    folder = StudyFolder(tmp_path, "busy")
    holder = _hold(folder)
    try:
        argv = ["--controllers", "baseline-p", "--seeds", "0", "--steps", "5", "--jobs", "1"]
        with pytest.raises(SystemExit) as info:
            solver_shootout.main([*argv, "--no-plots", "--out", str(tmp_path), "--name", "busy"])
        assert info.value.code == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and f"pid {holder.pid}" in err[0], err
    finally:
        holder.communicate("", timeout=30)
