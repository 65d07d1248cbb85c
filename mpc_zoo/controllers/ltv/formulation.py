"""The cvxpy formulation of the LTV CEC QP: parameters, variables, objective, constraints.

The finite-horizon problem is the shared one of :mod:`mpc_zoo.cec`, convexified about a
nominal trajectory ``(xbar, ubar)``:

* dynamics: ``x_{i+1} = f(xbar_i, ubar_i) + A_i (x_i - xbar_i) + B_i (u_i - ubar_i)`` with
  the model's analytic Jacobians (:func:`mpc_zoo.model.jacobians`); the entries that do
  not vary with the nominal (:func:`mpc_zoo.cec.jacobian_structure`) are
  constants of the QP;
* heading term: the Gauss-Newton model of the residual ``sqrt(q) (1 - cos(th - alpha))``,
  linearised about ``thbar`` and squared, so the QP stays convex;
* each obstacle: the half-space tangent to the margin-inflated circle at the projection of
  the nominal point (:func:`mpc_zoo.cec.obstacle_halfspaces`), softened by a slack with the
  exact-L1 weight ``gamma^i * slack_penalty``;
* map: hard bounds on the predicted positions ``p_1 .. p_T``, the values of
  :func:`mpc_zoo.cec.map_bounds` at the current state (the map shrunk by ``map_margin``,
  widened to contain the current position, so the QP stays feasible off the map).

The linearisation is the shared one (:meth:`mpc_zoo.cec.CECProblem.linearise`);
:meth:`CvxpyQP.fill` only maps its :class:`~mpc_zoo.cec.LinearisedQP` onto the
cvxpy parameters.

The cvxpy problem is built once with Parameters and is DPP, so cvxpy compiles it at the
first solve and each later step only writes parameter values. Expressions are stacked over
the horizon: only the Jacobian entries that vary with the nominal become (T,) parameter
columns multiplied elementwise into the state columns, which keeps the compiled parameter
map small. All per-step data (state, affine offsets, Jacobian columns, weighted reference,
heading model, half-space normals and offsets, map bounds) live in one flat packed
Parameter (:class:`ParameterPack`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cvxpy as cp
import numpy as np

from mpc_zoo.cec import CECProblem, LinearisedQP
from mpc_zoo.model import FloatArray


class ParameterPack:
    """All per-step data of the QP in one flat cvxpy Parameter, with named views.

    Assigning ``Parameter.value`` costs cvxpy a validation pass (~20 us) per parameter, so
    one parameter instead of a dozen saves a noticeable share of a ~2 ms step. The numpy
    ``buffers`` are views into one array; :meth:`commit` hands it to cvxpy. Slices and
    reshapes of a parameter are parameter-affine, so the problem stays DPP.
    """

    def __init__(self, layout: dict[str, tuple[int, ...]], name: str = "step_data") -> None:
        sizes = {key: int(np.prod(shape)) for key, shape in layout.items()}
        self.size = sum(sizes.values())
        self.parameter = cp.Parameter(self.size, name=name)
        self._data = np.zeros(self.size)
        self.buffers: dict[str, FloatArray] = {}
        self.expressions: dict[str, cp.Expression] = {}
        start = 0
        for key, shape in layout.items():
            stop = start + sizes[key]
            # C order on both sides, so buffer view and cvxpy expression agree entry by entry.
            self.buffers[key] = self._data[start:stop].reshape(shape)
            piece = self.parameter[start:stop]
            self.expressions[key] = piece if len(shape) == 1 else cp.reshape(piece, shape, "C")
            start = stop

    def commit(self) -> None:
        # cvxpy keeps the array it was given as the value (checked: the same object),
        # so the buffers' in-place writes are the value already; the setter's
        # validation pass runs only when that does not hold.
        if self.parameter.value is not self._data:
            self.parameter.value = self._data


def _parameter_layout(
    problem: CECProblem, a_entries: list[tuple[int, int]], b_entries: list[tuple[int, int]]
) -> dict[str, tuple[int, ...]]:
    """The named blocks of the one packed parameter."""
    T, n_obs = problem.horizon, problem.n_obstacles
    layout: dict[str, tuple[int, ...]] = {
        "x0": (3,),
        "offsets": (T, 3),
        "ref_weighted": (T, 2),
        "heading_gain": (T,),
        "heading_offset": (T,),
        **{f"A{r}{c}": (T,) for r, c in a_entries},
        **{f"B{r}{c}": (T,) for r, c in b_entries},
        **{f"normal{j}": (T, 2) for j in range(n_obs)},
        "map_lower": (2,),
        "map_upper": (2,),
    }
    if n_obs:
        layout["bounds"] = (T, n_obs)
    if problem.linearised_heading_room:
        layout.update({f"heading{j}": (T,) for j in range(n_obs)})
        layout.update({f"base_normal{j}": (T, 2) for j in range(n_obs)})
        layout["base_bounds"] = (T, n_obs)
    if n_obs and problem.settings.hard_obstacles:
        layout["slack_caps"] = (T, n_obs)
        layout["first_speed_limit"] = (1,)
    return layout


def _entries(mask: Any) -> list[tuple[int, int]]:
    return [(int(r), int(c)) for r, c in np.argwhere(mask)]


@dataclass
class CvxpyQP:
    """The DPP cvxpy problem of the linearised CEC problem and the map from a
    :class:`LinearisedQP` onto its parameters."""

    problem: cp.Problem
    variables: dict[str, cp.Variable]
    pack: ParameterPack
    a_entries: list[tuple[int, int]]
    b_entries: list[tuple[int, int]]
    heading_scale: FloatArray  # sqrt(w_i q): the heading residual's weight
    v_upper: float  # the speed bound, which caps the first-step speed limit

    @classmethod
    def build(cls, problem: CECProblem) -> CvxpyQP:
        structure = problem.jacobians
        a_entries, b_entries = _entries(structure.A_varies), _entries(structure.B_varies)
        pack = ParameterPack(_parameter_layout(problem, a_entries, b_entries))
        par = pack.expressions
        T, n_obs = problem.horizon, problem.n_obstacles
        # x_0 is a variable pinned to the state parameter: a Jacobian parameter times the
        # state parameter would be a parameter-parameter product, which DPP forbids.
        x_all = cp.Variable((T + 1, 3), name="x")  # x_0 .. x_T
        u = cp.Variable((T, 2), name="u")  # u_0 .. u_{T-1}
        variables = {"x": x_all, "u": u}
        constraints = [
            x_all[0, :] == par["x0"],
            *_dynamics(problem, par, x_all, u, a_entries, b_entries),
            *_bounds(problem, par, x_all, u),
        ]
        penalty: cp.Expression | float = 0.0
        if n_obs:
            slack = cp.Variable((T, n_obs), nonneg=True, name="obstacle_slack")
            variables["obstacle_slack"] = slack
            constraints += _obstacles(problem, par, x_all, slack)
            if "slack_caps" in par:
                constraints.append(slack <= par["slack_caps"])
                constraints.append(u[0, 0] <= par["first_speed_limit"][0])
            penalty = penalty + problem.slack_weights @ cp.sum(slack, axis=1)
        cost = _tracking_cost(problem, par, x_all, u) + penalty
        return cls(
            problem=cp.Problem(cp.Minimize(cost), constraints),
            variables=variables,
            pack=pack,
            a_entries=a_entries,
            b_entries=b_entries,
            heading_scale=np.sqrt(problem.state_weights) * problem.sqrt_q,
            v_upper=float(problem.u_upper[0]),
        )

    def fill(self, lin: LinearisedQP) -> None:
        """Write the linearised problem into the parameter and hand it to cvxpy."""
        buf = self.pack.buffers
        buf["x0"][:] = lin.x0
        buf["map_lower"][:], buf["map_upper"][:] = lin.map_lower, lin.map_upper
        # lin.offsets in einsum's summation order rather than its matmul's: the same numbers
        # to rounding, but ltv-osqp's closed loop moves by up to 1e-2 relative under a one-ulp
        # change of its data (measured on the golden seeds), and the golden record
        # (tests/golden) pins this order.
        xb, ub = lin.nominal.states[:-1], lin.nominal.controls
        buf["offsets"][:] = (
            lin.nominal_next
            - np.einsum("tij,tj->ti", lin.A, xb)
            - np.einsum("tij,tj->ti", lin.B, ub)
        )
        for r, c in self.a_entries:
            buf[f"A{r}{c}"][:] = lin.A[:, r, c]
        for r, c in self.b_entries:
            buf[f"B{r}{c}"][:] = lin.B[:, r, c]
        buf["ref_weighted"][:] = lin.reference.weighted_references
        # The heading residual sqrt(w q) (versine + sine (theta - theta_bar)) as gain * theta
        # + offset.
        theta_bar = lin.nominal.states[1:, 2]
        buf["heading_gain"][:] = self.heading_scale * lin.heading_sine
        buf["heading_offset"][:] = self.heading_scale * (
            lin.heading_versine - lin.heading_sine * theta_bar
        )
        if "bounds" in buf:
            buf["bounds"][:] = lin.bounds
            if "slack_caps" in buf and lin.slack_caps is not None:
                buf["slack_caps"][:] = lin.slack_caps
                # a finite number for the solver: no faster than the control bound allows
                buf["first_speed_limit"][0] = min(lin.first_speed_limit, self.v_upper)
            for j in range(lin.normals.shape[1]):
                buf[f"normal{j}"][:] = lin.normals[:, j]
                if lin.heading_coefficients is not None:
                    buf[f"heading{j}"][:] = lin.heading_coefficients[:, j]
                if lin.base_normals is not None:
                    buf[f"base_normal{j}"][:] = lin.base_normals[:, j]
            if lin.base_bounds is not None:
                buf["base_bounds"][:] = lin.base_bounds
        self.pack.commit()


def _dynamics(
    problem: CECProblem,
    par: dict[str, cp.Expression],
    x_all: cp.Variable,
    u: cp.Variable,
    a_entries: list[tuple[int, int]],
    b_entries: list[tuple[int, int]],
) -> list[cp.Constraint]:
    """``x_{i+1} = offsets_i + A_i x_i + B_i u_i`` row by row over the horizon: the varying
    Jacobian entries are (T,) parameter columns, the constant ones numbers."""
    A_constant, B_constant = problem.jacobians.A_constant, problem.jacobians.B_constant
    x_pred, x_prev = x_all[1:, :], x_all[:-1, :]
    rows = []
    for r in range(3):
        rhs: cp.Expression = par["offsets"][:, r]
        for c in range(3):
            if (r, c) in a_entries:
                rhs = rhs + cp.multiply(par[f"A{r}{c}"], x_prev[:, c])
            elif A_constant[r, c] != 0.0:
                rhs = rhs + A_constant[r, c] * x_prev[:, c]
        for c in range(2):
            if (r, c) in b_entries:
                rhs = rhs + cp.multiply(par[f"B{r}{c}"], u[:, c])
            elif B_constant[r, c] != 0.0:
                rhs = rhs + B_constant[r, c] * u[:, c]
        rows.append(x_pred[:, r] == rhs)
    return rows


def _bounds(
    problem: CECProblem, par: dict[str, cp.Expression], x_all: cp.Variable, u: cp.Variable
) -> list[cp.Constraint]:
    """The control bounds, and the hard map bounds on p_1 .. p_T: two (2,) parameters
    broadcast over the horizon."""
    T = problem.horizon
    x_pred = x_all[1:, :]
    return [
        u >= np.tile(problem.u_lower, (T, 1)),
        u <= np.tile(problem.u_upper, (T, 1)),
        x_pred[:, :2] >= par["map_lower"],
        x_pred[:, :2] <= par["map_upper"],
    ]


def _obstacles(
    problem: CECProblem, par: dict[str, cp.Expression], x_all: cp.Variable, slack: cp.Variable
) -> list[cp.Constraint]:
    """``n_ij' p_{i+1} + s_ij >= b_ij``, one stacked constraint per obstacle (plus
    ``h_ij th_{i+1}`` on the left with ``heading_room_gradient``)."""
    x_pred = x_all[1:, :]
    rows = []
    for j in range(problem.n_obstacles):
        lhs = cp.sum(cp.multiply(par[f"normal{j}"], x_pred[:, :2]), axis=1) + slack[:, j]
        if f"heading{j}" in par:
            lhs = lhs + cp.multiply(par[f"heading{j}"], x_pred[:, 2])
        rows.append(lhs >= par["bounds"][:, j])
        if f"base_normal{j}" in par:  # the base margin's row, sharing the slack
            base = cp.sum(cp.multiply(par[f"base_normal{j}"], x_pred[:, :2]), axis=1)
            rows.append(base + slack[:, j] >= par["base_bounds"][:, j])
    return rows


def _tracking_cost(
    problem: CECProblem, par: dict[str, cp.Expression], x_all: cp.Variable, u: cp.Variable
) -> cp.Expression:
    """The Gauss-Newton cost as sums of squares: position residuals ``sqrt(w_i) p' L``
    against their weighted references (``Q = L L'``), the heading residual model and the
    control residuals ``sqrt(gamma^i) u' L_R``."""
    x_pred = x_all[1:, :]
    sqrt_state = np.diag(np.sqrt(problem.state_weights))
    sqrt_control = np.diag(np.sqrt(problem.discounts))
    return (
        cp.sum_squares(sqrt_state @ x_pred[:, :2] @ problem.Q_factor - par["ref_weighted"])
        + cp.sum_squares(cp.multiply(par["heading_gain"], x_pred[:, 2]) + par["heading_offset"])
        + cp.sum_squares(sqrt_control @ u @ problem.R_factor)
    )
