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
:func:`~mpc_zoo.cec.geometry.margin_model`): ``"sigma_multiple"`` takes ``margin_sigmas``
standard deviations of the position noise accumulated over ``min(i, margin_growth_steps)``
steps, so that a one-step noise excursion toward an obstacle stays outside it with high
probability; ``"risk"`` derives it from a per-stage collision risk as a chance
constraint on the predicted position (:mod:`mpc_zoo.risk`). With ``heading_room`` the
margin of a predicted state that faces an obstacle grows by the noise of the steps the
robot needs to turn side-on (it cannot back away), so ``margin_{i+1}`` is then a
function of ``x_{i+1}``. The slack keeps every instance feasible when noise has already
pushed the robot inside the margin. The map bounds contain the current position, so
standing still is always admissible (:mod:`~mpc_zoo.cec.geometry`).

One module per part: :mod:`~mpc_zoo.cec.settings` (:class:`CECSettings`),
:mod:`~mpc_zoo.cec.presets` (:data:`PRESETS`, :func:`resolve_settings`),
:mod:`~mpc_zoo.cec.geometry` (margins, map bounds, obstacle half-spaces),
:mod:`~mpc_zoo.cec.cost` (weights, the exact objective), :mod:`~mpc_zoo.cec.trajectories`
(the reference window, the first guess, :class:`Nominal`), :mod:`~mpc_zoo.cec.linearised`
(:class:`LinearisedQP` and its parts) and :mod:`~mpc_zoo.cec.problem`
(:class:`CECProblem`, the object every solver family translates). Importing the package
loads no controller and no CasADi.
"""

from mpc_zoo.cec.cost import CECWeights, objective, weighted_state_cost, weights
from mpc_zoo.cec.geometry import (
    constraint_violation,
    map_bounds,
    margin_model,
    margins,
    obstacle_halfspace,
    obstacle_halfspaces,
    ray_entries,
    ray_halfspaces,
)
from mpc_zoo.cec.linearised import (
    JacobianStructure,
    LinearisedQP,
    ReferenceTerms,
    jacobian_structure,
)
from mpc_zoo.cec.presets import DEFAULT_PRESET, PRESET_NAMES, PRESETS, resolve_settings
from mpc_zoo.cec.problem import CORE_SMOOTHING, CECProblem
from mpc_zoo.cec.settings import MARGIN_RULES, CECSettings
from mpc_zoo.cec.trajectories import NOMINAL_SOURCES, Nominal, feasible_guess, horizon_references

__all__ = [
    "CORE_SMOOTHING",
    "DEFAULT_PRESET",
    "MARGIN_RULES",
    "NOMINAL_SOURCES",
    "PRESETS",
    "PRESET_NAMES",
    "CECProblem",
    "CECSettings",
    "CECWeights",
    "JacobianStructure",
    "LinearisedQP",
    "Nominal",
    "ReferenceTerms",
    "constraint_violation",
    "feasible_guess",
    "horizon_references",
    "jacobian_structure",
    "map_bounds",
    "margin_model",
    "margins",
    "objective",
    "obstacle_halfspace",
    "obstacle_halfspaces",
    "ray_entries",
    "ray_halfspaces",
    "resolve_settings",
    "weighted_state_cost",
    "weights",
]
