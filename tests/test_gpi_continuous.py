"""Continuous-value GPI: settings, quadrature, value iteration, policy and controller."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

import mpc_zoo.controllers as controllers
from mpc_zoo.controllers.gpi_continuous import GPIContinuousController, GPIContinuousOptions
from mpc_zoo.controllers.provisional import GPI_CONTINUOUS_SPEC
from mpc_zoo.gpi.continuous import (
    ContinuousGPISettings,
    ContinuousLookahead,
    axis_stencil,
    bellman_residual_continuous,
    bind_continuous,
    build_continuous_tables,
    continuous_grids,
    gauss_hermite,
    load_or_solve_continuous,
    resolve_continuous,
    solve_continuous,
    stencil_width,
)
from mpc_zoo.gpi.continuous.collision import UnsafeSet
from mpc_zoo.model import (
    Problem,
    error_state,
    error_step,
    in_collision,
    outside_map,
    reference,
    step,
    wrap_angle,
)
from mpc_zoo.simulate import simulate

GPI_CONTINUOUS = GPI_CONTINUOUS_SPEC.name


@pytest.mark.parametrize(
    ("overrides", "field"),
    [
        ({"n_x": 1}, "n_x"),
        ({"n_theta": 2.0}, "n_theta"),
        ({"n_v": True}, "n_v"),
        ({"quadrature": "simpson"}, "quadrature"),
        ({"quadrature_points": (0, 3, 1)}, "quadrature_points"),
        ({"quadrature_points": (3, 3)}, "quadrature_points"),
        ({"quadrature_points": (3, 3, 1.5)}, "quadrature_points"),
        ({"position_range": -1.0}, "position_range"),
        ({"position_concentration": 0.0}, "position_concentration"),
        ({"collision_margin": -0.1}, "collision_margin"),
        ({"collision_rule": "forbid"}, "collision_rule"),
        ({"collision_cost": float("nan")}, "collision_cost"),
        ({"gamma": 1.0}, "gamma"),
        ({"Q": ((1.0, 0.0),)}, "Q"),
        ({"q": 0.0}, "q"),
        ({"tol": 0.0}, "tol"),
        ({"max_sweeps": 0}, "max_sweeps"),
        ({"n_v": 100, "n_omega": 100}, "n_v * n_omega"),
    ],
)
def test_bad_settings_name_the_field(overrides: dict[str, object], field: str) -> None:
    with pytest.raises(ValueError, match=field.replace("*", r"\*")):
        ContinuousGPISettings(**overrides)  # type: ignore[arg-type]


def test_unknown_preset_and_field_are_named() -> None:
    with pytest.raises(ValueError, match="unknown preset 'nope'"):
        resolve_continuous("nope")
    with pytest.raises(ValueError, match="stencil"):
        resolve_continuous("tiny", stencil=(3, 3, 3))


def test_bad_options_name_the_field() -> None:
    with pytest.raises(ValueError, match="candidates"):
        GPIContinuousOptions(candidates=(1, 5))
    with pytest.raises(ValueError, match="search_rounds"):
        GPIContinuousOptions(search_rounds=-1)
    with pytest.raises(ValueError, match="search_lattice"):
        GPIContinuousOptions(search_lattice=8)
    with pytest.raises(ValueError, match="search_lattice"):
        GPIContinuousOptions(search_lattice=1)


def test_aperiodic_reference_is_refused() -> None:
    problem = Problem(dt=0.3)  # 50 s is not a whole number of steps
    assert problem.reference_period is None
    with pytest.raises(ValueError, match="periodic"):
        bind_continuous(problem, resolve_continuous("tiny"))
    controllers.register(GPI_CONTINUOUS_SPEC, overwrite=True)
    with pytest.raises(controllers.ControllerError, match="periodic"):
        controllers.make(GPI_CONTINUOUS, problem=problem, **GPI_CONTINUOUS_SPEC.test_settings)


def _interpolant(nodes: list[np.ndarray], values: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Multilinear interpolation written out: bounded x and y clipped to the grid, the
    heading wrapped (periodic, nodes in [-pi, pi))."""
    weights = []
    for axis, grid in enumerate(nodes):
        p = points[:, axis]
        n = len(grid)
        if axis == 2:
            ext = np.concatenate([grid - 2 * math.pi, grid, grid + 2 * math.pi])
            p = wrap_angle(p)
            lower = np.searchsorted(ext, p, side="right") - 1
            frac = (p - ext[lower]) / (ext[lower + 1] - ext[lower])
            lo, hi = np.mod(lower, n), np.mod(lower + 1, n)
        else:
            p = np.clip(p, grid[0], grid[-1])
            lo = np.clip(np.searchsorted(grid, p, side="right") - 1, 0, n - 2)
            hi = lo + 1
            frac = (p - grid[lo]) / (grid[hi] - grid[lo])
        weights.append(((lo, 1.0 - frac), (hi, frac)))
    total = np.zeros(len(points))
    for ix, wx in weights[0]:
        for iy, wy in weights[1]:
            for it, wt in weights[2]:
                total += wx * wy * wt * values[ix, iy, it]
    return total


