"""The fast GPI solver and lookahead against straightforward references.

The references are independent of the code they check: a brute-force Bellman backup
over the joint transition rows, the previous solver (:mod:`mpc_zoo.gpi.reference_solver`), the
seed grid's policy as that solver computed it before the fast one replaced it
(``tests/golden/gpi_policy_tuned.npz``), and the previous per-candidate lookahead.
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from mpc_zoo import gpi
from mpc_zoo.controllers.base import ControllerError
from mpc_zoo.controllers.gpi import GPIController
from mpc_zoo.gpi import bellman, reference_solver
from mpc_zoo.model import Problem
from mpc_zoo.presets import COST_WEIGHTS, DEFAULT_PRESET
from mpc_zoo.references import Circle, Waypoints

SEED_GRID_POLICY = Path(__file__).parent / "golden" / "gpi_policy_tuned.npz"
"""The "tuned" preset's policy on the seed grid (100x21x21x10 states, 6x11 controls),
computed by the previous solver before the fast one replaced it."""


def _tables(problem: Problem, **settings: object) -> tuple[gpi.GPISettings, gpi.MDPTables]:
    cost_problem, bound = gpi.bind(problem, gpi.resolve_settings("tiny", **settings))
    return bound, gpi.build_tables(cost_problem, bound, progress=False)


def _brute_force_q(tables: gpi.MDPTables, t: int, v_next: np.ndarray) -> np.ndarray:
    """Q(e, u) at ``t`` from the joint transition rows, shape (x, y, theta, v, omega)."""
    _, nx, ny, nth = tables.shape
    nv, nw = tables.control_cost.shape
    grids = np.meshgrid(*(np.arange(n) for n in (nx, ny, nth, nv, nw)), indexing="ij")
    index, prob = gpi.transition_rows(tables, t, *grids)
    expected = np.sum(prob * v_next[index[..., 0], index[..., 1], index[..., 2]], axis=-1)
    return tables.stage_cost_t(t) + tables.gamma * expected


@pytest.mark.parametrize("rule", gpi.COLLISION_RULES)
@pytest.mark.parametrize("kernel", gpi.KERNELS)
def test_q_operator_is_the_bellman_backup(problem: Problem, rule: str, kernel: str) -> None:
    _, tables = _tables(problem, collision_rule=rule, kernel=kernel, collision_margin=0.3)
    op = bellman.QOperator(tables)
    _, nx, ny, nth = tables.shape
    nv, nw = tables.control_cost.shape
    rng = np.random.default_rng(3)
    for t in (0, 41, tables.n_t - 1):
        v_next = rng.uniform(0.0, 50.0, (nx, ny, nth))  # public layout (x, y, theta)
        q = op.q_values(t, np.ascontiguousarray(v_next.transpose(2, 1, 0)))
        fast = q.reshape(nth, nv, nw, ny, nx).transpose(4, 3, 0, 1, 2)
        fast = fast + op.state_cost[t].transpose(2, 1, 0)[..., None, None]
        # Under "forbid" the joint rows renormalise over the heading weights too, which
        # sum to one only to float32 precision; the solver divides by the position mass.
        rtol = 1e-6 if rule == "forbid" else 1e-12
        np.testing.assert_allclose(fast, _brute_force_q(tables, t, v_next), rtol=rtol, atol=1e-9)


@pytest.mark.parametrize("rule", gpi.COLLISION_RULES)
def test_backups_by_heading_chunks_equal_the_whole(problem, monkeypatch, rule: str) -> None:
    bound, tables = _tables(problem, collision_rule=rule, collision_margin=0.3)
    whole = gpi.solve(tables, bound, progress=False)
    op = bellman.QOperator(tables)
    assert op.chunks == [slice(0, op.n_theta)]  # the tiny grid fits in one chunk
    # Two headings per chunk: three chunks on the tiny grid.
    monkeypatch.setattr(bellman, "CHUNK_VALUES", 2 * op.n_controls * op.n_y * op.n_x)
    op = bellman.QOperator(tables)
    if rule == "cost":  # "forbid" computes its Q-values whole
        assert len(op.chunks) == 3
    v_next = np.random.default_rng(5).uniform(0.0, 50.0, op.state_shape[1:])
    chunks = [q for _, q in op.q_chunks(17, v_next)]
    np.testing.assert_allclose(np.concatenate(chunks), op.q_values(17, v_next), rtol=1e-14)
    chunked = gpi.solve(tables, bound, progress=False)
    np.testing.assert_array_equal(chunked.policy_v, whole.policy_v)
    np.testing.assert_array_equal(chunked.policy_w, whole.policy_w)
    np.testing.assert_allclose(chunked.value, whole.value, rtol=1e-12)


@pytest.mark.parametrize(
    "settings",
    [
        {"algorithm": "policy_iteration"},
        {"algorithm": "value_iteration"},
        {"algorithm": "policy_iteration", "collision_rule": "forbid", "collision_margin": 0.3},
        {"algorithm": "value_iteration", "kernel": "gaussian"},
        # An odd heading count and a wider heading stencil than the tiny preset's.
        {"algorithm": "policy_iteration", "n_theta": 7, "stencil": (3, 3, 3), "n_omega": 4},
    ],
)
def test_fast_solver_reaches_the_reference_solvers_policy(
    problem: Problem, settings: dict[str, object]
) -> None:
    bound, tables = _tables(problem, **settings)
    fast = gpi.solve(tables, bound, progress=False)
    reference = reference_solver.solve(tables, bound)
    assert fast.converged and reference.converged
    np.testing.assert_array_equal(fast.policy_v, reference.policy_v)
    np.testing.assert_array_equal(fast.policy_w, reference.policy_w)
    np.testing.assert_allclose(fast.value, reference.value, rtol=1e-9, atol=1e-8)


def test_seed_grid_policy_is_the_previous_solvers_to_the_last_action(problem: Problem) -> None:
    """The registered controllers' MDP: every one of its 441,000 actions unchanged."""
    mdp = gpi.load_or_solve(problem, gpi.resolve_settings("tuned"), cache=False, progress=False)
    with np.load(SEED_GRID_POLICY) as stored:
        expected_v, expected_w = stored["policy_v"], stored["policy_w"]
    assert mdp.solution.policy_v.shape == expected_v.shape == (100, 21, 21, 10)
    np.testing.assert_array_equal(mdp.solution.policy_v, expected_v)
    np.testing.assert_array_equal(mdp.solution.policy_w, expected_w)
    # Policy iteration ends on a stable policy: it is greedy for its own value.
    assert mdp.solution.converged and mdp.solution.residuals[-1] < 1e-6


