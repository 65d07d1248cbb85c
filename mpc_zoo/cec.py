"""The receding-horizon CEC problem shared by every CEC controller.

The NLP (CasADi), the successive-linearisation QPs and the cvxpy LTV-MPC all solve
the *same* finite-horizon problem, defined once here. At step ``t`` from state ``x``,
with ``e_i`` the error state of the predicted ``x_i`` against ``r_{t+i}``::

    min  sum_{i=0}^{T-1} gamma^i [ p~_{i+1}' Q p~_{i+1} + q (1 - cos th~_{i+1})^2
                                   + u_i' R u_i ]
         + terminal_weight * gamma^T * ( p~_T' Q p~_T + q (1 - cos th~_T)^2 )
         + slack_penalty * sum_i gamma^i sum_j s_{i,j}                (exact L1)
    s.t. x_0 = x,  x_{i+1} = f(x_i, u_i),  u_min <= u_i <= u_max,
         ||p_{i+1} - c_j|| >= r_j + margin_{i+1} - s_{i,j},  s >= 0,
         map_lower(x) <= p_{i+1} <= map_upper(x)

The state cost is charged on the *predicted* states ``x_1 .. x_T`` (the cost of ``x_0``
is a constant). ``margin_i`` is noise-aware by default (``margin_rule``, see
:func:`margin_model`): ``"sigma_multiple"`` takes ``margin_sigmas`` standard deviations
of the position noise accumulated over ``min(i, margin_growth_steps)`` steps, so that a
one-step noise excursion toward an obstacle stays outside it with high probability;
``"risk"`` derives it from a per-stage collision risk as a chance constraint on the
predicted position (:mod:`mpc_zoo.risk`). With ``heading_room`` the margin of a
predicted state that faces an obstacle grows by the noise of the steps the robot needs
to turn side-on (it cannot back away), so ``margin_{i+1}`` is then a function of
``x_{i+1}``. The slack keeps every instance feasible when noise has already pushed the
robot inside the margin.

The map bounds are hard bounds on the predicted positions, ``map_min + map_margin`` and
``map_max - map_margin``, widened where needed to contain the current position
(:func:`map_bounds`): standing still is then always admissible, so a robot that noise
has pushed out of the map still has a feasible problem, and the bounds are the map's own
whenever the robot is inside it. Being simple variable bounds, they cost the solvers
next to nothing (no rows, no slacks).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mpc_zoo.model import (
    FloatArray,
    Problem,
    _as_matrix,
    error_state,
    obstacle_distances,
    reference_window,
    rollout_nominal,
    step,
)
from mpc_zoo.presets import COST_WEIGHTS, resolve_preset
from mpc_zoo.presets import DEFAULT_PRESET as SHARED_DEFAULT_PRESET
from mpc_zoo.risk import MarginModel, risk_quantile, stage_margins, turn_away_steps
from mpc_zoo.validation import MAX_HORIZON, flag, integer, real

MARGIN_RULES: tuple[str, ...] = ("sigma_multiple", "risk")


@dataclass(frozen=True)
class CECSettings:
    """Settings of the finite-horizon CEC problem (shared by all CEC controllers).

    The weights ``Q``, ``R``, ``q`` and ``gamma`` a controller plans with are, in this
    order, an explicit setting, the preset's, the problem's (:mod:`mpc_zoo.presets`,
    "Which weights a controller plans with"): a field left ``None`` takes the problem's.
    Every field is checked when the settings are made, with its bound in the message
    (:mod:`mpc_zoo.validation`; the horizon at most
    :data:`~mpc_zoo.validation.MAX_HORIZON` steps).
    """

    horizon: int = 15
    """Prediction horizon T in steps: the plan holds u_0 .. u_{T-1} and x_1 .. x_T."""
    Q: tuple[tuple[float, float], tuple[float, float]] | None = None
    """Position-error weight (2x2, positive definite) of ``e_p' Q e_p`` in each stage's
    cost; None takes the problem's (``Problem.Q``)."""
    R: tuple[tuple[float, float], tuple[float, float]] | None = None
    """Control weight (2x2, positive definite) of ``u' R u`` in each stage's cost; None
    takes the problem's (``Problem.R``)."""
    q: float | None = None
    """Heading-error weight of ``q (1 - cos th~)^2``, th~ the heading error; None takes
    the problem's (``Problem.q``)."""
    gamma: float | None = None
    """Discount factor in (0, 1]: plan stage i (u_i and x_{i+1}'s cost) is weighted by
    gamma^i (1: no discount). None takes the problem's (``Problem.gamma``, the course's
    0.95)."""
    terminal_weight: float = 0.0
    """Extra weight on the state cost of x_T (times gamma^T): a cheap stand-in for the
    cost-to-go beyond the horizon. 0 is the seed report's choice (no terminal cost)."""
    margin: float | None = None
    """Fixed obstacle safety margin in metres; None makes it noise-aware (see below)."""
    margin_sigmas: float = 4.0
    """Noise-aware margin: this many standard deviations of the accumulated position noise."""
    margin_growth_steps: int = 1
    """Noise accumulates over min(i, this) steps for predicted state i (1 = one step)."""
    margin_rule: str = "sigma_multiple"
    """``"sigma_multiple"``: ``margin_sigmas`` standard deviations; ``"risk"``: the
    chance constraint of per-stage risk ``collision_risk`` (:func:`margin_model`)."""
    collision_risk: float = 3.2e-5
    """Per-stage collision risk of the ``"risk"`` rule (3.2e-5 is 4.0 standard deviations)."""
    heading_room: bool = False
    """Add the steps needed to turn side-on to the noise accumulation of a predicted state
    that faces an obstacle (:class:`mpc_zoo.risk.MarginModel`)."""
    heading_room_gradient: bool = False
    """Linearisations only (the NLP's margin is exact): linearise a heading-aware margin
    in each obstacle row (its gradient in the predicted heading and position), so that
    the QP sees that turning side-on shrinks it, instead of holding it at the nominal's
    value. Needs ``heading_room``."""
    exact_first_stage: bool = False
    """Linearisations only (the NLP's constraint is exact): take x_1's obstacle half-space
    where the measured heading's ray enters the inflated circle (:func:`ray_halfspaces`),
    which is exact because x_1 can only move along that ray, instead of at the nominal
    x_1, whose tangent lets a fast step cut into the circle."""
    first_stage_entry: bool = False
    """Linearisations only (the NLP's rows are exact): when the robot is already inside an
    obstacle's margin and its measured heading's ray enters the obstacle itself, take
    x_1's rows for that obstacle at the entry point (the farthest x_1 can go, see
    :meth:`mpc_zoo.cec_problem.CECProblem.first_speed_limit`) instead of at the nominal
    x_1. Along the part of the ray x_1 can reach, the margin's violation only grows, and
    the tangent at the entry point says so; a tangent at a nominal x_1 beyond the entry
    can say the opposite, and a QP that believed it drove x_1 onto the obstacle's edge."""
    hard_obstacles: bool = False
    """Keep every predicted position out of the obstacles themselves as a hard constraint
    (the margin beyond them stays soft): a plan may then use its slack only inside the
    margin, never to cut into an obstacle, however far the reference has run ahead. The
    constraint is relaxed by how deep the robot already is, so stopping stays feasible
    (:meth:`mpc_zoo.cec_problem.CECProblem.core_allowance`)."""
    slack_penalty: float = 1000.0
    """Weight of the exact L1 penalty on constraint violation (per metre)."""
    map_margin: float = 0.0
    """Keep predicted positions this far inside the map bounds (metres)."""

    def __post_init__(self) -> None:
        # Each check names the field and its bound (mpc_zoo.validation); the horizon's
        # upper bound keeps a slip from building a problem for minutes before any run.
        object.__setattr__(self, "horizon", integer(self.horizon, "horizon", 1, MAX_HORIZON))
        if self.Q is not None:
            object.__setattr__(self, "Q", _as_matrix(self.Q, 2, "Q"))
        if self.R is not None:
            object.__setattr__(self, "R", _as_matrix(self.R, 2, "R"))
        if self.q is not None:
            real(self.q, "q", 0.0, low_open=True)
        if self.gamma is not None:
            real(self.gamma, "gamma", 0.0, 1.0, low_open=True)
        for name in ("terminal_weight", "margin_sigmas", "map_margin"):
            real(getattr(self, name), name, 0.0)
        if self.margin is not None:
            real(self.margin, "margin", 0.0)
        # The growth beyond the horizon changes nothing; the same bound as the horizon's.
        object.__setattr__(
            self,
            "margin_growth_steps",
            integer(self.margin_growth_steps, "margin_growth_steps", 1, MAX_HORIZON),
        )
        real(self.slack_penalty, "slack_penalty", 0.0, low_open=True)
        if self.margin_rule not in MARGIN_RULES:
            raise ValueError(f"margin_rule must be one of {MARGIN_RULES}, got {self.margin_rule!r}")
        real(self.collision_risk, "collision_risk", 0.0, 0.5, low_open=True, high_open=True)
        risk_quantile(self.collision_risk)  # a ValueError naming collision_risk if bad
        for name in (
            "heading_room",
            "hard_obstacles",
            "heading_room_gradient",
            "first_stage_entry",
            "exact_first_stage",
        ):
            flag(getattr(self, name), name)
        if self.heading_room and self.margin is not None:
            raise ValueError("heading_room needs a noise-aware margin (margin=None)")
        if self.heading_room_gradient and not self.heading_room:
            raise ValueError("heading_room_gradient needs heading_room=True")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def replace(self, **changes: Any) -> CECSettings:
        return replace(self, **changes)


