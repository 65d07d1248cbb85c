"""The GPI controller: a solved error-state MDP (:mod:`mpc_zoo.gpi`) used in closed loop.

Two ways to turn the grid solution into a control for a continuous error state:

- ``lookahead=False``: the policy's control at the nearest grid point (heading wrapped).
- ``lookahead=True``: a one-step lookahead on the value function over a finer control
  set, ``argmin_u l(e, u) + gamma E[V_{t+1}(e')]``, where the expectation over the noise
  uses the MDP's own 1-D kernels at the continuous mean ``error_step(t, e, u)``. For the
  default "smoothed" kernel that is the exact Gaussian expectation of the multilinearly
  interpolated value function (heading wrapped), so the lookahead is the MDP's Bellman
  operator evaluated off the grid. It is separable like the MDP: the position mean
  depends on the speed only and the heading mean on the turn rate only, so the kernels
  are built for the distinct speeds and turn rates (11 and 21) rather than for every
  candidate (231), and the expectation is two small products.

With ``lookahead_admissible=True`` (:class:`GPILookaheadRule`, held as
``controller.lookahead_rule``) the lookahead minimises over the admissible controls only,
the rule of :mod:`mpc_zoo.gpi.continuous.admissible`: those whose mean next world
position (the mean next error plus the reference at ``t + 1``) lies outside the MDP's
unsafe set (the obstacles inflated by its collision margin, the outside of the map) or,
where no control's does, those whose mean lies least far inside it. The MDP's collision
charge is the unsafe mass of the next state's stencil, which saturates: once the robot is
in the margin band facing an obstacle every speed's stencil is unsafe alike, and where
the value beyond the obstacle is lower, driving through it looks cheapest. The rule
keeps the mean out of the unsafe set while possible and otherwise takes the shallowest.

How the MDP is solved is ``solve_method`` and ``solve_workers``
(:class:`mpc_zoo.gpi.solver.GPISolveOptions`, held as ``controller.solve_options``):
the reference solve by default, or the heading-first value iteration on several threads.

The controller's presets are :data:`mpc_zoo.gpi.PRESETS` (``preset_names``), "tuned" by
default like every family's (:mod:`mpc_zoo.presets`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from mpc_zoo import gpi
from mpc_zoo.controllers.base import Controller, ControllerError, Status, StepResult
from mpc_zoo.controllers.setup import GPISetup
from mpc_zoo.gpi import (
    GPISettings,
    SolvedMDP,
    axis_weights,
    load_or_solve,
    nearest_index,
    resolve_settings,
)
from mpc_zoo.gpi.continuous.admissible import admissible
from mpc_zoo.gpi.continuous.collision import UnsafeSet
from mpc_zoo.gpi.settings import collision_margin
from mpc_zoo.gpi.solver import GPISolveOptions
from mpc_zoo.model import (
    FloatArray,
    Problem,
    control_cost,
    error_state,
    error_step,
    reference,
)
from mpc_zoo.presets import DEFAULT_PRESET


@dataclass(frozen=True)
class GPIControllerOptions:
    """How :class:`GPIController` turns the solved MDP into controls and where it gets
    it (the MDP's own settings are :class:`~mpc_zoo.gpi.GPISettings`), checked and held as
    ``controller.options``."""

    lookahead: bool = False
    """False: the policy's control at the nearest grid point; True: the one-step lookahead
    on the value function (the module's docstring)."""
    lookahead_controls: tuple[int, int] = (11, 21)
    """Speeds and turn rates, evenly spaced over U, of the lookahead's control set (each
    >= 2); the grid's own controls are added to them."""
    cache: bool = True
    """Load the solved MDP from the cache when it is there, and store it when built."""
    progress: bool | None = None
    """Show progress bars while building and solving; None leaves it to the MDP solver."""

    def __post_init__(self) -> None:
        lookahead, controls = self.lookahead, self.lookahead_controls
        if not isinstance(lookahead, bool | np.bool_):
            raise ValueError(f"lookahead must be a bool, got {lookahead!r}")
        try:
            n_v, n_w = (int(n) for n in controls)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"lookahead_controls must be two integers, got {controls!r}") from exc
        if n_v < 2 or n_w < 2:
            raise ValueError(f"lookahead_controls must be >= 2 each, got {controls!r}")
        # Frozen: the checked values are stored past the dataclass's __setattr__.
        object.__setattr__(self, "lookahead", bool(lookahead))
        object.__setattr__(self, "lookahead_controls", (n_v, n_w))
        object.__setattr__(self, "cache", bool(self.cache))


@dataclass(frozen=True)
class GPILookaheadRule:
    """Which controls :class:`GPIController`'s lookahead minimises over, checked and held
    as ``controller.lookahead_rule`` (kept apart from :class:`GPIControllerOptions`, whose
    fields the recorded rows name)."""

    admissible: bool = False
    """True: only the admissible controls (the module's docstring), which needs
    ``lookahead=True``; False: every candidate."""

    def __post_init__(self) -> None:
        if not isinstance(self.admissible, bool | np.bool_):
            raise ValueError(f"lookahead_admissible must be a bool, got {self.admissible!r}")
        object.__setattr__(self, "admissible", bool(self.admissible))


# The unsafe set's position rule: one point at the mean. The admissible rule reads only
# UnsafeSet.violation, which the rule does not enter.
_MEAN_ONLY = (np.zeros(1), np.ones(1))


class GPIController(Controller):
    """Control from the solved time-periodic error-state MDP."""

    name = "gpi"
    preset_names: ClassVar[tuple[str, ...]] = tuple(gpi.PRESETS)
    """The presets this family accepts (:data:`mpc_zoo.gpi.PRESETS`)."""
    setup: GPISetup

    def __init__(
        self,
        problem: Problem | None = None,
        preset: str | GPISettings = DEFAULT_PRESET,
        lookahead: bool = False,
        lookahead_controls: tuple[int, int] = (11, 21),
        cache: bool = True,
        progress: bool | None = None,
        solve_method: str = "reference",
        solve_workers: int = 1,
        lookahead_admissible: bool = False,
        **settings: Any,
    ) -> None:
        super().__init__(problem)
        self.settings = resolve_settings(preset, **settings)
        self.options = GPIControllerOptions(
            lookahead=lookahead,
            lookahead_controls=lookahead_controls,
            cache=cache,
            progress=progress,
        )
        self.lookahead_rule = GPILookaheadRule(admissible=lookahead_admissible)
        if self.lookahead_rule.admissible and not self.options.lookahead:
            raise ValueError(
                "lookahead_admissible=True restricts the lookahead's controls: it needs "
                "lookahead=True"
            )
        # Names its field in a ValueError, and refuses settings the method cannot solve
        # before the tables are built.
        self.solve_options = GPISolveOptions(method=solve_method, workers=solve_workers)
        self.solve_options.check(self.settings)
        self._setup()

    # -- set-up --------------------------------------------------------------------------
    def _setup(self) -> None:
        start = time.perf_counter()
        if self.problem.reference_period is None:
            raise ControllerError(
                "GPI needs a periodic reference: its MDP is time-periodic, and this "
                "reference never repeats"
            )
        options = self.options
        self.mdp: SolvedMDP = load_or_solve(
            self.problem,
            self.settings,
            cache=options.cache,
            progress=options.progress,
            options=self.solve_options,
        )
        mdp = self.mdp
        lo, hi = self.problem.u_lower, self.problem.u_upper
        v = np.linspace(lo[0], hi[0], options.lookahead_controls[0])
        w = np.linspace(lo[1], hi[1], options.lookahead_controls[1])
        # The grid controls are included so the lookahead never has fewer options.
        v = np.union1d(v, mdp.tables.grids.v)
        w = np.union1d(w, mdp.tables.grids.omega)
        vv, ww = np.meshgrid(v, w, indexing="ij")
        self._candidates = np.stack([vv.ravel(), ww.ravel()], axis=-1)
        self._candidate_cost = control_cost(mdp.problem, self._candidates)
        # The MDP's own unsafe set (its margin rule), for the admissible rule.
        self._unsafe = UnsafeSet(
            self.problem, collision_margin(self.problem, mdp.settings), [_MEAN_ONLY] * 2
        )
        # One control per distinct speed (turn rate 0), then one per distinct turn rate
        # (speed 0): the position means depend on the speed only, the heading mean on
        # the turn rate only (mpc_zoo.model.error_step).
        self._n_speeds = len(v)
        self._axis_controls = np.concatenate(
            [np.stack([v, np.zeros_like(v)], -1), np.stack([np.zeros_like(w), w], -1)]
        )
        # When x and y share their grid, noise and stencil (the seed grid does), one
        # kernel call serves both: the lookahead's cost is mostly numpy's per-call cost.
        grids, sigma, stencil = mdp.tables.grids, self.problem.sigma, mdp.settings.stencil
        self._xy_together = bool(
            np.array_equal(grids.x, grids.y) and sigma[0] == sigma[1] and stencil[0] == stencil[1]
        )
        self.setup = GPISetup(
            setup_time=time.perf_counter() - start,
            build_time=mdp.build_time,
            solve_time=mdp.solve_time,
            load_time=mdp.load_time,
            peak_memory=mdp.peak_memory,
            # What building and solving took when it was done, here or when the cache
            # entry was written: the figures a comparison wants whether or not this run
            # only read the cache.
            cold_build_time=mdp.cold_build_time,
            cold_solve_time=mdp.cold_solve_time,
            cold_setup_time=mdp.cold_setup_time,
            cold_peak_memory=mdp.cold_peak_memory,
            loaded_from_cache=bool(mdp.tables_cached and mdp.solution_cached),
            iterations=mdp.solution.iterations,
            eval_sweeps=mdp.solution.eval_sweeps,
            value_sweeps=mdp.solution.value_sweeps,
            bellman_residual=float(mdp.solution.residuals[-1]),
            tables_cached=bool(mdp.tables_cached),
            solution_cached=bool(mdp.solution_cached),
            table_bytes=mdp.tables.nbytes,
            n_states=int(np.prod(mdp.tables.shape)),
        )

    def rebind(self, problem: Problem) -> None:
        """A new problem means a new MDP: rebuild (or load) it."""
        self.problem = problem
        self._setup()

    # -- control -------------------------------------------------------------------------
    def compute(self, t: int, x: FloatArray) -> StepResult:
        start = time.perf_counter()
        e = error_state(self.problem, t, x)
        lookahead = self.options.lookahead
        if lookahead:
            u, expected = self._lookahead(t, e)
        else:
            u, expected = self._nearest(t, e)
        elapsed = time.perf_counter() - start
        return StepResult(
            control=u,
            status=Status.OK,
            solve_time=elapsed,
            iterations=0,
            solver_status="lookahead" if lookahead else "nearest",
            info={"value": expected},
        )

    def _nearest(self, t: int, e: FloatArray) -> tuple[FloatArray, float]:
        grids = self.mdp.tables.grids
        sol = self.mdp.solution
        k = t % self.mdp.tables.n_t
        ix = int(nearest_index(grids.x, e[0], False))
        iy = int(nearest_index(grids.y, e[1], False))
        ith = int(nearest_index(grids.theta, e[2], True))
        iv = int(sol.policy_v[k, ix, iy, ith])
        iw = int(sol.policy_w[k, ix, iy, ith])
        u = np.array([grids.v[iv], grids.omega[iw]])
        return u, float(sol.value[k, ix, iy, ith])

    def _lookahead(self, t: int, e: FloatArray) -> tuple[FloatArray, float]:
        tables = self.mdp.tables
        settings = self.mdp.settings
        grids = tables.grids
        sigma = self.problem.sigma
        kx, ky, kth = settings.stencil
        k_next = (t + 1) % tables.n_t
        means = error_step(self.problem, t, e, self._axis_controls)
        n_v = self._n_speeds
        if self._xy_together:
            position_means = means[:n_v, :2].T.reshape(-1)  # x means, then y means
            index, weight = axis_weights(
                grids.x, position_means, sigma[0], kx, False, settings.kernel
            )
            ix, iy, wx, wy = index[:n_v], index[n_v:], weight[:n_v], weight[n_v:]
        else:
            ix, wx = axis_weights(grids.x, means[:n_v, 0], sigma[0], kx, False, settings.kernel)
            iy, wy = axis_weights(grids.y, means[:n_v, 1], sigma[1], ky, False, settings.kernel)
        ith, wth = axis_weights(grids.theta, means[n_v:, 2], sigma[2], kth, True, settings.kernel)
        position = wx[:, :, None] * wy[:, None, :]  # (v, kx, ky)
        jx, jy = ix[:, :, None], iy[:, None, :]
        if tables.forbid:
            safe = ~tables.unsafe[k_next][jx, jy]
            kept = np.where(safe, position, 0.0)
            mass = kept.sum(axis=(1, 2), keepdims=True)
            ok = mass > 1e-12
            position = np.where(ok, kept / np.where(ok, mass, 1.0), position)
        values = self.mdp.solution.value[k_next][jx, jy]  # (v, kx, ky, n_theta)
        by_heading = np.einsum("vij,vijh->vh", position, values)
        expected = np.einsum("wk,vwk->vw", wth, by_heading[:, ith])  # (v, omega)
        q = self._candidate_cost + tables.gamma * expected.reshape(-1)
        if self.lookahead_rule.admissible:
            q = self._admissible_only(t, means[:n_v], q)
        best = int(np.argmin(q))
        return self._candidates[best].copy(), float(q[best])

    def speed_violations(self, t: int, position_means: FloatArray) -> FloatArray:
        """How far (m) the mean next world position of each distinct speed lies inside the
        unsafe set, from its mean next error ``position_means`` (rows x, y, ...): the
        error is the position minus the reference, unrotated (``error_step``)."""
        ref_next = reference(self.problem, t + 1)
        x = position_means[:, 0] + ref_next[0]
        y = position_means[:, 1] + ref_next[1]
        return self._unsafe.violation(x, y)

    def _admissible_only(self, t: int, position_means: FloatArray, q: FloatArray) -> FloatArray:
        """``q`` over the candidates (speed-major) with the inadmissible speeds' set to
        ``inf``: the mean position depends on the speed alone, so admissibility does."""
        allowed = admissible(self.speed_violations(t, position_means), axis=0)
        by_speed = q.reshape(self._n_speeds, -1)
        return np.where(allowed[:, None], by_speed, np.inf).reshape(-1)
