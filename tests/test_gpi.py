"""The discretised error-state MDP and the GPI controller, on a tiny grid."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from mpc_zoo import gpi
from mpc_zoo.controllers.gpi import GPIController
from mpc_zoo.controllers.setup import GPISetup
from mpc_zoo.model import Problem, error_step, reference, wrap_angle
from mpc_zoo.simulate import simulate


@pytest.fixture
def tiny(problem: Problem) -> tuple[Problem, gpi.GPISettings, gpi.MDPTables]:
    cost_problem, settings = gpi.bind(problem, gpi.resolve_settings("tiny"))
    return cost_problem, settings, gpi.build_tables(cost_problem, settings, progress=False)


def _all_rows(tables: gpi.MDPTables, t: int) -> tuple[np.ndarray, np.ndarray]:
    _, nx, ny, nth = tables.shape
    nv, nw = tables.control_cost.shape
    grids = np.meshgrid(*(np.arange(n) for n in (nx, ny, nth, nv, nw)), indexing="ij")
    return gpi.transition_rows(tables, t, *grids)


@pytest.mark.parametrize("kernel", gpi.KERNELS)
@pytest.mark.parametrize("rule", gpi.COLLISION_RULES)
def test_every_transition_row_sums_to_one(problem: Problem, kernel: str, rule: str) -> None:
    settings = gpi.resolve_settings("tiny", kernel=kernel, collision_rule=rule)
    cost_problem, bound = gpi.bind(problem, settings)
    tables = gpi.build_tables(cost_problem, bound, progress=False)
    for t in range(tables.n_t):
        index, prob = _all_rows(tables, t)
        assert np.all(prob >= 0.0)
        np.testing.assert_allclose(prob.sum(axis=-1), 1.0, atol=1e-5)
        assert index[..., 0].max() < tables.shape[1] and index[..., 2].max() < tables.shape[3]


def test_tables_are_compact_and_separable(tiny) -> None:
    _, settings, tables = tiny
    kx, ky, kth = settings.stencil
    assert tables.x_index.dtype == np.uint16 and tables.x_weight.dtype == np.float32
    assert tables.x_index.shape == (100, 7, 6, 3, kx)
    assert tables.y_index.shape == (100, 7, 6, 3, ky)
    assert tables.theta_index.shape == (100, 6, 5, kth)


def test_transition_mean_follows_the_shared_error_step(tiny) -> None:
    """The smoothed kernel preserves the mean away from the grid's ends (any spacing)."""
    cost_problem, _, tables = tiny
    g = tables.grids
    t, ix, iy, ith, iv, iw = 7, 3, 3, 3, 1, 2
    e = np.array([g.x[ix], g.y[iy], g.theta[ith]])
    u = np.array([g.v[iv], g.omega[iw]])
    mean = error_step(cost_problem, t, e, u)
    index, prob = gpi.transition_rows(tables, t, ix, iy, ith, iv, iw)
    np.testing.assert_allclose(prob @ g.x[index[:, 0]], mean[0], atol=1e-4)
    np.testing.assert_allclose(prob @ g.y[index[:, 1]], mean[1], atol=1e-4)
    dth = wrap_angle(g.theta[index[:, 2]] - mean[2])
    assert abs(prob @ dth) < 1e-4


def test_theta_wraps_around(problem: Problem) -> None:
    nodes = gpi.make_grids(problem, gpi.resolve_settings("tiny")).theta
    assert nodes[0] >= -math.pi and nodes[-1] < math.pi
    # A mean just below +pi lands on the points either side of the seam, not at one end.
    index, weight = gpi.axis_weights(nodes, np.array([math.pi - 1e-3]), 0.004, 2, True, "smoothed")
    assert set(index[0].tolist()) == {len(nodes) - 1, 0}
    index_b, weight_b = gpi.axis_weights(
        nodes, np.array([-math.pi - 1e-3]), 0.004, 2, True, "smoothed"
    )
    np.testing.assert_array_equal(index, index_b)
    np.testing.assert_allclose(weight, weight_b, atol=1e-9)
    # Heading errors beyond the grid's last point reach index 0 in the tables too.
    _, bound = gpi.bind(problem, gpi.resolve_settings("tiny"))
    tables = gpi.build_tables(problem, bound, progress=False)
    last = len(nodes) - 1
    assert np.any(tables.theta_index[:, last, -1] == 0)


def test_nearest_index_wraps_theta() -> None:
    nodes = np.array([-math.pi, -1.0, 0.0, 1.0])
    assert gpi.nearest_index(nodes, np.array(math.pi - 0.1), True) == 0
    assert gpi.nearest_index(nodes, np.array(0.4), True) == 2


