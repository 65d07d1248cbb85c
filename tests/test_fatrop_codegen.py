"""nlp-fatrop-c: FATROP's nlpsol generated to C by CasADi, compiled into the cache and
called through ctypes (mpc_zoo.controllers.nlp.fatrop_codegen, fatrop_generated): the
same solve as the plugin's from fixed states, the same closed loop as nlp-fatrop, one
library per problem, a memory per controller, and each failure path clear (no toolchain:
unavailable with the reason; a failed build: CompileError, nothing cached; a failed
solve: a fallback without NaN)."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from mpc_zoo.controllers.nlp import fatrop_codegen

_MISSING = fatrop_codegen.toolchain_problem()
if _MISSING is not None:
    pytest.skip(f"nlp-fatrop-c cannot be built here: {_MISSING}", allow_module_level=True)

import mpc_zoo.controllers as controllers  # noqa: E402
from mpc_zoo.controllers.base import ControllerError, Status  # noqa: E402
from mpc_zoo.controllers.ccompile import CompileError, library_path  # noqa: E402
from mpc_zoo.controllers.nlp.controller import NLPController  # noqa: E402
from mpc_zoo.controllers.nlp.fatrop_generated import GeneratedFatropController  # noqa: E402
from mpc_zoo.controllers.nlp.options import NLPOptions  # noqa: E402
from mpc_zoo.model import Problem  # noqa: E402
from mpc_zoo.simulate import simulate  # noqa: E402

NAME = "nlp-fatrop-c"
# Fixed states of the course (step, state), as tests/test_hpipm.py has them.
STATES = {
    "course-start": (0, (1.5, 0.0, math.pi / 2.0)),
    "free-space": (70, (-0.537, 1.15, 7.587)),
    "beside-obstacle-b": (11, (1.0, 1.38, 0.1)),
    "near-obstacle-a": (58, (-1.412, -1.93, 6.185)),
    "inside-margin-of-obstacle-a": (60, (-1.45, -1.85, -1.7)),
}


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """A cache folder of the module's own, as ``$MPC_ZOO_CACHE``."""
    folder = tmp_path_factory.mktemp("fatrop_codegen_cache")
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("MPC_ZOO_CACHE", str(folder))
        yield folder


@pytest.fixture(scope="module")
def problem() -> Problem:
    return Problem()


@pytest.fixture(scope="module")
def generated(cache: Path, problem: Problem) -> GeneratedFatropController:
    """The controller, its solver generated and compiled into the module's cache (once)."""
    ctrl = controllers.make(NAME, problem=problem)
    assert isinstance(ctrl, GeneratedFatropController)
    return ctrl


def test_the_registered_row_and_its_build(
    generated: GeneratedFatropController, cache: Path
) -> None:
    assert NAME in controllers.registered(include_benchmark=True)
    assert NAME in controllers.registered(include_benchmark=False)  # a catalog row
    assert generated.name == generated.registry_name == NAME
    assert generated.options == NLPOptions(solver="fatrop", jit=True)
    assert generated.setup.compiled and generated.setup.compile_time > 0
    library = generated.generated.library_path
    assert library.parent == cache / "casadi" and library.name.startswith("mpc_zoo_fatrop-")
    # the same problem again: the cached library, nothing compiled
    again = GeneratedFatropController(generated.problem)
    assert again.generated.library_path == library and again.setup.compile_time == 0.0


@pytest.mark.parametrize("case", list(STATES))
def test_it_solves_as_the_plugin_does(generated: GeneratedFatropController, case: str) -> None:
    """The generated solver and the plugin it came from, on the same inputs: the same
    iterations and solution (measured: bit for bit)."""
    t, x = STATES[case]
    generated.reset()
    state = np.array(x)
    generated._fill_inputs(t, state, generated._initial_guess(t, state))
    call = generated.generated
    ours = call.solve()
    solution, cost = call.x.copy(), float(call.f[0])
    plugin = call.solve_with_plugin()
    assert ours["success"] and plugin["success"]
    for key in ("return_status", "unified_return_status", "iter_count"):
        assert ours[key] == plugin[key], key
    np.testing.assert_allclose(solution, call.x, rtol=0, atol=1e-12)
    assert cost == pytest.approx(float(call.f[0]), rel=1e-12)


def test_a_closed_loop_follows_nlp_fatrop(
    generated: GeneratedFatropController, problem: Problem
) -> None:
    steps = 40
    expected = simulate(NLPController(problem, solver="fatrop", jit=False), seed=0, n_steps=steps)
    got = simulate(generated, seed=0, n_steps=steps)
    assert all(r.status == Status.OK for r in got.results)
    assert [r.iterations for r in got.results] == [r.iterations for r in expected.results]
    # the SX virtual machine and compiled C round differently; measured 0 (bit for bit)
    np.testing.assert_allclose(got.controls, expected.controls, atol=1e-9)
    assert got.results[0].solver_status == "fatrop flag 0 (SOLVER_RET_SUCCESS)"


