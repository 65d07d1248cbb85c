"""The full-NLP CEC controller (IPOPT and FATROP through CasADi)."""

from __future__ import annotations

import shutil
from dataclasses import replace

import numpy as np
import pytest

pytest.importorskip("casadi")

import mpc_zoo.controllers as controllers
from mpc_zoo import cec
from mpc_zoo.controllers import nlp_codegen
from mpc_zoo.controllers.base import Status
from mpc_zoo.controllers.nlp import NLPController
from mpc_zoo.model import Problem, obstacle_distances, rollout_nominal, step

PLAIN = "tuned-sigma"
"""Fixed stage margins: the tests of the plain margin rows, the solvers' agreement and the
layout use it (the default's heading-aware and hard rows: test_hard_obstacles, test_risk)."""


def _instance() -> tuple[Problem, int, np.ndarray]:
    """The first step of the course: from x0 = (1.5, 0, pi/2) the plan passes obstacle C2
    at (1, 2) with its margin constraint active. (Where the reference crosses C1, t = 45
    .. 60, the NLP has several local optima, one per side or manoeuvre, and the two
    solvers may pick different ones from the same guess: no place to compare them.)"""
    problem = Problem()
    return problem, 0, problem.x0_array


def test_instance_is_one_where_an_obstacle_matters():
    problem, t, x = _instance()
    guess_states, _ = cec.feasible_guess(problem, cec.resolve_settings(), t, x)
    assert obstacle_distances(problem, guess_states[1:, :2]).min() < 0.5


@pytest.mark.parametrize("solver", ["ipopt", "fatrop"])
def test_plan_honours_bounds_dynamics_and_margins(solver):
    problem, t, x = _instance()
    ctrl = NLPController(problem, solver=solver, preset=PLAIN)
    result = ctrl.step(t, x)
    assert result.status == Status.OK, result.solver_status
    assert result.iterations > 0
    u = result.plan_controls
    assert u.shape == (ctrl.settings.horizon, 2)
    assert result.plan_states.shape == (ctrl.settings.horizon + 1, 3)
    assert np.all(u >= problem.u_lower - 1e-7) and np.all(u <= problem.u_upper + 1e-7)
    # Multiple shooting: the plan's states are the model's rollout of its controls, to the
    # solvers' constraint tolerance (IPOPT's constr_viol_tol is 1e-4).
    np.testing.assert_allclose(result.plan_states, rollout_nominal(problem, x, u), atol=1e-4)
    # Feasible instance: the slack is zero and every predicted state clears its margin.
    assert result.info["max_slack"] < 1e-5
    clearance = (
        obstacle_distances(problem, result.plan_states[1:])
        - cec.margins(problem, ctrl.settings)[:, None]
    )
    assert clearance.min() > -1e-4
    # The obstacle constraint is active somewhere, or the instance would test nothing.
    assert clearance.min() < 1e-3


def test_ipopt_and_fatrop_reach_the_same_optimum():
    problem, t, x = _instance()
    tight = {"tol": 1e-9, "acceptable_tol": 1e-9}
    ipopt = NLPController(problem, solver="ipopt", preset=PLAIN, solver_options=tight)
    fatrop = NLPController(problem, solver="fatrop", preset=PLAIN, solver_options={"tol": 1e-9})
    a, b = ipopt.step(t, x), fatrop.step(t, x)
    assert a.status == Status.OK and b.status == Status.OK
    settings = ipopt.settings
    # Tolerance: the objective to 1e-6 relative and the applied control to 1e-5 (both
    # solvers stop at a KKT tolerance of 1e-9). The rest of the plan only to 2e-3: near
    # the end of the horizon v is close to 0, which leaves omega weakly determined.
    fa = cec.objective(problem, settings, t, x, a.plan_controls)
    fb = cec.objective(problem, settings, t, x, b.plan_controls)
    assert fa == pytest.approx(fb, rel=1e-6)
    np.testing.assert_allclose(a.control, b.control, atol=1e-5)
    np.testing.assert_allclose(a.plan_controls, b.plan_controls, atol=2e-3)
    # ... and it is the objective of mpc_zoo.cec, the one every CEC variant solves, up to
    # the solvers' bound relaxation: each of the T * n_obs = 30 obstacle slacks may sit at
    # -1e-8, times the penalty of 1000.
    n_slacks = settings.horizon * len(problem.obstacles)
    assert a.info["cost"] == pytest.approx(fa, abs=n_slacks * 1e-8 * settings.slack_penalty)
    assert b.info["cost"] == pytest.approx(fb, abs=n_slacks * 1e-8 * settings.slack_penalty)