def test_quadrature_expectation_matches_monte_carlo() -> None:
    rng = np.random.default_rng(3)
    theta = np.sort(rng.uniform(-math.pi, math.pi, 5))
    nodes = [np.sort(rng.uniform(-1.0, 1.0, 7)), np.sort(rng.uniform(-1.0, 1.0, 6)), theta]
    values = rng.normal(size=(7, 6, 5))
    sigma = np.array([0.3, 0.2, 0.5])
    mean = np.array([0.1, -0.3, 3.0])  # the heading's noise wraps across pi
    stencils = []
    for axis in range(3):
        z, c = gauss_hermite(24)
        width = stencil_width(nodes[axis], float(sigma[axis]), z, axis == 2)
        index, weight = axis_stencil(
            nodes[axis], mean[axis], float(sigma[axis]), z, c, axis == 2, width
        )
        np.testing.assert_allclose(weight.sum(), 1.0, atol=1e-12)
        stencils.append((index, weight))
    (ix, wx), (iy, wy), (it, wt) = stencils
    expected = float(np.einsum("i,j,k,ijk->", wx, wy, wt, values[np.ix_(ix, iy, it)]))
    samples = mean + sigma * rng.standard_normal((400_000, 3))
    draws = _interpolant(nodes, values, samples)
    error = draws.std() / math.sqrt(draws.size)
    # The rule integrates the interpolant's kinks approximately: a bound at 2 % of the
    # values' scale (standard normal) on top of the sampling error.
    assert abs(expected - draws.mean()) < 4.0 * error + 0.02


def test_one_point_rule_is_the_interpolant() -> None:
    rng = np.random.default_rng(4)
    theta = np.sort(rng.uniform(-math.pi, math.pi, 6))
    z, c = gauss_hermite(1)
    width = stencil_width(theta, 0.0, z, True)
    means = rng.uniform(-4.0, 4.0, 50)
    index, weight = axis_stencil(theta, means, 0.0, z, c, True, width)
    values = rng.normal(size=6)
    got = np.sum(weight * values[index], axis=-1)
    ext = np.concatenate([theta - 2 * math.pi, theta, theta + 2 * math.pi])
    want = np.interp(wrap_angle(means), ext, np.tile(values, 3))
    np.testing.assert_allclose(got, want, atol=1e-12)


