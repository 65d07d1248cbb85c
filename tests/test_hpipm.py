"""HPIPM through CasADi's conic (the hpipm backend, mpc_zoo.controllers.qp.stages): the
stage form is the QP, it solves the QP Clarabel solves, a closed loop follows Clarabel's,
an infeasible QP falls back without NaN, and each workaround of the plugin's defects is
needed."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
import textwrap
from typing import Any

import numpy as np
import pytest

casadi = pytest.importorskip("casadi")
if not casadi.has_conic("hpipm"):
    pytest.skip("this CasADi has no hpipm conic plugin", allow_module_level=True)

import mpc_zoo.controllers as controllers  # noqa: E402
from mpc_zoo.controllers.base import Status  # noqa: E402
from mpc_zoo.controllers.qp.backends import hpipm, installed_backends  # noqa: E402
from mpc_zoo.controllers.qp.backends.hpipm import MU0, HPIPMBackend  # noqa: E402
from mpc_zoo.controllers.qp.stages import stage_form  # noqa: E402
from mpc_zoo.controllers.qp.structure import QPData  # noqa: E402
from mpc_zoo.controllers.sqp import SQPController  # noqa: E402
from mpc_zoo.model import Problem  # noqa: E402
from mpc_zoo.simulate import simulate  # noqa: E402

NAME = "rti-hpipm"
# Fixed states of the course (step, state), as tests/test_condensed_daqp.py has them.
STATES = {
    "course-start": (0, (1.5, 0.0, math.pi / 2.0)),
    "free-space": (70, (-0.537, 1.15, 7.587)),
    "beside-obstacle-b": (11, (1.0, 1.38, 0.1)),
    "near-obstacle-a": (58, (-1.412, -1.93, 6.185)),
    "inside-margin-of-obstacle-a": (60, (-1.45, -1.85, -1.7)),
}
EXACT_TOL = 1e-10
"""The reference's QP tolerance: Clarabel at its default (1e-7) leaves the controls up to
2e-3 from its own tight solution on these states, HPIPM at its default 2e-5."""


@pytest.fixture(scope="module")
def problem() -> Problem:
    return Problem()


@pytest.fixture(scope="module")
def exact(problem: Problem) -> SQPController:
    return SQPController(problem, backend="clarabel", qp_tol=EXACT_TOL)


@pytest.fixture(scope="module")
def ours(problem: Problem) -> SQPController:
    return SQPController(problem, backend="hpipm")


def _data(ctrl: SQPController, case: str) -> QPData:
    t, x = STATES[case]
    nominal = ctrl.cec.feasible_guess(t, np.array(x))
    data = ctrl._qp.fill(ctrl.cec.linearise(t, np.array(x), nominal))
    return dataclasses.replace(
        data, **{f.name: getattr(data, f.name).copy() for f in dataclasses.fields(data)}
    )


def test_the_registered_row_and_the_stage_form(ours: SQPController) -> None:
    assert "hpipm" in installed_backends()
    assert NAME in controllers.registered(include_benchmark=True)
    assert NAME in controllers.registered(include_benchmark=False)  # a catalog row
    assert ours.qp_tol == HPIPMBackend.default_tol["rti"]
    assert ours.setup.compiled_fill is True
    form = ours._backend.form
    # horizon 15: no state at stage 0, the last slacks at stage 15, an empty stage 16
    assert form.N == 16
    assert form.nx == [0] + [3] * 15 + [0]
    assert form.nu == [2] + [4] * 14 + [2, 0]
    assert form.ng == [0] + [4] * 15 + [0]
    assert sorted(form.order.tolist()) == list(range(ours.structure.n))


def test_the_stage_form_is_the_qp(ours: SQPController) -> None:
    """Any point has the same objective and row values in both forms."""
    s = ours.structure
    data = _data(ours, "near-obstacle-a")
    form = stage_form(s)
    rng = np.random.default_rng(4)
    z = rng.normal(size=s.n)
    w = z[form.order]
    H = np.zeros((s.n, s.n))
    H[form.H_rows, form.H_cols] = data.P_vals[form.H_src]
    P = np.zeros((s.n, s.n))
    P[s.P_rows, s.P_cols] = data.P_vals
    P = P + np.triu(P, 1).T
    assert 0.5 * w @ H @ w == pytest.approx(0.5 * z @ P @ z, rel=1e-12)
    A = np.zeros((form.na, s.n))
    A[form.A_rows, form.A_cols] = data.A_vals[form.A_src]
    Az = np.zeros(s.m)
    np.add.at(Az, s.A_rows, data.A_vals * z[s.A_cols])
    np.testing.assert_allclose(A @ w, Az[form.rows], atol=1e-12)
    np.testing.assert_array_equal(form.expand(w), z)


@pytest.mark.parametrize("case", list(STATES))
def test_it_solves_the_qp_clarabel_solves(
    exact: SQPController, ours: SQPController, case: str
) -> None:
    t, x = STATES[case]
    nominal = exact.cec.feasible_guess(t, np.array(x))
    expected = exact.solve_linearised(t, x, nominal.states, nominal.controls)
    got = ours.solve_linearised(t, x, nominal.states, nominal.controls)
    assert expected.status == got.status == Status.OK, got.solver_status
    # measured: at most 1.8e-5 (free space), the objectives equal to 1e-11
    np.testing.assert_allclose(got.plan_controls, expected.plan_controls, atol=5e-5)
    np.testing.assert_allclose(got.plan_states, expected.plan_states, atol=5e-5)
    assert got.info["qp_objective"] == pytest.approx(expected.info["qp_objective"], rel=1e-9)


@pytest.mark.parametrize("seed", [0, 10])
def test_a_closed_loop_follows_clarabel(problem: Problem, seed: int) -> None:
    steps = 40
    reference = controllers.make("rti-clarabel", problem=problem, qp_tol=EXACT_TOL)
    expected = simulate(reference, seed=seed, n_steps=steps)
    got = simulate(controllers.make(NAME, problem=problem), seed=seed, n_steps=steps)
    assert all(r.status == Status.OK for r in got.results)
    # measured on seed 0: 3e-6
    np.testing.assert_allclose(got.controls, expected.controls, atol=1e-4)


def _unreachable(ctrl: SQPController, monkeypatch: pytest.MonkeyPatch) -> None:
    """x_1's position fixed far outside the map (the numpy fill, so that the change
    reaches the backend): no control reaches it."""
    fill = ctrl._qp.fill

    def changed(lin):
        data = fill(lin)
        row = ctrl._layout.MB[0, 0]
        data.l[row] = data.u[row] = 100.0
        return data

    monkeypatch.setattr(ctrl._qp, "fill", changed)


def test_an_infeasible_qp_is_a_failed_solve_and_the_step_falls_back(
    problem: Problem, monkeypatch: pytest.MonkeyPatch
) -> None:
    ctrl = SQPController(problem, backend="hpipm", fill="numpy", qp_max_iter=30)
    x0 = problem.x0_array
    assert ctrl.step(0, x0).status == Status.OK
    _unreachable(ctrl, monkeypatch)
    result = ctrl.step(1, x0)
    assert result.status == Status.FALLBACK
    assert np.all(np.isfinite(result.control))
    assert np.all(np.isfinite(result.plan_controls))
    data = ctrl._qp.fill(ctrl.cec.linearise(2, x0, ctrl.cec.feasible_guess(2, x0)))
    res = ctrl._backend.solve(data)
    assert not res.ok and res.x is None and res.status != "success"
    ctrl.reset()
    assert ctrl.step(0, x0).status == Status.FAILED


# -- the workarounds -------------------------------------------------------------------
def test_every_solve_takes_a_new_buffer(ours: SQPController, exact: SQPController) -> None:
    """A reused conic buffer solves its first QP again: one backend solving two QPs in
    turn gives each QP's own solution."""
    backend = HPIPMBackend(ours.structure)
    for case in ("course-start", "near-obstacle-a", "course-start"):
        data = _data(ours, case)
        expected = exact._backend.solve(data)
        got = backend.solve(data)
        assert got.ok and got.x is not None and expected.x is not None
        np.testing.assert_allclose(got.x, expected.x, atol=5e-5)
    # the defect itself: evaluating one buffer again ignores its new data
    buffer, evaluate = backend._buffer()
    backend._load(_data(ours, "course-start"))
    backend._solve(0.0)
    evaluate()
    first = backend._x.copy()
    backend._load(_data(ours, "near-obstacle-a"))
    backend._lbx[backend.form.box_var] = backend._box_l / backend._coef
    backend._ubx[backend.form.box_var] = backend._box_u / backend._coef
    evaluate()
    assert buffer.stats()["return_status"] == 0
    np.testing.assert_array_equal(backend._x, first)