def test_layout_has_obstacle_slacks_only_and_no_map_rows():
    problem = Problem()
    ctrl = NLPController(problem, solver="fatrop", preset=PLAIN)
    T, n_obs = ctrl.settings.horizon, len(problem.obstacles)
    lay = ctrl._built.layout
    assert lay.s_index.shape == (T, n_obs)
    assert lay.path_g_index.shape == (T, n_obs)
    assert lay.n_w == 3 * (T + 1) + 2 * T + n_obs * T
    assert lay.n_g == 3 * (T + 1) + n_obs * T
    np.testing.assert_array_equal(lay.pos_index, lay.x_index[1:, :2])


@pytest.mark.parametrize("solver", ["ipopt", "fatrop"])
def test_map_bounds_are_hard_bounds_on_the_plan(solver):
    # The reference passes (2, 2) early in the first horizon; a map shrunk to
    # [-1.7, 1.7]^2 cuts it off, so the bounds are active on the plan, and they hold to
    # the solvers' bound relaxation (no slack, no penalty).
    problem, t, x = _instance()
    ctrl = NLPController(problem, solver=solver, preset=PLAIN, map_margin=1.3)
    lower, upper = cec.map_bounds(problem, ctrl.settings, x)
    np.testing.assert_allclose(upper, [1.7, 1.7])
    free = NLPController(problem, solver=solver, preset=PLAIN).step(t, x)
    assert free.plan_states[1:, :2].max() > upper[0] + 0.1  # the map_margin=0 plan leaves it
    result = ctrl.step(t, x)
    assert result.status == Status.OK, result.solver_status
    positions = result.plan_states[1:, :2]
    assert np.all(positions >= lower - 1e-6) and np.all(positions <= upper + 1e-6)
    assert positions.max(axis=0) == pytest.approx(upper, abs=1e-4)  # active on both axes
    # The bounds follow the state each step (warm-started second step).
    x1 = step(problem, x, result.control)
    second = ctrl.step(t + 1, x1)
    assert second.status == Status.OK, second.solver_status
    _, upper1 = cec.map_bounds(problem, ctrl.settings, x1)
    assert np.all(second.plan_states[1:, :2] <= upper1 + 1e-6)


@pytest.mark.parametrize("solver", ["ipopt", "fatrop"])
def test_state_outside_the_map_is_feasible_within_the_widened_bounds(solver):
    # Noise has pushed the robot 5 cm past the right edge, heading further out: the
    # bounds widen to contain it (standing still is feasible) and the plan stays inside.
    problem = Problem()
    x = np.array([problem.map_max[0] + 0.05, 0.0, 0.0])
    ctrl = NLPController(problem, solver=solver)
    lower, upper = cec.map_bounds(problem, ctrl.settings, x)
    assert upper[0] == pytest.approx(x[0])
    result = ctrl.step(0, x)
    assert result.status == Status.OK, result.solver_status
    assert np.all(np.isfinite(result.control))
    positions = result.plan_states[1:, :2]
    assert np.all(positions >= lower - 1e-6) and np.all(positions <= upper + 1e-6)


def test_slack_keeps_the_problem_feasible_inside_the_margin():
    problem = Problem()
    center = problem.obstacle_centers[0]
    radius = problem.obstacle_radii[0]
    # 5 cm inside the margin (but outside the obstacle), heading into it.
    x = np.array([center[0] + radius + 0.05, center[1], np.pi])
    # the plain margin: from this cold start the default's hard and heading-aware rows
    # take IPOPT past its 100 iterations (a FAILED step with the safe stop; warm-started
    # closed loops had none in 4000 episodes, docs/safety.md)
    ctrl = NLPController(problem, solver="ipopt", preset=PLAIN)
    result = ctrl.step(0, x)
    assert result.status == Status.OK
    assert np.all(np.isfinite(result.control))
    assert result.info["max_slack"] > 1e-3


def test_solver_is_built_once_and_warm_started():
    problem = Problem()
    ctrl = NLPController(problem, solver="ipopt")
    function = ctrl.solver_function
    x = problem.x0_array
    iterations = []
    for t in range(4):
        result = ctrl.step(t, x)
        assert result.status == Status.OK
        # build_time is only the numeric fill: the solver is not rebuilt (same Function)
        assert result.build_time + result.solve_time <= result.step_time
        iterations.append(result.iterations)
        x = step(problem, x, result.control)
    assert ctrl.solver_function is function
    # The warm start pays off: later steps need fewer iterations than the first.
    assert max(iterations[1:]) < iterations[0]


def test_rebuild_entry_builds_every_step():
    ctrl = controllers.make("nlp-ipopt-rebuild")
    first = ctrl.solver_function
    result = ctrl.step(0, ctrl.problem.x0_array)
    assert result.status == Status.OK
    assert result.build_time > 0.0
    assert ctrl.solver_function is not first