def test_heading_stencil_is_periodic() -> None:
    theta = continuous_grids(*bind_continuous(Problem(), resolve_continuous("tiny"))).theta
    z, c = gauss_hermite(5)
    width = stencil_width(theta, 0.2, z, True)
    means = np.linspace(-math.pi, math.pi, 13)
    values = np.random.default_rng(5).normal(size=len(theta))
    read = []
    for shift in (0.0, 2 * math.pi, -4 * math.pi):
        index, weight = axis_stencil(theta, means + shift, 0.2, z, c, True, width)
        assert np.all((index >= 0) & (index < len(theta)))
        read.append(np.sum(weight * values[index], axis=-1))
    np.testing.assert_allclose(read[1], read[0], atol=1e-9)
    np.testing.assert_allclose(read[2], read[0], atol=1e-9)
    # Either side of the wrap reads the same value (the interpolant is continuous there).
    index, weight = axis_stencil(
        theta, np.array([math.pi - 1e-9, -math.pi]), 0.2, z, c, True, width
    )
    both = np.sum(weight * values[index], axis=-1)
    np.testing.assert_allclose(both[0], both[1], atol=1e-6)


@pytest.fixture(scope="module")
def tiny_solution() -> tuple[Problem, ContinuousGPISettings, object, object]:
    cost_problem, bound = bind_continuous(Problem(), resolve_continuous("tiny"))
    solution, tables = solve_continuous(cost_problem, bound)
    return cost_problem, bound, solution, tables


def test_value_iteration_converges(tiny_solution: tuple) -> None:
    cost_problem, bound, solution, backup = tiny_solution
    assert solution.converged
    rate = cost_problem.gamma**bound.n_t
    assert solution.residuals[-1] * rate / (1.0 - rate) < bound.tol
    assert np.all(np.isfinite(solution.value))
    # One Jacobi backup of the converged value moves it by little more than the tolerance.
    assert bellman_residual_continuous(backup, solution.value) < 10.0 * bound.tol
    assert solution.value.shape == (100, 7, 7, 6)
    # The value is at least the state cost (every stage cost is >= 0).
    assert np.all(solution.value >= -1e-9)


def test_every_stencil_row_sums_to_one(tiny_solution: tuple) -> None:
    cost_problem, bound, _, _ = tiny_solution
    tables = build_continuous_tables(cost_problem, bound)
    for weights in (tables.x_weight, tables.y_weight, tables.theta_weight):
        np.testing.assert_allclose(weights.sum(axis=-1), 1.0, atol=1e-5)
        assert np.all(weights >= 0.0)


def test_local_solve_never_worse_and_inside_box(tiny_solution: tuple) -> None:
    cost_problem, bound, solution, _ = tiny_solution
    policy = ContinuousLookahead(cost_problem, bound, solution, (5, 7), rounds=3, lattice=5)
    grid_only = ContinuousLookahead(cost_problem, bound, solution, (5, 7), rounds=0)
    rng = np.random.default_rng(6)
    lo, hi = cost_problem.u_lower, cost_problem.u_upper
    for _ in range(40):
        t = int(rng.integers(0, 200))
        e = np.array([rng.normal(0, 0.3), rng.normal(0, 0.3), rng.uniform(-math.pi, math.pi)])
        result = policy.solve(t, e)
        start = grid_only.solve(t, e)
        # Never worse by the rule: no more violation, and no higher value at as little.
        assert result.violation <= start.violation + 1e-12
        if result.violation >= start.violation - 1e-9:
            assert result.value <= start.value + 1e-12
        assert result.grid_value == pytest.approx(start.value, abs=1e-12)
        assert np.all(result.control >= lo) and np.all(result.control <= hi)
        affine = policy.affine_means(t, e)
        q = policy.q_values(t, affine, result.control[:1], result.control[1:])
        assert float(q[0, 0]) == pytest.approx(result.value, rel=1e-12, abs=1e-12)


