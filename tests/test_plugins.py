"""Controllers of one's own on the command line: ``--plugin MODULE`` on every study, the
``mpc_zoo.controllers`` entry-point group, and an empty ``--controllers`` refused.

The study CLIs run as subprocesses with the plugin's folder on PYTHONPATH, as a user
runs them; the report's recorded command is then typed again and must give the same
tables."""

from __future__ import annotations

import os
import pickle
import re
import shlex
import subprocess
import sys
import textwrap
from collections.abc import Callable
from pathlib import Path

import pandas as pd
import pytest

import mpc_zoo.controllers as controllers
from studies import safety, solver_shootout, sweep, tracking
from studies.suite import cli as suite_cli

PLUGIN = "mymod"
PLUGIN_CONTROLLER = "my-pursuit"
PURSUIT_SOURCE = textwrap.dedent(
    '''
    """A user's pure-pursuit controller, registered when the module is imported."""

    import numpy as np

    import mpc_zoo.controllers as controllers
    from mpc_zoo.controllers.base import Controller, Status, StepResult
    from mpc_zoo.model import reference, wrap_angle


    class PurePursuit(Controller):
        """Heads for the reference ``lookahead`` steps ahead, speed proportional to the
        distance to it."""

        name = "my-pursuit"

        def __init__(self, problem=None, lookahead=2, gain=0.8):
            super().__init__(problem)
            self.lookahead = int(lookahead)
            self.gain = float(gain)

        def compute(self, t, x):
            target = reference(self.problem, t + self.lookahead)
            dx, dy = target[0] - x[0], target[1] - x[1]
            v = self.gain * float(np.hypot(dx, dy))
            omega = 2.0 * float(wrap_angle(np.arctan2(dy, dx) - x[2]))
            u = np.clip([v, omega], self.problem.u_lower, self.problem.u_upper)
            return StepResult(control=u, status=Status.OK, iterations=0)


    controllers.register(
        controllers.ControllerSpec(
            name="my-pursuit",
            factory="{module}:PurePursuit",
            description="pure pursuit (a user's plugin)",
            family="user",
        )
    )
    '''
)


def write_plugin(folder: Path, module: str = PLUGIN) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{module}.py"
    path.write_text(PURSUIT_SOURCE.replace("{module}", module), encoding="utf-8")
    return path


def env_with_path(*folders: Path) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(
        [*(str(f) for f in folders), *filter(None, [env.get("PYTHONPATH")])]
    )
    return env


def deterministic(table: pd.DataFrame) -> pd.DataFrame:
    """A table without its timing and memory columns (measured, never reproduced)."""
    measured = ("time", "breakdown", "memory")
    return table.drop(columns=[c for c in table.columns if any(m in c for m in measured)])


def recorded_command(report: Path) -> list[str]:
    match = re.search(r"^\| Command \| `(.+)` \|$", report.read_text(encoding="utf-8"), re.M)
    assert match, "the report records no command line"
    return shlex.split(match.group(1))


def test_a_plugin_controller_runs_from_the_command_line_and_its_report_reruns_it(
    tmp_path: Path,
) -> None:
    plugins, out, work = tmp_path / "plugins", tmp_path / "out", tmp_path / "work"
    write_plugin(plugins)
    work.mkdir()  # not the plugin's folder: only PYTHONPATH finds it
    env = env_with_path(plugins)
    argv = ["--plugin", PLUGIN, "--controllers", PLUGIN_CONTROLLER, "--seeds", "0"]
    argv += ["--steps", "20", "--out", str(out), "--jobs", "2"]  # a process pool's workers
    first = subprocess.run(
        [sys.executable, "-m", "studies.solver_shootout", *argv],
        cwd=work,
        env=env,
        capture_output=True,
        text=True,
        check=False,
        timeout=300,
    )
    assert first.returncode == 0, first.stderr
    study = out / "solver_shootout-course"
    runs = pd.read_csv(study / "runs.csv")
    assert list(runs["controller"]) == [PLUGIN_CONTROLLER]
    assert (runs["status"] == "ok").all(), runs["error"].tolist()
    report = study / "report.md"
    assert f"`{PLUGIN}`" in report.read_text(encoding="utf-8")  # the config names it
    tables = {
        "runs": runs,
        "summary": pd.read_csv(study / "summary.csv"),
        "steps": pd.read_parquet(study / "steps.parquet"),
    }

    command = recorded_command(report)
    assert command[:3] == ["python", "-m", "studies.solver_shootout"]
    assert command[3:] == argv
    again = subprocess.run(
        [sys.executable, *command[1:]],
        cwd=work,
        env=env,
        capture_output=True,
        text=True,
        check=False,
        timeout=300,
    )
    assert again.returncode == 0, again.stderr
    rerun = {
        "runs": pd.read_csv(study / "runs.csv"),
        "summary": pd.read_csv(study / "summary.csv"),
        "steps": pd.read_parquet(study / "steps.parquet"),
    }
    for name, table in tables.items():
        pd.testing.assert_frame_equal(deterministic(rerun[name]), deterministic(table), obj=name)


def _exit_2(
    main: Callable[[list[str]], int], argv: list[str], capsys: pytest.CaptureFixture[str]
) -> str:
    """The one line ``main`` prints on stderr when it refuses ``argv`` with exit 2."""
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1, error
    assert "Traceback" not in error
    return error


STUDIES: dict[str, tuple[Callable[[list[str]], int], list[str]]] = {
    "solver_shootout": (solver_shootout.main, ["--seeds", "0", "--steps", "5"]),
    "sweep": (sweep.main, ["--grid", "k_v=0.5", "--seeds", "0", "--steps", "5"]),
    "safety": (safety.main, ["--episodes", "1"]),
    "suite": (suite_cli.main, ["--seeds", "0", "--steps", "5"]),
}


