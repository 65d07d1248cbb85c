"""``ltv-cvxpygen``: the cvxpy LTV problem generated to C by cvxpygen
(mpc_zoo.controllers.ltv.cvxpygen and .codegen): it solves the problem cvxpy solves, it is
built once per problem into the cache and loaded from there, it runs a closed loop through
the controller interface, and it says why where it cannot be built.

One problem (the course's) is generated and compiled, once, into a temporary cache
shared by the module's tests; skipped where cvxpygen or the toolchain is missing.
"""

from __future__ import annotations

import math
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

pytest.importorskip("cvxpygen", reason="cvxpygen is not installed (the codegen extra)")

import mpc_zoo.controllers as controllers
from mpc_zoo.controllers.base import Status
from mpc_zoo.controllers.ccompile import CompileError
from mpc_zoo.controllers.ltv import LTVController, codegen, generated
from mpc_zoo.controllers.ltv.cvxpygen import CvxpygenOptions, LTVCvxpygenController
from mpc_zoo.model import Problem
from mpc_zoo.simulate import simulate

if codegen.toolchain_problem() is not None:
    pytest.skip(f"cannot build here: {codegen.toolchain_problem()}", allow_module_level=True)

NAME = "ltv-cvxpygen"
GATE = "mpc_zoo.controllers.ltv.cvxpygen_gate"
# Fixed states of the course (step, state), as tests/test_hpipm.py has them.
STATES = {
    "course-start": (0, (1.5, 0.0, math.pi / 2.0)),
    "free-space": (70, (-0.537, 1.15, 7.587)),
    "beside-obstacle-b": (11, (1.0, 1.38, 0.1)),
    "near-obstacle-a": (58, (-1.412, -1.93, 6.185)),
}


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """A cache folder of the module's own, as ``$MPC_ZOO_CACHE``."""
    folder = tmp_path_factory.mktemp("cvxpygen_cache")
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("MPC_ZOO_CACHE", str(folder))
        yield folder


@pytest.fixture(scope="module")
def problem() -> Problem:
    return Problem()


@pytest.fixture(scope="module")
def built(cache: Path, problem: Problem) -> LTVCvxpygenController:
    """The one generated and compiled solver of this module (the course problem)."""
    return LTVCvxpygenController(problem)


def test_the_first_build_generates_into_the_cache(
    built: LTVCvxpygenController, cache: Path
) -> None:
    entry = built._generated.entry
    assert built.setup.generated is True
    assert entry.folder.parent == cache / codegen.CACHE_FOLDER
    assert entry.library.exists()
    assert built.setup.cold_compile_time > 0.0
    assert built.codegen.baked_settings() == {
        "max_iter": 10000,
        "eps_abs": 1e-4,
        "eps_rel": 1e-4,
        "polishing": False,
        "adaptive_rho_interval": 25,
        "warm_starting": True,
        "verbose": False,
    }


def test_a_second_build_loads_the_cached_solver(
    built: LTVCvxpygenController, problem: Problem
) -> None:
    folder = built._generated.entry.folder
    before = (folder.stat().st_mtime_ns, sorted(p.name for p in folder.iterdir()))
    builds = codegen.BUILDS_THIS_PROCESS[0]
    again = LTVCvxpygenController(problem)
    assert again.setup.generated is False
    assert again.setup.generate_time == again.setup.compile_time == 0.0
    assert again._generated.entry.folder == folder
    assert codegen.BUILDS_THIS_PROCESS[0] == builds
    assert (folder.stat().st_mtime_ns, sorted(p.name for p in folder.iterdir())) == before