def test_collision_probability_is_the_rule_at_its_points() -> None:
    problem = Problem()
    rules = [gauss_hermite(5), gauss_hermite(4)]
    unsafe = UnsafeSet(problem, 0.1, rules)
    rng = np.random.default_rng(7)
    # Means near the obstacles' inflated edges, near the map's edges, far away and beyond.
    centres = problem.obstacle_centers
    angle = rng.uniform(0, 2 * math.pi, 40)
    radius = 0.6 + rng.uniform(-0.15, 0.15, 40)
    near_obstacle = centres[rng.integers(0, 2, 40)] + radius[:, None] * np.stack(
        [np.cos(angle), np.sin(angle)], axis=-1
    )
    near_edge = np.stack([rng.uniform(2.8, 3.2, 20), rng.uniform(-3.5, 3.5, 20)], axis=-1)
    far = np.array([[0.0, 0.0], [2.0, -1.0], [5.0, 5.0], [-2.0, -2.0]])
    means = np.concatenate([near_obstacle, near_edge, far])
    got = unsafe.probability(means[:, 0], means[:, 1])
    (zx, cx), (zy, cy) = rules
    sx, sy = problem.sigma[0], problem.sigma[1]
    want = np.zeros(len(means))
    for i, (mx, my) in enumerate(means):
        for a in range(len(zx)):
            for b in range(len(zy)):
                point = np.array([mx + sx * zx[a], my + sy * zy[b]])
                bad = bool(in_collision(problem, point, 0.1)) or bool(outside_map(problem, point))
                want[i] += cx[a] * cy[b] * bad
    np.testing.assert_allclose(got, want, atol=1e-12)
    assert got[-4] == 0.0 and got[-2] == pytest.approx(1.0) and got[-1] == pytest.approx(1.0)


def test_violation_is_the_depth_in_the_unsafe_set() -> None:
    problem = Problem()
    unsafe = UnsafeSet(problem, 0.1, [gauss_hermite(5), gauss_hermite(5)])
    # C2 at (1, 2), radius 0.5: inflated 0.6. Outside, on the inflated edge, in the
    # margin, in the obstacle, at its centre; beyond the map's edge (3) by 0.25.
    x = np.array([1.0, 1.6, 1.55, 1.2, 1.0, 3.25, 0.0])
    y = np.array([3.0, 2.0, 2.0, 2.0, 2.0, 0.0, 0.0])
    want = np.array([0.0, 0.0, 0.05, 0.4, 0.6, 0.25, 0.0])
    np.testing.assert_allclose(unsafe.violation(x, y), want, atol=1e-12)


def test_backups_shut_only_the_speeds_of_more_violation(tiny_solution: tuple) -> None:
    cost_problem, bound, solution, backup = tiny_solution
    table = backup.collision  # (n_t, n_theta, n_v, n_y n_x)
    shut = np.isinf(table)
    assert shut.any() and not np.all(shut, axis=2).any()  # some speed always admissible
    grids = solution.grids
    unsafe = UnsafeSet(cost_problem, bound.collision_margin, [gauss_hermite(3)] * 2)
    t, ith = 40, 2
    # The table's states in its (y, x) order, x varying fastest.
    e = np.stack(np.meshgrid(grids.x, grids.y, indexing="xy"), axis=-1).reshape(-1, 2)
    states = np.column_stack([e, np.full(len(e), grids.theta[ith])])
    ref = reference(cost_problem, t + 1)
    depths = np.empty((len(grids.v), len(e)))
    for iv, v in enumerate(grids.v):
        means = error_step(cost_problem, t, states, np.array([v, 0.0]))
        depths[iv] = unsafe.violation(means[:, 0] + ref[0], means[:, 1] + ref[1])
    least = depths.min(axis=0)
    np.testing.assert_array_equal(shut[t, ith], depths > least + 1e-9)