def test_the_boxes_are_bounded_below_the_plugins_infinity(
    ours: SQPController, monkeypatch: pytest.MonkeyPatch
) -> None:
    """With the plugin's own infinity (1e8) HPIPM stalls at the iteration cap."""
    data = _data(ours, "free-space")
    assert HPIPMBackend(ours.structure).solve(data).ok
    monkeypatch.setattr(hpipm, "INFINITY", 1e8)
    stalled = HPIPMBackend(ours.structure, max_iter=30).solve(data)
    # the robust-mode retry of a stalled solve stalls too
    assert not stalled.ok and stalled.x is None
    assert stalled.status == "iteration limit, retried in robust mode: iteration limit"


def test_the_conic_is_called_directly_never_inside_an_mx_function(
    ours: SQPController,
) -> None:
    """casadi#3921: the conic evaluated inside an MX Function segfaults (checked in a
    subprocess); the backend evaluates the conic itself."""
    assert ours._backend.solver.class_name() == "HpipmInterface"
    script = textwrap.dedent(
        """
        import casadi as ca, numpy as np
        from mpc_zoo.model import Problem
        from mpc_zoo.controllers.sqp import SQPController
        backend = SQPController(Problem(), backend="hpipm")._backend
        f = backend.solver
        symbols = [ca.MX.sym(name, f.sparsity_in(name)) for name in ("h", "g", "a")]
        out = f(h=symbols[0], g=symbols[1], a=symbols[2], lba=backend._lba,
                uba=backend._uba, lbx=backend._lbx, ubx=backend._ubx)
        wrapped = ca.Function("wrapped", symbols, [out["x"]])
        wrapped(ca.DM(f.sparsity_in("h"), backend._h), backend._g,
                ca.DM(f.sparsity_in("a"), backend._a))
        """
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, timeout=120)
    if done.returncode == 0:
        pytest.skip("casadi#3921 does not reproduce with this CasADi")
    assert done.returncode < 0, done.stderr.decode()[-2000:]