PRESETS: dict[str, CECSettings] = {
    # The seed report's values: Q = R = I, q = 1, gamma = 0.95, T = 15, no terminal cost.
    "seed": CECSettings(**COST_WEIGHTS["seed"].all_fields()),
    # The tuned weights (docs/presets.md) with a margin that covers two steps
    # of noise: the robot cannot back away (v >= 0), so a push toward an obstacle can be
    # followed by a second one before it has turned. Chosen on held-out seeds 100-139 in
    # both noise modes (nlp-fatrop: aligned 22.26 crn / 22.11 course, no collision; the
    # one-step margin gave 21.96 but 2 collision steps in course mode). It was "tuned",
    # the default, until the safety study (docs/safety.md) measured 2-9 collision
    # episodes in 2000 with it; every figure made before then is reproduced with it.
    "tuned-sigma": CECSettings(**COST_WEIGHTS["tuned"].all_fields(), margin_growth_steps=2),
    # The tuned weights with the margin from a risk level (mpc_zoo.risk; docs/safety.md):
    # per-stage risk 3.2e-5 (4.0 sigma) of the noise accumulated over two steps, plus
    # heading room, and (for the linearising controllers) x_1's exact half-space. Chosen
    # with nlp-fatrop and rti-osqp on held-out seeds 1000-1199 in both noise modes against
    # a larger uniform margin and other risk levels.
    "tuned-risk": CECSettings(
        **COST_WEIGHTS["tuned"].all_fields(),
        margin_growth_steps=2,
        margin_rule="risk",
        collision_risk=3.2e-5,
        heading_room=True,
        exact_first_stage=True,
    ),
}
# tuned-risk with the obstacles themselves hard (docs/safety.md): the settings under which
# nlp-ipopt and nlp-fatrop had no collision in 2000 fresh episodes per noise mode
# (docs/safety.md, its *-hard-2000 runs) at about 2 % more aligned error than "tuned-sigma"; the
# linearising controllers pay about 4.5 % with it, because they hold the heading room at
# the nominal heading.
PRESETS["tuned-safe"] = PRESETS["tuned-risk"].replace(hard_obstacles=True)
# tuned-safe with the heading room linearised in the QPs' obstacle rows (and the base margin
# kept as a second row), which brings the linearising controllers' price down from about
# 4.5 % to 2.5-3.0 % (held-out seeds 1000-1199, both noise modes); the NLP solves the exact
# margin, so for it this is "tuned-safe". The default ("tuned") until first_stage_entry;
# the 2000- and 1000-episode safety studies made before it used it (docs/safety.md).
PRESETS["tuned-gradient"] = PRESETS["tuned-safe"].replace(heading_room_gradient=True)
# The default: tuned-gradient with x_1's rows taken where the measured heading's ray enters
# an obstacle, for a robot inside that obstacle's margin (first_stage_entry). A tangent at
# a nominal x_1 beyond the entry had told the QPs that driving on reduces the violation,
# and they drove x_1 onto the obstacle's edge: one of ltv-osqp's two collision episodes
# in 2000 crn episodes under tuned-gradient (seed 11023, with rti-clarabel and
# ltv-clarabel), and the one of sqp-osqp and sqp-clarabel in 1000 (seed 10960). The NLP's
# rows are exact, so for it "tuned" is "tuned-gradient" and "tuned-safe" (docs/safety.md).
PRESETS["tuned"] = PRESETS["tuned-gradient"].replace(first_stage_entry=True)
DEFAULT_PRESET = SHARED_DEFAULT_PRESET


