"""The condensed QP on DAQP (mpc_zoo.controllers.qp.condense, the condensed-daqp backend):
the condensing is exact, it solves the QP rti-daqp solves, a closed loop follows
rti-daqp's, a failed solve falls back without NaN, and the warm start changes the
iterations only."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

import mpc_zoo.controllers as controllers
from mpc_zoo.controllers.base import Status
from mpc_zoo.controllers.qp.backends import installed_backends
from mpc_zoo.controllers.qp.backends.condensed_daqp import CondensedDAQPBackend
from mpc_zoo.controllers.qp.condense import Condenser, cec_layout
from mpc_zoo.controllers.qp.structure import QPData
from mpc_zoo.controllers.sqp import SQPController
from mpc_zoo.model import Problem
from mpc_zoo.simulate import simulate

pytest.importorskip("daqp")

NAME = "rti-condensed-daqp"
# Fixed states of the course (step, state): the start, free space, beside obstacle b,
# next to obstacle a inside its margin while the reference runs through it, and inside
# obstacle a's margin heading into it.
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
def sparse(problem: Problem) -> SQPController:
    return SQPController(problem, backend="daqp")


@pytest.fixture(scope="module")
def condensed(problem: Problem) -> SQPController:
    return SQPController(problem, backend="condensed-daqp")


def _data(ctrl: SQPController, t: int, x: np.ndarray) -> QPData:
    nominal = ctrl.cec.feasible_guess(t, x)
    data = ctrl._qp.fill(ctrl.cec.linearise(t, x, nominal))
    return dataclasses.replace(
        data, **{f.name: getattr(data, f.name).copy() for f in dataclasses.fields(data)}
    )


def _dense_P(ctrl: SQPController, data: QPData, floor: float) -> np.ndarray:
    s = ctrl.structure
    P = np.zeros((s.n, s.n))
    P[s.P_rows, s.P_cols] = data.P_vals
    P = P + np.triu(P, 1).T
    np.fill_diagonal(P, np.maximum(np.diag(P), floor))
    return P


def test_the_registered_row_and_the_condensed_size(condensed: SQPController) -> None:
    assert "condensed-daqp" in installed_backends()
    assert NAME in controllers.registered(include_benchmark=True)
    assert NAME in controllers.registered(include_benchmark=False)  # a catalog row
    assert not controllers.spec(NAME).benchmark_only
    backend = condensed._backend
    assert isinstance(backend, CondensedDAQPBackend)
    assert condensed.qp_tol == CondensedDAQPBackend.default_tol["rti"]
    c = backend.condenser
    # the course, horizon 15: 30 controls and 30 slacks; 90 rows beside their bounds
    # (obstacle, map and base-margin rows), the 45 states eliminated
    assert (c.n_u, c.n_s, c.n_x, c.n_g) == (30, 30, 45, 90)
    assert condensed.setup.compiled_fill is True


@pytest.mark.parametrize("case", ["free-space", "near-obstacle-a"])
def test_the_condensing_is_exact(sparse: SQPController, case: str) -> None:
    """Any (u, s) expanded meets the dynamics rows, keeps the objective up to a constant
    and maps every other row onto the dense QP's rows and bounds."""
    t, x = STATES[case]
    data = _data(sparse, t, np.array(x))
    floor = 1e-5
    condenser = Condenser(sparse.structure, floor)
    condenser.load(data)
    dense = condenser.condense()
    s = sparse.structure
    rng = np.random.default_rng(3)
    P = _dense_P(sparse, data, floor)
    values = []
    for _ in range(3):
        u, sl = rng.normal(size=condenser.n_u), rng.normal(size=condenser.n_s)
        z = condenser.expand(u, sl, dense)
        Az = np.zeros(s.m)
        np.add.at(Az, s.A_rows, data.A_vals * z[s.A_cols])
        np.testing.assert_allclose(Az[s.equality], data.l[s.equality], atol=1e-12)
        sparse_value = 0.5 * z @ P @ z + data.q @ z
        dense_value = (
            0.5 * u @ dense.H_uu @ u + dense.f_u @ u + 0.5 * sl @ (dense.h_s * sl) + dense.f_s @ sl
        )
        values.append(sparse_value - dense_value)
        rows = condenser.general_rows
        Gw = dense.G_u @ u + dense.G_s @ sl
        n_w = condenser.n_u + condenser.n_s
        finite = np.isfinite(data.l[rows])
        np.testing.assert_allclose(
            (data.l[rows] - Az[rows])[finite], (dense.lower[n_w:] - Gw)[finite], atol=1e-12
        )
    np.testing.assert_allclose(values, values[0], atol=1e-9)
    np.testing.assert_allclose(dense.H_uu, dense.H_uu.T, atol=1e-12)


@pytest.mark.parametrize("case", list(STATES))
def test_it_solves_the_qp_rti_daqp_solves(
    sparse: SQPController, condensed: SQPController, case: str
) -> None:
    t, x = STATES[case]
    nominal = sparse.cec.feasible_guess(t, np.array(x))
    expected = sparse.solve_linearised(t, x, nominal.states, nominal.controls)
    got = condensed.solve_linearised(t, x, nominal.states, nominal.controls)
    assert expected.status == got.status == Status.OK, got.solver_status
    np.testing.assert_allclose(got.plan_controls, expected.plan_controls, atol=1e-6)
    np.testing.assert_allclose(got.plan_states, expected.plan_states, atol=1e-6)
    assert got.info["qp_objective"] == pytest.approx(expected.info["qp_objective"], rel=1e-7)


