"""sqp-hpipm: full SQP on HPIPM (the hpipm backend in SQP mode): the row, its
converged solution equal to tight SQP on Clarabel and OSQP from fixed states, the warm
start changing the iterations and not the solution, and the robust-mode retry of a QP
that stalls at HPIPM's iteration cap (a stall of its own: a clear status, never a NaN)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

casadi = pytest.importorskip("casadi")
if not casadi.has_conic("hpipm"):
    pytest.skip("this CasADi has no hpipm conic plugin", allow_module_level=True)

import mpc_zoo.controllers as controllers  # noqa: E402
from mpc_zoo.controllers.base import Status  # noqa: E402
from mpc_zoo.controllers.qp.backends.hpipm import RETRY_MODE, HPIPMBackend  # noqa: E402
from mpc_zoo.controllers.qp.structure import QPData, QPResult  # noqa: E402
from mpc_zoo.controllers.sqp import SQPController  # noqa: E402
from mpc_zoo.model import FloatArray, Problem  # noqa: E402
from mpc_zoo.simulate import simulate  # noqa: E402

NAME = "sqp-hpipm"
# Fixed states of the course (step, state), as tests/test_hpipm.py has them.
STATES = {
    "course-start": (0, (1.5, 0.0, math.pi / 2.0)),
    "free-space": (70, (-0.537, 1.15, 7.587)),
    "beside-obstacle-b": (11, (1.0, 1.38, 0.1)),
    "near-obstacle-a": (58, (-1.412, -1.93, 6.185)),
    "inside-margin-of-obstacle-a": (60, (-1.45, -1.85, -1.7)),
}
TIGHT: dict[str, float | int] = {"qp_tol": 1e-9, "tol": 1e-9, "max_sqp_iter": 100}
"""Full SQP run to convergence on every backend: 1e-9 is as tight as HPIPM's residuals go
here (at 1e-10 it stops at its iteration cap)."""
STALL = (0, 44)
"""(seed, step) of the course's first warm-started SQP QP that HPIPM's "speed" mode does
not solve within its iteration cap (seed 0's closed loop, default settings)."""


@pytest.fixture(scope="module")
def problem() -> Problem:
    return Problem()


@pytest.fixture(scope="module")
def tight(problem: Problem) -> dict[str, SQPController]:
    return {
        backend: SQPController(problem, mode="sqp", backend=backend, **TIGHT)  # type: ignore[arg-type]
        for backend in ("hpipm", "clarabel", "osqp")
    }


def test_the_registered_row(problem: Problem) -> None:
    assert NAME in controllers.registered(include_benchmark=True)
    assert NAME in controllers.registered(include_benchmark=False)  # a catalog row
    ctrl = controllers.make(NAME, problem=problem)
    assert isinstance(ctrl, SQPController)
    assert ctrl.options.mode == "sqp" and ctrl.options.backend == "hpipm"
    assert ctrl.qp_tol == HPIPMBackend.default_tol["sqp"]
    assert ctrl.setup.compiled_fill is True
    assert isinstance(ctrl._backend, HPIPMBackend) and ctrl._backend.retry_solver is not None


@pytest.mark.parametrize("case", list(STATES))
def test_the_converged_step_is_tight_sqp_on_clarabel_and_osqp(
    tight: dict[str, SQPController], case: str
) -> None:
    t, x = STATES[case]
    results = {}
    for backend, ctrl in tight.items():
        ctrl.reset()
        results[backend] = ctrl.step(t, np.array(x))
        assert results[backend].status == Status.OK, results[backend].solver_status
    got, clarabel, osqp = results["hpipm"], results["clarabel"], results["osqp"]
    assert got.solver_status.endswith("sqp: converged"), got.solver_status
    # measured: controls within 3.5e-6 of Clarabel's, merits equal to 2e-9 (relative)
    np.testing.assert_allclose(got.plan_controls, clarabel.plan_controls, atol=2e-5)
    assert got.info["merit"] == pytest.approx(clarabel.info["merit"], rel=1e-8)
    # OSQP at 1e-9 is the least accurate of the three (3.4e-4 off Clarabel near obstacle a)
    np.testing.assert_allclose(got.plan_controls, osqp.plan_controls, atol=1e-3)
    assert got.info["merit"] == pytest.approx(osqp.info["merit"], rel=1e-6)


def test_the_warm_start_changes_the_iterations_not_the_solution(problem: Problem) -> None:
    steps = 30
    runs = {}
    for warm in (True, False):
        ctrl = SQPController(problem, mode="sqp", backend="hpipm", fill="numpy")
        ctrl._backend = HPIPMBackend(ctrl.structure, tol=ctrl.qp_tol, warm_start=warm)
        ctrl._backend.prepare(ctrl._qp.data())
        runs[warm] = simulate(ctrl, seed=1, n_steps=steps)
        assert all(r.status == Status.OK for r in runs[warm].results)
    np.testing.assert_allclose(runs[True].controls, runs[False].controls, atol=1e-5)
    iterations = {warm: sum(r.iterations for r in run.results) for warm, run in runs.items()}
    assert iterations[True] < iterations[False]


@pytest.fixture(scope="module")
def stalled_qp(problem: Problem) -> tuple[QPData, FloatArray]:
    """The stalling QP of :data:`STALL` and its warm start, recorded from the closed loop."""
    ctrl = SQPController(problem, mode="sqp", backend="hpipm", fill="numpy")
    backend = ctrl._backend
    solve = backend.solve
    recorded: list[tuple[QPData, FloatArray, QPResult]] = []

    def recording(data: QPData) -> QPResult:
        # the start the solve takes, in the QP's order: the warm start set, else the last
        # solution (held in the stage order)
        start = backend.warm_x
        warm = start.copy() if start is not None else backend.form.expand(backend._x0)
        copy = dataclasses.replace(
            data, **{f.name: getattr(data, f.name).copy() for f in dataclasses.fields(data)}
        )
        result = solve(data)
        if "retried" in result.status:
            recorded.append((copy, warm, result))
        return result

    backend.solve = recording  # type: ignore[method-assign]
    seed, step = STALL
    simulate(ctrl, seed=seed, n_steps=step + 1)
    assert recorded, "no QP of this closed loop stalled (HPIPM or the problem changed)"
    data, warm, result = recorded[0]
    assert result.ok and result.status == f"iteration limit, retried in {RETRY_MODE} mode: success"
    return data, warm


def test_a_stalled_qp_is_solved_by_the_retry(
    problem: Problem, stalled_qp: tuple[QPData, FloatArray], tight: dict[str, SQPController]
) -> None:
    data, warm = stalled_qp
    structure = tight["hpipm"].structure
    backend = HPIPMBackend(structure, tol=HPIPMBackend.default_tol["sqp"])
    backend.retry_solver = None  # the defect itself: "speed" from this start stalls
    backend.set_warm_start(warm)
    stalled = backend.solve(data)
    assert not stalled.ok and stalled.x is None and stalled.status == "iteration limit"
    retrying = HPIPMBackend(structure, tol=HPIPMBackend.default_tol["sqp"])
    retrying.set_warm_start(warm)
    solved = retrying.solve(data)
    assert solved.ok and solved.x is not None
    assert solved.iterations > retrying.max_iter  # the stalled solve's, then the retry's
    expected = tight["clarabel"]._backend.solve(data)
    assert expected.ok and expected.x is not None
    np.testing.assert_allclose(solved.x, expected.x, atol=1e-4)


def test_a_qp_the_retry_cannot_solve_is_a_clear_failure_without_nan(problem: Problem) -> None:
    """Two HPIPM iterations solve no QP of this problem in either mode: the first step has
    no plan to fall back on (failed, the safe control), the status names both tries."""
    ctrl = SQPController(problem, mode="sqp", backend="hpipm", qp_max_iter=2)
    result = ctrl.step(0, problem.x0_array)
    assert result.status == Status.FAILED
    assert np.all(np.isfinite(result.control))
    expected = f"hpipm: iteration limit, retried in {RETRY_MODE} mode: iteration limit"
    assert result.solver_status == f"{expected}; sqp: qp_failed"


def test_the_benchmark_prints_sqp_ratios_only_when_asked() -> None:
    import pandas as pd

    from studies import bench_hpipm as bench

    columns = {"step_median": [4.0, 8.0, 10.0], "step_p95": [10.0, 20.0, 20.0]}
    columns["step_max"] = [30.0, 30.0, 60.0]
    table = pd.DataFrame(columns, index=[NAME, *bench.SQP_BASELINES])
    lines = bench.sqp_ratio_lines(table)
    assert lines == [
        f"ratio {NAME} / same-run sqp-osqp: median 0.50, p95 0.50, max 1.00",
        f"ratio {NAME} / same-run sqp-clarabel: median 0.40, p95 0.50, max 0.50",
    ]
    assert bench.sqp_ratio_lines(table.drop(index=NAME)) == []
    assert bench.build_parser().parse_args(["--sqp"]).sqp