def resolve_settings(preset: str | CECSettings | None = None, **overrides: Any) -> CECSettings:
    """A :class:`CECSettings` from a preset name (or instance) and field overrides."""
    if preset is None:
        preset = DEFAULT_PRESET
    return resolve_preset(CECSettings, PRESETS, preset, overrides, "CEC")


@dataclass(frozen=True)
class CECWeights:
    """Numeric weights resolved against a problem."""

    Q: FloatArray
    R: FloatArray
    q: float
    gamma: float
    horizon: int
    terminal_weight: float
    slack_penalty: float

    @property
    def discounts(self) -> FloatArray:
        """gamma^i for i = 0 .. T-1 (weights of stage i: u_i and x_{i+1})."""
        return np.asarray(self.gamma ** np.arange(self.horizon), dtype=float)

    @property
    def terminal_discount(self) -> float:
        return float(self.terminal_weight * self.gamma**self.horizon)


def weights(problem: Problem, settings: CECSettings) -> CECWeights:
    return CECWeights(
        Q=np.array(settings.Q if settings.Q is not None else problem.Q, dtype=float),
        R=np.array(settings.R if settings.R is not None else problem.R, dtype=float),
        q=float(settings.q if settings.q is not None else problem.q),
        gamma=float(settings.gamma if settings.gamma is not None else problem.gamma),
        horizon=settings.horizon,
        terminal_weight=settings.terminal_weight,
        slack_penalty=settings.slack_penalty,
    )


