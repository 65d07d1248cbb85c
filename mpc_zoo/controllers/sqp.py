"""CEC by successive linearisation: sparse QPs, as the real-time iteration or full SQP.

The optimal control problem is the one of :mod:`mpc_zoo.cec` (the NLP controller solves the
same one). At every control step it is linearised about a nominal trajectory, the previous
plan shifted by one step and rolled out from the measured state (the first step starts
from :func:`mpc_zoo.cec.feasible_guess`), which gives the QP in
``z = (u_0..u_{T-1}, x_1..x_T, s)``:

- dynamics ``x_{i+1} = f(xb_i, ub_i) + A_i (x_i - xb_i) + B_i (u_i - ub_i)`` with ``x_0`` the
  measured state and ``A_i, B_i`` from :func:`mpc_zoo.model.jacobians`;
- Gauss-Newton cost, weight ``c_i = gamma^i`` (plus ``terminal_weight * gamma^T`` on x_T):
  residuals ``sqrt(Q) (p_{i+1} - r_{t+i+1})``, ``sqrt(R) u_i`` and the heading residual
  ``sqrt(q) (1 - cos(theta - alpha))`` linearised at the nominal heading (derivative
  ``sqrt(q) sin(theta - alpha)``), so the angle term ``q (1 - cos)^2`` is exact at the
  nominal point with its exact gradient;
- control bounds ``u_min <= u_i <= u_max``;
- each obstacle constraint as the tangent half-space at the projection of the nominal
  predicted point onto the circle inflated by its margin
  (:func:`mpc_zoo.cec.obstacle_halfspace`), ``n' p_{i+1} + s_{ij} >= b_{ij}``, ``s >= 0``,
  charged ``gamma^i * slack_penalty * s_{ij}`` (the exact L1 penalty of the NLP), so every
  QP is feasible;
- hard map bounds ``lower <= p_{i+1} <= upper``, one row per axis and predicted position,
  with ``(lower, upper) = cec.map_bounds(problem, settings, x)`` at the measured state:
  the map shrunk by ``map_margin``, widened to contain the current position. ``v = 0``
  with the nominal's turn rates keeps every linearised p_{i+1} at the measured position
  (the nominal is rolled out from it), so the QP stays feasible when noise has pushed the
  robot out of the map (or inside the margin).

``mode="rti"`` solves one QP per control step and applies its first control (the real-time
iteration). ``mode="sqp"`` iterates, each QP linearised about the last iterate, with a
backtracking line search on the exact L1 merit function :func:`mpc_zoo.cec.objective`
(nothing for the map: its bounds are hard in every QP) until the step ``max |du|`` falls
below ``tol`` or the model's predicted decrease is negligible, or ``max_sqp_iter`` QPs
have been solved.

The QP's sparsity pattern is fixed at construction (:class:`QPStructure`); a step only
writes numbers into preallocated triplet arrays and hands them to the backend
(:mod:`mpc_zoo.controllers.qp_backends`), which gathers them into its own CSC data arrays.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from mpc_zoo import cec
from mpc_zoo.controllers.base import (
    Controller,
    ControllerError,
    Status,
    StepResult,
    fallback_result,
    shifted_plan,
    stage_shift_index,
)
from mpc_zoo.controllers.qp_backends import (
    QPBackend,
    QPData,
    QPResult,
    QPStructure,
    installed_backends,
    make_backend,
)
from mpc_zoo.model import FloatArray, Problem, jacobians, step

MODES: tuple[str, ...] = ("rti", "sqp")

# Structurally nonzero entries of the unicycle's Jacobians (row, col); everything else is
# identically zero, which the constructor checks against model.jacobians.
A_PATTERN: tuple[tuple[int, int], ...] = ((0, 0), (0, 2), (1, 1), (1, 2), (2, 2))
B_PATTERN: tuple[tuple[int, int], ...] = ((0, 0), (1, 0), (2, 1))

# Default QP tolerances: loose enough for real time in RTI, tight in SQP so that the step
# norm can converge below ``tol``.
DEFAULT_QP_TOL: dict[tuple[str, str], float] = {
    ("rti", "osqp"): 1e-4,
    # 1e-7, not tighter: at 1e-8 and 1e-9 ADMM hit its iteration cap in 1-2 of 240 steps
    # of the seed-10 episode; SQP stops once the predicted decrease is below the QP's
    # accuracy (measured controls within ~1e-4 of IPOPT's).
    ("sqp", "osqp"): 1e-7,
}
DEFAULT_QP_TOL_OTHER: dict[str, float] = {"rti": 1e-7, "sqp": 1e-9}

ARMIJO = 1e-4
MIN_STEP = 2.0**-12


@dataclass(frozen=True)
class _Layout:
    """Index maps of the QP: variable blocks, row blocks and triplet slices."""

    U: np.ndarray  # (T, 2) variable index of u_i
    X: np.ndarray  # (T, 3) variable index of x_{i+1}
    S: np.ndarray  # (T, n_obs) obstacle slacks
    D: np.ndarray  # (T, 3) dynamics rows
    O: np.ndarray  # (T, n_obs) obstacle rows
    MB: np.ndarray  # (T, 2) map-bound rows, l <= p_{i+1} <= u
    var_shift: np.ndarray  # z index of the same entity one stage later (last repeated)
    row_shift: np.ndarray
    A_dyn: slice  # triplets -A_i[r, c] for i >= 1, shape (T-1, 5)
    B_dyn: slice  # triplets -B_i[r, c], shape (T, 3)
    A_obs: slice  # triplets of the obstacle normals, shape (T, n_obs, 2)
    P_theta: slice  # P triplets of the heading curvature, shape (T,)


class SQPController(Controller):
    """Successive-linearisation CEC on sparse QPs (RTI or full SQP)."""

    name = "sqp"

    def __init__(
        self,
        problem: Problem | None = None,
        preset: str | cec.CECSettings = cec.DEFAULT_PRESET,
        mode: str = "rti",
        backend: str = "osqp",
        tol: float = 1e-6,
        max_sqp_iter: int = 30,
        qp_tol: float | None = None,
        qp_max_iter: int | None = None,
        fail_at_steps: Iterable[int] = (),
        **cec_overrides: Any,
    ) -> None:
        super().__init__(problem)
        self.settings = cec.resolve_settings(preset, **cec_overrides)
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        installed = installed_backends()
        if not isinstance(backend, str) or backend not in installed:
            raise ValueError(
                f"unknown or uninstalled QP backend {backend!r}; installed: {', '.join(installed)}"
            )
        if not isinstance(tol, int | float) or not math.isfinite(tol) or tol <= 0:
            raise ValueError(f"tol must be > 0, got {tol!r}")
        if int(max_sqp_iter) != max_sqp_iter or max_sqp_iter < 1:
            raise ValueError(f"max_sqp_iter must be a positive integer, got {max_sqp_iter!r}")
        if qp_tol is not None and (not math.isfinite(qp_tol) or qp_tol <= 0):
            raise ValueError(f"qp_tol must be > 0 or None, got {qp_tol!r}")
        try:
            self.fail_at_steps = frozenset(int(s) for s in fail_at_steps)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"fail_at_steps must be step indices, got {fail_at_steps!r}") from exc
        self.mode = mode
        self.backend_name = backend
        self.tol = float(tol)
        self.max_sqp_iter = int(max_sqp_iter)
        if qp_tol is None:
            qp_tol = DEFAULT_QP_TOL.get((mode, backend), DEFAULT_QP_TOL_OTHER[mode])
        self.qp_tol = float(qp_tol)
        self.qp_max_iter = qp_max_iter
        self._build()

    # -- construction ------------------------------------------------------------------
    def _build(self) -> None:
        start = time.perf_counter()
        problem, settings = self.problem, self.settings
        self._check_jacobian_pattern()
        T = settings.horizon
        n_obs = len(problem.obstacles)
        self._T, self._n_obs = T, n_obs
        w = cec.weights(problem, settings)
        self._weights = w
        self._discounts = w.discounts
        self._state_weight = w.discounts.copy()
        self._state_weight[-1] += w.terminal_discount
        self._margins = cec.margins(problem, settings)
        self._centers = problem.obstacle_centers
        self._radii = problem.obstacle_radii
        self._sqrt_q = math.sqrt(w.q)

        counter = iter(range(10**9))

        def block(width: int) -> np.ndarray:
            return np.array([next(counter) for _ in range(T * width)], dtype=np.int64).reshape(
                T, width
            )

        U, X, S = block(2), block(3), block(n_obs)
        n = next(counter)
        counter = iter(range(10**9))
        D, UB, O, MB, SP = block(3), block(2), block(n_obs), block(2), block(n_obs)
        m = next(counter)

        a_rows: list[np.ndarray] = []
        a_cols: list[np.ndarray] = []
        a_vals: list[np.ndarray] = []
        slices: dict[str, slice] = {}
        cursor = 0

        def add(name: str, rows: np.ndarray, cols: np.ndarray, value: np.ndarray | float) -> None:
            nonlocal cursor
            rows, cols = np.broadcast_arrays(rows, cols)
            a_rows.append(rows.ravel())
            a_cols.append(cols.ravel())
            a_vals.append(np.broadcast_to(np.asarray(value, dtype=float), rows.shape).ravel())
            slices[name] = slice(cursor, cursor + rows.size)
            cursor += rows.size

        add("dyn_self", D, X, 1.0)
        ar = np.array([r for r, _ in A_PATTERN])
        ac = np.array([c for _, c in A_PATTERN])
        add("dyn_A", D[1:, ar], X[:-1, ac], 0.0)
        br = np.array([r for r, _ in B_PATTERN])
        bc = np.array([c for _, c in B_PATTERN])
        add("dyn_B", D[:, br], U[:, bc], 0.0)
        add("u_bounds", UB, U, 1.0)
        add("obs_p", O[:, :, None], X[:, None, :2], 0.0)
        add("obs_s", O, S, 1.0)
        add("map_bounds", MB, X[:, :2], 1.0)
        add("slack_pos", SP, S, 1.0)
        A_rows = np.concatenate(a_rows)
        A_cols = np.concatenate(a_cols)
        self._A_vals = np.concatenate(a_vals)

        # P: 2 x the Gauss-Newton weights (OSQP's 1/2 z'Pz convention), upper triangle.
        R2 = 2.0 * w.R
        Q2 = 2.0 * w.Q
        gam = self._discounts
        cw = self._state_weight
        p_rows = [
            U[:, [0, 0, 1]],
            X[:, [0, 0, 1]],
            X[:, 2],
        ]
        p_cols = [
            U[:, [0, 1, 1]],
            X[:, [0, 1, 1]],
            X[:, 2],
        ]
        p_vals = [
            gam[:, None] * np.array([R2[0, 0], R2[0, 1], R2[1, 1]]),
            cw[:, None] * np.array([Q2[0, 0], Q2[0, 1], Q2[1, 1]]),
            np.zeros(T),
        ]
        n_u_entries = 3 * T + 3 * T
        P_rows = np.concatenate([r.ravel() for r in p_rows])
        P_cols = np.concatenate([c.ravel() for c in p_cols])
        self._P_vals = np.concatenate([v.ravel() for v in p_vals])
        P_theta = slice(n_u_entries, n_u_entries + T)

        lower = np.full(m, -np.inf)
        upper = np.full(m, np.inf)
        equality = np.zeros(m, dtype=bool)
        equality[D.ravel()] = True
        lower[UB] = problem.u_lower
        upper[UB] = problem.u_upper
        # Map rows: both sides finite; the numbers, cec.map_bounds at the measured state,
        # are written at every step (until then they hold the plain map).
        lower[MB] = np.asarray(problem.map_min, dtype=float)
        upper[MB] = np.asarray(problem.map_max, dtype=float)
        lower[SP] = 0.0
        # obstacle rows: l is written at every step, u stays +inf
        lower[O] = 0.0
        self._l = lower
        self._u = upper
        self._q = np.zeros(n)
        self._q[S] = (w.slack_penalty * gam)[:, None]
        self._dyn_flat = D.ravel()
        self._obs_flat = O.ravel()
        self._pos_flat = X[:, :2].ravel()
        self._theta_flat = X[:, 2].copy()
        self._inflated = self._radii[None, :] + self._margins[:, None]
        self._two_state_weight = 2.0 * self._state_weight
        ar = np.array([r for r, _ in A_PATTERN])
        ac = np.array([c for _, c in A_PATTERN])
        self._a_take = (slice(1, None), ar, ac)
        br = np.array([r for r, _ in B_PATTERN])
        bc = np.array([c for _, c in B_PATTERN])
        self._b_take = (slice(None), br, bc)
        self._ref_cache: dict[int, tuple[FloatArray, FloatArray]] = {}

        lower_finite = np.isfinite(lower)
        upper_finite = np.isfinite(upper)
        self.structure = QPStructure(
            n=n,
            m=m,
            P_rows=P_rows,
            P_cols=P_cols,
            A_rows=A_rows,
            A_cols=A_cols,
            equality=equality,
            lower_finite=lower_finite,
            upper_finite=upper_finite,
        )

        self._layout = _Layout(
            U=U,
            X=X,
            S=S,
            D=D,
            O=O,
            MB=MB,
            var_shift=stage_shift_index(n, [U, X, S]),
            row_shift=stage_shift_index(m, [D, UB, O, MB, SP]),
            A_dyn=slices["dyn_A"],
            B_dyn=slices["dyn_B"],
            A_obs=slices["obs_p"],
            P_theta=P_theta,
        )
        self._backend: QPBackend = make_backend(
            self.backend_name, self.structure, tol=self.qp_tol, max_iter=self.qp_max_iter
        )
        # Solver set-up (OSQP's setup and factorisation, Clarabel's solver object) on a
        # representative instance, so that it is a one-off cost and not the first step's.
        x0 = problem.x0_array
        guess_states, guess_controls = cec.feasible_guess(problem, settings, 0, x0)
        self._backend.prepare(self._fill(0, x0, guess_states, guess_controls))
        self._plan_controls: FloatArray | None = None
        self._last_z: FloatArray | None = None
        self.setup_info = {
            "setup_time": time.perf_counter() - start,
            "n_variables": float(n),
            "n_constraints": float(m),
            "nnz_P": float(self.structure.nnz_P),
            "nnz_A": float(self.structure.nnz_A),
        }

    def _check_jacobian_pattern(self) -> None:
        rng = np.random.default_rng(0)
        A, B = jacobians(self.problem, rng.normal(size=(4, 3)), rng.uniform(0.1, 1.0, (4, 2)))
        mask_a = np.ones((3, 3), dtype=bool)
        mask_b = np.ones((3, 2), dtype=bool)
        for r, c in A_PATTERN:
            mask_a[r, c] = False
        for r, c in B_PATTERN:
            mask_b[r, c] = False
        if np.any(A[:, mask_a] != 0) or np.any(B[:, mask_b] != 0):
            raise ControllerError("model.jacobians has entries outside the fixed QP pattern")

    def rebind(self, problem: Problem) -> None:
        self.problem = problem
        self._build()

    def on_reset(self) -> None:
        self._plan_controls = None
        self._last_z = None
        # Cold start, so that an episode does not depend on the one before.
        self._backend.reset()

    # -- the QP ------------------------------------------------------------------------
    def _fill(
        self, t: int, x: FloatArray, nominal_states: FloatArray, nominal_controls: FloatArray
    ) -> QPData:
        """Write the QP linearised about the nominal trajectory into the value arrays."""
        T = self._T
        lay = self._layout
        xb = nominal_states[:T]
        A, B = jacobians(self.problem, xb, nominal_controls)
        f = step(self.problem, xb, nominal_controls)
        affine = (
            f
            - np.matmul(A, xb[:, :, None])[:, :, 0]
            - np.matmul(B, nominal_controls[:, :, None])[:, :, 0]
        )
        affine[0] += A[0] @ x
        rhs = affine.ravel()
        self._l[self._dyn_flat] = rhs
        self._u[self._dyn_flat] = rhs
        self._A_vals[lay.A_dyn] = A[self._a_take].ravel()
        self._A_vals[lay.A_dyn] *= -1.0
        self._A_vals[lay.B_dyn] = B[self._b_take].ravel()
        self._A_vals[lay.B_dyn] *= -1.0

        # Hard map bounds on p_1 .. p_T, from the measured state (~2 us).
        self._l[lay.MB], self._u[lay.MB] = cec.map_bounds(self.problem, self.settings, x)

        # Tangent half-spaces at the projections of the nominal points onto the inflated
        # circles (radius + margin_i).
        normals, offsets = cec.obstacle_halfspaces(
            self._centers, self._inflated, nominal_states[1:, :2]
        )
        self._A_vals[lay.A_obs] = normals.ravel()
        self._l[self._obs_flat] = offsets.ravel()

        q_pos, alpha = self._reference_terms(t)
        self._q[self._pos_flat] = q_pos
        theta = nominal_states[1:, 2]
        err = theta - alpha
        rho = self._sqrt_q * (1.0 - np.cos(err))
        jac = self._sqrt_q * np.sin(err)
        cw2 = self._two_state_weight
        self._P_vals[lay.P_theta] = cw2 * jac * jac
        self._q[self._theta_flat] = cw2 * jac * (rho - jac * theta)
        return self._qp_data()

    def _qp_data(self) -> QPData:
        """The QP as it stands in the value arrays (views, not copies)."""
        return QPData(P_vals=self._P_vals, q=self._q, A_vals=self._A_vals, l=self._l, u=self._u)

    def _reference_terms(self, t: int) -> tuple[FloatArray, FloatArray]:
        """Linear cost of the positions and the reference headings over the horizon; the
        reference is periodic, so they are cached per phase ``t mod period``."""
        key = t % self.problem.reference.period
        cached = self._ref_cache.get(key)
        if cached is None:
            refs = cec.horizon_references(self.problem, t, self._T)[1:]
            q_pos = -2.0 * self._state_weight[:, None] * (refs[:, :2] @ self._weights.Q.T)
            cached = (q_pos.ravel(), refs[:, 2].copy())
            self._ref_cache[key] = cached
        return cached

    def _nominal_z(self, nominal_states: FloatArray, nominal_controls: FloatArray) -> FloatArray:
        """The nominal trajectory as a point of the QP, slacks at their least values."""
        lay = self._layout
        z = np.zeros(self.structure.n)
        z[lay.U] = nominal_controls
        z[lay.X] = nominal_states[1:]
        p = nominal_states[1:, :2]
        normals = self._A_vals[lay.A_obs].reshape(self._T, self._n_obs, 2)
        z[lay.S] = np.maximum(0.0, self._l[lay.O] - np.einsum("toi,ti->to", normals, p))
        return z

    def _qp_objective(self, z: FloatArray) -> float:
        s = self.structure
        quad = self._P_vals * z[s.P_rows] * z[s.P_cols]
        quad = np.where(s.P_rows == s.P_cols, quad, 2.0 * quad)
        return float(0.5 * quad.sum() + self._q @ z)

    def _solve_qp(self, t: int) -> QPResult:
        if t in self.fail_at_steps:
            return QPResult(x=None, ok=False, status="injected failure")
        return self._backend.solve(self._qp_data())

    def _controls_of(self, z: FloatArray) -> FloatArray:
        # The QP meets the bounds to its tolerance only; the plan must lie inside U.
        return np.clip(z[self._layout.U], self.problem.u_lower, self.problem.u_upper)

    def merit(self, t: int, x: FloatArray, controls: FloatArray) -> float:
        """The exact L1 merit, :func:`mpc_zoo.cec.objective`. The map bounds add nothing:
        they are hard bounds of every QP, so no QP step leaves them."""
        return cec.objective(self.problem, self.settings, t, x, controls)

    # -- public ------------------------------------------------------------------------
    def solve_linearised(
        self, t: int, x: Any, nominal_states: Any, nominal_controls: Any
    ) -> StepResult:
        """Build and solve the QP linearised about the given nominal trajectory.

        ``nominal_states`` (T+1, 3) gives the linearisation points ``xb_0 .. xb_T``
        (``xb_0`` linearises the first step, ``xb_1 .. xb_T`` the cost, the heading
        residual and the obstacle half-spaces), ``nominal_controls`` (T, 2) ``ub_i``.
        ``x`` is the initial state. The result's ``plan_states`` are the QP's own
        (linearised) predictions, which keep to the hard map bounds
        :func:`mpc_zoo.cec.map_bounds` at ``x`` (to the QP's tolerance); a failed QP
        returns the nominal controls (FALLBACK).
        The controller's plan and warm start across steps are left untouched.
        """
        T = self._T
        x = np.asarray(x, dtype=float).reshape(-1)
        states = np.asarray(nominal_states, dtype=float)
        controls = np.asarray(nominal_controls, dtype=float)
        if x.shape != (3,) or not np.all(np.isfinite(x)):
            raise ValueError(f"x must be 3 finite numbers, got {x}")
        if states.shape != (T + 1, 3) or not np.all(np.isfinite(states)):
            raise ValueError(f"nominal_states must be finite with shape ({T + 1}, 3)")
        if controls.shape != (T, 2) or not np.all(np.isfinite(controls)):
            raise ValueError(f"nominal_controls must be finite with shape ({T}, 2)")
        start = time.perf_counter()
        self._fill(int(t), x, states, controls)
        build = time.perf_counter() - start
        res = self._solve_qp(int(t))
        result = StepResult(
            control=controls[0].copy(),
            status=Status.FALLBACK,
            solve_time=res.solve_time,
            build_time=build + res.prep_time,
            iterations=res.iterations,
            plan_controls=controls.copy(),
            plan_states=states.copy(),
            solver_status=res.status,
        )
        if res.ok and res.x is not None:
            z = res.x
            plan = self._controls_of(z)
            result.control = plan[0].copy()
            result.status = Status.OK
            result.plan_controls = plan
            result.plan_states = np.vstack([x, z[self._layout.X]])
            result.info = {
                "qp_objective": self._qp_objective(z),
                "max_slack": float(np.max(z[self._layout.S], initial=0.0)),
            }
        else:
            result.message = f"QP failed ({res.status}); nominal controls returned"
        return result

    def compute(self, t: int, x: FloatArray) -> StepResult:
        build_time = 0.0
        solve_time = 0.0
        qp_iterations = 0
        start = time.perf_counter()
        previous = shifted_plan(self._plan_controls)
        controls = (
            previous
            if previous is not None
            else cec.feasible_guess(self.problem, self.settings, t, x)[1]
        )
        states = _rollout(self.problem, x, controls)
        if self._last_z is not None:
            # Primal only: a shifted dual start measured slower (OSQP took ~3x the
            # iterations of a primal-only warm start over an episode).
            self._backend.set_warm_start(self._last_z[self._layout.var_shift], None)
        build_time += time.perf_counter() - start

        merit = math.nan
        sqp_iter = 0
        accepted = 0
        outcome = "max_sqp_iter" if self.mode == "sqp" else "rti"
        statuses: list[str] = []
        last: QPResult | None = None
        failed = False
        while sqp_iter < self.max_sqp_iter:
            sqp_iter += 1
            fill_start = time.perf_counter()
            self._fill(t, x, states, controls)
            build_time += time.perf_counter() - fill_start
            res = self._solve_qp(t)
            build_time += res.prep_time
            solve_time += res.solve_time
            qp_iterations += max(res.iterations, 0)
            statuses.append(res.status)
            if not res.ok or res.x is None:
                failed = True
                outcome = "qp_failed"
                break
            last = res
            new_controls = self._controls_of(res.x)
            if self.mode == "rti":
                controls = new_controls
                states = _rollout(self.problem, x, controls)
                accepted = 1
                break
            # -- full SQP: backtracking on the L1 merit ----------------------------------
            if math.isnan(merit):
                merit = self.merit(t, x, controls)
            z_nominal = self._nominal_z(states, controls)
            qp_value = self._qp_objective(res.x)
            predicted = self._qp_objective(z_nominal) - qp_value
            du = new_controls - controls
            step_norm = float(np.max(np.abs(du)))
            # Below the QP's own accuracy the predicted decrease is noise: the model cannot
            # improve the nominal any further, which is convergence to that accuracy.
            if step_norm <= self.tol or predicted <= self.qp_tol * (1.0 + abs(qp_value)):
                outcome = "converged"
                if step_norm > 0:
                    controls = new_controls
                    states = _rollout(self.problem, x, controls)
                    merit = self.merit(t, x, controls)
                    accepted += 1
                break
            alpha = 1.0
            trial_merit = math.inf
            while alpha >= MIN_STEP:
                trial = controls + alpha * du
                trial_merit = self.merit(t, x, trial)
                if trial_merit <= merit - ARMIJO * alpha * max(predicted, 0.0):
                    break
                alpha *= 0.5
            if alpha < MIN_STEP:
                outcome = "line_search_stalled"
                break
            controls = controls + alpha * du
            states = _rollout(self.problem, x, controls)
            merit = trial_merit
            accepted += 1
            self._backend.set_warm_start(res.x, res.y)
            if alpha * step_norm <= self.tol:
                outcome = "converged"
                break

        if last is not None:
            self._last_z = last.x
        status_text = f"{self.backend_name}: {statuses[-1] if statuses else 'not solved'}"
        if self.mode == "sqp":
            status_text += f"; sqp: {outcome}"
        info: dict[str, float] = {
            "sqp_iterations": float(sqp_iter),
            "accepted_steps": float(accepted),
        }
        if last is not None and last.x is not None:
            slacks = last.x[self._layout.S]
            info["max_slack"] = float(np.max(slacks, initial=0.0))
            info["first_stage_slack"] = float(np.max(slacks[0], initial=0.0))
        if failed and accepted == 0:
            # The nominal is the shifted previous plan (or nothing): apply it.
            self._plan_controls = previous
            return fallback_result(
                self.problem,
                x,
                previous,
                "QP failed",
                plan_states=states if previous is not None else None,
                solve_time=solve_time,
                build_time=build_time,
                iterations=qp_iterations,
                solver_status=status_text,
                info=info,
            )
        self._plan_controls = controls
        if self.mode == "sqp":
            info["merit"] = merit if not math.isnan(merit) else self.merit(t, x, controls)
        return StepResult(
            control=controls[0].copy(),
            status=Status.FALLBACK if failed else Status.OK,
            solve_time=solve_time,
            build_time=build_time,
            iterations=qp_iterations,
            plan_states=states,
            plan_controls=controls.copy(),
            solver_status=status_text,
            message="a later SQP iteration's QP failed: last accepted iterate applied"
            if failed
            else "",
            info=info,
        )


def _rollout(problem: Problem, x: FloatArray, controls: FloatArray) -> FloatArray:
    """Noise-free rollout (the arithmetic of :func:`mpc_zoo.model.step`) in plain floats:
    a numpy call per step would cost more than the QP at this size."""
    dt = problem.dt
    T = controls.shape[0]
    out = np.empty((T + 1, 3))
    px, py, th = float(x[0]), float(x[1]), float(x[2])
    out[0] = (px, py, th)
    for i, (v, omega) in enumerate(controls.tolist()):
        px, py, th = px + dt * (v * math.cos(th)), py + dt * (v * math.sin(th)), th + dt * omega
        out[i + 1] = (px, py, th)
    return out
