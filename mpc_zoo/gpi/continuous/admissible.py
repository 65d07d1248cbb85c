"""The admissible controls of continuous-value GPI: the safety rule of backups and policy.

A control is admissible at a state when the mean of its next world position lies outside
the unsafe set (:class:`~mpc_zoo.gpi.continuous.collision.UnsafeSet`: the obstacles
inflated by ``collision_margin`` and the outside of the map) or, where no control's mean
does, when its mean lies least far inside it (:meth:`UnsafeSet.violation`). The backups
minimise over the admissible controls only (:func:`~mpc_zoo.gpi.continuous.tables.
collision_table` charges the others ``inf``), and so does the lookahead policy
(:mod:`~mpc_zoo.gpi.continuous.policy`), so the policy stays the solved Bellman operator
evaluated off the grid.

The rule is needed beside the collision charge because the charge is a probability,
which saturates: inside the inflated obstacle every control whose mean stays there pays
nearly ``collision_cost``, grazing the margin or driving deep into the obstacle alike,
and where the value beyond an obstacle is lower, driving through it looks cheapest. The
rule instead keeps the mean out of the unsafe set while that is possible and otherwise
takes the mean farthest out of it, whatever the value beyond. The mean position depends
on the speed and not on the turn rate, so admissibility is a property of the speed.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from mpc_zoo.model import FloatArray

TOLERANCE = 1e-9
"""Violations (m) within this of the least count as the least: rounding never makes a
tie, and a turn rate never changes the mean position, so its controls tie exactly."""


def admissible(violation: FloatArray, axis: int) -> NDArray[np.bool_]:
    """Where ``violation`` is the least along ``axis`` (the controls' axis), within
    :data:`TOLERANCE`: the admissible controls (module docstring)."""
    least = np.min(violation, axis=axis, keepdims=True)
    return np.asarray(violation <= least + TOLERANCE)