def weighted_state_cost(w: CECWeights, errors: FloatArray) -> FloatArray:
    """``p~' Q p~ + q (1 - cos th~)^2`` with the CEC weights, vectorised."""
    p = errors[..., :2]
    return np.einsum("...i,ij,...j->...", p, w.Q, p) + w.q * (1.0 - np.cos(errors[..., 2])) ** 2


def margins(problem: Problem, settings: CECSettings) -> FloatArray:
    """Obstacle margin for the predicted states x_1 .. x_T, shape (T,), for a state that
    faces no obstacle (with ``heading_room``, :func:`margin_model` gives the rest)."""
    steps = np.minimum(np.arange(1, settings.horizon + 1), settings.margin_growth_steps)
    if settings.margin is not None:
        return np.full(settings.horizon, float(settings.margin))
    sigma_xy = 0.5 * (problem.sigma[0] + problem.sigma[1])
    if settings.margin_rule == "risk":
        return stage_margins(
            sigma_xy,
            settings.horizon,
            settings.collision_risk,
            growth_cap=settings.margin_growth_steps,
            sigma_theta=problem.sigma[2],
            step_length=float(problem.u_upper[0]) * problem.dt,
        )
    return settings.margin_sigmas * sigma_xy * np.sqrt(steps)


def margin_model(problem: Problem, settings: CECSettings) -> MarginModel:
    """The margins of :func:`margins` and, with ``heading_room``, the room a predicted
    state facing an obstacle adds (the noise of the steps it needs to turn side-on)."""
    stage = margins(problem, settings)
    if not settings.heading_room:
        return MarginModel(stage_margins=stage)
    sigma_xy = 0.5 * (problem.sigma[0] + problem.sigma[1])
    z = (
        risk_quantile(settings.collision_risk)
        if settings.margin_rule == "risk"
        else settings.margin_sigmas
    )
    return MarginModel(
        stage_margins=stage,
        room_margin=z * sigma_xy,
        turn_steps=turn_away_steps(float(problem.u_upper[1]), problem.dt),
    )


