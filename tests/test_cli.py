"""Every study CLI: bad input is one line and exit 2 before anything runs, Ctrl-C is one
line and exit 130, and the exit status tells whether the runs failed (issue 12, points
2-4). The CLIs run as subprocesses, as a user runs them."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import mpc_zoo.controllers as controllers
from mpc_zoo.controllers.base import Controller, ControllerError, Status, StepResult
from mpc_zoo.controllers.baseline import ProportionalController
from mpc_zoo.model import FloatArray, Problem
from studies import solver_shootout, sweep
from studies.runner import RunStore

REPO = Path(__file__).resolve().parents[1]
TINY = ["--seeds", "0-1", "--steps", "10", "--jobs", "1", "--no-plots"]


class FailingController(Controller):
    """Raises at step 1 on the seeds in ``fail_seeds`` (every seed when empty); elsewhere
    it drives straight on."""

    name = "test-failing"

    def __init__(self, problem: Problem | None = None, fail_seeds: tuple[int, ...] = ()) -> None:
        super().__init__(problem)
        self.fail_seeds = tuple(fail_seeds)
        self._seed: int | None = None

    def reset(self, seed: int | None = None, problem: Problem | None = None) -> None:
        self._seed = seed
        super().reset(seed=seed, problem=problem)

    def compute(self, t: int, x: FloatArray) -> StepResult:
        if t == 1 and (not self.fail_seeds or self._seed in self.fail_seeds):
            raise ControllerError(f"deliberate failure on seed {self._seed}")
        return StepResult(control=np.array([0.2, 0.0]), status=Status.OK, iterations=0)


class BlockedOnSeed(ProportionalController):
    """The baseline, but on seed 1 its first step waits until ``release_file`` exists
    (or an hour: a safety net the tests never reach)."""

    name = "test-blocked-on-seed"

    def __init__(self, problem: Problem | None = None, release_file: str = "") -> None:
        super().__init__(problem)
        self.release_file = Path(release_file)
        self._seed: int | None = None

    def reset(self, seed: int | None = None, problem: Problem | None = None) -> None:
        self._seed = seed
        super().reset(seed=seed, problem=problem)

    def compute(self, t: int, x: FloatArray) -> StepResult:
        if t == 0 and self._seed == 1:
            give_up = time.monotonic() + 3600.0
            while not self.release_file.exists() and time.monotonic() < give_up:
                time.sleep(0.02)
        return super().compute(t, x)


def _cli(module: str, *args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", f"studies.{module}", *args],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=timeout,
        check=False,
    )


def _closed_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])  # closed again when the block ends


@pytest.fixture
def failing() -> Iterator[str]:
    spec = controllers.ControllerSpec(
        name="test-failing",
        factory="tests.test_cli:FailingController",
        description="raises at step 1",
        family="test",
    )
    controllers.register(spec, overwrite=True)
    yield spec.name
    controllers.unregister(spec.name, missing_ok=True)


@pytest.mark.parametrize(
    ("module", "args", "message"),
    [
        (
            "solver_shootout",
            ["--controllers", "rti-osqp", "--set", "rti-osqp:nonexistent=1"],
            "unknown CEC setting(s) ['nonexistent']; settings: Q, R, ",
        ),
        (
            "solver_shootout",
            ["--controllers", "rti-osqp", "--set", "rti-osqp:horizon=0"],
            "horizon must be an integer in [1, 200], got 0",
        ),
        (
            "solver_shootout",
            ["--controllers", "rti-osqp", "--set", "rti-osqp:Q=notanumber"],
            "Q must be a 2x2 matrix, got 'notanumber'",
        ),
        (
            "solver_shootout",
            ["--controllers", "baseline-p", "--set", "baseline-p:gain=2"],
            "no setting named 'gain'; its settings: k_omega, k_v",
        ),
        (
            "sweep",
            ["--controllers", "rti-osqp", "--grid", "horizn=5,10"],
            "unknown CEC setting(s) ['horizn']",
        ),
        (
            "solver_shootout",
            ["--controllers", "baseline-p", "--preset", "nosuch"],
            "--preset 'nosuch': no controller of this study knows it",
        ),
        (
            "solver_shootout",
            ["--controllers", "baseline-p", "--plot-seed", "99"],
            "--plot-seed 99 is not one of this study's seeds (0, 1)",
        ),
        (
            "solver_shootout",
            ["--controllers", "baseline-p", "--seeds", "5-2"],
            "the range 5-2 is reversed (did you mean 2-5?)",
        ),
        (
            "solver_shootout",
            ["--controllers", "baseline-p", "--steps", "0"],
            "--steps must be a positive number of steps, got 0",
        ),
        (
            "sweep",
            ["--controllers", "baseline-p", "--grid", "k_v=0.3", "--run-timeout", "-1"],
            "--run-timeout must be > 0 seconds, got -1",
        ),
        ("tracking", ["nosuch"], "unknown controller(s): nosuch"),
        ("tracking", ["baseline-p", "--seeds", "abc"], "'abc' is not a seed"),
        ("tracking", ["baseline-p", "--seeds", "5-2"], "reversed"),
        ("tracking", ["baseline-p", "--set", "k_v=-1"], "k_v must be > 0, got -1"),
    ],
)
def test_bad_input_is_one_line_and_exit_2_before_anything_runs(
    module: str, args: list[str], message: str, tmp_path: Path
) -> None:
    out = tmp_path / "out"
    extra = [] if module == "tracking" else [*TINY, "--out", str(out)]
    # later options win: the case's own --seeds overrides TINY's
    done = _cli(module, *extra, *args)
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], done.stderr
    assert "Traceback" not in done.stderr
    assert not out.exists()  # nothing run, nothing written


def test_an_output_root_that_cannot_be_written_is_refused(tmp_path: Path) -> None:
    a_file = tmp_path / "results.txt"
    a_file.write_text("not a folder")
    done = _cli("solver_shootout", "--controllers", "baseline-p", *TINY, "--out", str(a_file))
    assert done.returncode == 2
    assert done.stderr.strip().endswith(f"{a_file} is a file, not a folder (see --help)")
    below = a_file / "deeper"
    done = _cli("sweep", "--controllers", "baseline-p", "--grid", "k_v=0.3", "--out", str(below))
    assert done.returncode == 2 and "is a file, not a folder" in done.stderr
    if Path("/sys").is_dir() and sys.platform.startswith("linux"):  # writable by nobody
        done = _cli("solver_shootout", "--controllers", "baseline-p", *TINY, "--out", "/sys/x")
        assert done.returncode == 2, done.stderr
        assert "--out /sys/x: cannot write there" in done.stderr
    assert a_file.read_text() == "not a folder"


def test_a_dask_scheduler_that_does_not_answer_is_one_line(tmp_path: Path) -> None:
    pytest.importorskip("distributed")
    address = f"tcp://127.0.0.1:{_closed_port()}"
    args = ["--controllers", "baseline-p", *TINY, "--out", str(tmp_path / "out")]
    done = _cli("solver_shootout", *args, "--executor", "dask", "--dask-scheduler", address)
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and f"--dask-scheduler {address}: nothing answers" in lines[0]
    assert not (tmp_path / "out").exists()


def test_every_run_failing_exits_1_with_the_first_failure(
    failing: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["--controllers", failing, *TINY, "--out", str(tmp_path)]
    assert solver_shootout.main(argv) == 1
    err = capsys.readouterr().err
    assert "all 2 runs failed, first: test-failing seed 0: ControllerError: deliberate" in err


@pytest.mark.parametrize("executor", ["serial", "process"])
def test_some_runs_failing_exits_0_and_says_how_many(
    executor: str, failing: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # the process executor's workers build the controller from the factory path alone
    argv = ["--controllers", "baseline-p", failing, *TINY, "--out", str(tmp_path)]
    argv += ["--set", f"{failing}:fail_seeds=(1,)", "--executor", executor, "--jobs", "2"]
    assert solver_shootout.main(argv) == 0
    err = capsys.readouterr().err
    assert "1 of 4 runs failed, first: test-failing seed 1: ControllerError" in err
    runs = RunStore(tmp_path / "solver_shootout-course").load_runs()
    assert list(runs["status"]) == ["ok", "ok", "ok", "failed"]


def test_a_sweep_where_every_run_fails_exits_1(
    failing: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["--controllers", failing, "--grid", "fail_seeds=(),(0, 1)", *TINY]
    argv += ["--out", str(tmp_path)]
    assert sweep.main(argv) == 1
    assert "all 4 runs failed, first: test-failing seed 0" in capsys.readouterr().err


_INTERRUPTIBLE = """
import sys
import mpc_zoo.controllers as controllers
controllers.register(controllers.ControllerSpec(
    name="test-blocked-on-seed", factory="tests.test_cli:BlockedOnSeed",
    description="blocks on seed 1", family="test", settings={{"release_file": {release!r}}}))
