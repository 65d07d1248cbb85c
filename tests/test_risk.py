"""mpc_zoo.risk: exact binomial bounds, margins from a risk level, the per-step collision
probability, each against known values or a Monte-Carlo estimate."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mpc_zoo.model import FloatArray, Problem, signed_distance, step
from mpc_zoo.risk import (
    MarginModel,
    clopper_pearson_lower,
    clopper_pearson_upper,
    predicted_position_std,
    risk_quantile,
    stage_margins,
    step_collision_probability,
    turn_away_steps,
)


# -- Clopper-Pearson ------------------------------------------------------------------------
def test_zero_events_one_sided_is_the_closed_form() -> None:
    # P(0 events | p) = (1 - p)^n = alpha  <=>  p = 1 - alpha^(1/n); the "rule of three"
    # -ln(alpha) / n = 0.0014979 is its first-order approximation.
    upper = clopper_pearson_upper(0, 2000)
    assert upper == pytest.approx(1.0 - 0.05 ** (1 / 2000), rel=1e-9)
    assert upper == pytest.approx(0.00149674, abs=5e-9)
    assert upper < -math.log(0.05) / 2000 < 0.0015


def test_zero_events_two_sided_matches_the_table_value() -> None:
    assert clopper_pearson_upper(0, 10, two_sided=True) == pytest.approx(0.30850, abs=5e-6)
    assert clopper_pearson_upper(0, 10) == pytest.approx(0.25887, abs=5e-6)


def test_mid_value_matches_the_classic_interval() -> None:
    # 5 events in 100 trials: the textbook exact 95 % interval is (0.0164, 0.1128).
    assert clopper_pearson_lower(5, 100, two_sided=True) == pytest.approx(0.016431, abs=5e-6)
    assert clopper_pearson_upper(5, 100, two_sided=True) == pytest.approx(0.112835, abs=5e-6)


def test_bounds_bracket_the_rate_and_hit_the_edges() -> None:
    for k, n in [(0, 1), (1, 7), (3, 50), (49, 50), (50, 50)]:
        lower, upper = clopper_pearson_lower(k, n), clopper_pearson_upper(k, n)
        assert 0.0 <= lower <= k / n <= upper <= 1.0
    assert clopper_pearson_lower(0, 30) == 0.0
    assert clopper_pearson_upper(30, 30) == 1.0


@pytest.mark.parametrize(
    ("k", "n", "confidence", "field"),
    [(-1, 10, 0.95, "k"), (11, 10, 0.95, "k"), (0, 0, 0.95, "n"), (0, 10, 1.0, "confidence")],
)
def test_bad_counts_name_the_field(k: int, n: int, confidence: float, field: str) -> None:
    with pytest.raises(ValueError, match=rf"^{field} must"):
        clopper_pearson_upper(k, n, confidence)


# -- margins from a risk --------------------------------------------------------------------
def test_quantile_of_known_risks() -> None:
    assert risk_quantile(0.0013499) == pytest.approx(3.0, abs=1e-4)
    assert risk_quantile(0.02275) == pytest.approx(2.0, abs=1e-4)
    with pytest.raises(ValueError, match=r"^collision_risk must"):
        risk_quantile(0.0)


def test_position_std_grows_as_sqrt_of_steps_then_stops_at_the_cap() -> None:
    s = predicted_position_std(0.04, 8)
    assert s == pytest.approx(0.04 * np.sqrt(np.arange(1, 9)))
    capped = predicted_position_std(0.04, 8, growth_cap=3)
    assert capped[:3] == pytest.approx(s[:3])
    assert capped[3:] == pytest.approx(np.full(5, s[2]))


def test_margin_matches_monte_carlo_spread_of_the_prediction() -> None:
    """Open-loop rollouts of the plant at full speed: the prediction's spread along its
    widest direction is what stage_margins assumes, and a circle whose edge lies the
    margin away from the prediction, on that side, is hit in about eps of the rollouts
    (at most eps: the tangent half-space contains the circle)."""
    problem = Problem()
    horizon, eps, n = 12, 0.01, 40000
    sigma_xy, sigma_theta = problem.sigma[0], problem.sigma[2]
    control = np.array([problem.u_upper[0], 0.3])
    rng = np.random.default_rng(7)
    start = np.array([0.0, 0.0, 0.2])
    x = np.tile(start, (n, 1))
    nominal = start.copy()
    positions = np.empty((horizon, n, 2))
    predictions = np.empty((horizon, 2))
    for k in range(horizon):
        x = step(problem, x, control, rng.standard_normal((n, 3)) * problem.sigma_array)
        nominal = step(problem, nominal, control)
        positions[k], predictions[k] = x[:, :2], nominal[:2]

    expected = predicted_position_std(
        sigma_xy, horizon, None, sigma_theta, step_length=control[0] * problem.dt
    )
    margins = stage_margins(
        sigma_xy, horizon, eps, None, sigma_theta, step_length=control[0] * problem.dt
    )
    assert margins == pytest.approx(risk_quantile(eps) * expected)
    radius = 0.5
    for k in range(horizon):
        eigenvalues, eigenvectors = np.linalg.eigh(np.cov((positions[k] - predictions[k]).T))
        assert np.sqrt(eigenvalues[-1]) == pytest.approx(expected[k], rel=0.03)
        widest = eigenvectors[:, -1]
        centre = predictions[k] + widest * (radius + margins[k])
        hit_rate = np.mean(np.hypot(*(positions[k] - centre).T) < radius)
        # 400 expected hits: a binomial standard error of 5 %; the circle's curvature
        # makes the true rate a little below eps
        assert 0.7 * eps < hit_rate < eps * 1.15, (k, hit_rate)


def test_bad_margin_inputs_name_the_field() -> None:
    with pytest.raises(ValueError, match=r"^horizon must"):
        stage_margins(0.04, 0, 0.01)
    with pytest.raises(ValueError, match=r"^growth_cap must"):
        stage_margins(0.04, 5, 0.01, growth_cap=0)
    with pytest.raises(ValueError, match=r"^sigma_xy must"):
        stage_margins(-0.04, 5, 0.01)


# -- the per-step collision probability -----------------------------------------------------
def test_step_collision_probability_against_monte_carlo() -> None:
    problem = Problem()
    sigma = problem.sigma[0]
    centre, radius = problem.obstacle_centers[0], problem.obstacle_radii[0]
    rng = np.random.default_rng(3)
    noise = rng.standard_normal((400000, 2)) * sigma
    for distance in (0.52, 0.56, 0.6):
        predicted = centre + np.array([distance, 0.0])
        exact = step_collision_probability(
            problem.obstacle_centers, problem.obstacle_radii, predicted, sigma
        )
        inside = signed_distance(problem, predicted + noise) < 0.0
        estimate = inside.mean()
        standard_error = math.sqrt(exact * (1 - exact) / noise.shape[0])
        assert abs(estimate - exact) < 4 * standard_error + 1e-6, (distance, estimate, exact)
        assert radius < distance


def test_step_collision_probability_is_negligible_far_away() -> None:
    problem = Problem()
    far = np.array([[0.0, 0.0], [2.5, -2.5]])
    probability = step_collision_probability(
        problem.obstacle_centers, problem.obstacle_radii, far, problem.sigma[0]
    )
    assert probability.shape == (2,)
    assert np.all(probability < 1e-30)


# -- heading room -----------------------------------------------------------------------------
def _model(turn_steps: float) -> MarginModel:
    sigma = 0.04
    return MarginModel(
        stage_margins=4.0 * sigma * np.sqrt(np.minimum(np.arange(1, 6), 2.0)),
        room_margin=4.0 * sigma,
        turn_steps=turn_steps,
    )


def test_turn_away_steps_of_the_course_robot() -> None:
    problem = Problem()
    assert turn_away_steps(problem.u_upper[1], problem.dt) == pytest.approx(math.pi)


def test_heading_room_is_zero_side_on_or_away_and_full_facing_the_centre() -> None:
    model = _model(turn_away_steps(1.0, 0.5))
    centre = np.array([[1.0, 0.0]])
    stage = model.stage_margins
    variance = (stage / 4.0) ** 2
    headings = {"facing": 0.0, "side-on": math.pi / 2, "away": math.pi, "half": math.pi / 4}
    margins = {
        name: model.state_margins(np.tile([0.0, 0.0, h], (5, 1)), centre)[:, 0]
        for name, h in headings.items()
    }
    assert margins["away"] == pytest.approx(stage)
    assert margins["side-on"] == pytest.approx(stage, abs=1e-12)
    full = 4.0 * np.sqrt(variance + 0.04**2 * math.pi)
    assert margins["facing"] == pytest.approx(full)
    assert np.all(stage < margins["half"]) and np.all(margins["half"] < margins["facing"])
    # cos(pi/4)^2 = 1/2: half the turn's steps
    half = 4.0 * np.sqrt(variance + 0.04**2 * math.pi / 2)
    assert margins["half"] == pytest.approx(half)
    assert _model(0.0).state_margins(np.tile([0.0, 0.0, 0.0], (5, 1)), centre)[:, 0] == (
        pytest.approx(stage)
    )


def test_symbolic_margin_equals_the_numeric_one() -> None:
    casadi = pytest.importorskip("casadi")
    model = _model(math.pi)
    centre = np.array([1.0, 2.0])
    x = casadi.SX.sym("x", 3)
    distance = casadi.sqrt((x[0] - centre[0]) ** 2 + (x[1] - centre[1]) ** 2)
    rng = np.random.default_rng(0)
    for stage in (1, 2, 5):
        f = casadi.Function("m", [x], [model.symbolic_margin(stage, x, centre, distance)])
        for state in rng.uniform([-1, -1, -4], [3, 3, 4], (20, 3)):
            numeric = model.state_margins(np.tile(state, (5, 1)), centre[None, :])[stage - 1, 0]
            assert float(f(state)) == pytest.approx(numeric, rel=1e-12)


# -- GPI's margin, expressed the same way -----------------------------------------------------
def test_gpi_margin_rules_and_their_cache_keys() -> None:
    from mpc_zoo import gpi

    problem = Problem()
    fixed = gpi.resolve_settings("tiny")
    risk = gpi.resolve_settings("tiny", margin_rule="risk", collision_risk=3.2e-5)
    assert gpi.collision_margin(problem, fixed) == fixed.collision_margin == 0.1
    expected = stage_margins(problem.sigma[0], 1, 3.2e-5)[0]
    assert gpi.collision_margin(problem, risk) == pytest.approx(expected)
    assert expected == pytest.approx(4.0 * problem.sigma[0], rel=1e-3)
    grown = gpi.resolve_settings("tiny", margin_rule="risk", margin_growth_steps=2)
    assert gpi.collision_margin(problem, grown) == pytest.approx(np.sqrt(2) * expected)
    # the tables depend on the rule only through the margin it gives
    unused = gpi.resolve_settings("tiny", collision_risk=1e-3)
    assert gpi.cache_key(problem, unused, "tables") == gpi.cache_key(problem, fixed, "tables")
    assert gpi.cache_key(problem, risk, "tables") != gpi.cache_key(problem, fixed, "tables")
    wider = gpi.build_tables(*gpi.bind(problem, risk), progress=False).unsafe
    narrower = gpi.build_tables(*gpi.bind(problem, fixed), progress=False).unsafe
    assert np.all(wider >= narrower) and wider.sum() > narrower.sum()
    with pytest.raises(ValueError, match=r"^margin_rule must"):
        gpi.resolve_settings("tiny", margin_rule="sigma")


# -- in closed loop: a state pushed inside the tightened set recovers -------------------------
RECOVERY_CONTROLLERS = ("nlp-fatrop", "rti-osqp", "ltv-osqp")
PLANTED_CLEARANCE_M = 0.06


def _pushed_episode(name: str, push_at: int, settings: dict[str, object]) -> list[float]:
    """Noise-free closed loop to ``push_at``, a push that leaves the robot 6 cm from the
    nearest obstacle (heading kept), then ten more steps: the clearances after the push."""
    import mpc_zoo.controllers as controllers
    from mpc_zoo.model import obstacle_distances

    problem = Problem()
    controller = controllers.make(name, problem=problem, **settings)
    controller.reset(seed=0, problem=problem)
    x = problem.x0_array.copy()
    for t in range(push_at):
        x = step(problem, x, controller.step(t, x).control)
    distances = obstacle_distances(problem, x[None, :2])[0]
    j = int(np.argmin(distances))
    centre = problem.obstacle_centers[j]
    outward = (x[:2] - centre) / np.linalg.norm(x[:2] - centre)
    x[:2] = centre + outward * (problem.obstacle_radii[j] + PLANTED_CLEARANCE_M)
    clearances = [PLANTED_CLEARANCE_M]
    for t in range(push_at, push_at + 10):
        x = step(problem, x, controller.step(t, x).control)
        clearances.append(float(obstacle_distances(problem, x[None, :2])[0, j]))
    return clearances


@pytest.mark.parametrize("preset", ["tuned", "tuned-risk"])
@pytest.mark.parametrize("name", RECOVERY_CONTROLLERS)
@pytest.mark.parametrize("push_at", [8, 56])  # at C2's corner (facing it), past C1 (side-on)
def test_a_state_pushed_inside_the_margin_recovers(name: str, push_at: int, preset: str) -> None:
    """Where the reference runs C2's corner the robot faces the obstacle and must turn
    before it can leave. It may hold its ground while turning, or edge forward as it
    turns, but it must not drive in, it must leave the tightened set within a half turn's
    steps (pi / (omega_max dt) = 6.3), and the collision risk it runs on the way out must
    be below that of standing at the planted point for that half turn."""
    import mpc_zoo.controllers as controllers

    if name not in controllers.available():
        pytest.skip(f"{name} is not installed")
    problem = Problem()
    clearances = np.array(_pushed_episode(name, push_at, {"preset": preset}))
    assert np.all(clearances >= PLANTED_CLEARANCE_M - 0.03), clearances
    stage_one = 4.0 * problem.sigma[0] - 1e-3  # both presets' margin of x_1, side-on
    left_at = int(np.argmax(clearances > stage_one))
    assert clearances[left_at] > stage_one and left_at <= 7, clearances
    assert clearances[-1] > PLANTED_CLEARANCE_M + 0.2, clearances

    radius = problem.obstacle_radii[:1]

    def risk_at(clearance: FloatArray) -> FloatArray:
        """The chance that one step of noise puts a robot this far from the edge inside."""
        points = np.stack([radius[0] + np.asarray(clearance), np.zeros(np.size(clearance))], -1)
        return step_collision_probability(np.zeros((1, 2)), radius, points, problem.sigma[0])

    # the risk of the step into each state after the push, from the state before it
    recovery_risk = float(np.sum(risk_at(clearances[1:])))
    standing_risk = float(6 * risk_at(np.array([PLANTED_CLEARANCE_M]))[0])
    assert recovery_risk < standing_risk, (recovery_risk, standing_risk, clearances)


# -- the CEC settings ---------------------------------------------------------------------------
def test_cec_margin_rules() -> None:
    from mpc_zoo import cec

    problem = Problem()
    sigma = problem.sigma[0]
    sigma_rule = cec.resolve_settings("tuned-sigma")
    assert cec.margins(problem, sigma_rule) == pytest.approx(
        4.0 * sigma * np.sqrt(np.minimum(np.arange(1, 16), 2))
    )
    assert not cec.margin_model(problem, sigma_rule).heading_aware
    assert cec.margin_model(problem, cec.resolve_settings()).heading_aware  # the default
    risky = cec.resolve_settings("tuned-sigma", margin_rule="risk", collision_risk=1e-3)
    expected = stage_margins(
        sigma, 15, 1e-3, growth_cap=2, sigma_theta=problem.sigma[2], step_length=0.5
    )
    assert cec.margins(problem, risky) == pytest.approx(expected)
    model = cec.margin_model(problem, cec.resolve_settings("tuned-risk"))
    assert model.heading_aware and model.turn_steps == pytest.approx(math.pi)
    # a predicted state 0.2 m outside C1 breaks its constraint by more facing it than
    # side-on
    centre = problem.obstacle_centers[0]
    near = centre + np.array([0.7, 0.0])
    facing = np.tile([near[0], near[1], math.pi], (16, 1))
    side_on = np.tile([near[0], near[1], math.pi / 2], (16, 1))
    settings = cec.resolve_settings("tuned-risk")
    facing_violation = cec.constraint_violation(problem, settings, facing)[:, 0]
    side_on_violation = cec.constraint_violation(problem, settings, side_on)[:, 0]
    assert np.all(facing_violation > side_on_violation)
    assert side_on_violation[0] == 0.0 and side_on_violation[1] > 0.0


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"margin_rule": "sigmas"}, "margin_rule"),
        ({"collision_risk": 0.0}, "collision_risk"),
        ({"heading_room": "yes"}, "heading_room"),
        ({"heading_room": True, "margin": 0.2}, "heading_room"),
        ({"exact_first_stage": 1}, "exact_first_stage"),
    ],
)
def test_bad_cec_margin_settings_name_the_field(changes: dict[str, object], field: str) -> None:
    from mpc_zoo import cec

    with pytest.raises(ValueError, match=rf"^{field}"):
        cec.resolve_settings("tuned", **changes)


def test_ray_halfspaces_are_exact_along_the_ray() -> None:
    """The next position of a robot moves only along its measured heading's ray: the
    half-space must admit exactly the ray's points before it enters the circle."""
    from mpc_zoo.cec import ray_halfspaces

    rng = np.random.default_rng(1)
    centers = np.array([[-2.0, -2.0], [1.0, 2.0]])
    radii = np.array([0.66, 0.7])
    s = np.linspace(0.0, 1.0, 201)
    checked = 0
    for _ in range(500):
        x = np.r_[rng.uniform(-3, 3, 2), rng.uniform(-math.pi, math.pi)]
        normals, offsets, defined = ray_halfspaces(x, centers, radii)
        points = x[:2] + s[:, None] * np.array([math.cos(x[2]), math.sin(x[2])])
        for j in np.flatnonzero(defined):
            inside = np.hypot(*(points - centers[j]).T) < radii[j] - 1e-9
            before_entry = np.arange(s.size) < (np.argmax(inside) if inside.any() else s.size)
            admitted = points @ normals[j] >= offsets[j] - 1e-9
            assert np.array_equal(admitted, before_entry)
            checked += 1
        outside = np.hypot(*(x[:2] - centers).T) > radii
        assert np.array_equal(defined, outside)
    assert checked > 800
