"""A study's worker processes die with it: ``kill -9`` of its main process leaves no
pool worker, nor the multiprocessing resource tracker, running."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

REPO = Path(__file__).resolve().parents[1]
WORKERS = 2
GONE_WITHIN_S = 10.0

pytestmark = pytest.mark.skipif(
    not sys.platform.startswith("linux"), reason="the parent-death signal is Linux's"
)


def _alive(process: psutil.Process) -> bool:
    """Running, and not merely a zombie left for a reaper that never reaps (pid 1 in
    some containers)."""
    try:
        return process.status() != psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return False


def _workers(main: psutil.Process) -> list[psutil.Process]:
    found = []
    for child in main.children(recursive=True):
        try:
            if "spawn_main" in " ".join(child.cmdline()):
                found.append(child)
        except psutil.Error:  # gone meanwhile
            continue
    return found


def test_kill_9_of_a_study_leaves_no_child_alive(tmp_path: Path) -> None:
    # long enough that the pool is still running when it is killed
    command = [sys.executable, "-m", "studies.solver_shootout", "--controllers", "rti-osqp"]
    command += ["--seeds", "0-19", "--steps", "240", "--executor", "process"]
    command += ["--jobs", str(WORKERS), "--no-plots", "--out", str(tmp_path)]
    study = subprocess.Popen(
        command, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    main = psutil.Process(study.pid)
    children: list[psutil.Process] = []
    try:
        deadline = time.monotonic() + 300
        while len(_workers(main)) < WORKERS:
            assert study.poll() is None, "the study ended before its workers started"
            assert time.monotonic() < deadline, "the pool's workers never started"
            time.sleep(0.2)
        children = main.children(recursive=True)  # the workers and the resource tracker
        assert any("resource_tracker" in " ".join(c.cmdline()) for c in children)
        study.send_signal(signal.SIGKILL)
        study.wait(timeout=30)
        deadline = time.monotonic() + GONE_WITHIN_S
        while any(_alive(c) for c in children) and time.monotonic() < deadline:
            time.sleep(0.1)
        left = [(c.pid, " ".join(c.cmdline())[-80:]) for c in children if _alive(c)]
        assert not left, f"alive {GONE_WITHIN_S:g} s after kill -9 of their parent: {left}"
    finally:
        for process in [*children, main]:
            if _alive(process):
                process.kill()