@pytest.mark.parametrize("case", list(STATES))
def test_it_solves_the_problem_cvxpy_solves(built: LTVCvxpygenController, case: str) -> None:
    """The same linearised problem from a cold start: the generated OSQP gives what
    cvxpy's OSQP (``ltv-osqp``, the same settings) gives, and its first control is
    within OSQP's tolerance (eps 1e-4) of cvxpy's Clarabel (the later controls of a
    plan are less determined: up to 0.25 apart at that tolerance)."""
    t, x = STATES[case]
    problem = built.problem
    exact = LTVController(problem, solver="CLARABEL")
    nominal = exact.cec.feasible_guess(t, np.array(x))
    results = {
        name: ctrl.solve_linearised(t, x, nominal.states, nominal.controls)
        for name, ctrl in (
            ("exact", exact),
            ("osqp", LTVController(problem)),
            ("generated", LTVCvxpygenController(problem)),
        )
    }
    got, osqp = results["generated"], results["osqp"]
    assert {r.status for r in results.values()} == {Status.OK}, got.solver_status
    assert got.solver_status == "optimal"
    # measured: the same iterations, the plans at most 3e-11 apart
    assert got.iterations == osqp.iterations
    np.testing.assert_allclose(got.plan_controls, osqp.plan_controls, atol=1e-6)
    np.testing.assert_allclose(got.plan_states, osqp.plan_states, atol=1e-6)
    # measured: at most 6.4e-4 from Clarabel's (free space)
    np.testing.assert_allclose(got.control, results["exact"].control, atol=1e-2)


def test_a_closed_loop_through_the_registry(cache: Path, problem: Problem) -> None:
    steps = 12
    ctrl = controllers.make(NAME, problem=problem)
    rollout = simulate(ctrl, seed=0, n_steps=steps)
    assert [r.status for r in rollout.results] == [Status.OK] * steps
    for result in rollout.results:
        assert np.all(np.isfinite(result.control))
        assert np.all(result.control >= problem.u_lower)
        assert np.all(result.control <= problem.u_upper)
        assert result.build_time + result.solve_time <= result.step_time
        assert math.isfinite(result.solver_reported_time)
        assert result.iterations > 0
    # A second episode starts the solver cold again: the same loop, to rounding.
    again = simulate(ctrl, seed=0, n_steps=steps)
    np.testing.assert_allclose(again.controls, rollout.controls, atol=1e-6)


def test_a_status_other_than_solved_falls_back(
    built: LTVCvxpygenController, monkeypatch: pytest.MonkeyPatch
) -> None:
    built.reset(seed=0)
    t, x = STATES["course-start"]
    first = built.step(t, np.array(x))
    assert first.status == Status.OK
    solve = built._generated.solve

    def unsolved(data: np.ndarray) -> generated.Solution:
        solution = solve(data)
        solution.solved, solution.status = False, "maximum iterations reached"
        return solution

    monkeypatch.setattr(built._generated, "solve", unsolved)
    second = built.step(t + 1, first.plan_states[1])
    assert second.status == Status.FALLBACK
    assert second.solver_status == "maximum iterations reached"
    np.testing.assert_allclose(second.control, first.plan_controls[1])

    def nan_solution(data: np.ndarray) -> generated.Solution:
        solution = solve(data)
        solution.states = np.full_like(solution.states, np.nan)
        return solution

    monkeypatch.setattr(built._generated, "solve", nan_solution)
    built.reset(seed=0)
    failed = built.step(t, np.array(x))  # no plan to fall back on yet
    assert failed.status == Status.FAILED
    assert np.all(np.isfinite(failed.control))


def test_without_cmake_it_is_unavailable_with_the_reason(
    monkeypatch: pytest.MonkeyPatch, problem: Problem
) -> None:
    monkeypatch.setattr(codegen, "find_cmake", lambda: None)
    monkeypatch.delitem(sys.modules, GATE, raising=False)
    controllers.register(controllers.spec(NAME), overwrite=True)  # forgets what was available
    try:
        assert NAME not in controllers.available(include_benchmark=True)
        with pytest.raises(controllers.ControllerNotAvailable, match="no cmake"):
            controllers.make(NAME, problem=problem)
        with pytest.raises(codegen.CodegenError, match="cannot build its solver here: no cmake"):
            LTVCvxpygenController(problem)
    finally:
        monkeypatch.undo()
        controllers.register(controllers.spec(NAME), overwrite=True)
    assert NAME in controllers.available(include_benchmark=True)


