"""The policy of continuous-value GPI: a one-step lookahead over the continuous controls.

At error state ``e`` and step ``t`` the control minimises ``u' R u + gamma
E[V_{t+1}(e')]`` over U (the state's own cost does not depend on ``u``), where
``e' = error_step(t, e, u) + w`` and the expectation is the quadrature of the
interpolated value that the backups use (:mod:`mpc_zoo.gpi.continuous.quadrature`), so
the policy is the solved Bellman operator evaluated off the grid. The position mean
depends on the speed only and the heading mean on the turn rate only, so the lookahead
over a product of ``a`` speeds and ``b`` turn rates builds ``a`` position stencils and
``b`` heading stencils, and the expectation is two small contractions
(:meth:`ContinuousLookahead.q_values`); under the collision rule "next" the step's
expected collision cost is added as the backups add it.

The minimum is over the admissible controls only, as in the backups
(:mod:`mpc_zoo.gpi.continuous.admissible`): those whose mean next position lies outside
the unsafe set, or where none does, those whose mean lies least far inside it.

:meth:`ContinuousLookahead.solve` first takes the best of a grid of candidate controls,
then refines it by a local lattice search: an ``m x m`` lattice (``m`` odd) spanning one
step either side of the incumbent (the first step the candidates' spacing), clipped to U,
each round's step the previous round's lattice spacing, so each round resolves the
control ``(m - 1) / 2`` times finer. The incumbent is in every lattice, so the result is
never worse than the best candidate, and it stays in U. Every round keeps the rule: the
admissible controls are those of least violation among the incumbent and the lattice, so
a lattice point of less violation displaces the incumbent whatever its value, and
otherwise only an admissible point of lower value does. The mean next state is affine in
the control (``error_step`` is), so each step evaluates ``error_step`` once and every
lattice reads the means off that.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mpc_zoo.gpi.continuous.admissible import TOLERANCE
from mpc_zoo.gpi.continuous.collision import UnsafeSet
from mpc_zoo.gpi.continuous.quadrature import axis_stencil
from mpc_zoo.gpi.continuous.settings import ContinuousGPISettings
from mpc_zoo.gpi.continuous.solver import ContinuousSolution
from mpc_zoo.gpi.continuous.tables import quadrature_rules, stencil_widths
from mpc_zoo.model import FloatArray, Problem, error_step, reference, wrap_angle


@dataclass(frozen=True)
class LookaheadResult:
    """One lookahead: the control and the lookahead values it compares."""

    control: FloatArray
    value: float
    """``u' R u + gamma E[V_{t+1}]`` at :attr:`control`."""
    grid_value: float
    """The same at the best candidate of the grid, where the local search started."""
    violation: float = 0.0
    """How far (m) the mean next position at :attr:`control` lies inside the unsafe set
    (:meth:`~mpc_zoo.gpi.continuous.collision.UnsafeSet.violation`); 0 outside it."""


@dataclass(frozen=True)
class StepMeans:
    """The mean next error state of one step as an affine function of the control."""

    base: FloatArray
    """At ``u = 0``."""
    per_v: FloatArray
    """Change per unit speed (position only)."""
    per_w: FloatArray
    """Change per unit turn rate (heading only)."""
    ref_next: FloatArray | None
    """The next reference position where the collision term or the violation can be
    nonzero this step, None where neither can."""


