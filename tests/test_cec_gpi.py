"""cec-gpi (mpc_zoo.controllers.nlp.cec_gpi): its options refuse bad values by name, the
value spline equals the table at the grid's nodes and is periodic and smooth in the
heading, the NLP with the value runs a closed loop through the controller contract on the
tiny GPI grid, and a reference that never repeats is refused."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

casadi = pytest.importorskip("casadi")
pytest.importorskip("scipy")

import mpc_zoo.controllers as controllers  # noqa: E402
from mpc_zoo import gpi  # noqa: E402
from mpc_zoo.controllers.base import ControllerError, Status  # noqa: E402
from mpc_zoo.controllers.nlp.cec_gpi import CECGPIController, CECGPIOptions  # noqa: E402
from mpc_zoo.controllers.nlp.terminal_value import (  # noqa: E402
    TerminalValue,
    continuation_table,
    smooth_clip,
)
from mpc_zoo.controllers.provisional import CEC_GPI_SPEC  # noqa: E402
from mpc_zoo.model import Problem  # noqa: E402
from mpc_zoo.simulate import simulate  # noqa: E402

NODE_TOL = 1e-8
"""How close the spline is to the table at a node (the fit is a linear solve: 1e-12
relative here; the clip moves an interior node by far less)."""
CEC_GPI = CEC_GPI_SPEC.name
FAST: dict[str, Any] = dict(CEC_GPI_SPEC.test_settings)


@pytest.fixture(scope="module")
def problem() -> Problem:
    return Problem()


@pytest.fixture(scope="module")
def tiny_mdp(problem: Problem) -> gpi.SolvedMDP:
    return gpi.load_or_solve(problem, gpi.resolve_settings("tiny"), cache=False, progress=False)


@pytest.fixture(scope="module")
def controller(problem: Problem) -> controllers.Controller:
    controllers.register(CEC_GPI_SPEC, overwrite=True)
    return controllers.make(CEC_GPI, problem=problem, **FAST)


# -- options ---------------------------------------------------------------------------
@pytest.mark.parametrize("horizon", [2, 9, 0, 2.5, True])
def test_a_horizon_outside_3_to_8_is_refused_by_name(horizon: object) -> None:
    with pytest.raises(ValueError, match="horizon"):
        CECGPIOptions(horizon=horizon)  # type: ignore[arg-type]


@pytest.mark.parametrize("horizon", [3, 8])
def test_the_horizon_bounds_are_accepted(horizon: int) -> None:
    assert CECGPIOptions(horizon=horizon).horizon == horizon


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"interpolant": "quintic"}, "interpolant"),
        ({"gpi_preset": "nope"}, "nope"),
        ({"gpi_settings": {"n_q": 3}}, "n_q"),
        ({"gpi_settings": [("n_x", 3)]}, "gpi_settings"),
        ({"cache": "yes"}, "cache"),
        ({"progress": 1}, "progress"),
    ],
)
def test_bad_options_are_refused_by_name(changes: dict[str, object], field: str) -> None:
    with pytest.raises(ValueError, match=field):
        CECGPIOptions(**changes)  # type: ignore[arg-type]


def test_the_options_are_frozen() -> None:
    options = CECGPIOptions()
    with pytest.raises(AttributeError):
        options.horizon = 4  # type: ignore[misc]


@pytest.mark.parametrize("weight", ["Q", "q", "gamma", "terminal_weight"])
def test_weights_come_from_the_mdp_not_the_cec_settings(problem: Problem, weight: str) -> None:
    overrides: dict[str, Any] = {**FAST, weight: 1.0}
    with pytest.raises(ValueError, match="gpi_settings"):
        CECGPIController(problem, **overrides)


def test_the_cubic_fit_names_a_grid_too_small(problem: Problem) -> None:
    mdp = gpi.load_or_solve(
        problem, gpi.resolve_settings("tiny", n_x=3), cache=False, progress=False
    )
    with pytest.raises(ValueError, match="n_x"):
        TerminalValue.from_mdp(mdp, "cubic", 5)


# -- the value spline --------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["cubic", "linear"])
def test_the_spline_equals_the_table_at_interior_nodes(tiny_mdp: gpi.SolvedMDP, kind: str) -> None:
    grids = tiny_mdp.tables.grids
    table = continuation_table(tiny_mdp.solution.value, grids, tiny_mdp.problem)
    evaluate = TerminalValue.from_mdp(tiny_mdp, kind, 5).evaluator()
    # the outermost position nodes are where the clip saturates, so only the interior
    for k in range(0, table.shape[0], 7):
        for ix in range(1, len(grids.x) - 1):
            for iy in range(1, len(grids.y) - 1):
                for ith, theta in enumerate(grids.theta):
                    value = float(evaluate(k, [grids.x[ix], grids.y[iy], theta]))
                    assert value == pytest.approx(table[k, ix, iy, ith], abs=NODE_TOL)


def test_the_continuation_is_the_value_less_the_state_cost(tiny_mdp: gpi.SolvedMDP) -> None:
    grids = tiny_mdp.tables.grids
    table = continuation_table(tiny_mdp.solution.value, grids, tiny_mdp.problem)
    e = np.array([grids.x[2], grids.y[4], grids.theta[1]])
    own = tiny_mdp.problem.Q_matrix[0, 0] * e[0] ** 2 + tiny_mdp.problem.Q_matrix[1, 1] * e[1] ** 2
    own += tiny_mdp.problem.q * (1.0 - math.cos(e[2])) ** 2
    assert table[3, 2, 4, 1] + own == pytest.approx(tiny_mdp.solution.value[3, 2, 4, 1])


@pytest.mark.parametrize("kind", ["cubic", "linear"])
def test_the_spline_is_periodic_in_the_heading(tiny_mdp: gpi.SolvedMDP, kind: str) -> None:
    evaluate = TerminalValue.from_mdp(tiny_mdp, kind, 5).evaluator()
    for theta in np.linspace(-7.0, 7.0, 29):
        for turns in (-1, 1, 2):
            here = float(evaluate(4, [0.03, -0.07, theta]))
            there = float(evaluate(4, [0.03, -0.07, theta + 2.0 * math.pi * turns]))
            assert there == pytest.approx(here, rel=1e-9, abs=1e-9)


def test_the_cubic_spline_is_smooth_across_the_heading_wrap(tiny_mdp: gpi.SolvedMDP) -> None:
    term = TerminalValue.from_mdp(tiny_mdp, "cubic", 5)
    e = casadi.SX.sym("e", 3)
    value = term.continuation_symbolic(e, 2.0)
    gradient = casadi.Function("g", [e], [casadi.gradient(value, e)])
    hessian = casadi.Function("h", [e], [casadi.hessian(value, e)[0]])
    # the wrap sits half a period from the first heading node
    wrap = term.heading_start + math.pi + math.pi
    eps = 1e-6
    below = np.array([0.02, 0.05, wrap - eps])
    above = np.array([0.02, 0.05, wrap + eps])
    np.testing.assert_allclose(gradient(below), gradient(above), atol=1e-4)
    np.testing.assert_allclose(hessian(below), hessian(above), rtol=1e-3, atol=1e-3)


def test_the_clip_is_the_identity_inside_and_saturates_outside() -> None:
    x = casadi.SX.sym("x")
    clip = casadi.Function("clip", [x], [smooth_clip(x, -3.0, 3.0, 20.0)])
    for inside in (-2.0, -0.3, 0.0, 0.7, 2.0):
        # exp(-20 d) / 20 from the identity at a distance d >= 1 from an edge
        assert float(clip(inside)) == pytest.approx(inside, abs=1e-9)
    values = [float(clip(v)) for v in np.linspace(-50.0, 50.0, 201)]
    assert all(-3.0 <= v <= 3.0 for v in values)  # the ends in floats far outside
    assert np.all(np.diff(values) >= 0.0)


# -- the controller ----------------------------------------------------------------------
def test_the_nlp_takes_the_mdp_weights_with_the_stage_discount(
    controller: controllers.Controller,
) -> None:
    assert isinstance(controller, CECGPIController) and controller.mdp is not None
    costs = controller.mdp.problem
    gamma = costs.gamma
    settings = controller.settings
    assert settings.horizon == 5 and settings.terminal_weight == 0.0
    np.testing.assert_allclose(np.asarray(settings.Q), gamma * costs.Q_matrix)
    assert settings.q == pytest.approx(gamma * costs.q)
    np.testing.assert_allclose(np.asarray(settings.R), costs.R_matrix)
    assert settings.gamma == pytest.approx(gamma)


def test_the_row_solves_its_mdp_with_the_lower_collision_cost(
    controller: controllers.Controller,
) -> None:
    # the NLP keeps its own margins; GPI's 100 per unsafe step would count them twice
    assert isinstance(controller, CECGPIController) and controller.mdp is not None
    assert CEC_GPI_SPEC.settings["gpi_settings"] == {"collision_cost": 30.0}
    assert controller.mdp.settings.collision_cost == 30.0
    assert gpi.resolve_settings("fine").collision_cost == 100.0


def test_a_short_closed_loop_stays_finite_and_inside_the_box(
    controller: controllers.Controller, problem: Problem
) -> None:
    rollout = simulate(controller, problem=problem, seed=3, n_steps=25)
    frame = rollout.to_frame()
    controls = rollout.controls
    assert controls.shape == (25, 2)
    assert np.all(np.isfinite(controls))
    assert np.all(controls >= problem.u_lower - 1e-9)
    assert np.all(controls <= problem.u_upper + 1e-9)
    assert (frame["status"] == Status.OK.value).mean() >= 0.9


def test_each_step_writes_the_value_time_index(
    controller: controllers.Controller, problem: Problem
) -> None:
    assert isinstance(controller, CECGPIController)
    controller.reset()
    assert problem.reference_period is not None
    t = problem.reference_period - 2  # x_T's time index wraps past the period
    controller.step(t, problem.x0_array)
    built = controller._built
    assert built is not None and controller.mdp is not None
    n_t = controller.mdp.tables.n_t
    assert built.call.p.size == 3 + 3 * 5 + 1
    assert built.call.p[-1] == (t + 5) % n_t


def test_a_second_controller_reuses_the_nlp_and_steps_as_the_first(
    controller: controllers.Controller, problem: Problem
) -> None:
    twin = controllers.make(CEC_GPI, problem=problem, **FAST)
    other = controllers.make(CEC_GPI, problem=problem, **{**FAST, "horizon": 4})
    assert isinstance(twin, CECGPIController) and isinstance(controller, CECGPIController)
    assert isinstance(other, CECGPIController)
    assert controller._built is not None and twin._built is not None and other._built is not None
    assert twin._built.call.function is controller._built.call.function
    assert other._built.call.function is not controller._built.call.function
    # each has its own buffer: the same state gives the same plan, one after the other
    x = problem.x0_array
    controller.reset()
    twin.reset()
    first = controller.step(0, x).control
    second = twin.step(0, x).control
    np.testing.assert_array_equal(first, second)


def test_a_reference_that_never_repeats_is_refused() -> None:
    aperiodic = Problem(dt=0.3)
    assert aperiodic.reference_period is None
    with pytest.raises(ControllerError, match="periodic reference"):
        CECGPIController(aperiodic, **FAST)


def test_the_row_is_registered_outside_the_catalog() -> None:
    controllers.register(CEC_GPI_SPEC, overwrite=True)
    spec = controllers.spec(CEC_GPI)
    assert spec.benchmark_only and spec.needs_periodic_reference
    assert CEC_GPI not in controllers.available()


def test_the_benchmark_pairs_the_shared_cost_and_says_met_or_missed() -> None:
    from studies import bench_cec_gpi as bench

    def result(errors: list[float], costs: list[float], step: float) -> Any:
        return bench.Result(
            errors=np.array(errors),
            shared_costs=np.array(costs),
            collisions=np.zeros(len(errors)),
            step_ms=np.full(4, step),
            build_s=1.0,
        )

    results = {
        bench.BASELINE: result([20.0, 22.0], [10.0, 12.0], 2.0),
        bench.CEC_GPI: result([21.0, 23.5], [9.0, 11.5], 0.5),
    }
    rows = bench.row_lines(results)
    assert "shared cost" in rows[0]
    assert "-0.750 ± 0.250" in rows[2]  # the paired shared-cost difference
    lines = bench.target_lines(results)
    assert lines[0].startswith(f"target {bench.CEC_GPI} aligned error: paired difference")
    assert lines[0].endswith("MISSED")  # +1.25 beyond one SE (0.25)
    assert lines[1].endswith("met")  # ratio 0.25
    assert "shared discounted cost" in lines[2] and lines[2].endswith("-0.750 ± 0.250")