def test_without_a_compiler_the_reason_says_so(monkeypatch: pytest.MonkeyPatch) -> None:
    def no_compiler() -> str:
        raise CompileError("no C compiler: $CC is not set and none of gcc is on the PATH")

    monkeypatch.setattr(codegen, "require_compiler", no_compiler)
    assert "no C compiler" in str(codegen.toolchain_problem())
    monkeypatch.undo()
    monkeypatch.setattr(codegen, "find_cxx_compiler", lambda: None)
    assert "no C++ compiler" in str(codegen.toolchain_problem())


def test_a_failed_build_is_one_clear_error_and_leaves_no_entry(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.setenv("MPC_ZOO_CACHE", str(tmp_path))

    def failing(command: list[str], **kwargs: object) -> subprocess.CompletedProcess[str]:
        if "pip" not in command:  # the compilers' --version
            return subprocess.CompletedProcess(command, 0, "version 1\n", "")
        return subprocess.CompletedProcess(command, 1, "", "error: workspace.c: no space\n")

    monkeypatch.setattr(codegen.subprocess, "run", failing)
    problem = Problem()
    with pytest.raises(codegen.CodegenError, match=r"failed \(exit 1\).*no space"):
        LTVCvxpygenController(problem, solver_options={"max_iter": 4000})
    assert not any(p.is_dir() for p in (tmp_path / codegen.CACHE_FOLDER).iterdir())


def test_the_fingerprint_follows_the_problem_not_the_build() -> None:
    first = codegen.problem_fingerprint(LTVController(Problem()).cvx_problem)
    again = codegen.problem_fingerprint(LTVController(Problem()).cvx_problem)
    shorter = codegen.problem_fingerprint(LTVController(Problem(), horizon=10).cvx_problem)
    assert first == again
    assert shorter != first


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"solver": "SCS"}, "solver"),
        ({"solver_options": {"polishing": True}}, "polishing"),
        ({"solver_options": {"warm_starting": False}}, "warm_starting"),
        ({"solver_options": {"not_a_setting": 1}}, "not_a_setting"),
        ({"solver_options": {"eps_abs": math.nan}}, "eps_abs"),
        ({"solver_options": {"eps_abs": "small"}}, "eps_abs"),
        ({"solver_options": {"max_iter": 0}}, "max_iter"),
    ],
)
def test_bad_options_name_the_field(kwargs: dict[str, object], field: str) -> None:
    with pytest.raises(ValueError, match=field):
        CvxpygenOptions(**kwargs)  # type: ignore[arg-type]


def test_the_benchmark_judges_its_target_from_its_own_table() -> None:
    from studies import bench_cvxpygen as bench

    table = pd.DataFrame(
        {"step_median": [0.9, 3.0], "step_p95": [2.0, 5.0], "solver_own_median": [0.5, 2.4]},
        index=pd.Index([NAME, bench.OSQP], name="controller"),
    )
    assert "is 0.80 of its median step" in bench.floor_line(table)
    assert bench.ratio_line(table).endswith("0.300 <= 0.3: met")
    table.loc[NAME, "step_median"] = 2.7
    assert bench.ratio_line(table).endswith("0.900 > 0.3: MISSED")
    same = np.array([20.0, 21.0, 22.0])
    assert bench.accuracy_lines(same, same, range(3))[1].endswith("agree (|mean| <= 2 SE)")
    lines = bench.accuracy_lines(same + np.array([1.0, 1.1, 0.9]), same, range(3))
    assert "mean +1.0000" in lines[1]
    assert lines[1].endswith("differ (|mean| > 2 SE)")


@pytest.mark.parametrize("argv", [["--repeats", "0"], ["--seed", "-1"], ["--accuracy-seeds", "-2"]])
def test_the_benchmark_refuses_bad_arguments(argv: list[str]) -> None:
    from studies import bench_cvxpygen as bench

    with pytest.raises(SystemExit) as exit_info:
        bench.main(argv)
    assert exit_info.value.code == 2