@pytest.mark.parametrize("solver", ["ipopt", "fatrop"])
def test_injected_failure_falls_back_then_fails_never_nan(solver):
    problem = Problem()
    ctrl = NLPController(problem, solver=solver)
    x = problem.x0_array
    good = ctrl.step(0, x)
    assert good.status == Status.OK
    x1 = step(problem, x, good.control)
    # An iteration limit of one cannot converge: the shifted previous plan is used.
    ctrl.options = replace(ctrl.options, max_iter=1)
    ctrl._build()
    fallback = ctrl.step(1, x1)
    assert fallback.status == Status.FALLBACK
    expected = "Maximum_Iterations_Exceeded" if solver == "ipopt" else "fatrop flag 1"
    assert expected in fallback.solver_status
    np.testing.assert_allclose(fallback.control, good.plan_controls[1])
    np.testing.assert_allclose(fallback.plan_controls[:-1], good.plan_controls[1:])
    assert np.all(np.isfinite(fallback.plan_states))
    # No plan at all (a fresh episode) -> the safe control, status FAILED.
    ctrl.reset()
    failed = ctrl.step(0, x)
    assert failed.status == Status.FAILED
    np.testing.assert_array_equal(failed.control, problem.safe_control)


def test_solver_exception_falls_back_like_a_failed_solve(monkeypatch):
    problem = Problem()
    ctrl = NLPController(problem, solver="fatrop")
    x = problem.x0_array
    good = ctrl.step(0, x)
    assert good.status == Status.OK

    calls = []

    def crash() -> dict[str, object]:
        calls.append(1)
        raise RuntimeError("injected solver crash")

    monkeypatch.setattr(ctrl._built.call, "solve", crash)
    fallback = ctrl.step(1, step(problem, x, good.control))
    assert len(calls) == 2  # the default (hard_obstacles) retries once, standing still
    assert fallback.status == Status.FALLBACK
    assert "injected solver crash" in fallback.solver_status
    np.testing.assert_allclose(fallback.control, good.plan_controls[1])
    ctrl.on_reset()
    failed = ctrl.step(0, x)
    assert failed.status == Status.FAILED
    np.testing.assert_array_equal(failed.control, problem.safe_control)


@pytest.mark.parametrize(
    ("settings", "field"),
    [
        ({"solver": "snopt"}, "solver"),
        ({"horizon": 0}, "horizon"),
        ({"margin": -0.1}, "margin"),
        ({"no_such_setting": 1}, "no_such_setting"),
        ({"max_iter": 0}, "max_iter"),
        ({"jit": "yes"}, "jit"),
        ({"solver_options": {"no_such_option": 1}}, "no_such_option"),
    ],
)
def test_bad_settings_raise_value_error_naming_the_field(settings, field):
    with pytest.raises(ValueError, match=field):
        NLPController(Problem(), **settings)


def test_ipopt_rejects_an_unusable_option_value_at_construction():
    # IPOPT validates option values only when it is called.
    with pytest.raises(ValueError, match="linear_solver"):
        NLPController(Problem(), solver="ipopt", solver_options={"linear_solver": "no_such_solver"})


def test_fatrop_rejects_an_unknown_option_at_construction():
    with pytest.raises(ValueError, match="no_such_option"):
        NLPController(Problem(), solver="fatrop", solver_options={"no_such_option": 1})


needs_compiler = pytest.mark.skipif(
    nlp_codegen.find_compiler() is None, reason="compiling the NLP needs a C compiler"
)


@needs_compiler
@pytest.mark.parametrize("solver", ["ipopt", "fatrop"])
def test_compiled_nlp_gives_the_same_plan_as_the_sx_virtual_machine(solver):
    problem, t, x = _instance()
    interpreted = NLPController(problem, solver=solver, jit=False)
    compiled = NLPController(problem, solver=solver, jit=True)
    assert interpreted.setup.compiled is False
    assert compiled.setup.compiled is True
    for step_index in range(3):
        a = interpreted.step(t + step_index, x)
        b = compiled.step(t + step_index, x)
        assert a.status == b.status == Status.OK
        assert a.iterations == b.iterations
        np.testing.assert_allclose(b.plan_controls, a.plan_controls, atol=1e-9)
        x = step(problem, x, a.control)


