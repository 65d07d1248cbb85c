"""GPI's value function as a smooth terminal cost the CEC NLP can differentiate.

:class:`TerminalValue` turns a solved MDP (:class:`mpc_zoo.gpi.SolvedMDP`) into the term
``gamma^T C_{t+T}(e_T)`` on the NLP's last predicted state, where ``C = V - s`` is the
MDP's value less the state cost ``s(e) = p~' Q p~ + q (1 - cos th~)^2`` of the state
itself (the NLP charges ``s(e_T)`` in its last stage; see
:mod:`mpc_zoo.controllers.nlp.cec_gpi` for the weighting that makes the sum the MDP's
objective) and ``e_T = x_T - r_{t+T}`` the error state.

The table ``C[k, ix, iy, ith]`` becomes a tensor-product B-spline (CasADi's
``Function.bspline``, coefficients fitted here, so building it takes milliseconds):

- time ``k`` (the table's own time points, one period or a multiple): degree 1, so at
  the integer ``k`` the NLP passes as a parameter it is exactly that time's slice; slice
  0 is repeated after the last, so every ``k`` lies inside the knots;
- position errors: ``"cubic"`` fits the not-a-knot cubic interpolant on the (tanh
  spaced) grid nodes, which passes through every node and is twice continuously
  differentiable; ``"linear"`` is the multilinear interpolation GPI's own lookahead
  uses (continuous, with kinks at the nodes);
- heading error: the periodic cubic interpolant (``"cubic"``), or linear with the
  table wrapped one node beyond each end (``"linear"``), on one period starting at the
  first heading node.

The NLP's arguments are made to fit it without losing smoothness: each position error is
saturated into its grid's range by a smooth clip (identity to within
``exp(-SATURATION_SHARPNESS * distance to the edge)``, so equal to the table at every
interior node to far below float noise in the value), and the heading error is wrapped
into the spline's period through ``atan2(sin, cos)``, whose derivative is 1 everywhere;
the periodic spline has equal values and derivatives at both ends of the period, so the
wrapped composite is smooth across the wrap.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from mpc_zoo.gpi import Grids, SolvedMDP
from mpc_zoo.model import STATE_DIM, FloatArray, Problem, state_cost
from mpc_zoo.validation import choice

INTERPOLANTS: tuple[str, ...] = ("cubic", "linear")
"""The interpolants of the value table (module docstring)."""

SATURATION_SHARPNESS = 20.0
"""1/m: how sharply a position error beyond the grid is clipped to its edge (the clip
departs from the identity by ``exp(-20 d) / 20`` metres at a distance ``d`` from the
edge: 1e-10 m a metre inside, 2e-18 m at the course grids' last inner node)."""

_CUBIC_POINTS = 4
"""Grid nodes per axis a cubic not-a-knot fit needs."""


def _linear_axis(nodes: FloatArray) -> FloatArray:
    """Degree-1 knots that interpolate at ``nodes`` (the ends doubled)."""
    return np.concatenate([nodes[:1], nodes, nodes[-1:]])


def _fit_matrix(nodes: FloatArray, kind: str, periodic: bool) -> tuple[FloatArray, FloatArray]:
    """One axis's interpolation as a linear map: the knots and the matrix ``M`` that
    takes the values at ``nodes`` to the B-spline coefficients (periodic: period 2 pi,
    starting at ``nodes[0]``). The fit is linear in the values, so each column is the fit
    of one unit vector, and a table is fitted by one product per axis."""
    n = len(nodes)
    period = 2.0 * math.pi
    if kind == "linear":
        if not periodic:
            return _linear_axis(nodes), np.eye(n)
        # one wrapped node beyond each end, so that the period's ends lie inside the knots
        extended = np.concatenate(
            [[nodes[-1] - period], nodes, [nodes[0] + period, nodes[1] + period]]
        )
        order = np.concatenate([[n - 1], np.arange(n), [0, 1]])
        return _linear_axis(extended), np.eye(n)[order]
    from scipy.interpolate import make_interp_spline

    columns = []
    knots = np.empty(0)
    for j in range(n):
        unit = np.zeros(n)
        unit[j] = 1.0
        if periodic:
            spline = make_interp_spline(
                np.append(nodes, nodes[0] + period),
                np.append(unit, unit[0]),
                k=3,
                bc_type="periodic",
            )
        else:
            spline = make_interp_spline(nodes, unit, k=3)
        knots = np.asarray(spline.t, dtype=float)
        columns.append(np.asarray(spline.c, dtype=float))
    return knots, np.stack(columns, axis=1)


def _apply(matrix: FloatArray, table: FloatArray, axis: int) -> FloatArray:
    """``matrix`` applied along ``axis`` of ``table``."""
    return np.moveaxis(np.tensordot(matrix, table, axes=([1], [axis])), 0, axis)


def continuation_table(value: FloatArray, grids: Grids, costs: Problem) -> FloatArray:
    """``C = V - s`` on the grid, (n_t, n_x, n_y, n_theta): the value less the state
    cost (``costs``' weights) of the state itself; the collision cost an MDP charges an
    unsafe state stays in ``C``."""
    ex, ey, eth = np.meshgrid(grids.x, grids.y, grids.theta, indexing="ij")
    own = state_cost(costs, np.stack([ex, ey, eth], axis=-1))
    return np.asarray(value, dtype=float) - own[None]


def value_spline(table: FloatArray, grids: Grids, kind: str) -> Any:
    """The B-spline of a table over ``(k, e_x, e_y, e_theta)`` (a
    :func:`continuation_table`) as a CasADi Function of one 4-vector, never inlined (an
    SX graph calls it as one node). A ValueError names the GPI grid field that is too
    small for a cubic fit."""
    import casadi as ca

    choice(kind, "interpolant", INTERPOLANTS)
    if kind == "cubic":
        for name, nodes in (("n_x", grids.x), ("n_y", grids.y), ("n_theta", grids.theta)):
            if len(nodes) < _CUBIC_POINTS:
                raise ValueError(
                    f"the cubic interpolant needs {name} >= {_CUBIC_POINTS} in the GPI "
                    f"settings, got {len(nodes)}"
                )
    n_t = table.shape[0]
    coefficients = np.concatenate([table, table[:1]], axis=0)  # k = n_t is k = 0 again
    knots = [_linear_axis(np.arange(n_t + 1, dtype=float))]
    for axis, nodes in ((1, grids.x), (2, grids.y), (3, grids.theta)):
        axis_knots, matrix = _fit_matrix(nodes, kind, periodic=axis == 3)
        knots.append(axis_knots)
        coefficients = _apply(matrix, coefficients, axis)
    degree = 3 if kind == "cubic" else 1
    spline = ca.Function.bspline(
        "cec_gpi_value_spline",
        [k.tolist() for k in knots],
        np.asarray(coefficients, dtype=float).ravel(order="F").tolist(),
        [1, degree, degree, degree],
        1,
        {},
    )
    argument = ca.MX.sym("k_e", 4)
    return ca.Function("cec_gpi_value", [argument], [spline(argument)], {"never_inline": True})


def smooth_clip(value: Any, lower: float, upper: float, sharpness: float) -> Any:
    """``value`` saturated smoothly into ``[lower, upper]`` (the open interval in exact
    arithmetic, an end itself in floats far outside): increasing, the identity far inside
    (to within ``exp(-sharpness * distance to an edge) / sharpness``)."""
    import casadi as ca

    def softplus(z: Any) -> Any:  # log(1 + exp(sharpness z)) / sharpness, overflow-free
        return ca.fmax(z, 0.0) + ca.log1p(ca.exp(-sharpness * ca.fabs(z))) / sharpness

    centre, half = 0.5 * (lower + upper), 0.5 * (upper - lower)
    z = value - centre
    return centre + z - softplus(z - half) + softplus(-z - half)


@dataclass(frozen=True)
class TerminalValue:
    """``discount * C_k(e_T)`` on the NLP's last predicted state: an
    :class:`~mpc_zoo.controllers.nlp.transcription.TerminalTerm` whose one parameter is
    the table's time index ``k = (t + T) mod n_t``."""

    spline: Any
    """The value spline (:func:`value_spline`)."""
    n_t: int
    """Time points of the table (a multiple of the reference period)."""
    x_limits: tuple[float, float]
    """The x error grid's range: x errors are clipped into it."""
    y_limits: tuple[float, float]
    """The y error grid's range."""
    heading_start: float
    """The first heading node: the spline's period is ``[heading_start, + 2 pi]``."""
    discount: float
    """``gamma^T``: the weight of the value of x_T."""
    horizon: int
    """T: the value is read at time ``t + T``."""
    n_parameters: int = 1
    """The time index ``k``."""

    @classmethod
    def from_table(
        cls, value: FloatArray, grids: Grids, costs: Problem, kind: str, horizon: int
    ) -> TerminalValue:
        """The term for a value table ``value[k, ix, iy, ith]`` on ``grids``, solved
        under the weights and discount of ``costs``."""
        table = continuation_table(value, grids, costs)
        return cls(
            spline=value_spline(table, grids, kind),
            n_t=int(table.shape[0]),
            x_limits=(float(grids.x[0]), float(grids.x[-1])),
            y_limits=(float(grids.y[0]), float(grids.y[-1])),
            heading_start=float(grids.theta[0]),
            discount=float(costs.gamma**horizon),
            horizon=horizon,
        )

    @classmethod
    def from_mdp(cls, mdp: SolvedMDP, kind: str, horizon: int) -> TerminalValue:
        """The term for a solved grid MDP's value."""
        return cls.from_table(mdp.solution.value, mdp.tables.grids, mdp.problem, kind, horizon)

    def parameters(self, t: int) -> FloatArray:
        """The term's parameters at step ``t``: the time index of x_T, ``(t + T) mod n_t``."""
        return np.array([float((t + self.horizon) % self.n_t)])

    def continuation_symbolic(self, e: Any, k: Any) -> Any:
        """``C_k(e)`` for an error state ``e`` (3-vector), clipped and wrapped."""
        import casadi as ca

        ex = smooth_clip(e[0], *self.x_limits, SATURATION_SHARPNESS)
        ey = smooth_clip(e[1], *self.y_limits, SATURATION_SHARPNESS)
        centre = self.heading_start + math.pi
        shifted = e[2] - centre
        heading = centre + ca.atan2(ca.sin(shifted), ca.cos(shifted))
        return self.spline(ca.vertcat(k, ex, ey, heading))

    def symbolic(self, x: Any, r: Any, parameters: Any) -> Any:
        """``discount * C_k(x_T - r_{t+T})``."""
        return self.discount * self.continuation_symbolic(x - r, parameters[0])

    def evaluator(self) -> Any:
        """``C_k(e)`` as a CasADi Function of ``(k, e)``, for checks."""
        import casadi as ca

        k = ca.SX.sym("k")
        e = ca.SX.sym("e", STATE_DIM)
        return ca.Function("cec_gpi_continuation", [k, e], [self.continuation_symbolic(e, k)])
