"""The condensed real-time iteration in one compiled call (``rti-condensed-daqp-c``,
mpc_zoo.controllers.qp.condensed_step): it solves the QP the numpy path solves, its
closed loop follows ``rti-condensed-daqp``'s, its warm start changes the iterations
only, a failed solve falls back without NaN, and without the toolchain the row is
listed unavailable with the reason."""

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
from mpc_zoo.controllers.base import Status
from mpc_zoo.controllers.qp import condensed_step
from mpc_zoo.model import Problem
from mpc_zoo.simulate import simulate

pytest.importorskip("daqp")
_MISSING = condensed_step.toolchain_problem()
pytestmark = pytest.mark.skipif(_MISSING is not None, reason=f"compiled step: {_MISSING}")

NAME = "rti-condensed-daqp-c"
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
    from mpc_zoo.controllers.condensed_rti import CondensedRTIController

    return CondensedRTIController(problem)


def test_the_registered_row_builds_the_compiled_step(compiled: Any) -> None:
    assert NAME in controllers.available(include_benchmark=True)
    ctrl: Any = controllers.make(NAME)
    assert type(ctrl).__name__ == "CondensedRTIController"
    assert ctrl._step is not None and ctrl.setup.compiled_fill
    assert compiled._step is not None


@pytest.mark.parametrize("case", sorted(STATES))
def test_it_solves_the_qp_the_numpy_path_solves(compiled: Any, case: str) -> None:
    t, state = STATES[case]
    x = np.asarray(state)
    step, backend, fill = compiled._step, compiled._backend, compiled._compiled
    controls = compiled.cec.feasible_guess(t, x).controls
    step.reset()
    flag = step.step(t, x, -1, controls)
    fill.fill(t, x, None, controls)
    backend.reset()
    expected = backend.solve_bound(np.empty(0))
    assert flag > 0 and expected.ok, expected.status
    # two exact active-set solutions, to DAQP's tolerance (1e-6 on the rows)
    np.testing.assert_allclose(step.u, expected.x[backend.condenser.u_index], atol=1e-5)
    np.testing.assert_allclose(step.s, expected.x[backend.condenser.s_index], atol=1e-5)
    # the plan: the controls clipped into the box, rolled out from the state
    plan = np.clip(step.u.reshape(-1, 2), compiled.problem.u_lower, compiled.problem.u_upper)
    np.testing.assert_array_equal(step.plan_controls, plan)
    # the C library's cos/sin against numpy's: the same to rounding, not to the last bit
    np.testing.assert_allclose(step.plan_states, compiled.cec.rollout(x, plan), rtol=0, atol=1e-12)
    compiled.reset()


@pytest.mark.parametrize("seed", [0, 10])
def test_a_closed_loop_follows_rti_condensed_daqp(problem: Problem, seed: int) -> None:
    steps = 40
    expected = simulate(
        controllers.make("rti-condensed-daqp", problem=problem), seed=seed, n_steps=steps
    )
    got = simulate(controllers.make(NAME, problem=problem), seed=seed, n_steps=steps)
    assert all(r.status == Status.OK for r in got.results)
    np.testing.assert_allclose(got.controls, expected.controls, atol=1e-4)
    for result in got.results:
        assert result.build_time + result.solve_time <= result.step_time
        assert result.info["accepted_steps"] == 1.0
        assert result.info["max_slack"] >= result.info["first_stage_slack"] >= 0.0


def test_the_warm_start_changes_the_iterations_not_the_solution(problem: Problem) -> None:
    steps = 60
    warm = controllers.make(NAME, problem=problem)
    cold: Any = controllers.make(NAME, problem=problem)
    cold_step = cold._step
    original = cold_step.step

    def always_cold(*args: Any, **kwargs: Any) -> int:
        cold_step.reset()
        return original(*args, **kwargs)

    cold_step.step = always_cold
    runs = {
        "warm": simulate(warm, seed=10, n_steps=steps),
        "cold": simulate(cold, seed=10, n_steps=steps),
    }
    # the same QPs to the tolerance (a 60-step loop carries a difference of the two
    # solutions at the tolerance along)
    np.testing.assert_allclose(runs["warm"].controls, runs["cold"].controls, atol=1e-4)
    iterations = {label: sum(r.iterations for r in run.results) for label, run in runs.items()}
    assert iterations["warm"] < 0.25 * iterations["cold"]


@pytest.mark.parametrize(("flag", "status"), [(-1, "infeasible"), (-105, "not positive definite")])
def test_a_failed_solve_falls_back_without_nan(
    problem: Problem, monkeypatch: pytest.MonkeyPatch, flag: int, status: str
) -> None:
    ctrl: Any = controllers.make(NAME, problem=problem)
    x0 = problem.x0_array
    assert ctrl.step(0, x0).status == Status.OK
    lib = ctrl._step._lib
    solved = lib.mpc_zoo_condensed_step
    monkeypatch.setattr(lib, "mpc_zoo_condensed_step", lambda ref, shift: flag)
    result = ctrl.step(1, x0)
    assert result.status == Status.FALLBACK
    assert status in result.solver_status
    assert result.plan_controls is not None
    assert np.all(np.isfinite(result.control)) and np.all(np.isfinite(result.plan_controls))
    # the next step starts from the plan the fallback kept (given, not shifted in C)
    monkeypatch.setattr(lib, "mpc_zoo_condensed_step", solved)
    assert ctrl._stepped is None
    assert ctrl.step(2, x0).status == Status.OK
    assert ctrl._stepped == 2
    # without a kept plan: the safe control
    ctrl.reset()
    monkeypatch.setattr(lib, "mpc_zoo_condensed_step", lambda ref, shift: flag)
    assert ctrl.step(0, x0).status == Status.FAILED


def test_without_a_toolchain_the_row_is_unavailable_with_the_reason(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(ccompile, "find_compiler", lambda: None)
    assert condensed_step.toolchain_problem() == "no C compiler (set $CC, or install gcc or clang)"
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


@pytest.mark.parametrize(
    "tolerance", ["DATA_RTOL", "OBJECTIVE_RTOL", "PRIMAL_TOL", "VIOLATION_TOL"]
)
def test_a_disagreeing_step_is_not_used(
    problem: Problem, monkeypatch: pytest.MonkeyPatch, tolerance: str
) -> None:
    from mpc_zoo.controllers.base import ControllerError
    from mpc_zoo.controllers.condensed_rti import CondensedRTIController

    monkeypatch.setattr(condensed_step, tolerance, -1.0)
    with pytest.raises(ControllerError, match="differ from the numpy path"):
        CondensedRTIController(problem)


def test_two_exact_solutions_of_a_near_linear_slack_qp_agree_to_daqps_tolerance() -> None:
    """On the big centre obstacle the slacks' weights sum to thousands and their quadratic
    weight is the regularisation: two exact solutions of one sample QP differ by 9e-4 in
    its objective, which DAQP's primal tolerance times those weights covers. The step is
    built there, and follows the numpy row's closed loop."""
    from mpc_zoo.controllers.condensed_rti import CondensedRTIController
    from mpc_zoo.scenarios import load_scenario

    scenario = load_scenario("obstacles-big-centre")
    compiled = CondensedRTIController(scenario.problem)
    numpy_row = controllers.make("rti-condensed-daqp", problem=scenario.problem)
    ours = scenario.episode(compiled, 0).metrics()
    theirs = scenario.episode(numpy_row, 0).metrics()
    assert ours["n_failed"] == ours["n_fallback"] == 0
    assert ours["aligned_error_trans"] == pytest.approx(theirs["aligned_error_trans"], rel=1e-6)