@pytest.mark.parametrize("seed", [0, 10])
def test_a_closed_loop_follows_rti_daqp(problem: Problem, seed: int) -> None:
    steps = 40
    expected = simulate(controllers.make("rti-daqp", problem=problem), seed=seed, n_steps=steps)
    got = simulate(controllers.make(NAME, problem=problem), seed=seed, n_steps=steps)
    assert all(r.status == Status.OK for r in got.results)
    np.testing.assert_allclose(got.controls, expected.controls, atol=1e-4)


def _with_bounds(ctrl: SQPController, monkeypatch: pytest.MonkeyPatch, change) -> None:
    """The controller's QP with its row sides changed by ``change(layout, l, u)`` (the
    numpy fill, so that the change reaches the backend)."""
    fill = ctrl._qp.fill

    def changed(lin):
        data = fill(lin)
        change(ctrl._layout, data.l, data.u)
        return data

    monkeypatch.setattr(ctrl._qp, "fill", changed)


def _unreachable(lay, l, u) -> None:
    # x_1's position fixed far outside the map: no control reaches it
    l[lay.MB[0, 0]] = u[lay.MB[0, 0]] = 100.0


def _crossed(lay, l, u) -> None:
    # a control bound whose lower side lies above its upper side
    l[lay.UB[3, 1]] = u[lay.UB[3, 1]] + 1.0


@pytest.mark.parametrize("change", [_unreachable, _crossed], ids=["unreachable", "crossed"])
def test_an_infeasible_qp_is_a_failed_solve_and_the_step_falls_back(
    problem: Problem, monkeypatch: pytest.MonkeyPatch, change
) -> None:
    ctrl = SQPController(problem, backend="condensed-daqp", fill="numpy")
    x0 = problem.x0_array
    first = ctrl.step(0, x0)
    assert first.status == Status.OK
    _with_bounds(ctrl, monkeypatch, change)
    result = ctrl.step(1, x0)
    assert result.status == Status.FALLBACK
    assert "infeasible" in result.solver_status
    assert np.all(np.isfinite(result.control))
    assert np.all(np.isfinite(result.plan_controls))
    # the backend's own answer: failed, no solution, never NaN
    data = ctrl._qp.fill(ctrl.cec.linearise(2, x0, ctrl.cec.feasible_guess(2, x0)))
    res = ctrl._backend.solve(data)
    assert not res.ok and res.x is None and res.status == "infeasible"
    # without a kept plan: the safe control
    ctrl.reset()
    assert ctrl.step(0, x0).status == Status.FAILED


def test_the_warm_start_changes_the_iterations_not_the_solution(problem: Problem) -> None:
    steps = 60
    warm = controllers.make(NAME, problem=problem)
    cold = controllers.make(NAME, problem=problem)
    cold._backend.warm_start_mode = "cold"
    kept = controllers.make(NAME, problem=problem)
    kept._backend.warm_start_mode = "keep"
    runs = {
        label: simulate(ctrl, seed=10, n_steps=steps)
        for label, ctrl in (("shift", warm), ("cold", cold), ("keep", kept))
    }
    iterations = {label: sum(r.iterations for r in run.results) for label, run in runs.items()}
    for label in ("shift", "keep"):
        np.testing.assert_allclose(runs[label].controls, runs["cold"].controls, atol=1e-9)
    # measured on seed 10: about 3 iterations a step shifted, 6 kept, 35 cold
    assert iterations["shift"] < iterations["keep"] < iterations["cold"]
    assert iterations["shift"] < 0.25 * iterations["cold"]


def test_which_warm_start_a_primal_selects(condensed: SQPController, problem: Problem) -> None:
    backend = condensed._backend
    condensed.reset()
    condensed.step(0, problem.x0_array)
    last = backend._last_z
    assert last is not None
    shift = condensed._layout.var_shift
    for primal, expected in ((last[shift], "shift"), (last, "keep"), (np.zeros_like(last), "cold")):
        backend.set_warm_start(primal, None)
        assert backend._next == expected
    backend.reset()
    backend.set_warm_start(last[shift], None)
    assert backend._next == "cold"  # nothing to shift after a reset


def test_a_qp_of_another_shape_is_refused(sparse: SQPController) -> None:
    s = sparse.structure
    other = dataclasses.replace(s, equality=np.zeros(s.m, dtype=bool))
    with pytest.raises(ValueError, match="not a CEC QP"):
        cec_layout(other)
    with pytest.raises(ValueError, match="warm_start must be one of"):
        CondensedDAQPBackend(s, warm_start="sideways")


def test_the_benchmark_says_met_or_missed_and_refuses_bad_arguments(
    capsys: pytest.CaptureFixture[str],
) -> None:
    import pandas as pd

    from studies import bench_condensed as bench

    table = pd.DataFrame(
        {"step_median": [0.09, 0.3, 1.0], "step_p95": [0.3, 0.9, 2.0]},
        index=[NAME, "rti-osqp", "rti-daqp"],
    )
    lines = bench.step_target_lines(table)
    assert lines[0] == f"target {NAME} median step: 0.090 ms <= 0.1 ms: met"
    assert lines[1] == f"target {NAME} p95 step: 0.300 ms > 0.2 ms: MISSED"
    assert lines[2].endswith("target median ratio 0.300 <= 0.5: met")
    errors = np.array([1.0, 3.0])
    line = bench.accuracy_line(errors + 0.5, errors, range(2))
    assert line.endswith("|difference| 0.5000 <= 2 SE 2.0000: met")
    assert bench.accuracy_line(errors + 3.0, errors, range(2)).endswith("MISSED")
    with pytest.raises(SystemExit) as excinfo:
        bench.main(["--accuracy-seeds", "-1"])
    assert excinfo.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--accuracy-seeds must be >= 0" in err[0]
    with pytest.raises(SystemExit) as excinfo:
        bench.main(["--repeats", "0"])
    assert excinfo.value.code == 2
    assert "--repeats must be >= 1" in capsys.readouterr().err
