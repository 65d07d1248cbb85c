"""The heading-first solve of GPI's MDP against the reference one.

The heading-first operator is the reference operator's Bellman backup summed in another
order, so the two agree to rounding; its value iteration reaches the reference value
iteration's value to the tolerance and its policy; the thread count changes nothing; the
reference method is the solution every catalog row had before, keyed as before.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np
import pytest

import mpc_zoo.controllers as controllers
from mpc_zoo import gpi
from mpc_zoo.controllers.gpi import GPIController
from mpc_zoo.controllers.provisional import GPI_LOOKAHEAD_51_SPEC
from mpc_zoo.gpi import bellman, blas
from mpc_zoo.gpi.solver import GPISolveOptions, options_key, solve
from mpc_zoo.model import Problem

HEADING_FIRST = GPISolveOptions(method="heading-first")
POLICY_AGREEMENT = 0.999
"""The least share of states where the heading-first policy is the reference solve's."""


def _tables(problem: Problem, preset: str = "tiny", **settings: Any) -> tuple[Any, Any]:
    cost_problem, bound = gpi.bind(problem, gpi.resolve_settings(preset, **settings))
    return bound, gpi.build_tables(cost_problem, bound, progress=False)


@pytest.mark.parametrize("kernel", gpi.KERNELS)
def test_heading_first_backup_is_the_q_operators_minimum(problem: Problem, kernel: str) -> None:
    # An odd grid and a wide stencil: blocks of unequal rows, windows clipped at the ends.
    _, tables = _tables(problem, kernel=kernel, n_x=11, n_y=9, n_theta=7, stencil=(5, 3, 3))
    op, fast = bellman.QOperator(tables), bellman.HeadingFirstOperator(tables)
    work = fast.workspace()
    rng = np.random.default_rng(5)
    for t in (0, 17, tables.n_t - 1):
        v_next = rng.uniform(0.0, 80.0, (op.n_theta, op.n_y, op.n_x))
        best = np.empty((op.n_theta, op.n_y * op.n_x))
        policy = np.empty(best.shape, dtype=np.uint16)
        fast.backup(t, v_next, range(op.n_theta), work, best, policy)
        q = op.q_values(t, v_next)  # (th, u, y x)
        np.testing.assert_allclose(best, q.min(axis=1), rtol=1e-13, atol=1e-12)
        chosen = np.take_along_axis(q, policy[:, None].astype(np.intp), axis=1)[:, 0]
        np.testing.assert_allclose(chosen, q.min(axis=1), rtol=1e-13, atol=1e-12)


def test_heading_first_reaches_the_reference_value_iteration(problem: Problem) -> None:
    bound, tables = _tables(problem, collision_margin=0.3)
    reference = solve(tables, bound)
    fast = solve(tables, bound, options=HEADING_FIRST)
    assert fast.converged and fast.residuals[-1] < bound.tol
    np.testing.assert_allclose(fast.value, reference.value, rtol=0.0, atol=10 * bound.tol)
    # The two sum in other orders: where two controls tie to rounding, another CPU may
    # pick the other one, so the policies agree almost everywhere, not to the last state.
    same = (fast.policy_v == reference.policy_v) & (fast.policy_w == reference.policy_w)
    assert same.mean() >= POLICY_AGREEMENT, f"policies agree on {same.mean():.4%} of the states"
    assert gpi.bellman_residual(tables, fast.value) < 10 * bound.tol


def test_the_solution_is_the_same_on_any_number_of_threads(problem: Problem) -> None:
    bound, tables = _tables(problem)
    one = solve(tables, bound, options=HEADING_FIRST)
    three = solve(tables, bound, options=replace(HEADING_FIRST, workers=3))
    np.testing.assert_array_equal(one.value, three.value)
    np.testing.assert_array_equal(one.policy_v, three.policy_v)
    np.testing.assert_array_equal(one.policy_w, three.policy_w)
    assert one.residuals == three.residuals


def test_the_sweep_cap_still_gives_a_policy(problem: Problem) -> None:
    bound, tables = _tables(problem, max_iterations=2)
    capped = solve(tables, bound, options=HEADING_FIRST)
    assert not capped.converged and capped.value_sweeps == 2
    greedy = gpi.solve(tables, replace(bound, max_iterations=2))  # the same two sweeps
    np.testing.assert_allclose(capped.value, greedy.value, rtol=1e-12)


