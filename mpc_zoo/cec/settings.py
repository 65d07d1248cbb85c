"""The settings of the finite-horizon CEC problem: :class:`CECSettings`, every field
checked when the settings are made (the problem itself: :mod:`mpc_zoo.cec`)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import Any

from mpc_zoo.model import _as_matrix
from mpc_zoo.risk import risk_quantile
from mpc_zoo.validation import MAX_HORIZON, flag, integer, real

MARGIN_RULES: tuple[str, ...] = ("sigma_multiple", "risk")
"""The rules a noise-aware margin follows (``CECSettings.margin_rule``)."""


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
    chance constraint of per-stage risk ``collision_risk``
    (:func:`~mpc_zoo.cec.geometry.margin_model`)."""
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
    where the measured heading's ray enters the inflated circle
    (:func:`~mpc_zoo.cec.geometry.ray_halfspaces`), which is exact because x_1 can only move
    along that ray, instead of at the nominal x_1, whose tangent lets a fast step cut into
    the circle."""
    first_stage_entry: bool = False
    """Linearisations only (the NLP's rows are exact): when the robot is already inside an
    obstacle's margin and its measured heading's ray enters the obstacle itself, take
    x_1's rows for that obstacle at the entry point (the farthest x_1 can go, see
    :meth:`mpc_zoo.cec.CECProblem.first_speed_limit`) instead of at the nominal
    x_1. Along the part of the ray x_1 can reach, the margin's violation only grows, and
    the tangent at the entry point says so; a tangent at a nominal x_1 beyond the entry
    can say the opposite, and a QP that believed it drove x_1 onto the obstacle's edge."""
    hard_obstacles: bool = False
    """Keep every predicted position out of the obstacles themselves as a hard constraint
    (the margin beyond them stays soft): a plan may then use its slack only inside the
    margin, never to cut into an obstacle, however far the reference has run ahead. The
    constraint is relaxed by how deep the robot already is, so stopping stays feasible
    (:meth:`mpc_zoo.cec.CECProblem.core_allowance`)."""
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
