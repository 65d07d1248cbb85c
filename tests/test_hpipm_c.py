"""The real-time iteration on HPIPM's C API in one compiled call (``rti-hpipm-c``,
mpc_zoo.controllers.qp.hpipm_step): it solves the plugin row's QPs, its closed loop
follows ``rti-hpipm``'s, a failed solve falls back without NaN, the agreement check
refuses a step that differs, and without the toolchain the row is listed unavailable
with the reason."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import mpc_zoo.controllers as controllers
from mpc_zoo.controllers import ccompile
from mpc_zoo.controllers.base import ControllerError, Status
from mpc_zoo.controllers.qp import hpipm_layout, hpipm_step
from mpc_zoo.model import Problem
from mpc_zoo.simulate import simulate

pytest.importorskip("casadi")
_MISSING = hpipm_step.toolchain_problem()
pytestmark = pytest.mark.skipif(_MISSING is not None, reason=f"compiled step: {_MISSING}")

NAME = "rti-hpipm-c"
STATES = {
    "course-start": (0, (1.5, 0.0, math.pi / 2.0)),
    "free-space": (70, (-0.537, 1.15, 7.587)),
    "beside-obstacle-b": (11, (1.0, 1.38, 0.1)),
    "near-obstacle-a": (58, (-1.412, -1.93, 6.185)),
    "inside-margin-of-obstacle-a": (60, (-1.45, -1.85, -1.7)),
}


@pytest.fixture(scope="module")
def problem() -> Problem:
    return Problem()


@pytest.fixture(scope="module")
def compiled(problem: Problem) -> Any:
    from mpc_zoo.controllers.hpipm_rti import HPIPMRTIController

    return HPIPMRTIController(problem)


def test_the_registered_row_builds_the_compiled_step(compiled: Any) -> None:
    assert NAME in controllers.available(include_benchmark=True)
    ctrl: Any = controllers.make(NAME)
    assert type(ctrl).__name__ == "HPIPMRTIController"
    assert ctrl._step is not None and ctrl.setup.compiled_fill
    assert compiled._step is not None


@pytest.mark.parametrize("case", sorted(STATES))
def test_it_solves_the_qp_the_plugin_solves(compiled: Any, case: str) -> None:
    t, state = STATES[case]
    x = np.asarray(state)
    step, backend, fill = compiled._step, compiled._backend, compiled._compiled
    controls = compiled.cec.feasible_guess(t, x).controls
    step.reset()
    backend.reset()
    status = step.step(t, x, -1, controls)
    fill.fill(t, x, None, controls)
    expected = backend.solve_bound(np.empty(0))
    assert status == 0 and expected.ok, expected.status
    # the plugin's data to the last bit, solved by the same library
    np.testing.assert_allclose(step.w, expected.x[backend.form.order], rtol=0, atol=1e-12)
    assert step.iterations == expected.iterations
    # the plan: the controls clipped into the box, rolled out from the state
    layout = compiled._layout
    plan = np.clip(expected.x[layout.U], compiled.problem.u_lower, compiled.problem.u_upper)
    np.testing.assert_allclose(step.plan_controls, plan, rtol=0, atol=1e-12)
    np.testing.assert_allclose(step.plan_states, compiled.cec.rollout(x, plan), rtol=0, atol=1e-12)
    slacks = expected.x[layout.S]
    assert step.max_slack == pytest.approx(max(float(slacks.max()), 0.0), abs=1e-12)
    assert step.first_stage_slack == pytest.approx(max(float(slacks[0].max()), 0.0), abs=1e-12)
    compiled.reset()


@pytest.mark.parametrize("seed", [0, 10])
def test_a_closed_loop_follows_rti_hpipm(problem: Problem, seed: int) -> None:
    steps = 40
    plugin = controllers.make("rti-hpipm", problem=problem)
    expected = simulate(plugin, seed=seed, n_steps=steps)
    got = simulate(controllers.make(NAME, problem=problem), seed=seed, n_steps=steps)
    assert all(r.status == Status.OK for r in got.results)
    # the same QPs from the same starts: the same controls to rounding
    np.testing.assert_allclose(got.controls, expected.controls, rtol=0, atol=1e-9)
    assert [r.iterations for r in got.results] == [r.iterations for r in expected.results]
    assert [r.solver_status for r in got.results] == [r.solver_status for r in expected.results]
    for result in got.results:
        assert result.build_time + result.solve_time <= result.step_time
        assert result.info["accepted_steps"] == 1.0
        assert result.info["max_slack"] >= result.info["first_stage_slack"] >= 0.0


def test_the_warm_start_is_the_last_solution_shifted(problem: Problem) -> None:
    ctrl: Any = controllers.make(NAME, problem=problem)
    x0 = problem.x0_array
    assert ctrl.step(0, x0).status == Status.OK
    step = ctrl._step
    last = step.w.copy()
    shift = hpipm_layout.stage_maps(ctrl._backend.form, ctrl._layout, step.stages)["shift_src"]
    assert ctrl.step(1, ctrl._plan.states[1]).status == Status.OK
    np.testing.assert_array_equal(step._guess, last[shift])
    ctrl.reset()
    assert step._struct.have_last == 0


@pytest.mark.parametrize(("status", "text"), [(1, "iteration limit"), (3, "NaN")])
def test_a_failed_solve_falls_back_without_nan(
    problem: Problem, monkeypatch: pytest.MonkeyPatch, status: int, text: str
) -> None:
    ctrl: Any = controllers.make(NAME, problem=problem)
    x0 = problem.x0_array
    assert ctrl.step(0, x0).status == Status.OK
    lib = ctrl._step._lib
    solved = lib.mpc_zoo_hpipm_step
    monkeypatch.setattr(lib, "mpc_zoo_hpipm_step", lambda ref, shift: status)
    result = ctrl.step(1, x0)
    assert result.status == Status.FALLBACK
    assert text in result.solver_status
    assert result.plan_controls is not None
    assert np.all(np.isfinite(result.control)) and np.all(np.isfinite(result.plan_controls))
    # the next step starts from the plan the fallback kept (given, not shifted in C)
    monkeypatch.setattr(lib, "mpc_zoo_hpipm_step", solved)
    assert ctrl._stepped is None
    assert ctrl.step(2, x0).status == Status.OK
    assert ctrl._stepped == 2
    # without a kept plan: the safe control
    ctrl.reset()
    monkeypatch.setattr(lib, "mpc_zoo_hpipm_step", lambda ref, shift: status)
    failed = ctrl.step(0, x0)
    assert failed.status == Status.FAILED
    assert np.all(np.isfinite(failed.control))


def test_a_stalled_solve_is_retried_then_falls_back(problem: Problem) -> None:
    """One iteration is too few for any QP: the speed-mode solve stops at the cap, the
    robust retry too, and the step falls back (the plugin row says the same)."""
    from mpc_zoo.controllers.hpipm_rti import HPIPMRTIController

    ctrl = HPIPMRTIController(problem, qp_max_iter=1)
    plugin = controllers.make("rti-hpipm", problem=problem, qp_max_iter=1)
    x0 = problem.x0_array
    got, expected = ctrl.step(0, x0), plugin.step(0, x0)
    assert got.status == expected.status == Status.FAILED
    assert got.solver_status == expected.solver_status
    assert "retried in robust mode" in got.solver_status
    assert got.iterations == expected.iterations == 2
    assert np.all(np.isfinite(got.control))


def test_without_a_toolchain_the_row_is_unavailable_with_the_reason(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(ccompile, "find_compiler", lambda: None)
    assert hpipm_step.toolchain_problem() == "no C compiler (set $CC, or install gcc or clang)"
    code = (
        "import mpc_zoo.controllers as c\n"
        f"print('{NAME}' in c.available(include_benchmark=True))\n"
        "try:\n"
        f"    c.make('{NAME}')\n"
        "except c.ControllerNotAvailable as exc:\n"
        "    print(exc)\n"
    )
    env = {**os.environ, "PATH": str(Path(sys.executable).parent), "CC": ""}
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300
    )
    assert done.returncode == 0, done.stderr[-2000:]
    lines = done.stdout.strip().splitlines()
    assert lines[0] == "False"
    assert "unavailable: no C compiler" in lines[1]


def test_the_agreement_check_refuses_a_tolerance_nothing_meets(
    problem: Problem, monkeypatch: pytest.MonkeyPatch
) -> None:
    from mpc_zoo.controllers.hpipm_rti import HPIPMRTIController

    monkeypatch.setattr(hpipm_step, "SOLUTION_RTOL", -1.0)
    with pytest.raises(ControllerError, match=r"differ from the hpipm plugin's.*sample 0, cold"):
        HPIPMRTIController(problem)


@pytest.mark.parametrize("corrupt", ["g_dst", "shift_src"])
def test_the_agreement_check_refuses_a_corrupted_step(
    problem: Problem, monkeypatch: pytest.MonkeyPatch, corrupt: str
) -> None:
    """A wrong gather (two of the linear term's entries swapped) changes the QPs; a wrong
    warm start (the last solution unshifted) changes the warm-started solves' ends only."""
    from mpc_zoo.controllers.hpipm_rti import HPIPMRTIController

    original = hpipm_step.stage_maps

    def corrupted(*args: Any) -> dict[str, np.ndarray]:
        maps = original(*args)
        if corrupt == "g_dst":
            maps["g_dst"][[2, 3]] = maps["g_dst"][[3, 2]]
        else:
            maps["shift_src"] = np.arange(maps["shift_src"].size, dtype=np.int32)
        return maps

    monkeypatch.setattr(hpipm_step, "stage_maps", corrupted)
    label = "sample" if corrupt == "g_dst" else "warm-started"
    with pytest.raises(ControllerError, match=rf"differ from the hpipm plugin's.*{label}"):
        HPIPMRTIController(problem)


def test_the_step_starts_from_the_backends_mu0(compiled: Any) -> None:
    """The C step sets HPIPM's mu0 from the backend (as the plugin does): given another,
    its cold solves leave the plugin's."""
    step, backend = compiled._step, compiled._backend
    assert step._struct.mu0 == backend.mu0
    assert hpipm_step.disagreement(step, backend, compiled.cec, compiled._layout) is None
    step._struct.mu0 = backend.mu0 / 3.0
    try:
        setup = step._lib.mpc_zoo_hpipm_setup(step._ref)
        assert setup == 0
        found = hpipm_step.disagreement(step, backend, compiled.cec, compiled._layout)
    finally:
        step._struct.mu0 = backend.mu0
        step._lib.mpc_zoo_hpipm_setup(step._ref)
    assert found is not None and ", cold: the solutions differ" in found


def test_a_stage_form_that_does_not_fit_is_refused(compiled: Any) -> None:
    from dataclasses import replace

    form = compiled._backend.form
    cols = form.H_cols.copy()
    cols[0] = form.n - 1  # an entry coupling the first stage with the last one
    with pytest.raises(ValueError, match="couples two stages"):
        hpipm_layout.stage_maps(replace(form, H_cols=cols), compiled._layout, compiled._step.stages)