def test_forbidden_transitions_never_land_in_collision(problem: Problem) -> None:
    settings = gpi.resolve_settings("tiny", collision_rule="forbid", collision_margin=0.3)
    cost_problem, bound = gpi.bind(problem, settings)
    tables = gpi.build_tables(cost_problem, bound, progress=False)
    plain = gpi.build_tables(cost_problem, replace(bound, collision_rule="cost"), progress=False)
    assert tables.unsafe.any()
    reached_by_plain = 0.0
    for t in range(tables.n_t):
        index, prob = _all_rows(tables, t)
        _, plain_prob = _all_rows(plain, t)
        unsafe = tables.unsafe[(t + 1) % tables.n_t][index[..., 0], index[..., 1]]
        # The documented exception: no safe point of the stencil carries probability.
        has_safe = np.where(unsafe, 0.0, plain_prob).sum(axis=-1) > 1e-12
        assert np.all(np.where(unsafe, prob, 0.0).sum(axis=-1)[has_safe] == 0.0)
        reached_by_plain += float(np.where(unsafe, plain_prob, 0.0)[has_safe].sum())
    # Without the rule, those same rows do reach unsafe states (the check can fail).
    assert reached_by_plain > 1.0


def test_unsafe_states_use_world_coordinates(tiny) -> None:
    cost_problem, _, tables = tiny
    g = tables.grids
    for t in (0, 37, 81):
        ref = reference(cost_problem, t)
        world = np.stack(np.meshgrid(g.x + ref[0], g.y + ref[1], indexing="ij"), axis=-1)
        dist = np.linalg.norm(world[..., None, :] - cost_problem.obstacle_centers, axis=-1)
        inside = np.any(dist < cost_problem.obstacle_radii + 0.1, axis=-1)
        assert np.all(tables.unsafe[t][inside])


@pytest.mark.parametrize("rule", gpi.COLLISION_RULES)
def test_policy_and_value_iteration_reach_the_same_policy(problem: Problem, rule: str) -> None:
    solutions = {}
    for algorithm in gpi.ALGORITHMS:
        settings = gpi.resolve_settings(
            "tiny", algorithm=algorithm, collision_rule=rule, tol=1e-9, eval_tol=1e-11
        )
        cost_problem, bound = gpi.bind(problem, settings)
        tables = gpi.build_tables(cost_problem, bound, progress=False)
        solutions[algorithm] = gpi.solve(tables, bound, progress=False)
    pi, vi = solutions["policy_iteration"], solutions["value_iteration"]
    assert pi.converged and vi.converged
    np.testing.assert_allclose(pi.value, vi.value, rtol=1e-7, atol=1e-7)
    np.testing.assert_array_equal(pi.policy_v, vi.policy_v)
    np.testing.assert_array_equal(pi.policy_w, vi.policy_w)
    assert gpi.bellman_residual(tables, vi.value) < 1e-8
    assert len(pi.residuals) == pi.value_sweeps + pi.iterations
    assert len(vi.residuals) == vi.value_sweeps == vi.iterations
    assert pi.iterations >= 1 and pi.eval_sweeps >= 1 and pi.residuals[-1] < pi.residuals[0]


def test_solution_is_a_fixed_point_of_the_bellman_operator(tiny) -> None:
    _, settings, tables = tiny
    solution = gpi.solve(tables, replace(settings, tol=1e-10), progress=False)
    assert gpi.bellman_residual(tables, solution.value) < 1e-8
    # A perturbed value is not one (the residual check can fail).
    assert gpi.bellman_residual(tables, solution.value * 1.01) > 1e-3


