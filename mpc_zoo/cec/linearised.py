"""What a linearisation of the CEC problem is made of: the structure of the dynamics'
Jacobians, the weighted reference window, and :class:`LinearisedQP`, the problem
linearised about a nominal trajectory that every QP family writes into its solver."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from mpc_zoo.cec.trajectories import Nominal
from mpc_zoo.model import CONTROL_DIM, STATE_DIM, FloatArray, Problem, step_casadi


@dataclass(frozen=True)
class JacobianStructure:
    """Which entries of ``A = df/dx`` (3x3) and ``B = df/du`` (3x2) vary with the
    linearisation point, and the values of the others (0 where they vary)."""

    A_varies: NDArray[np.bool_]
    A_constant: FloatArray
    B_varies: NDArray[np.bool_]
    B_constant: FloatArray

    @property
    def A_nonzero(self) -> NDArray[np.bool_]:
        """The structurally nonzero entries of A."""
        return self.A_varies | (self.A_constant != 0.0)

    @property
    def B_nonzero(self) -> NDArray[np.bool_]:
        return self.B_varies | (self.B_constant != 0.0)


def jacobian_structure(problem: Problem) -> JacobianStructure:
    """The structure of the dynamics' Jacobians, read from the symbolic derivative of
    :func:`mpc_zoo.model.step_casadi`: an entry is a structural zero, a constant, or
    varies with the point."""
    import casadi as ca

    x = ca.SX.sym("x", STATE_DIM)
    u = ca.SX.sym("u", CONTROL_DIM)
    f = step_casadi(problem, x, u)
    parts = []
    for jacobian in (ca.jacobian(f, x), ca.jacobian(f, u)):
        rows, cols = jacobian.shape
        varies = np.zeros((rows, cols), dtype=bool)
        constant = np.zeros((rows, cols))
        for r in range(rows):
            for c in range(cols):
                entry = jacobian[r, c]
                if entry.is_constant():
                    constant[r, c] = float(ca.evalf(entry))
                else:
                    varies[r, c] = True
        parts += [varies, constant]
    return JacobianStructure(*parts)


@dataclass(frozen=True)
class ReferenceTerms:
    """The reference over the horizon and its weighted forms, for one phase of it."""

    references: FloatArray
    """r_{t+1} .. r_{t+T}, shape (T, 3)."""
    position_linear: FloatArray
    """``-2 w_i Q r_{t+i+1}`` (T, 2): the linear term of the expanded position cost
    ``w_i (p - r)' Q (p - r)``, for solvers that take ``1/2 z'Pz + q'z``."""
    weighted_references: FloatArray
    """``sqrt(w_i) r_{t+i+1}' L`` (T, 2) with ``Q = L L'``: the target of the position
    residual ``sqrt(w_i) p' L``, for solvers that take sums of squares."""


@dataclass(frozen=True)
class LinearisedQP:
    """The CEC problem linearised about a nominal trajectory ``(xb, ub)``.

    In the predicted states ``x_1 .. x_T``, the controls ``u_0 .. u_{T-1}`` and the
    obstacle slacks ``s`` (the weights are the problem's, :class:`CECProblem`)::

        min  sum_i  w_i (p_{i+1} - r_{i+1})' Q (p_{i+1} - r_{i+1})
                  + w_i q (versine_i + sine_i (th_{i+1} - thb_{i+1}))^2
                  + gamma^i u_i' R u_i + slack_weight_i sum_j s_ij
        s.t. x_{i+1} = offsets_i + A_i x_i + B_i u_i,   x_0 = x0
             normals_ij' p_{i+1} + s_ij >= bounds_ij,  s >= 0
             u_lower <= u_i <= u_upper,  map_lower <= p_{i+1} <= map_upper

    The heading term is the Gauss-Newton model of the residual
    ``sqrt(q) (1 - cos(th - alpha))``: exact, with its exact gradient, at the nominal.
    """

    t: int
    x0: FloatArray
    """The measured state, (3,)."""
    nominal: Nominal
    A: FloatArray
    """df/dx at (xb_i, ub_i), (T, 3, 3)."""
    B: FloatArray
    """df/du at (xb_i, ub_i), (T, 3, 2)."""
    nominal_next: FloatArray
    """``f(xb_i, ub_i)``, (T, 3)."""
    offsets: FloatArray
    """``f(xb_i, ub_i) - A_i xb_i - B_i ub_i``, (T, 3)."""
    reference: ReferenceTerms
    heading_versine: FloatArray
    """``1 - cos(thb_{i+1} - alpha_{i+1})``, (T,)."""
    heading_sine: FloatArray
    """``sin(thb_{i+1} - alpha_{i+1})``: the versine's derivative, (T,)."""
    normals: FloatArray
    """Unit normals of the obstacle half-spaces, (T, n_obs, 2)."""
    bounds: FloatArray
    """Offsets of the obstacle half-spaces, (T, n_obs)."""
    map_lower: FloatArray
    """Lower bound on every predicted position, (2,) (:func:`mpc_zoo.cec.map_bounds`)."""
    map_upper: FloatArray
    slack_caps: FloatArray | None = None
    """With ``hard_obstacles``: the most each slack may be, (T, n_obs), so that the
    half-space, moved back by its margin, is hard (:meth:`CECProblem.slack_caps`)."""
    first_speed_limit: float = math.inf
    """With ``hard_obstacles``: the most v_0 may be (:meth:`CECProblem.first_speed_limit`)."""
    heading_coefficients: FloatArray | None = None
    """With ``heading_room_gradient``: the coefficient of th_{i+1} in each obstacle row,
    (T, n_obs), which then reads ``normals' p + heading_coefficients th + s >= bounds``
    (``normals`` no longer unit: they carry the margin's position gradient)."""
    base_normals: FloatArray | None = None
    """With ``heading_room_gradient``: a second row per obstacle and stage, sharing its
    slack, ``base_normals' p + s >= base_bounds``: the plain half-space of the margin that
    faces no obstacle, (T, n_obs, 2). The heading room only ever adds to that margin, but
    its linearisation, far from the nominal heading, can fall below it; this row keeps the
    QP's margin at least the base one."""
    base_bounds: FloatArray | None = None
    """(T, n_obs), see :attr:`base_normals`."""
