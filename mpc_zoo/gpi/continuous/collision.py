"""The expected collision cost of a step, from the continuous next position.

Under the rule ``"next"`` (:attr:`ContinuousGPISettings.collision_rule`) a step from
error state ``e`` under control ``u`` at time ``t`` costs ``collision_cost`` times the
probability that the next world position (next error plus the reference at ``t + 1``)
lies in an obstacle inflated by ``collision_margin`` or outside the map. The probability
is the tensor Gauss-Hermite rule of the position noise (the rules of x and y) at the
continuous mean, so no grid blurs the obstacle's edge: the value's interpolant then only
carries the cost of the steps after. The position mean depends on ``(t, e_x, e_y,
e_theta, v)`` and not on the turn rate, so the backups' table is ``(n_t, n_theta, n_v,
n_y n_x)``. Only means whose rule points can reach an unsafe set are evaluated; the
probability of the others is exactly zero under the rule.

The probability saturates: once the mean lies in the inflated obstacle, every control
whose mean does too is charged nearly ``collision_cost``, whether its mean grazes the
margin or lies deep inside the obstacle itself. :meth:`UnsafeSet.violation` measures how
far a mean lies inside the unsafe set (zero outside it), which the admissible controls
of :mod:`mpc_zoo.gpi.continuous.admissible` are ranked by.
"""

from __future__ import annotations

import numpy as np

from mpc_zoo.model import FloatArray, Problem


class UnsafeSet:
    """The inflated obstacles and the outside of the map, with the position rule."""

    def __init__(
        self, problem: Problem, margin: float, rules: list[tuple[FloatArray, FloatArray]]
    ) -> None:
        self.centres = problem.obstacle_centers
        self.radii = problem.obstacle_radii + margin
        self.low = np.array(problem.map_min, dtype=float)
        self.high = np.array(problem.map_max, dtype=float)
        (zx, cx), (zy, cy) = rules[0], rules[1]
        sx, sy = float(problem.sigma[0]), float(problem.sigma[1])
        self.offsets_x, self.offsets_y = sx * zx, sy * zy
        self.weights_x, self.weights_y = cx, cy
        self.weights = np.outer(cx, cy)
        # The rule's points lie within this of the mean (the corners of its tensor grid).
        self.reach = float(np.hypot(np.max(np.abs(self.offsets_x)), np.max(np.abs(self.offsets_y))))
        self.reach += 1e-9

    def may_reach(
        self, x: FloatArray, y: FloatArray, radius: FloatArray | float = 0.0
    ) -> np.ndarray:
        """Where a disc of ``radius`` around ``(x, y)`` widened by the rule's reach meets
        an unsafe set (a conservative test: False means probability zero there)."""
        reach = self.reach + radius
        near = (
            (x - self.low[0] < reach)
            | (self.high[0] - x < reach)
            | (y - self.low[1] < reach)
            | (self.high[1] - y < reach)
        )
        for (cx, cy), r in zip(self.centres, self.radii, strict=True):
            near = near | (np.hypot(x - cx, y - cy) < r + reach)
        return np.asarray(near)

    def violation(self, x: FloatArray, y: FloatArray) -> FloatArray:
        """How far (m) world positions ``(x, y)`` (one broadcast shape) lie inside the
        unsafe set: the depth in the deepest inflated obstacle or the distance beyond the
        map's edge, whichever is larger; zero outside the unsafe set."""
        x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
        # Each coordinate on its own shape first (the table's x varies along one axis,
        # its y along another): the full broadcast shape is paid once per term.
        beyond_x = np.maximum(self.low[0] - x, x - self.high[0])
        beyond_y = np.maximum(self.low[1] - y, y - self.high[1])
        # (An array even for one position: the obstacles' terms are assigned into it.)
        depth = np.array(np.maximum(np.maximum(beyond_x, beyond_y), 0.0), dtype=float, copy=None)
        for (cx, cy), r in zip(self.centres, self.radii, strict=True):
            # The distance only where the position is in the disc (widened a little, so
            # that rounding at its edge loses no point whose depth is positive).
            near = (x - cx) ** 2 + (y - cy) ** 2 < (r + 1e-6) ** 2
            if np.any(near):
                dx = np.broadcast_to(x, near.shape)[near] - cx
                dy = np.broadcast_to(y, near.shape)[near] - cy
                depth[near] = np.maximum(depth[near], r - np.hypot(dx, dy))
        return np.asarray(depth, dtype=float)

    def probability(self, x: FloatArray, y: FloatArray) -> FloatArray:
        """``P(unsafe)`` of world positions ``(x, y) + noise`` (one broadcast shape).

        Unsafe is the outside of the map or, inside it, an inflated obstacle: two
        disjoint events. The first is separable (``1 - P(x in) P(y in)`` under the
        tensor rule), so only the means near an obstacle need the 2-D rule."""
        # The separable part on each coordinate's own shape (the table's x varies along
        # one axis, its y along another), before broadcasting them together.
        x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
        inside_x = np.zeros(x.shape)
        inside_y = np.zeros(y.shape)
        for offset, weight in zip(self.offsets_x, self.weights_x, strict=True):
            inside_x += weight * ((x + offset >= self.low[0]) & (x + offset <= self.high[0]))
        for offset, weight in zip(self.offsets_y, self.weights_y, strict=True):
            inside_y += weight * ((y + offset >= self.low[1]) & (y + offset <= self.high[1]))
        out = 1.0 - inside_x * inside_y
        near = np.zeros(out.shape, dtype=bool)
        for (cx, cy), r in zip(self.centres, self.radii, strict=True):
            near |= (x - cx) ** 2 + (y - cy) ** 2 < (r + self.reach) ** 2
        if not np.any(near):
            return out
        x, y = np.broadcast_to(x, out.shape), np.broadcast_to(y, out.shape)
        qx = x[near][:, None, None] + self.offsets_x[None, :, None]
        qy = y[near][:, None, None] + self.offsets_y[None, None, :]
        inside = (
            (qx >= self.low[0]) & (qx <= self.high[0]) & (qy >= self.low[1]) & (qy <= self.high[1])
        )
        hit = np.zeros(inside.shape, dtype=bool)
        for (cx, cy), r in zip(self.centres, self.radii, strict=True):
            hit |= (qx - cx) ** 2 + (qy - cy) ** 2 < r * r
        out[near] += np.einsum("nij,ij->n", (inside & hit).astype(float), self.weights)
        return out