def map_bounds(
    problem: Problem, settings: CECSettings, x: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Lower and upper bounds (each shape (2,)) on every predicted position x_1 .. x_T:
    the map shrunk by ``map_margin``, widened to contain the current position ``x``."""
    position = np.asarray(x, dtype=float)[:2]
    lower = np.asarray(problem.map_min, dtype=float) + settings.map_margin
    upper = np.asarray(problem.map_max, dtype=float) - settings.map_margin
    return np.minimum(lower, position), np.maximum(upper, position)


def horizon_references(problem: Problem, t: int, horizon: int) -> FloatArray:
    """References r_{t} .. r_{t+T}, shape (T+1, 3)."""
    return reference_window(problem, t, horizon + 1)


def feasible_guess(
    problem: Problem, settings: CECSettings, t: int, x: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """A dynamically feasible first guess: the course's proportional law (the baseline
    controller's, with its gains) rolled out on the noise-free model. Returns
    ``(states (T+1, 3), controls (T, 2))``."""
    # Imported here, so that importing this module does not load the controller registry.
    from mpc_zoo.controllers.baseline import proportional_law

    T = settings.horizon
    states = np.empty((T + 1, 3))
    controls = np.empty((T, 2))
    states[0] = x
    for i in range(T):
        controls[i] = proportional_law(problem, t + i, states[i])
        states[i + 1] = step(problem, states[i], controls[i])
    return states, controls


def constraint_violation(problem: Problem, settings: CECSettings, states: FloatArray) -> FloatArray:
    """Violation (>= 0) of the obstacle constraints by states x_1 .. x_T, shape (T, n_obs)."""
    d = obstacle_distances(problem, states[1:])
    model = margin_model(problem, settings)
    return np.maximum(0.0, model.state_margins(states[1:], problem.obstacle_centers) - d)


def objective(
    problem: Problem,
    settings: CECSettings,
    t: int,
    x: FloatArray,
    controls: FloatArray,
    include_penalty: bool = True,
) -> float:
    """The CEC objective of the module docstring for a control sequence (noise-free
    rollout from ``x``); with ``include_penalty`` the L1 obstacle penalty is added at the
    least slack that makes the obstacle constraints hold."""
    w = weights(problem, settings)
    controls = np.asarray(controls, dtype=float).reshape(settings.horizon, 2)
    states = rollout_nominal(problem, x, controls)
    errors = error_state(problem, np.arange(t + 1, t + settings.horizon + 1), states[1:])
    state_terms = weighted_state_cost(w, errors)
    stage = state_terms + np.einsum("ti,ij,tj->t", controls, w.R, controls)
    total = float(np.sum(w.discounts * stage) + w.terminal_discount * state_terms[-1])
    if include_penalty:
        viol = constraint_violation(problem, settings, states).sum(axis=1)
        total += float(w.slack_penalty * np.sum(w.discounts * viol))
    return total


def obstacle_halfspace(
    center: FloatArray, radius: float, point: FloatArray
) -> tuple[FloatArray, float]:
    """The half-space ``n' p >= b`` tangent to the circle (``center``, ``radius``) at the
    projection of ``point`` onto it. ``point`` at the centre takes the +x normal."""
    normals, offsets = obstacle_halfspaces(
        np.asarray(center, dtype=float).reshape(1, 2),
        np.array([[float(radius)]]),
        np.asarray(point, dtype=float)[:2].reshape(1, 2),
    )
    return normals[0, 0], float(offsets[0, 0])


def obstacle_halfspaces(
    centers: FloatArray, radii: FloatArray, points: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """:func:`obstacle_halfspace` for every point and circle at once: ``points`` (T, 2)
    against ``centers`` (m, 2) with radii (T, m) (or (m,)), giving the unit normals
    (T, m, 2) and the offsets (T, m) of ``n' p >= b``."""
    diff = np.asarray(points, dtype=float)[:, None, :2] - centers
    dist = np.hypot(diff[..., 0], diff[..., 1])
    if dist.size == 0 or dist.min() > 1e-9:
        normals = diff / dist[..., None]
    else:
        normals = np.where(
            (dist > 1e-9)[..., None],
            diff / np.maximum(dist, 1e-300)[..., None],
            np.array([1.0, 0.0]),
        )
    return normals, np.einsum("tmi,mi->tm", normals, centers) + radii


def ray_entries(x: FloatArray, centers: FloatArray, radii: FloatArray) -> FloatArray:
    """How far along its heading's ray a robot at ``x`` can go before it enters each
    circle (``centers`` (m, 2), ``radii`` (m,)): (m,), ``inf`` where the ray misses the
    circle or the robot is inside it already."""
    p0 = np.asarray(x, dtype=float)[:2]
    heading = np.array([math.cos(float(x[2])), math.sin(float(x[2]))])
    d = p0 - np.asarray(centers, dtype=float)
    along = d @ heading  # < 0: the ray heads toward the centre
    gap = np.einsum("mi,mi->m", d, d) - np.asarray(radii, dtype=float) ** 2
    discriminant = along**2 - gap
    ahead = (along < 0.0) & (discriminant > 0.0) & (gap > 0.0)
    return np.where(ahead, -along - np.sqrt(np.maximum(discriminant, 0.0)), math.inf)


def ray_halfspaces(
    x: FloatArray, centers: FloatArray, radii: FloatArray
) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
    """Half-spaces ``n' p >= b`` for the next position ``p = p_0 + s h_0`` (``s >= 0``)
    of a robot at ``x`` with heading ``h_0``, one per circle (``centers`` (m, 2), ``radii``
    (m,)), exact along that ray: the tangent where the ray enters the circle, or, when it
    never enters, one that holds along the whole ray (tangent at the ray's point nearest
    the centre). Returns normals (m, 2), offsets (m,) and whether each is defined: not
    where ``p_0`` is inside the circle already (the caller keeps its own there)."""
    p0 = np.asarray(x, dtype=float)[:2]
    heading = np.array([math.cos(float(x[2])), math.sin(float(x[2]))])
    d = p0 - np.asarray(centers, dtype=float)
    radii = np.asarray(radii, dtype=float)
    along = d @ heading  # < 0 when the ray heads toward the centre
    gap = np.einsum("mi,mi->m", d, d) - radii**2
    discriminant = along**2 - gap
    enters = (along < 0.0) & (discriminant > 0.0)
    entry = -along - np.sqrt(np.maximum(discriminant, 0.0))
    # the point of the ray where the half-space touches: the entry point, else the ray's
    # point nearest the centre (its foot, or p_0 itself when the ray heads away)
    reach = np.where(enters, entry, np.maximum(0.0, -along))
    touch = d + reach[:, None] * heading
    length = np.hypot(touch[:, 0], touch[:, 1])
    defined = (gap > 0.0) & (length > 1e-12)
    normals = touch / np.where(defined, length, 1.0)[:, None]
    offsets = np.einsum("mi,mi->m", normals, centers) + radii
    return normals, offsets, defined