@needs_compiler
def test_compiled_library_is_built_once_and_keyed_by_the_nlp(tmp_path, monkeypatch):
    monkeypatch.setenv("MPC_ZOO_CACHE", str(tmp_path))
    first = NLPController(Problem(), solver="fatrop", horizon=6, jit=True)
    assert first.setup.compile_time > 0.0
    again = NLPController(Problem(), solver="fatrop", horizon=6, jit=True)
    assert again.setup.compile_time == 0.0  # loaded from the cache
    other = NLPController(Problem(), solver="fatrop", horizon=7, jit=True)
    assert other.setup.compile_time > 0.0  # a different NLP, a library of its own
    libraries = sorted(p.name for p in (tmp_path / "casadi").glob("*.so"))
    assert len(libraries) == 2
    assert not list((tmp_path / "casadi").glob("*.tmp"))  # no partial file left behind


@needs_compiler
def test_a_corrupt_cached_library_is_a_clear_error_or_a_warned_fallback(tmp_path, monkeypatch):
    monkeypatch.setenv("MPC_ZOO_CACHE", str(tmp_path))
    NLPController(Problem(), solver="ipopt", horizon=4, jit=True)
    (library,) = (tmp_path / "casadi").glob("*.so")
    library.write_bytes(b"not a shared library")
    with pytest.raises(ValueError, match="cannot load"):
        NLPController(Problem(), solver="ipopt", horizon=4, jit=True)
    with pytest.warns(RuntimeWarning, match="SX virtual machine"):
        ctrl = NLPController(Problem(), solver="ipopt", horizon=4)
    assert ctrl.step(0, ctrl.problem.x0_array).status == Status.OK


def test_a_failing_compiler_is_a_clear_error_or_a_warned_fallback(tmp_path, monkeypatch):
    failing = shutil.which("false")
    if failing is None:
        pytest.skip("no 'false' executable to stand in for a broken compiler")
    monkeypatch.setenv("MPC_ZOO_CACHE", str(tmp_path))
    monkeypatch.setenv("CC", failing)
    with pytest.raises(ValueError, match="jit=True: compiling the NLP failed"):
        NLPController(Problem(), solver="fatrop", horizon=5, jit=True)
    assert not list((tmp_path / "casadi").glob("*.so*"))  # neither a library nor a partial
    with pytest.warns(RuntimeWarning, match="SX virtual machine"):
        ctrl = NLPController(Problem(), solver="fatrop", horizon=5, jit="auto")
    assert ctrl.setup.compiled is False
    assert ctrl.step(0, ctrl.problem.x0_array).status == Status.OK


def test_without_a_compiler_auto_interprets_and_true_is_refused(monkeypatch):
    monkeypatch.setattr(nlp_codegen, "find_compiler", lambda: None)
    assert NLPController(Problem(), solver="ipopt", jit="auto").setup.compiled is False
    with pytest.raises(ValueError, match="jit=True needs a C compiler"):
        NLPController(Problem(), solver="ipopt", jit=True)


def test_seed_preset_and_registered_names():
    assert {"nlp-ipopt", "nlp-fatrop"} <= set(controllers.available())
    assert "nlp-ipopt-rebuild" not in controllers.available()
    ctrl = controllers.make("nlp-fatrop", preset="seed")
    assert ctrl.settings == cec.PRESETS["seed"]
    result = ctrl.step(0, ctrl.problem.x0_array)
    assert result.status == Status.OK


def test_reference_parameters_are_the_shared_horizon_window():
    ctrl = NLPController(Problem(), solver="fatrop", horizon=7)
    for t in (0, 93, 99, 100, 239, 1001):
        expected = cec.horizon_references(ctrl.problem, t, 7)[1:].ravel()
        np.testing.assert_array_equal(ctrl.cec.reference_parameters(t), expected)


@pytest.mark.parametrize("solver", ["ipopt", "fatrop"])
def test_buffered_solve_matches_a_plain_nlpsol_call(solver):
    """The step writes into arrays bound to the solver by address; a plain Function call
    on the same inputs must give the same solution (a stale or misbound array would not)."""
    problem = Problem()
    ctrl = NLPController(problem, solver=solver)
    x = problem.x0_array
    for t in range(3):  # past the first step, so the warm start is in the inputs too
        last_state = x
        result = ctrl.step(t, x)
        x = step(problem, x, result.control)
    call = ctrl._built.call
    inputs = [
        a.copy()
        for a in (call.x0, call.p, call.lbx, call.ubx, call.lbg, call.ubg, call.lam_x0, call.lam_g0)
    ]
    buffered = call.x.copy()
    plain = np.asarray(ctrl.solver_function.call(inputs)[0]).ravel()
    np.testing.assert_allclose(plain, buffered, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(call.p[:3], last_state)
    lay = ctrl._built.layout
    np.testing.assert_allclose(buffered[lay.u_index], result.plan_controls, atol=0)
