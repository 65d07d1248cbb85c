"""The QP's value arrays and their numpy fill from the shared linearisation.

:class:`QPFill` builds the CEC QP's fixed structure (:mod:`mpc_zoo.controllers.qp.structure`)
for one :class:`~mpc_zoo.cec.CECProblem` and, at every solve, translates the
problem's :class:`~mpc_zoo.cec.LinearisedQP` into the value arrays in triplet
order, in place. The compiled fill (:mod:`mpc_zoo.controllers.qp.compiled_fill`) writes the
same arrays with the same numbers; SQP's merit and model values read them either way.
"""

from __future__ import annotations

import numpy as np

from mpc_zoo.cec import CECProblem, LinearisedQP, Nominal
from mpc_zoo.controllers.qp.structure import (
    FloatArray,
    QPData,
    QPStructure,
    constraint_triplets,
    cost_triplets,
    obstacle_row_width,
    qp_layout,
    row_bounds,
)


class QPFill:
    """The QP's value arrays and their translation from a :class:`LinearisedQP`."""

    def __init__(self, problem: CECProblem) -> None:
        T, n_obs = problem.horizon, problem.n_obstacles
        lay = qp_layout(T, n_obs, base_rows=problem.linearised_heading_room)
        A = constraint_triplets(problem, lay)
        P = cost_triplets(problem, lay)
        A_rows, A_cols, self.A_vals = A.arrays()
        P_rows, P_cols, self.P_vals = P.arrays()
        lower, upper = row_bounds(problem, lay)
        # l and u side by side in one buffer (a compiled fill's gathers read both).
        self.lu = np.concatenate([lower, upper])
        self.l, self.u = self.lu[: lay.m], self.lu[lay.m :]
        self.slices = {**A.slices, **P.slices}
        equality = np.zeros(lay.m, dtype=bool)
        equality[lay.D.ravel()] = True
        self.q = np.zeros(lay.n)
        self.q[lay.S] = problem.slack_weights[:, None]
        self.structure = QPStructure(
            n=lay.n,
            m=lay.m,
            P_rows=P_rows,
            P_cols=P_cols,
            A_rows=A_rows,
            A_cols=A_cols,
            equality=equality,
            lower_finite=np.isfinite(self.l),
            upper_finite=np.isfinite(self.u),
        )
        self.layout = lay
        self.horizon, self.n_obs = T, n_obs
        self.sqrt_q = problem.sqrt_q
        self.two_state_weights = 2.0 * problem.state_weights
        a_rows, a_cols = np.nonzero(problem.jacobians.A_nonzero)
        b_rows, b_cols = np.nonzero(problem.jacobians.B_nonzero)
        self._a_take = (slice(1, None), a_rows, a_cols)
        self._b_take = (slice(None), b_rows, b_cols)
        self._A_dyn, self._B_dyn = A.slices["dyn_A"], A.slices["dyn_B"]
        self._A_obs, self._P_theta = A.slices["obs_p"], P.slices["heading"]
        self._dyn_flat = lay.D.ravel()
        self._dyn_first = lay.D[0]
        self._obs_flat = lay.O.ravel()
        self._slack_flat = lay.SP.ravel()
        self._first_speed_row = int(lay.UB[0, 0])
        self._v_upper = float(problem.u_upper[0])
        self._pos_flat = lay.X[:, :2].ravel()
        self._theta_flat = lay.X[:, 2].copy()
        self._obs_width = obstacle_row_width(problem)
        self._obs_rows = np.zeros((T, n_obs, self._obs_width))
        self._A_obs_base = A.slices["obs_base_p"]
        self._obs_base_flat = lay.OB.ravel()

    def fill(self, lin: LinearisedQP) -> QPData:
        """Write the linearised problem into the value arrays (views, not copies)."""
        # Dynamics rows x_{i+1} - A_i x_i - B_i u_i = offsets_i, with A_0 x_0 moved to the
        # right-hand side (x_0 is the measured state, not a variable).
        self.l[self._dyn_flat] = lin.offsets.ravel()
        self.l[self._dyn_first] += lin.A[0] @ lin.x0
        self.u[self._dyn_flat] = self.l[self._dyn_flat]
        self.A_vals[self._A_dyn] = lin.A[self._a_take].ravel()
        self.A_vals[self._A_dyn] *= -1.0
        self.A_vals[self._B_dyn] = lin.B[self._b_take].ravel()
        self.A_vals[self._B_dyn] *= -1.0
        self.l[self.layout.MB], self.u[self.layout.MB] = lin.map_lower, lin.map_upper
        if lin.heading_coefficients is None:
            self.A_vals[self._A_obs] = lin.normals.ravel()
        else:
            self._obs_rows[..., :2] = lin.normals
            self._obs_rows[..., 2] = lin.heading_coefficients
            self.A_vals[self._A_obs] = self._obs_rows.ravel()
        if lin.base_normals is not None and lin.base_bounds is not None:
            self.A_vals[self._A_obs_base] = lin.base_normals.ravel()
            self.l[self._obs_base_flat] = lin.base_bounds.ravel()
        self.l[self._obs_flat] = lin.bounds.ravel()
        if lin.slack_caps is not None:
            self.u[self._slack_flat] = lin.slack_caps.ravel()
            self.u[self._first_speed_row] = min(self._v_upper, lin.first_speed_limit)
        self.q[self._pos_flat] = lin.reference.position_linear.ravel()
        # The heading residual rho + jac (theta - theta_bar), squared and weighted.
        theta = lin.nominal.states[1:, 2]
        rho = self.sqrt_q * lin.heading_versine
        jac = self.sqrt_q * lin.heading_sine
        cw2 = self.two_state_weights
        self.P_vals[self._P_theta] = cw2 * jac * jac
        self.q[self._theta_flat] = cw2 * jac * (rho - jac * theta)
        return self.data()

    def data(self) -> QPData:
        return QPData(P_vals=self.P_vals, q=self.q, A_vals=self.A_vals, l=self.l, u=self.u)

    def objective(self, z: FloatArray) -> float:
        """``1/2 z'Pz + q'z`` with the current values."""
        s = self.structure
        quad = self.P_vals * z[s.P_rows] * z[s.P_cols]
        quad = np.where(s.P_rows == s.P_cols, quad, 2.0 * quad)
        return float(0.5 * quad.sum() + self.q @ z)

    def point(self, nominal: Nominal) -> FloatArray:
        """The nominal trajectory as a point of the QP, slacks at their least values."""
        lay = self.layout
        z = np.zeros(self.structure.n)
        z[lay.U] = nominal.controls
        z[lay.X] = nominal.states[1:]
        width = self._obs_width
        rows = self.A_vals[self._A_obs].reshape(self.horizon, self.n_obs, width)
        offsets = self.l[lay.O]
        z[lay.S] = np.maximum(
            0.0, offsets - np.einsum("toi,ti->to", rows, nominal.states[1:, :width])
        )
        if lay.OB.size:
            base = self.A_vals[self._A_obs_base].reshape(self.horizon, self.n_obs, 2)
            needed = self.l[lay.OB] - np.einsum("toi,ti->to", base, nominal.states[1:, :2])
            z[lay.S] = np.maximum(z[lay.S], needed)
        return z