def test_the_reference_method_keeps_its_solution_and_its_key(problem: Problem) -> None:
    bound, tables = _tables(problem)
    default = solve(tables, bound)
    named = solve(tables, bound, options=GPISolveOptions())
    np.testing.assert_array_equal(default.value, named.value)
    np.testing.assert_array_equal(default.policy_v, named.policy_v)
    key = gpi.cache_key(problem, bound, "solution")
    assert options_key(key, None) == key == options_key(key, GPISolveOptions())
    fast_key = options_key(key, HEADING_FIRST)
    assert fast_key != key and fast_key == options_key(key, replace(HEADING_FIRST, workers=2))


def test_the_cache_keeps_the_methods_apart(problem: Problem, tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("MPC_ZOO_CACHE", str(tmp_path))
    settings = gpi.resolve_settings("tiny")
    reference = gpi.load_or_solve(problem, settings, progress=False)
    fast = gpi.load_or_solve(problem, settings, progress=False, options=HEADING_FIRST)
    assert fast.tables_cached and not fast.solution_cached  # the tables are shared
    again = gpi.load_or_solve(problem, settings, progress=False, options=HEADING_FIRST)
    assert again.solution_cached
    np.testing.assert_array_equal(again.solution.value, fast.solution.value)
    plain = gpi.load_or_solve(problem, settings, progress=False)
    np.testing.assert_array_equal(plain.solution.value, reference.solution.value)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"method": "fastest"}, "method"),
        ({"workers": 0}, "workers"),
        ({"workers": 65}, "workers"),
        ({"workers": 1.5}, "workers"),
        ({"workers": True}, "workers"),
        ({"workers": "2"}, "workers"),
        ({"method": "reference", "workers": 2}, "workers"),
    ],
)
def test_bad_solve_options_name_the_field(kwargs: dict[str, Any], field: str) -> None:
    with pytest.raises(ValueError, match=field):
        GPISolveOptions(**kwargs)


@pytest.mark.parametrize(
    ("setting", "value"), [("algorithm", "policy_iteration"), ("collision_rule", "forbid")]
)
def test_settings_the_heading_first_solve_cannot_take_are_named(
    problem: Problem, setting: str, value: str
) -> None:
    bound, tables = _tables(problem, **{setting: value})
    with pytest.raises(ValueError, match=setting):
        solve(tables, bound, options=HEADING_FIRST)
    with pytest.raises(ValueError, match=setting):  # before any table is built
        GPIController(problem, preset="tiny", solve_method="heading-first", **{setting: value})


def test_the_controller_takes_the_solve_options(problem: Problem) -> None:
    with pytest.raises(ValueError, match="method"):
        GPIController(problem, preset="tiny", cache=False, solve_method="nope")
    ctrl = GPIController(
        problem,
        preset="tiny",
        cache=False,
        progress=False,
        lookahead=True,
        solve_method="heading-first",
        solve_workers=2,
    )
    assert ctrl.solve_options == GPISolveOptions("heading-first", 2)
    reference = GPIController(problem, preset="tiny", cache=False, progress=False)
    assert reference.solve_options == GPISolveOptions()
    np.testing.assert_allclose(
        ctrl.mdp.solution.value, reference.mdp.solution.value, rtol=0.0, atol=1e-5
    )


def test_the_provisional_row_is_the_51_grid_solved_heading_first() -> None:
    spec = controllers.spec(GPI_LOOKAHEAD_51_SPEC.name)
    settings = gpi.resolve_settings(
        **{k: v for k, v in spec.settings.items() if k in {"preset", "n_x", "n_y", "n_theta"}}
    )
    assert (settings.n_x, settings.n_y, settings.n_theta) == (51, 51, 30)
    assert spec.settings["solve_method"] == "heading-first" and spec.settings["lookahead"]
    # Its test settings are the tiny grid whole: none of the row's sizes left over it.
    tiny = gpi.PRESETS["tiny"]
    test = spec.test_settings
    assert (test["n_x"], test["n_y"], test["n_theta"]) == (tiny.n_x, tiny.n_y, tiny.n_theta)


def test_blas_threads_are_restored() -> None:
    before = blas.blas_thread_count()
    with blas.blas_threads(1):
        assert blas.blas_thread_count() in (None, 1)
    assert blas.blas_thread_count() == before
    with pytest.raises(ValueError, match="count"), blas.blas_threads(0):
        pass
