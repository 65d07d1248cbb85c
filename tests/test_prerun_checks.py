"""The checks before the first run show progress and answer Ctrl-C at once, even when a
build is one long C call; a build's output and warnings reach the parent; a build that
kills its process is a one-line refusal. And the runner builds each controller once
before its workers start, and marks the runs that ran cold."""

from __future__ import annotations

import io
import os
import select
import signal
import subprocess
import sys
import textwrap
import time
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

import mpc_zoo.controllers as controllers
from mpc_zoo.controllers.baseline import ProportionalController
from mpc_zoo.model import Problem
from studies.runner import RunStore, SettingsError, StudyConfig, check_settings, run_study
from studies.runner.checks import Progress
from studies.runner.executors import distinct_configurations
from studies.runner.tasks import study_tasks

REPO = Path(__file__).resolve().parents[1]

# A user's plugin: a controller whose build is one long C call that never checks for
# signals (as a solver's set-up of a huge problem), and one whose build kills its process.
SPIN_PLUGIN = textwrap.dedent(
    """
    import os
    import signal

    import mpc_zoo.controllers as controllers
    from mpc_zoo.controllers.baseline import ProportionalController


    class Spinner(ProportionalController):
        name = "test-spin"

        def __init__(self, problem=None, spin=0):
            super().__init__(problem)
            if spin:
                sum(range(10**13))


    class Crasher(ProportionalController):
        name = "test-crash"

        def __init__(self, problem=None, crash=0):
            super().__init__(problem)
            if crash:
                os.kill(os.getpid(), signal.SIGSEGV)


    for name, factory in (("test-spin", "Spinner"), ("test-crash", "Crasher")):
        controllers.register(
            controllers.ControllerSpec(
                name=name, factory=f"spinmod:{factory}", description=name, family="user"
            )
        )
    """
)


def _cli(folder: Path, *argv: str) -> list[str]:
    """A shootout command line that can name the plugin controllers in ``folder``."""
    (folder / "spinmod.py").write_text(SPIN_PLUGIN, encoding="utf-8")
    command = [sys.executable, "-m", "studies.solver_shootout", "--plugin", "spinmod"]
    return [*command, *argv, "--seeds", "0", "--steps", "5", "--jobs", "1"]


def _default_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _env(folder: Path) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(folder), env.get("PYTHONPATH")]))
    return env


class NoisyController(ProportionalController):
    """The baseline, printing and warning as it is built with ``noisy``."""

    name = "test-noisy"

    def __init__(self, problem: Problem | None = None, noisy: bool = False) -> None:
        super().__init__(problem)
        if noisy:
            print("noisy build", flush=True)
            warnings.warn("a noisy build", UserWarning, stacklevel=2)


SPECS = [
    controllers.ControllerSpec(
        name=cls.name,
        factory=f"tests.test_prerun_checks:{cls.__name__}",
        description=cls.__doc__ or "",
        family="test",
    )
    for cls in (NoisyController,)
]


@pytest.fixture
def registered() -> Iterator[None]:
    for spec in SPECS:
        controllers.register(spec, overwrite=True)
    yield
    for spec in SPECS:
        controllers.unregister(spec.name, missing_ok=True)


def _tasks(name: str, **settings: Any) -> list[Any]:
    config = StudyConfig(controllers=(name,), seeds=(0,), n_steps=5, settings={name: settings})
    return study_tasks(config)


def test_ctrl_c_during_a_build_in_one_long_c_call_is_answered_at_once(tmp_path: Path) -> None:
    command = _cli(tmp_path, "--controllers", "test-spin", "--set", "test-spin:spin=1")
    command += ["--out", str(tmp_path / "out")]
    child = subprocess.Popen(
        command,
        cwd=REPO,
        env=_env(tmp_path),
        stderr=subprocess.PIPE,
        text=True,
        # with Ctrl-C's default action, as a terminal's foreground job: a shell starts
        # background jobs (pytest run with &) with SIGINT ignored, and the child would
        # inherit that and never see the interrupt
        preexec_fn=_default_sigint,
    )
    assert child.stderr is not None
    try:
        # the progress line, once the check is slow (waited for at most a minute)
        assert select.select([child.stderr], [], [], 60)[0], "no progress line"
        line = child.stderr.readline()
        assert line.startswith("checking test-spin with spin=1 (1 of 1)"), line
        time.sleep(1.0)  # well inside the C call, which would take hours
        child.send_signal(signal.SIGINT)
        # answered, not left to finish the C call: a hang fails here
        _, rest = child.communicate(timeout=60)
    finally:
        if child.poll() is None:
            child.kill()
    assert child.returncode == 130, rest
    assert "Traceback" not in rest
    assert rest.strip().splitlines() == ["interrupted; nothing was written"]
    assert not (tmp_path / "out" / "solver_shootout-course").exists()


def test_a_build_that_kills_its_process_is_a_one_line_refusal(tmp_path: Path) -> None:
    command = _cli(tmp_path, "--controllers", "test-crash", "--set", "test-crash:crash=1")
    done = subprocess.run(
        [*command, "--out", str(tmp_path / "out")],
        cwd=REPO,
        env=_env(tmp_path),
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1, lines
    assert lines[0].endswith(
        "error: test-crash with crash=1: building it ended its process (killed by SIGSEGV) "
        "(see --help)"
    )


def test_what_a_build_prints_and_warns_reaches_the_parent(
    registered: None, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.warns(UserWarning, match="a noisy build"):
        check_settings(_tasks("test-noisy", noisy=True))
    assert "noisy build" in capsys.readouterr().out


def test_a_rejection_is_still_the_controllers_own_message() -> None:
    with pytest.raises(SettingsError, match="baseline-p rejects bogus=1: no setting named"):
        check_settings(_tasks("baseline-p", bogus=1))


def test_progress_is_quiet_while_checks_are_quick_then_names_each() -> None:
    stream = io.StringIO()
    progress = Progress(after_s=0.2, stream=stream)
    with progress.step("quick"):
        pass
    assert stream.getvalue() == ""
    with progress.step("slow"):
        time.sleep(0.5)
    with progress.step("next"):
        pass  # once slow, the series names every check as it starts
    assert stream.getvalue().splitlines() == ["slow", "next"]


def test_each_configuration_is_built_once_and_cold_runs_are_marked(tmp_path: Path) -> None:
    config = StudyConfig(
        controllers=("baseline-p",),
        seeds=(0, 1, 2, 3),
        n_steps=10,
        executor="process",
        jobs=2,
    )
    tasks = study_tasks(config)
    assert len(distinct_configurations(tasks)) == 1  # seeds share one build
    runs = run_study(config, store=RunStore(tmp_path / "study")).runs
    assert (runs["status"] == "ok").all()
    # one cold run per worker process at most, and the first run is always one
    assert 1 <= int(runs["cold"].sum()) <= 2
    assert bool(runs["cold"].iloc[0])
    assert RunStore(tmp_path / "study").load_runs()["cold"].tolist() == runs["cold"].tolist()