def test_cyclic_windows_are_the_smallest_covering_ones() -> None:
    reach = np.array(
        [
            [True, False, False, False, False, True],  # wraps: {5, 0}
            [False, True, True, False, True, False],  # {1, 2, 4}: window 1..4
            [False, False, False, True, False, False],
        ]
    )
    start, width = bellman.cyclic_windows(reach)
    assert width == 4  # the widest row's window
    np.testing.assert_array_equal(start, [5, 1, 3])
    for row, s in zip(reach, start, strict=True):
        window = (s + np.arange(width)) % len(row)
        assert set(np.flatnonzero(row)) <= set(window.tolist())
    full, width = bellman.cyclic_windows(np.ones((1, 5), dtype=bool))
    assert width == 5 and full[0] == 0


@pytest.mark.parametrize(
    "settings",
    [
        {},  # x and y share grid, noise and stencil: one kernel call for both
        {"collision_rule": "forbid", "collision_margin": 0.3},
        {"n_y": 5, "stencil": (3, 2, 2)},  # a kernel call per axis
    ],
)
def test_separable_lookahead_equals_the_per_candidate_one(
    problem: Problem, settings: dict[str, Any]
) -> None:
    ctrl = GPIController(
        problem, preset="tiny", lookahead=True, cache=False, progress=False, **settings
    )
    assert ctrl._xy_together == ("n_y" not in settings)
    rng = np.random.default_rng(0)
    for t in rng.integers(0, 200, 25):
        e = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-math.pi, math.pi)])
        control, value = ctrl._lookahead(int(t), e)
        best, expected_value = reference_solver.per_candidate_lookahead(
            ctrl.mdp, ctrl.problem, ctrl._candidates, ctrl._candidate_cost, int(t), e
        )
        np.testing.assert_array_equal(control, ctrl._candidates[best])
        assert value == pytest.approx(expected_value, rel=1e-9)