def _forty_steps(problem: Problem, **backend_options: Any) -> Any:
    """Seed 0's first 40 closed-loop steps of RTI on an HPIPM backend with these options;
    the rollout and its total QP iterations."""
    ctrl = SQPController(problem, backend="hpipm", fill="numpy")
    ctrl._backend = HPIPMBackend(ctrl.structure, tol=ctrl.qp_tol, **backend_options)
    ctrl._backend.prepare(ctrl._qp.data())
    run = simulate(ctrl, seed=0, n_steps=40)
    return run, sum(r.iterations for r in run.results)


def test_the_warm_start_changes_the_iterations_not_the_solution(problem: Problem) -> None:
    warm, warm_iterations = _forty_steps(problem, warm_start=True)
    cold, cold_iterations = _forty_steps(problem, warm_start=False)
    np.testing.assert_allclose(warm.controls, cold.controls, atol=1e-5)
    # measured on seed 0: 7.5 a step warm, 11.4 cold (at MU0)
    assert warm_iterations < cold_iterations


def test_mu0_changes_the_iterations_not_the_solution(problem: Problem) -> None:
    """MU0 (30) takes fewer iterations than HPIPM's default (10) to the same controls."""
    ours, our_iterations = _forty_steps(problem, mu0=MU0)
    default, default_iterations = _forty_steps(problem, mu0=10.0)
    np.testing.assert_allclose(ours.controls, default.controls, atol=1e-5)
    # measured on seed 0: 7.5 a step at MU0, 10.4 at 10
    assert our_iterations < default_iterations


@pytest.mark.parametrize("mu0", [0.0, -1.0, math.inf, "30"])
def test_a_bad_mu0_is_refused_by_name(ours: SQPController, mu0: object) -> None:
    with pytest.raises(ValueError, match="mu0 must be"):
        HPIPMBackend(ours.structure, mu0=mu0)  # type: ignore[arg-type]


def test_a_qp_of_another_shape_is_refused(ours: SQPController) -> None:
    s = ours.structure
    with pytest.raises(ValueError, match="not a CEC QP"):
        stage_form(dataclasses.replace(s, equality=np.zeros(s.m, dtype=bool)))
    with pytest.raises(ValueError, match="mode must be one of"):
        HPIPMBackend(s, mode="fastest")