def test_two_controllers_of_one_library_keep_their_own_memories(
    generated: GeneratedFatropController, problem: Problem
) -> None:
    """One loaded library, a solver memory per controller (the generated code holds one
    only unless told otherwise), each solving its own steps."""
    other = GeneratedFatropController(problem)
    assert other.generated.library_path == generated.generated.library_path
    assert other.generated._memory != generated.generated._memory
    t, x = STATES["near-obstacle-a"]
    generated.reset()
    alone = generated.step(t, np.array(x))
    other.reset()
    t_other, x_other = STATES["free-space"]
    assert other.step(t_other, np.array(x_other)).status == Status.OK
    generated.reset()
    again = generated.step(t, np.array(x))
    assert alone.status == again.status == Status.OK
    np.testing.assert_array_equal(alone.plan_controls, again.plan_controls)


def test_another_problem_gets_a_library_of_its_own(
    generated: GeneratedFatropController, problem: Problem
) -> None:
    """Every number of the NLP is a constant of the generated code: another horizon is
    another source, so another cache entry (checked without compiling it)."""
    compiler = generated._compiler
    assert compiler is not None
    short = NLPController(problem, solver="fatrop", jit=False, horizon=10).solver_function
    paths = [
        library_path(
            fatrop_codegen.generated_source(function),
            fatrop_codegen.SOURCE_NAME,
            compiler,
            f"casadi {__import__('casadi').__version__}",
            fatrop_codegen.compile_args(),
        )
        for function in (generated.solver_function, short)
    ]
    assert paths[0] == generated.generated.library_path
    assert paths[1] != paths[0]


def test_a_failed_solve_falls_back_with_fatrops_status_never_nan(
    problem: Problem, monkeypatch: pytest.MonkeyPatch, generated: GeneratedFatropController
) -> None:
    """Crossed map bounds (which CasADi's plugin refuses before solving): the generated
    solver reports FATROP's failure, the step is the safe control, flagged."""
    ctrl = GeneratedFatropController(problem)

    def crossed(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        T = ctrl._built.layout.horizon if ctrl._built is not None else 0
        return np.full((T, 2), 5.0), np.full((T, 2), 4.0)

    monkeypatch.setattr(ctrl.cec, "map_bounds", crossed)
    result = ctrl.step(0, problem.x0_array)
    assert result.status == Status.FAILED
    assert np.all(np.isfinite(result.control))
    assert result.solver_status.startswith("fatrop flag ") and "SOLVER_RET_SUCCESS" not in (
        result.solver_status
    )


def test_a_failed_build_is_a_compile_error_and_caches_nothing(
    cache: Path, problem: Problem, monkeypatch: pytest.MonkeyPatch
) -> None:
    before = set(cache.rglob("*.so"))
    monkeypatch.setattr(fatrop_codegen, "generated_source", lambda solver: "not C at all;\n")
    with pytest.raises(CompileError, match=r"building nlp-fatrop-c's generated FATROP solver"):
        GeneratedFatropController(problem)
    assert set(cache.rglob("*.so")) == before


def test_bad_solver_options_are_refused_before_generating(
    problem: Problem, monkeypatch: pytest.MonkeyPatch
) -> None:
    def never(solver: object, compiler: str) -> None:
        raise AssertionError("generated despite a bad option")

    monkeypatch.setattr(fatrop_codegen, "compiled_library", never)
    with pytest.raises(ValueError, match="solver_options rejected by fatrop"):
        GeneratedFatropController(problem, solver_options={"no_such_option": 1})


def test_without_a_toolchain_the_row_is_unavailable_with_the_reason(
    monkeypatch: pytest.MonkeyPatch, problem: Problem
) -> None:
    monkeypatch.setattr(fatrop_codegen, "find_compiler", lambda: None)
    assert fatrop_codegen.toolchain_problem() == (
        "no C compiler ($CC, gcc, cc or clang on the PATH)"
    )
    with pytest.raises(ControllerError, match=r"nlp-fatrop-c cannot be built here: no C compiler"):
        GeneratedFatropController(problem)
    # in a fresh interpreter without a compiler on the PATH: listed, not available
    code = (
        "import mpc_zoo.controllers as c\n"
        "print('nlp-fatrop-c' in c.available(include_benchmark=True))\n"
        "try:\n"
        "    c.make('nlp-fatrop-c')\n"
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


def test_the_benchmark_says_met_or_missed_and_refuses_bad_arguments(
    capsys: pytest.CaptureFixture[str],
) -> None:
    import pandas as pd

    from studies import bench_fatrop_codegen as bench

    table = pd.DataFrame(
        {
            "step_median": [0.4, 0.5],
            "step_p95": [0.8, 1.0],
            "step_max": [2.0, 2.0],
            "solve_median": [0.3, 0.4],
        },
        index=[bench.GENERATED, bench.BASELINE],
    )
    lines = bench.target_lines(table, 0.0)
    assert lines[0].startswith(f"ratio {bench.GENERATED} / same-run {bench.BASELINE}: median 0.800")
    assert lines[1].endswith("0.800: met")
    table.loc[bench.GENERATED, "step_median"] = 0.5
    assert bench.target_lines(table, 0.0)[1].endswith("1.000: MISSED")
    with pytest.raises(SystemExit) as excinfo:
        bench.main(["--repeats", "0"])
    assert excinfo.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--repeats must be >= 1" in err[-1]