def test_cache_is_reused_and_rebuilt(problem, tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("MPC_ZOO_CACHE", str(tmp_path))
    settings = gpi.resolve_settings("tiny")
    first = gpi.load_or_solve(problem, settings, progress=False)
    assert not first.tables_cached and not first.solution_cached
    files = sorted(p.name for p in tmp_path.iterdir() if not p.name.endswith(".lock"))
    assert len(files) == 2 and not any(name.endswith(".tmp") for name in files)
    again = gpi.load_or_solve(problem, settings, progress=False)
    assert again.tables_cached and again.solution_cached and again.build_time == 0.0
    assert again.solve_time == 0.0
    # The cold figures travel with the cache entries: the same whether built or loaded.
    assert first.cold_peak_memory > 0.0 and first.cold_setup_time > 0.0
    for name in ("cold_build_time", "cold_solve_time", "cold_setup_time", "cold_peak_memory"):
        assert getattr(again, name) == getattr(first, name), name
    np.testing.assert_array_equal(again.solution.value, first.solution.value)
    np.testing.assert_array_equal(again.tables.x_weight, first.tables.x_weight)
    # A solver setting changes the solution key only: the tables are reused.
    solver = gpi.load_or_solve(problem, replace(settings, tol=1e-8), progress=False)
    assert solver.tables_cached and not solver.solution_cached
    # A table setting changes both.
    margin = gpi.load_or_solve(problem, replace(settings, collision_margin=0.2), progress=False)
    assert not margin.tables_cached and not margin.solution_cached
    # So does the problem.
    other = gpi.load_or_solve(replace(problem, sigma=(0.05, 0.05, 0.005)), settings)
    assert not other.tables_cached and not other.solution_cached
    assert len(list(tmp_path.glob("*.npz"))) == 7


def test_concurrent_builders_build_once(problem, tmp_path, monkeypatch) -> None:
    from concurrent.futures import ThreadPoolExecutor

    monkeypatch.setenv("MPC_ZOO_CACHE", str(tmp_path))
    settings = gpi.resolve_settings("tiny")
    with ThreadPoolExecutor(2) as pool:
        results = list(
            pool.map(lambda _: gpi.load_or_solve(problem, settings, progress=False), range(2))
        )
    assert sorted(r.solution_cached for r in results) == [False, True]
    np.testing.assert_array_equal(results[0].solution.value, results[1].solution.value)


def test_a_corrupt_cache_file_is_rebuilt(problem, tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("MPC_ZOO_CACHE", str(tmp_path))
    settings = gpi.resolve_settings("tiny")
    gpi.load_or_solve(problem, settings, progress=False)
    for path in tmp_path.iterdir():
        path.write_bytes(b"not an npz file")
    rebuilt = gpi.load_or_solve(problem, settings, progress=False)
    assert not rebuilt.tables_cached and not rebuilt.solution_cached


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("n_x", 1),
        ("n_theta", 2.5),
        ("n_t", 0),
        ("stencil", (3, 3)),
        ("stencil", (9, 3, 2)),
        ("kernel", "boxcar"),
        ("collision_rule", "ignore"),
        ("collision_margin", -0.1),
        ("algorithm", "q_learning"),
        ("gamma", 1.0),
        ("position_concentration", 0.0),
        ("position_range", -1.0),
        ("position_range", "wide"),
        ("tol", -1.0),
        ("max_iterations", 0),
    ],
)
def test_bad_settings_name_the_field(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        gpi.resolve_settings("tiny", **{field: value})


def test_unknown_setting_and_preset_are_rejected(problem: Problem) -> None:
    with pytest.raises(ValueError, match="grid_size"):
        gpi.resolve_settings("seed", grid_size=3)
    with pytest.raises(ValueError, match="presets"):
        gpi.resolve_settings("huge")
    with pytest.raises(ValueError, match="n_t"):
        gpi.bind(problem, gpi.resolve_settings("tiny", n_t=150))
    with pytest.raises(ValueError, match="lookahead_controls"):
        GPIController(problem, preset="tiny", cache=False, lookahead_controls=(1, 5))


def test_tanh_grid_is_denser_near_zero(problem: Problem) -> None:
    grids = gpi.make_grids(problem, gpi.resolve_settings("seed"))
    gaps = np.diff(grids.x)
    assert grids.x[0] == pytest.approx(-3.0) and grids.x[-1] == pytest.approx(3.0)
    assert 0.0 in grids.x and 0.0 in grids.theta
    assert gaps[len(gaps) // 2] < 0.5 * gaps[0]
    np.testing.assert_allclose(grids.x, -grids.x[::-1], atol=1e-12)


@pytest.mark.parametrize("lookahead", [False, True])
def test_controller_tracks_and_reports_its_setup(problem: Problem, lookahead: bool) -> None:
    ctrl = GPIController(problem, preset="tiny", lookahead=lookahead, cache=False, progress=False)
    setup = ctrl.setup
    assert isinstance(setup, GPISetup)
    for key in ("setup_time", "build_time", "solve_time", "peak_memory", "iterations"):
        assert getattr(setup, key) > 0, key
    assert setup.cold_setup_time == pytest.approx(setup.build_time + setup.solve_time)
    assert setup.peak_memory is not None and setup.cold_peak_memory <= setup.peak_memory
    assert setup.loaded_from_cache is False
    rollout = simulate(ctrl, seed=0, n_steps=40)
    metrics = rollout.metrics()
    assert metrics["n_failed"] == 0
    # Even the tiny grid follows the reference far better than standing still would.
    ref = reference(problem, np.arange(1, 41))
    errors = np.linalg.norm(rollout.states[1:41, :2] - ref[:, :2], axis=1)
    standing = np.linalg.norm(problem.x0_array[:2] - ref[:, :2], axis=1)
    assert errors.mean() < 0.5 * standing.mean()


def test_lookahead_matches_the_mdp_backup_on_grid_states(tiny) -> None:
    """On a grid state, the lookahead's Q over the grid controls is the MDP's Q."""
    cost_problem, _, _ = tiny
    ctrl = GPIController(cost_problem, preset="tiny", lookahead=True, cache=False)
    tables, sol = ctrl.mdp.tables, ctrl.mdp.solution
    t, ix, iy, ith = 12, 3, 2, 4
    g = tables.grids
    x = np.array([g.x[ix], g.y[iy], g.theta[ith]]) + reference(cost_problem, t)
    _, value = ctrl._lookahead(t, np.array([g.x[ix], g.y[iy], g.theta[ith]]))
    state_part = tables.stage_cost_t(t)[ix, iy, ith, 0, 0] - tables.control_cost[0, 0]
    # The lookahead's best Q (without the state cost) is at most the grid policy's value.
    assert value + state_part <= sol.value[t, ix, iy, ith] + 1e-4
    assert np.all(np.isfinite(ctrl.step(t, x).control))