def test_presets_are_scoped_and_weights_shared() -> None:
    assert GPIController.preset_names == tuple(gpi.PRESETS)
    assert DEFAULT_PRESET == "tuned" and gpi.resolve_settings() == gpi.PRESETS["tuned"]
    tuned = gpi.PRESETS["tuned"]
    weights = COST_WEIGHTS["tuned"]
    assert (tuned.Q, tuned.R, tuned.q, tuned.gamma) == (weights.Q, weights.R, weights.q, None)
    seed = gpi.PRESETS["seed"]
    assert (seed.Q, seed.R, seed.q, seed.gamma) == (None, None, None, None)
    ctrl = GPIController(preset="tiny", cache=False, progress=False)
    assert ctrl.settings.n_x == gpi.PRESETS["tiny"].n_x


def test_position_range_comes_from_the_map(problem: Problem) -> None:
    assert gpi.bind(problem, gpi.resolve_settings("tiny"))[1].position_range == 3.0
    wide = replace(problem, map_min=(-4.0, -2.0), map_max=(4.0, 2.0))
    _, bound = gpi.bind(wide, gpi.resolve_settings("tiny"))
    assert bound.position_range == 4.0
    assert gpi.make_grids(wide, bound).x[-1] == pytest.approx(4.0)
    # A setting still wins over the map.
    _, fixed = gpi.bind(wide, gpi.resolve_settings("tiny", position_range=2.5))
    assert fixed.position_range == 2.5


def test_any_periodic_reference_gets_its_own_mdp() -> None:
    circle = Problem(reference=Circle(center=(0.0, 0.0), radius=1.5, speed=0.5))
    period = circle.reference_period
    assert period is not None and period != 100
    ctrl = GPIController(circle, preset="tiny", cache=False, progress=False)
    assert ctrl.mdp.tables.n_t == period
    assert np.all(np.isfinite(ctrl.step(period + 3, np.array(circle.x0)).control))


def test_an_aperiodic_reference_is_refused() -> None:
    open_path = Problem(
        reference=Waypoints(points=((0.0, 0.0), (2.0, 0.0)), speed=0.5, closed=False)
    )
    assert open_path.reference_period is None
    with pytest.raises(ControllerError, match="periodic reference"):
        GPIController(open_path, preset="tiny", cache=False, progress=False)


def test_cold_figures_are_the_same_built_or_loaded(problem, tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("MPC_ZOO_CACHE", str(tmp_path))
    built = GPIController(problem, preset="tiny", progress=False).setup
    loaded = GPIController(problem, preset="tiny", progress=False).setup
    assert built.loaded_from_cache is False and loaded.loaded_from_cache is True
    assert loaded.build_time == 0.0 and loaded.solve_time == 0.0
    for key in ("cold_build_time", "cold_solve_time", "cold_setup_time", "cold_peak_memory"):
        assert getattr(built, key) > 0.0 and getattr(loaded, key) == getattr(built, key), key


def test_cold_figures_combine_cached_tables_with_a_new_solve(problem, tmp_path, monkeypatch):
    monkeypatch.setenv("MPC_ZOO_CACHE", str(tmp_path))
    settings = gpi.resolve_settings("tiny")
    first = gpi.load_or_solve(problem, settings, progress=False)
    # A solver setting: the tables come from the cache, the solution is computed now.
    again = gpi.load_or_solve(problem, replace(settings, tol=1e-9), progress=False)
    assert again.tables_cached and not again.solution_cached
    assert again.cold_build_time == first.cold_build_time and again.build_time == 0.0
    assert again.cold_solve_time == again.solve_time > 0.0
    assert again.cold_setup_time == again.cold_build_time + again.cold_solve_time
    build_peak = first.tables.build_peak_memory
    assert again.cold_peak_memory == max(build_peak, again.solution.solve_peak_memory)