def test_the_benchmark_says_met_or_missed_and_refuses_bad_arguments(
    capsys: pytest.CaptureFixture[str],
) -> None:
    import pandas as pd

    from studies import bench_hpipm as bench

    matched = bench.label_of(bench.MATCHED)
    table = pd.DataFrame(
        {"step_median": [0.5, 0.9, 1.0], "step_p95": [0.8, 2.0, 2.0]},
        index=[NAME, "rti-osqp", matched],
    )
    lines = bench.step_target_lines(table, acados=False)
    assert lines[1].endswith("target median ratio 0.500 <= 0.6: met")
    assert "not measured" in lines[2] and "acados" in lines[2]
    table.loc[NAME, "step_median"] = 0.7
    assert bench.step_target_lines(table, acados=False)[1].endswith("MISSED")
    # with acados: the step target, then the row's step against acados' own time
    table = pd.DataFrame(
        {
            "step_median": [0.3, 0.9, 1.0, 1.0],
            "step_p95": [0.8, 2.0, 2.0, 2.0],
            "solver_own_median": [np.nan, 0.2, 0.9, 0.6],
        },
        index=[NAME, "rti-osqp", matched, bench.ACADOS],
    )
    lines = bench.step_target_lines(table, acados=True)
    assert lines[2].endswith("target median ratio 0.300 <= 0.3: met")
    assert lines[3].startswith(f"{NAME} median step 0.300 ms is 0.50 x {bench.ACADOS}'s own")
    assert f"the other 0.400 ms of {bench.ACADOS}'s median step is the exchange" in lines[3]
    table.loc[bench.ACADOS, "solver_own_median"] = np.nan  # no time reported: no line
    assert len(bench.step_target_lines(table, acados=True)) == 3
    errors = np.array([1.0, 3.0])
    assert bench.accuracy_line(errors + 0.5, errors, range(2)).endswith("met")
    assert bench.accuracy_line(errors - 5.0, errors, range(2)).endswith("met")
    assert bench.accuracy_line(errors + 3.0, errors, range(2)).endswith("MISSED")
    with pytest.raises(SystemExit) as excinfo:
        bench.main(["--accuracy-seeds", "-1"])
    assert excinfo.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--accuracy-seeds must be >= 0" in err[0]


def test_the_benchmark_compares_each_row_with_acados_on_acados_problem() -> None:
    import pandas as pd

    from studies import bench_hpipm as bench

    run = bench.on_peer_problem(NAME)
    label = bench.label_of(run)
    assert label == f"{NAME} preset={bench.PEER_PRESET}" and bench.PEER_PRESET == "sigma-margin"
    assert bench.label_of(("rti-osqp", 1e-7, None)) == bench.label_of(bench.MATCHED)
    # the row on acados' problem: its ratio to acados and the same target, nothing else
    table = pd.DataFrame(
        {
            "step_median": [0.3, 0.25, 0.9, 1.0, 1.0],
            "step_p95": [0.8, 0.7, 2.0, 2.0, 2.0],
            "solver_own_median": [np.nan, np.nan, 0.2, 0.9, 0.5],
        },
        index=[NAME, label, "rti-osqp", bench.label_of(bench.MATCHED), bench.ACADOS],
    )
    lines = bench.step_target_lines(table, acados=True)
    assert lines[-2] == (
        f"ratio {label} / same-run {bench.ACADOS}: median 0.25, p95 0.35; "
        "target median ratio 0.250 <= 0.3: met"
    )
    assert lines[-1].startswith(f"{label} median step 0.250 ms is 0.50 x {bench.ACADOS}'s own")
    peer = np.array([22.0, 23.0, 24.0])
    seeds = range(3)
    assert bench.peer_accuracy_line(peer - 0.1, peer, seeds, label).endswith("equal or lower: met")
    # higher, but within two standard errors of the paired differences: equal
    noisy = peer + np.array([0.3, -0.1, 0.1])
    assert bench.peer_accuracy_line(noisy, peer, seeds, label).endswith("met")
    higher = bench.peer_accuracy_line(peer + np.array([0.9, 1.0, 1.1]), peer, seeds, label)
    assert "paired difference +1.0000 ± 0.0577" in higher and higher.endswith("MISSED")


def test_the_benchmark_times_its_rows_round_robin(capsys: pytest.CaptureFixture[str]) -> None:
    from studies import bench_hpipm as bench
    from studies.bench_common import load_scenario, print_episode_table, round_robin_table

    scen = load_scenario("course")
    runs = [("rti-osqp", None, None), ("rti-osqp", 1e-5, None)]
    table = round_robin_table(runs, lambda run: bench.make(run, scen), scen, 0, bench.label_of, 2)
    assert list(table.index) == ["rti-osqp", "rti-osqp qp_tol=1e-05"]
    progress = capsys.readouterr().err.splitlines()
    # every row once per round, round after round
    assert [line.split()[0] for line in progress] == ["[1/2]", "[1/2]", "[2/2]", "[2/2]"]
    single = scen.episode(bench.make(runs[0], scen), 0).metrics()
    assert table.loc["rti-osqp", "aligned_err"] == pytest.approx(single["aligned_error_trans"])
    assert (table["total_s"] > 0).all() and (table["step_median"] > 0).all()
    print_episode_table(table, scen, 0, repeats=2)
    assert "over 2 episodes per row (seed 0), run round-robin" in capsys.readouterr().out
    with pytest.raises(SystemExit) as excinfo:
        bench.main(["--repeats", "0"])
    assert excinfo.value.code == 2
    assert "--repeats must be >= 1" in capsys.readouterr().err