def test_lookahead_never_drives_into_an_obstacle_it_can_stay_out_of(
    tiny_solution: tuple,
) -> None:
    cost_problem, bound, solution, _ = tiny_solution
    policy = ContinuousLookahead(cost_problem, bound, solution, (6, 11), rounds=2)
    speeds = np.linspace(0.0, 1.0, 401)
    rng = np.random.default_rng(8)
    checked = 0
    for _ in range(200):
        # States around C2 (1, 2) within the inflated obstacle's band and near it,
        # headings at random: many face the obstacle.
        t = int(rng.integers(0, 100))
        angle, radius = rng.uniform(0, 2 * math.pi), rng.uniform(0.52, 0.9)
        heading = rng.uniform(-math.pi, math.pi)
        x = np.array([1.0 + radius * math.cos(angle), 2.0 + radius * math.sin(angle), heading])
        e = error_state(cost_problem, t, x)
        result = policy.solve(t, e)
        affine = policy.affine_means(t, e)
        depth = policy.violations(affine, speeds)
        # The chosen control's mean is as far out of the unsafe set as any speed's
        # (the lattice resolves the speed finely, so within a small fraction of it).
        assert result.violation <= depth.min() + 0.01
        mean = step(cost_problem, x, result.control, np.zeros(3))
        got = float(policy.unsafe.violation(mean[0], mean[1]))
        assert got == pytest.approx(result.violation, abs=1e-9)
        checked += int(depth.max() > 0.0)
    assert checked > 20  # the states did put unsafe speeds on the table


def test_state_rule_solves_too() -> None:
    settings = resolve_continuous("tiny", collision_rule="state")
    cost_problem, bound = bind_continuous(Problem(), settings)
    solution, backup = solve_continuous(cost_problem, bound)
    assert solution.converged and backup.collision is not None
    # No collision charge under "state": the table only shuts the inadmissible speeds.
    assert set(np.unique(backup.collision)) <= {0.0, np.inf}
    assert bellman_residual_continuous(backup, solution.value) < 10.0 * bound.tol


def test_cache_round_trip(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MPC_ZOO_CACHE", str(tmp_path))
    settings = resolve_continuous("tiny")
    first = load_or_solve_continuous(Problem(), settings, cache=True)
    second = load_or_solve_continuous(Problem(), settings, cache=True)
    assert not first.cached and second.cached
    np.testing.assert_array_equal(first.solution.value, second.solution.value)
    # A damaged entry is rebuilt, never trusted.
    for path in tmp_path.glob("gpi-continuous-*.npz"):
        path.write_bytes(b"damaged")
    third = load_or_solve_continuous(Problem(), settings, cache=True)
    assert not third.cached
    np.testing.assert_allclose(third.solution.value, first.solution.value)


def test_controller_closed_loop_through_the_contract() -> None:
    controllers.register(GPI_CONTINUOUS_SPEC, overwrite=True)
    controller = controllers.make(
        GPI_CONTINUOUS, problem=Problem(), **GPI_CONTINUOUS_SPEC.test_settings
    )
    assert isinstance(controller, GPIContinuousController)
    assert controllers.spec(GPI_CONTINUOUS).needs_periodic_reference
    rollout = simulate(controller, seed=1, n_steps=25)
    assert np.all(np.isfinite(rollout.controls))
    assert np.all(rollout.controls >= controller.problem.u_lower)
    assert np.all(rollout.controls <= controller.problem.u_upper)
    assert all(r.status == "ok" for r in rollout.results)
    assert all(r.build_time + r.solve_time <= r.step_time for r in rollout.results)
    assert controller.setup.value_sweeps >= 1
    assert not controller.setup.loaded_from_cache
    # The course loop's call.
    u = controller(0, np.array([1.5, 0.0, math.pi / 2]), np.zeros(3))
    assert u.shape == (2,) and np.all(np.isfinite(u))


def test_benchmark_refuses_bad_arguments(capsys: pytest.CaptureFixture[str]) -> None:
    from studies import bench_gpi_continuous as bench

    with pytest.raises(SystemExit) as exit_info:
        bench.main(["--seeds", "1"])
    assert exit_info.value.code == 2
    assert "--seeds must be >= 2" in capsys.readouterr().err