@pytest.mark.parametrize("study", [*STUDIES, "tracking"])
def test_an_unknown_plugin_module_is_one_line_and_exit_2(
    study: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    if study == "tracking":
        main, argv = tracking.main, [PLUGIN_CONTROLLER, "--seeds", "0"]
    else:
        main, extra = STUDIES[study]
        argv = ["--controllers", PLUGIN_CONTROLLER, *extra, "--out", str(tmp_path)]
    error = _exit_2(main, [*argv, "--plugin", "no_such_plugin_module"], capsys)
    assert "--plugin no_such_plugin_module: no module named 'no_such_plugin_module'" in error
    assert not list(tmp_path.iterdir())  # nothing run, nothing written


def test_a_plugin_that_raises_on_import_is_one_line_naming_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "broken_plugin_mod.py").write_text(
        "import mpc_zoo\n\nraise RuntimeError('no licence for the solver')\n", encoding="utf-8"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    try:
        argv = ["--plugin", "broken_plugin_mod", "--controllers", "baseline-p"]
        error = _exit_2(solver_shootout.main, [*argv, "--out", str(tmp_path / "out")], capsys)
    finally:
        sys.modules.pop("broken_plugin_mod", None)
    assert "--plugin broken_plugin_mod: failed to import" in error
    assert "RuntimeError: no licence for the solver (at broken_plugin_mod.py:3)" in error
    assert not (tmp_path / "out").exists()


def test_load_plugin_registers_and_a_repeated_entry_is_harmless(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    module = "pursuit_plugin_in_process"
    write_plugin(tmp_path, module)
    monkeypatch.syspath_prepend(str(tmp_path))
    try:
        assert controllers.load_plugin(module) == [PLUGIN_CONTROLLER]
        assert controllers.load_plugin(module) == []  # imported already: nothing new
        entry = controllers.spec(PLUGIN_CONTROLLER)
        assert controllers.register(entry) is entry  # the same entry again: a no-op
        with pytest.raises(ValueError, match="already registered"):
            controllers.register(controllers.ControllerSpec(**{**vars(entry), "family": "x"}))
        controller = controllers.make(PLUGIN_CONTROLLER, lookahead=3)
        assert controller.registry_name == PLUGIN_CONTROLLER
    finally:
        controllers.unregister(PLUGIN_CONTROLLER, missing_ok=True)
        sys.modules.pop(module, None)
    with pytest.raises(controllers.PluginError, match="not a module name") as info:
        controllers.load_plugin("./mine.py")
    assert "give the module's name, 'mine'" in str(info.value)
    copy = pickle.loads(pickle.dumps(info.value))  # crosses to and from workers
    assert (copy.module, copy.reason) == (info.value.module, info.value.reason)


def test_entry_points_register_controllers_and_a_broken_one_is_one_warning_line(
    tmp_path: Path,
) -> None:
    """A package installed with entry points in the ``mpc_zoo.controllers`` group (here
    a distribution's metadata on PYTHONPATH, as pip leaves it in site-packages)."""
    write_plugin(tmp_path, "ep_pursuit_impl")
    (tmp_path / "ep_pursuit_impl.py").write_text(
        (tmp_path / "ep_pursuit_impl.py").read_text().replace('"my-pursuit"', '"ep-pursuit"')
    )
    (tmp_path / "ep_spec.py").write_text(
        "import mpc_zoo.controllers as c\n\n\ndef specs():\n"
        "    return [c.ControllerSpec(name='ep-returned', factory='ep_pursuit_impl:PurePursuit',"
        " description='returned by an entry point', family='user')]\n",
        encoding="utf-8",
    )
    (tmp_path / "ep_broken.py").write_text("import not_installed_anywhere\n", encoding="utf-8")
    info = tmp_path / "demo_controllers-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(
        "Metadata-Version: 2.1\nName: demo-controllers\nVersion: 0.1\n", encoding="utf-8"
    )
    (info / "entry_points.txt").write_text(
        f"[{controllers.ENTRY_POINT_GROUP}]\n"
        "pursuit = ep_pursuit_impl\nreturned = ep_spec:specs\nbroken = ep_broken\n",
        encoding="utf-8",
    )
    done = subprocess.run(
        [sys.executable, "-m", "studies.solver_shootout", "--list"],
        cwd=tmp_path,
        env=env_with_path(tmp_path),
        capture_output=True,
        text=True,
        check=False,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    listed = [line.split()[0] for line in done.stdout.splitlines()[1:] if line.startswith("   ")]
    assert {"ep-pursuit", "ep-returned"} <= set(listed)
    warning = done.stderr.strip().splitlines()
    assert len(warning) == 1, done.stderr
    assert warning[0].startswith("warning: controller plugin broken = ep_broken")
    assert "demo-controllers" in warning[0] and "not_installed_anywhere" in warning[0]


@pytest.mark.parametrize("study", [*STUDIES, "tracking"])
@pytest.mark.parametrize("selection", ["", ",", " , "])
def test_an_empty_controller_selection_is_refused(
    study: str, selection: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    if study == "tracking":
        error = _exit_2(tracking.main, [selection, "--seeds", "0"], capsys)
        assert "controllers: empty list" in error
        return
    main, extra = STUDIES[study]
    error = _exit_2(main, ["--controllers", selection, *extra, "--out", str(tmp_path)], capsys)
    assert "--controllers: empty list" in error
    assert not list(tmp_path.iterdir())