from studies.solver_shootout import main
sys.exit(main({argv!r}))
"""


def _default_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)


@pytest.mark.parametrize("executor", ["serial", "process", "dask"])
def test_ctrl_c_is_one_line_exit_130_and_resume_finishes(executor: str, tmp_path: Path) -> None:
    if executor == "dask":
        pytest.importorskip("distributed")
    release = tmp_path / "release"
    argv = ["--controllers", "test-blocked-on-seed", "--seeds", "0-2", "--steps", "10"]
    argv += ["--no-plots", "--out", str(tmp_path / "out"), "--executor", executor]
    argv += ["--jobs", "1"]
    script = _INTERRUPTIBLE.format(release=str(release), argv=argv)
    child = subprocess.Popen(
        [sys.executable, "-c", script],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,  # its own process group, as a terminal's foreground job
        # and, like one, with Ctrl-C's default action: a shell starts background jobs with
        # SIGINT ignored, Python keeps an inherited SIG_IGN, and the child would then
        # never see the interrupt this test sends (pytest run as `pytest &` did so)
        preexec_fn=_default_sigint,
    )
    runs_csv = tmp_path / "out" / "solver_shootout-course.partial" / "runs.csv"
    try:
        # a guard against a hang, not a speed check: a dask cluster on a loaded 2-core
        # machine takes minutes to start
        deadline = time.monotonic() + 600
        # seed 0 is recorded, seed 1 is blocked: interrupt now
        while not (runs_csv.exists() and len(runs_csv.read_text().splitlines()) == 2):
            assert child.poll() is None and time.monotonic() < deadline
            time.sleep(0.05)
        os.killpg(child.pid, signal.SIGINT)  # Ctrl-C: to the whole group, workers too
        _, err = child.communicate(timeout=300)
    finally:
        if child.poll() is None:
            child.kill()
    assert child.returncode == 130, err
    assert "Traceback" not in err
    last = err.strip().splitlines()[-1]
    assert last.startswith("interrupted: 1 run(s) kept in ") and "--resume" in last
    assert not (tmp_path / "out" / "solver_shootout-course").exists()  # nothing published
    release.touch()
    resumed = subprocess.run(
        [
            sys.executable,
            "-c",
            _INTERRUPTIBLE.format(release=str(release), argv=[*argv, "--resume"]),
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    assert resumed.returncode == 0, resumed.stderr
    assert "3 runs (2 new, 0 failed)" in resumed.stdout


@pytest.mark.parametrize(
    ("module", "args", "message"),
    [
        ("bench_qp", ["nosuch"], "unknown controller(s): nosuch"),
        ("bench_nlp", ["--controllers", "nosuch"], "unknown controller(s): nosuch"),
        ("bench_gpi", ["--set", "nosuch=1"], "unknown GPI setting(s) ['nosuch']"),
        ("bench_gpi", ["--presets", "nosuch"], "unknown preset 'nosuch'"),
        ("bench_gpi", ["--workers", "0"], "--workers:"),
    ],
)
def test_benchmarks_speak_in_one_line_errors_too(
    module: str, args: list[str], message: str
) -> None:
    done = _cli(module, *args)
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], done.stderr


def test_tracking_shows_progress_and_prints_times_with_units() -> None:
    done = _cli("tracking", "baseline-p", "--seeds", "10", "--noise", "course")
    assert done.returncode == 0, done.stderr
    assert "tracking: 100%" in done.stderr and "1/1" in done.stderr  # the progress bar
    assert "step_time_median [ms]" in done.stdout
    assert "144.4" in done.stdout  # seed 10's course error, the course loop's figure


def test_bench_qp_says_met_or_missed_for_every_target() -> None:
    from studies.bench_qp import _verdict

    row = pd.Series({"step_median": 0.3, "step_p95": 0.9}, name="rti-osqp")
    assert _verdict(row) == "median 0.300 ms <= 0.4 ms: met; p95 0.900 ms > 0.8 ms: MISSED"
    assert _verdict(pd.Series({"step_median": 1.0}, name="no-target")) == ""


def test_a_preset_goes_only_to_the_controllers_whose_family_knows_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["--controllers", "baseline-p", "rti-osqp", *TINY, "--out", str(tmp_path)]
    assert solver_shootout.main([*argv, "--preset", "seed"]) == 0
    err = capsys.readouterr().err
    assert "preset 'seed' given to rti-osqp; the others keep their default" in err
    runs = RunStore(tmp_path / "solver_shootout-course").load_runs().set_index("controller")
    assert '"preset": "seed"' in runs.loc["rti-osqp", "settings"].iloc[0]
    assert (runs.loc["baseline-p", "settings"] == "{}").all()
    with pytest.raises(SystemExit) as excinfo:  # a GPI-only preset, and no GPI here
        solver_shootout.main([*argv, "--preset", "tiny", "--name", "other"])
    assert excinfo.value.code == 2
    assert "--preset 'tiny': no controller of this study knows it" in capsys.readouterr().err


BENCHMARKS = ("bench_qp", "bench_nlp", "bench_cvxpy", "bench_gpi")


@pytest.mark.parametrize("module", BENCHMARKS)
@pytest.mark.parametrize("fault", ["missing", "bad-key"])
def test_a_benchmark_given_a_bad_scenario_says_so_in_one_line(
    module: str, fault: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import importlib

    main = importlib.import_module(f"studies.{module}").main
    path = tmp_path / f"{fault}.toml"
    if fault == "bad-key":
        path.write_text('name = "loud"\nnoise_scale = "very"\n', encoding="utf-8")
    with pytest.raises(SystemExit) as excinfo:
        main(["--scenario", str(path)])
    assert excinfo.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and str(path) in lines[0], lines
    if fault == "bad-key":
        assert "noise_scale" in lines[0]


def test_bench_gpi_refuses_an_aperiodic_reference_in_one_line(
    capsys: pytest.CaptureFixture[str],
) -> None:
    from studies import bench_gpi

    with pytest.raises(SystemExit) as excinfo:
        bench_gpi.main(["--presets", "tiny", "--scenario", "ref-zigzag-open"])
    assert excinfo.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "GPI needs a periodic reference" in lines[0], lines


def test_bench_qp_runs_on_the_scenario_it_is_given(capsys: pytest.CaptureFixture[str]) -> None:
    from studies import bench_qp

    if "rti-osqp" not in controllers.available(include_benchmark=True):
        pytest.skip("rti-osqp is not installed here")
    assert bench_qp.main(["rti-osqp", "--no-baseline", "--scenario", "obstacles-none"]) == 0
    out = capsys.readouterr().out
    assert "scenario obstacles-none:" in out
    assert "the targets below are set on the course problem" in out
    assert "target rti-osqp:" in out  # the pinned target lines still come out


def test_bench_qp_also_runs_another_preset_in_the_same_run(
    capsys: pytest.CaptureFixture[str],
) -> None:
    from studies import bench_qp

    if "rti-osqp" not in controllers.available(include_benchmark=True):
        pytest.skip("rti-osqp is not installed here")
    argv = ["rti-osqp", "--no-baseline", "--scenario", "obstacles-none"]
    assert bench_qp.main([*argv, "--also-preset", "tuned-sigma"]) == 0
    out = capsys.readouterr().out
    assert "rti-osqp preset=tuned-sigma" in out
    with pytest.raises(SystemExit):
        bench_qp.main([*argv, "--also-preset", "nosuch"])