class ContinuousLookahead:
    """The lookahead policy on a solved value (module docstring)."""

    def __init__(
        self,
        problem: Problem,
        settings: ContinuousGPISettings,
        solution: ContinuousSolution,
        candidates: tuple[int, int],
        rounds: int,
        lattice: int = 13,
    ) -> None:
        """``problem`` is the cost problem, ``settings`` bound; ``candidates`` the speeds
        and turn rates of the start grid, evenly spaced over U; ``rounds`` the lattice
        search's rounds (0: the grid's best) and ``lattice`` its points per axis (odd,
        >= 3)."""
        if lattice < 3 or lattice % 2 == 0:
            raise ValueError(f"lattice must be an odd integer >= 3, got {lattice!r}")
        self.offsets = np.linspace(-1.0, 1.0, lattice)
        self.shrink = (lattice - 1) / 2.0
        self.problem = problem
        self.grids = solution.grids
        self.value = solution.value
        self.n_t = int(solution.value.shape[0])
        self.gamma = float(problem.gamma)
        self.sigma = problem.sigma_array
        self.rules = quadrature_rules(settings)
        self.widths = stencil_widths(solution.grids, self.sigma, settings)
        self.lower, self.upper = problem.u_lower, problem.u_upper
        self.v = np.linspace(self.lower[0], self.upper[0], candidates[0])
        self.w = np.linspace(self.lower[1], self.upper[1], candidates[1])
        self.R = problem.R_matrix
        self.rounds = rounds
        self.unsafe = UnsafeSet(problem, settings.collision_margin, self.rules)
        self.charged = settings.collision_rule == "next"
        self.collision_scale = problem.gamma * settings.collision_cost
        # The first search step: the candidate grid's spacing.
        self.step0 = np.array(
            [
                (self.upper[0] - self.lower[0]) / (candidates[0] - 1),
                (self.upper[1] - self.lower[1]) / (candidates[1] - 1),
            ]
        )
        # x and y share the grid, the noise and the rule when their settings agree: one
        # stencil call then serves both (the lookahead's cost is mostly numpy's per call).
        self._xy_together = bool(
            np.array_equal(self.grids.x, self.grids.y)
            and self.sigma[0] == self.sigma[1]
            and settings.quadrature_points[0] == settings.quadrature_points[1]
        )

    def affine_means(self, t: int, e: FloatArray) -> StepMeans:
        """The mean next error state at ``u = 0`` and its change per unit of ``v`` and of
        ``omega``: ``error_step`` is affine in ``u`` (the heading before wrapping)."""
        base, per_v, per_w = error_step(self.problem, t, e, np.array([[0, 0], [1, 0], [0, 1]]))
        per_v, per_w = per_v - base, wrap_angle(per_w - base)
        per_v[2] = 0.0
        per_w[:2] = 0.0
        ref_next = None
        # The next mean positions lie on a segment over the speeds: the collision term
        # and the violation are zero this step unless the rule can reach an unsafe set
        # from it (the rule's reach is >= 0, so a mean it cannot reach from is outside).
        ref = reference(self.problem, t + 1)
        top = self.upper[0] * per_v[:2]
        mid = base[:2] + ref[:2] + 0.5 * (self.lower[0] * per_v[:2] + top)
        half = 0.5 * float(np.hypot(*(top - self.lower[0] * per_v[:2])))
        if bool(self.unsafe.may_reach(mid[0], mid[1], half)):
            ref_next = ref[:2]
        return StepMeans(base, per_v, per_w, ref_next)

    def expected(self, t: int, affine: StepMeans, v: FloatArray, w: FloatArray) -> FloatArray:
        """``E[V_{t+1}(e')]`` for the controls ``(v[i], w[j])``, shape (len(v), len(w)),
        from the means' :meth:`affine_means`."""
        g = self.grids
        a = len(v)
        base, per_v, per_w = affine.base, affine.per_v, affine.per_w
        (zx, cx), (zy, cy), (zt, ct) = self.rules
        wx_, wy_, wt_ = self.widths
        mx, my = base[0] + per_v[0] * v, base[1] + per_v[1] * v
        mth = base[2] + per_w[2] * w
        if self._xy_together:
            index, weight = axis_stencil(
                g.x, np.concatenate([mx, my]), self.sigma[0], zx, cx, False, wx_
            )
            ix, iy, px, py = index[:a], index[a:], weight[:a], weight[a:]
        else:
            ix, px = axis_stencil(g.x, mx, self.sigma[0], zx, cx, False, wx_)
            iy, py = axis_stencil(g.y, my, self.sigma[1], zy, cy, False, wy_)
        ith, pth = axis_stencil(g.theta, mth, self.sigma[2], zt, ct, True, wt_)
        # Only the headings the turn rates reach: a few of the grid's.
        heads, place = np.unique(ith, return_inverse=True)
        v_next = self.value[(t + 1) % self.n_t]
        values = v_next[ix[:, :, None, None], iy[:, None, :, None], heads]  # (a, kx, ky, H)
        position = (px[:, :, None] * py[:, None, :]).reshape(a, 1, -1)
        by_heading = np.matmul(position, values.reshape(a, position.shape[-1], -1))[:, 0]
        return np.einsum("wk,vwk->vw", pth, by_heading[:, place.reshape(ith.shape)])

    def q_values(self, t: int, affine: StepMeans, v: FloatArray, w: FloatArray) -> FloatArray:
        """``u' R u + gamma E[V_{t+1}]`` for the controls ``(v[i], w[j])``, plus under the
        rule "next" the step's expected collision cost (``gamma * collision_cost`` times
        the probability, as the backups charge it)."""
        R = self.R
        effort = (
            R[0, 0] * v[:, None] ** 2
            + (R[0, 1] + R[1, 0]) * v[:, None] * w[None, :]
            + R[1, 1] * w[None, :] ** 2
        )
        q = effort + self.gamma * self.expected(t, affine, v, w)
        if self.charged and affine.ref_next is not None:
            x = affine.base[0] + affine.per_v[0] * v + affine.ref_next[0]
            y = affine.base[1] + affine.per_v[1] * v + affine.ref_next[1]
            q += self.collision_scale * self.unsafe.probability(x, y)[:, None]
        return q

    def violations(self, affine: StepMeans, v: FloatArray) -> FloatArray:
        """How far the mean next position lies inside the unsafe set for each speed
        ``v[i]`` (the turn rate does not move it), shape (len(v),)."""
        if affine.ref_next is None:
            return np.zeros(len(v))
        x = affine.base[0] + affine.per_v[0] * v + affine.ref_next[0]
        y = affine.base[1] + affine.per_v[1] * v + affine.ref_next[1]
        return self.unsafe.violation(x, y)

    def solve(self, t: int, e: FloatArray) -> LookaheadResult:
        """The best admissible candidate, refined by the lattice search (module
        docstring)."""
        affine = self.affine_means(t, e)
        q = self.q_values(t, affine, self.v, self.w)
        violation = self.violations(affine, self.v)
        least = float(violation.min())
        i, j = _best_admissible(q, violation, least)
        u = np.array([self.v[i], self.w[j]])
        grid_value = best = float(q[i, j])
        held = float(violation[i])  # the incumbent's violation
        step = self.step0.copy()
        for _ in range(self.rounds):
            v = np.unique(np.clip(u[0] + self.offsets * step[0], self.lower[0], self.upper[0]))
            w = np.unique(np.clip(u[1] + self.offsets * step[1], self.lower[1], self.upper[1]))
            q = self.q_values(t, affine, v, w)
            violation = self.violations(affine, v)
            least = min(least, float(violation.min()))
            i, j = _best_admissible(q, violation, least)
            # A point of less violation than the incumbent's displaces it whatever its
            # value; otherwise only a lower value does.
            if held > least + TOLERANCE or q[i, j] < best:
                best = float(q[i, j])
                u = np.array([v[i], w[j]])
                held = float(violation[i])
            step /= self.shrink
        return LookaheadResult(control=u, value=best, grid_value=grid_value, violation=held)


def _best_admissible(q: FloatArray, violation: FloatArray, least: float) -> tuple[int, int]:
    """The index ``(i, j)`` of the least ``q[i, j]`` over the speeds ``i`` whose
    violation is within :data:`TOLERANCE` of ``least`` (one of them always is)."""
    allowed = violation <= least + TOLERANCE
    masked = np.where(allowed[:, None], q, np.inf)
    i, j = np.unravel_index(int(np.argmin(masked)), q.shape)
    return int(i), int(j)
