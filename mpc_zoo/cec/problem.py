"""The CEC problem of :mod:`mpc_zoo.cec` as one object every solver family translates.

:class:`CECProblem` is built once from ``(Problem, CECSettings)`` and holds everything the
finite-horizon problem is made of: the horizon reference window, the state, control,
terminal and slack weights, the obstacle margins, the map bounds, the structure of the
dynamics' Jacobians, the symbolic (CasADi) stage and terminal costs and constraints from
which the NLP is built, and :meth:`CECProblem.linearise`, which gives the problem
linearised about a nominal trajectory as a :class:`~mpc_zoo.cec.linearised.LinearisedQP`.
A solver family only translates: the NLP controller puts the symbolic pieces into its
``nlpsol``, the sparse-QP controller writes a ``LinearisedQP`` into its triplets, the
cvxpy controller into its parameters. The numbers it shares with the free functions of
:mod:`~mpc_zoo.cec.geometry`, :mod:`~mpc_zoo.cec.cost` and
:mod:`~mpc_zoo.cec.trajectories` (the map bounds, the objective, the violation, the first
guess) are theirs: its methods call them with its problem and settings.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from mpc_zoo.cec import cost, geometry, trajectories
from mpc_zoo.cec.linearised import LinearisedQP, ReferenceTerms, jacobian_structure
from mpc_zoo.cec.settings import CECSettings
from mpc_zoo.cec.trajectories import Nominal
from mpc_zoo.model import (
    STATE_DIM,
    FloatArray,
    Problem,
    jacobians,
    reference_phase,
    step,
    step_casadi,
)

CORE_SMOOTHING = 1e-6
"""Metres added in quadrature to the distance of the hard obstacle rows (``hard_obstacles``)
so that their derivative exists at an obstacle's centre: it moves the distance by at most
1e-12 m / distance."""


class CECProblem:
    """The finite-horizon CEC problem of :mod:`mpc_zoo.cec` for one problem and settings."""

    def __init__(self, problem: Problem, settings: CECSettings) -> None:
        self.problem = problem
        self.settings = settings
        self.horizon = settings.horizon
        self.n_obstacles = len(problem.obstacles)
        self.weights = cost.weights(problem, settings)
        self.discounts = self.weights.discounts
        """gamma^i, the weight of u_i and of x_{i+1}'s stage cost, (T,)."""
        state_weights = self.discounts.copy()
        state_weights[-1] += self.weights.terminal_discount
        self.state_weights = state_weights
        """The weight w_i of x_{i+1}'s state cost, the terminal term included, (T,)."""
        self.slack_weights = self.weights.slack_penalty * self.discounts
        """The exact-L1 weight of each slack of x_{i+1}, (T,)."""
        self.sqrt_q = math.sqrt(self.weights.q)
        self.Q_factor = np.linalg.cholesky(self.weights.Q)
        """L with Q = L L': the position residual of a sum of squares is ``p' L``."""
        self.R_factor = np.linalg.cholesky(self.weights.R)
        self.margin_model = geometry.margin_model(problem, settings)
        """The margins and, with ``heading_room``, how a state facing an obstacle adds
        to them (:class:`mpc_zoo.risk.MarginModel`)."""
        self.linearised_heading_room = bool(
            settings.heading_room_gradient and self.margin_model.heading_aware and self.n_obstacles
        )
        """Whether the linearisations carry the heading room's gradient and the base rows:
        ``heading_room_gradient``, with a heading room to linearise (none without position
        noise) and obstacles to apply it to."""
        self.margins = self.margin_model.stage_margins
        """The margin of x_{i+1} facing no obstacle, (T,)."""
        self.obstacle_centers = problem.obstacle_centers
        self.obstacle_radii = problem.obstacle_radii
        self.inflated_radii = self.obstacle_radii[None, :] + self.margins[:, None]
        """Obstacle radius plus the margin of x_{i+1} facing no obstacle, (T, n_obs)."""
        self.u_lower = problem.u_lower
        self.u_upper = problem.u_upper
        self.jacobians = jacobian_structure(problem)
        # A periodic reference: one period plus a horizon of it, flattened, gives every
        # step's window by slicing; an aperiodic one is tabulated over the episode.
        cycle = problem.reference_period or problem.n_steps
        table = trajectories.horizon_references(problem, 0, cycle + self.horizon)
        self._reference_table = np.ascontiguousarray(table.ravel())
        self._reference_terms: dict[int, ReferenceTerms] = {}

    # -- data --------------------------------------------------------------------------
    def reference_parameters(self, t: int) -> FloatArray:
        """r_{t+1} .. r_{t+T} flattened (a view, (3T,)): the values of
        :func:`~mpc_zoo.cec.trajectories.horizon_references`."""
        start = STATE_DIM * (reference_phase(self.problem, t) + 1)
        window = self._reference_table[start : start + STATE_DIM * self.horizon]
        if window.size < STATE_DIM * self.horizon:  # aperiodic, past the tabulated episode
            return trajectories.horizon_references(self.problem, t, self.horizon)[1:].ravel()
        return window

    def reference_terms(self, t: int) -> ReferenceTerms:
        """The reference window and its weighted forms; cached per phase of the period."""
        key = reference_phase(self.problem, t)
        terms = self._reference_terms.get(key)
        if terms is None:
            refs = trajectories.horizon_references(self.problem, t, self.horizon)[1:]
            w = self.state_weights
            terms = ReferenceTerms(
                references=refs,
                position_linear=-2.0 * w[:, None] * (refs[:, :2] @ self.weights.Q.T),
                weighted_references=np.sqrt(w)[:, None] * (refs[:, :2] @ self.Q_factor),
            )
            self._reference_terms[key] = terms
        return terms

    def map_bounds(self, x: FloatArray) -> tuple[FloatArray, FloatArray]:
        """The bounds on every predicted position (:func:`mpc_zoo.cec.geometry.map_bounds`)."""
        return geometry.map_bounds(self.problem, self.settings, x)

    def objective(self, t: int, x: FloatArray, controls: FloatArray) -> float:
        """The exact objective with the L1 obstacle penalty (:func:`mpc_zoo.cec.cost.objective`)."""
        return cost.objective(self.problem, self.settings, t, x, controls)

    def constraint_violation(self, states: FloatArray) -> FloatArray:
        """The obstacle rows' violation by x_1 .. x_T
        (:func:`mpc_zoo.cec.geometry.constraint_violation`)."""
        return geometry.constraint_violation(self.problem, self.settings, states)

    # -- trajectories ------------------------------------------------------------------
    def rollout(self, x: FloatArray, controls: FloatArray) -> FloatArray:
        """Noise-free states x_0 .. x_T under ``controls``: :func:`mpc_zoo.model.step`'s
        arithmetic in plain floats (the same numbers, tested), because a numpy call per
        step would cost more than a whole QP solve at this size."""
        dt = self.problem.dt
        out = np.empty((controls.shape[0] + 1, STATE_DIM))
        px, py, th = float(x[0]), float(x[1]), float(x[2])
        out[0] = (px, py, th)
        for i, (v, omega) in enumerate(np.asarray(controls).tolist()):
            px, py, th = (
                px + dt * (v * math.cos(th)),
                py + dt * (v * math.sin(th)),
                th + dt * omega,
            )
            out[i + 1] = (px, py, th)
        return out

    def feasible_guess(self, t: int, x: FloatArray) -> Nominal:
        """The proportional law rolled out (:func:`mpc_zoo.cec.trajectories.feasible_guess`)."""
        states, controls = trajectories.feasible_guess(self.problem, self.settings, t, x)
        return Nominal(states, controls, "feasible-guess")

    # -- the linearisation -------------------------------------------------------------
    def linearise(self, t: int, x: FloatArray, nominal: Nominal) -> LinearisedQP:
        """The problem at step ``t`` from state ``x`` linearised about ``nominal``."""
        states, controls = nominal.states, nominal.controls
        xb = states[: self.horizon]
        A, B = jacobians(self.problem, xb, controls)
        nominal_next = step(self.problem, xb, controls)
        offsets = (
            nominal_next
            - np.matmul(A, xb[:, :, None])[:, :, 0]
            - np.matmul(B, controls[:, :, None])[:, :, 0]
        )
        reference = self.reference_terms(t)
        heading_error = states[1:, 2] - reference.references[:, 2]
        # Tangent half-spaces at the projections of the nominal points onto the inflated
        # circles (radius + margin of that step). A heading-aware margin is taken at the
        # nominal heading: a constant of this QP, re-evaluated at every linearisation.
        inflated = self.inflated_radii
        heading_coefficients = None
        if self.margin_model.heading_aware:
            margins, d_position, d_heading = self.margin_model.state_margin_gradients(
                states[1:], self.obstacle_centers
            )
            inflated = self.obstacle_radii[None, :] + margins
        normals, bounds = geometry.obstacle_halfspaces(
            self.obstacle_centers, inflated, states[1:, :2]
        )
        base_normals = base_bounds = None
        if self.linearised_heading_room:
            base_normals, base_bounds = self._base_halfspaces(x, states)
            # ||p - c|| - r - M(p, theta) >= 0 with M linearised at the nominal: the row
            # n' p - dM/dp' p - dM/dtheta theta >= n' c + r + M - dM/dp' pb - dM/dtheta thb.
            normals = normals - d_position
            heading_coefficients = -d_heading
            bounds = bounds - (
                np.einsum("tmi,ti->tm", d_position, states[1:, :2])
                + d_heading * states[1:, 2, None]
            )
        if self.settings.exact_first_stage and self.n_obstacles:
            ray_normals, ray_bounds, defined = geometry.ray_halfspaces(
                x, self.obstacle_centers, inflated[0]
            )
            normals[0, defined], bounds[0, defined] = ray_normals[defined], ray_bounds[defined]
            if heading_coefficients is not None:
                # x_1's position is exact on the ray; its margin still turns with th_1
                bounds[0, defined] += heading_coefficients[0, defined] * states[1, 2]
        if self.settings.first_stage_entry and self.n_obstacles:
            self._entry_rows(
                x,
                states,
                inflated[0],
                normals,
                bounds,
                heading_coefficients,
                base_normals,
                base_bounds,
            )
        lower, upper = self.map_bounds(x)
        caps, speed_limit = None, math.inf
        if self.settings.hard_obstacles:
            if base_normals is None or base_bounds is None:
                caps = self.slack_caps(x, normals, bounds, inflated)
            else:
                # The shared slack is capped at the base margin, so that the base row keeps
                # the obstacle itself hard as the plain rows do (and the heading room's
                # linearised excess over the base margin is hard too); the caps grow where
                # standing still needs more, so standing still stays feasible.
                caps = np.maximum(
                    self.slack_caps(x, base_normals, base_bounds, self.inflated_radii),
                    self.slack_caps(
                        x, normals, bounds, self.inflated_radii, heading_coefficients, states
                    ),
                )
            speed_limit = self.first_speed_limit(x)
        return LinearisedQP(
            t=t,
            x0=x,
            nominal=nominal,
            A=A,
            B=B,
            nominal_next=nominal_next,
            offsets=offsets,
            reference=reference,
            heading_versine=1.0 - np.cos(heading_error),
            heading_sine=np.sin(heading_error),
            normals=normals,
            bounds=bounds,
            map_lower=lower,
            map_upper=upper,
            slack_caps=caps,
            first_speed_limit=speed_limit,
            heading_coefficients=heading_coefficients,
            base_normals=base_normals,
            base_bounds=base_bounds,
        )

    def _base_halfspaces(self, x: FloatArray, states: FloatArray) -> tuple[FloatArray, FloatArray]:
        """The plain half-spaces of the margin facing no obstacle (x_1's on its ray with
        ``exact_first_stage``), (T, n_obs, 2) and (T, n_obs)."""
        normals, bounds = geometry.obstacle_halfspaces(
            self.obstacle_centers, self.inflated_radii, states[1:, :2]
        )
        if self.settings.exact_first_stage:
            ray_normals, ray_bounds, defined = geometry.ray_halfspaces(
                x, self.obstacle_centers, self.inflated_radii[0]
            )
            normals[0, defined], bounds[0, defined] = ray_normals[defined], ray_bounds[defined]
        return normals, bounds

    def _entry_rows(
        self,
        x: FloatArray,
        states: FloatArray,
        inflated_first: FloatArray,
        normals: FloatArray,
        bounds: FloatArray,
        heading_coefficients: FloatArray | None,
        base_normals: FloatArray | None,
        base_bounds: FloatArray | None,
    ) -> None:
        """``first_stage_entry``: x_1's rows, in place, for each obstacle whose edge the
        robot's ray enters while the robot is inside the row's inflated circle (outside
        it, the ray row is exact already), taken at the entry point: the tangent there,
        with the margin of a state at that point and x_1's nominal heading (its heading
        coefficient kept, as on the ray rows)."""
        entries = geometry.ray_entries(x, self.obstacle_centers, self.obstacle_radii)
        if not np.any(np.isfinite(entries)):
            return
        p0 = np.asarray(x, dtype=float)[:2]
        from_centres = p0 - self.obstacle_centers
        distance_squared = np.einsum("mi,mi->m", from_centres, from_centres)
        heading = np.array([math.cos(float(x[2])), math.sin(float(x[2]))])
        moved = states[1:].copy()
        for j in np.flatnonzero(np.isfinite(entries)):
            center = self.obstacle_centers[j]
            point = p0 + entries[j] * heading
            diff = point - center
            normal = diff / np.hypot(diff[0], diff[1])
            # written out (no BLAS dot), so that the compiled fill can repeat it exactly
            offset = float(normal[0] * center[0]) + float(normal[1] * center[1])
            if (
                base_normals is not None
                and base_bounds is not None
                and distance_squared[j] - self.inflated_radii[0, j] ** 2 <= 0.0
            ):
                base_normals[0, j] = normal
                base_bounds[0, j] = offset + self.inflated_radii[0, j]
            if distance_squared[j] - inflated_first[j] ** 2 > 0.0:
                continue
            normals[0, j] = normal
            if heading_coefficients is None:
                bounds[0, j] = offset + inflated_first[j]
                continue
            moved[0, :2] = point
            margins, _, d_heading = self.margin_model.state_margin_gradients(
                moved, self.obstacle_centers[j : j + 1]
            )
            heading_coefficients[0, j] = -d_heading[0, 0]
            radius = self.obstacle_radii[j] + margins[0, 0]
            bounds[0, j] = (offset + radius) - d_heading[0, 0] * states[1, 2]

    def first_speed_limit(self, x: FloatArray) -> float:
        """The largest v_0 that keeps x_1 out of every obstacle, exactly (the linearising
        controllers' bound under ``hard_obstacles``; the NLP's obstacle rows are exact).

        x_1 lies on the ray from ``x``'s position along its heading (the measured heading
        is no linearisation), at distance ``v_0 dt``; the limit is where that ray enters
        the nearest obstacle ahead, or ``inf``. The linearised half-spaces cannot say
        this: a tangent taken at a nominal point beside the robot lets a fast first step
        cut into the circle. A robot already inside an obstacle is not limited here (its
        slack caps keep it from going deeper). Stopping to turn away whenever the robot
        faces an obstacle from inside its margin was tried and measured worse (held-out
        seeds: the noise walks a standing robot in, and tracking suffers)."""
        entries = geometry.ray_entries(x, self.obstacle_centers, self.obstacle_radii)
        return float(np.min(entries)) / self.problem.dt if entries.size else math.inf

    def core_allowance(self, x: FloatArray) -> FloatArray:
        """How deep inside each obstacle the robot at ``x`` already is (0 outside), (n_obs,).

        With ``hard_obstacles`` every predicted position keeps ``||p - c_j|| >= r_j -
        allowance_j``: out of the obstacle, or no deeper than now. Standing still (v = 0)
        keeps every predicted position at ``x``'s, so the constraint can always be met."""
        diff = np.asarray(x, dtype=float)[:2] - self.obstacle_centers
        return np.maximum(0.0, self.obstacle_radii - np.hypot(diff[:, 0], diff[:, 1]))

    def slack_caps(
        self,
        x: FloatArray,
        normals: FloatArray,
        bounds: FloatArray,
        inflated: FloatArray,
        heading_coefficients: FloatArray | None = None,
        states: FloatArray | None = None,
    ) -> FloatArray:
        """The linearised :meth:`core_allowance`: the largest slack of each half-space
        ``n' p + s >= b``, (T, n_obs).

        ``b - (n' c + r)`` is the half-space's margin (``inflated - r``), so a slack up to
        it keeps ``n' p >= n' c + r``, the tangent of the obstacle itself. Where the
        measured position is already past that tangent the cap grows to reach it: the
        predicted positions of a standing robot stay at ``x``'s, in the linearised
        dynamics too (zero speed at the nominal turn rates keeps the nominal headings), so
        the QP stays feasible."""
        margins = inflated - self.obstacle_radii[None, :]
        here = normals @ np.asarray(x, dtype=float)[:2]
        if heading_coefficients is not None and states is not None:
            # standing still keeps the nominal headings (see above)
            here = here + heading_coefficients * states[1:, 2, None]
        return np.maximum(margins, bounds - here)

    # -- the symbolic problem (CasADi) -------------------------------------------------
    def state_cost_symbolic(self, x: Any, r: Any) -> Any:
        """``p~' Q p~ + q (1 - cos(theta - alpha))^2`` of a predicted state against its
        reference; smooth and 2 pi periodic in the heading, which needs no wrapping."""
        import casadi as ca

        dp = x[:2] - r[:2]
        return (
            ca.bilin(ca.DM(self.weights.Q), dp, dp)
            + self.weights.q * (1.0 - ca.cos(x[2] - r[2])) ** 2
        )

    def control_cost_symbolic(self, i: int, u: Any) -> Any:
        """The discounted control cost ``gamma^i u_i' R u_i``."""
        import casadi as ca

        return self.weights.gamma**i * ca.bilin(ca.DM(self.weights.R), u, u)

    def stage_state_cost_symbolic(self, i: int, x: Any, slacks: Any, r: Any) -> Any:
        """The discounted cost of the predicted state x_{i+1} (against r_{t+i+1}) and the
        exact-L1 penalty on its obstacle slacks."""
        import casadi as ca

        state = self.state_cost_symbolic(x, r)
        return self.weights.gamma**i * (state + self.weights.slack_penalty * ca.sum1(slacks))

    def terminal_cost_symbolic(self, x: Any, r: Any) -> Any | None:
        """The terminal term on x_T, or None when its weight is zero."""
        if self.weights.terminal_discount <= 0.0:
            return None
        return self.weights.terminal_discount * self.state_cost_symbolic(x, r)

    def dynamics_gap_symbolic(self, x: Any, u: Any, x_next: Any) -> Any:
        """``x_{i+1} - f(x_i, u_i)``, zero on a feasible trajectory."""
        return x_next - step_casadi(self.problem, x, u)

    def obstacle_core_symbolic(self, x: Any) -> list[Any]:
        """``||p - c_j|| - r_j`` per obstacle: with ``hard_obstacles``, kept at least
        ``-core_allowance(x_now)_j`` without any slack."""
        import casadi as ca

        centers, radii = self.obstacle_centers, self.obstacle_radii
        # + CORE_SMOOTHING^2 under the root: differentiable at the centre itself (a robot
        # measured there, standing still, is a point these rows must take)
        return [
            ca.sqrt((x[0] - centers[j, 0]) ** 2 + (x[1] - centers[j, 1]) ** 2 + CORE_SMOOTHING**2)
            - radii[j]
            for j in range(self.n_obstacles)
        ]

    def obstacle_constraints_symbolic(self, i: int, x: Any, slacks: Any) -> list[Any]:
        """One expression per obstacle, ``>= 0`` where x_{i+1} (softened by its slack)
        keeps the obstacle's margin: ``||p - c_j|| + s_j - (r_j + margin_i)``."""
        import casadi as ca

        centers, radii = self.obstacle_centers, self.obstacle_radii
        rows = []
        # With heading room or hard rows the distance is smoothed as the hard rows' is, so
        # that a predicted state at the centre itself (the standing-still retry of a robot
        # measured there) has a value and a derivative; the fixed-margin presets keep the
        # plain distance, so their figures reproduce to the bit.
        smoothing = (
            CORE_SMOOTHING**2
            if self.margin_model.heading_aware or self.settings.hard_obstacles
            else 0.0
        )
        for j in range(self.n_obstacles):
            squared = (x[0] - centers[j, 0]) ** 2 + (x[1] - centers[j, 1]) ** 2
            dist = ca.sqrt(squared + smoothing) if smoothing else ca.sqrt(squared)
            margin = self.margin_model.symbolic_margin(i + 1, x, centers[j], dist)
            rows.append(dist + slacks[j] - (radii[j] + margin))
        return rows
