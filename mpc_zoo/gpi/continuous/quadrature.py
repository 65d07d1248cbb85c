"""Expectations of a multilinear interpolant over Gaussian noise, one axis at a time.

The value lives on a grid and is read between the points by multilinear interpolation
(the hat basis of each axis, constant beyond the ends of a bounded axis, wrapped on the
periodic heading). The noise is diagonal, so the expectation of the interpolant at
``mean + w`` is separable: it is the tensor product of one 1-D weight vector per axis,
``E[phi_j(m + w)] ~ sum_q c_q phi_j(m + sigma z_q)`` with the Gauss-Hermite nodes
``z_q`` and weights ``c_q`` of :func:`gauss_hermite`. Each node touches the two grid
points around it, so a 1-D expectation is a *stencil*: a contiguous window of grid
points (wrapped on the heading) and its weights, which sum to one
(:func:`axis_stencil`). Nothing truncates it: the window holds every point that any
quadrature node reaches.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from mpc_zoo.model import FloatArray, wrap_angle

IntArray = NDArray[np.intp]


def gauss_hermite(points: int) -> tuple[FloatArray, FloatArray]:
    """Nodes and weights of the ``points``-point rule for ``E[f(z)]``, ``z ~ N(0, 1)``
    (the weights sum to one)."""
    nodes, weights = np.polynomial.hermite_e.hermegauss(points)
    return nodes, weights / math.sqrt(2.0 * math.pi)


def _extended(nodes: FloatArray, periodic: bool) -> FloatArray:
    """The axis's nodes, with a copy shifted by -2 pi and +2 pi on the periodic axis."""
    if not periodic:
        return nodes
    return np.concatenate([nodes - 2.0 * math.pi, nodes, nodes + 2.0 * math.pi])


def stencil_width(nodes: FloatArray, sigma: float, z: FloatArray, periodic: bool) -> int:
    """A window width that holds every grid point the rule with nodes ``z`` reaches from
    any mean: the points span ``s = sigma (max z - min z)``, so the cells holding them
    lie at most ``floor(s / h) + 1`` cells apart (``h`` the least spacing), and the
    window holds the nodes of all those cells, one more than that."""
    n = len(nodes)
    gaps = np.diff(nodes)
    if periodic:
        gaps = np.append(gaps, nodes[0] + 2.0 * math.pi - nodes[-1])
    span = sigma * float(np.max(z) - np.min(z))
    # One point (span 0) lies in one cell: its two nodes.
    apart = math.floor(span / float(np.min(gaps))) + 1 if span > 0.0 else 0
    return int(min(n, apart + 2))


def axis_stencil(
    nodes: FloatArray,
    means: FloatArray,
    sigma: float,
    z: FloatArray,
    c: FloatArray,
    periodic: bool,
    width: int,
) -> tuple[IntArray, FloatArray]:
    """Indices ``(..., width)`` and weights ``(..., width)`` of ``E[phi_j(m + sigma Z)]``.

    ``means`` may have any shape; ``(z, c)`` is the quadrature rule. A bounded axis clips
    each quadrature point to the grid (the interpolant is constant beyond it); the
    periodic axis (heading, ``nodes`` in [-pi, pi)) wraps. ``width`` must hold every
    point the rule reaches (:func:`stencil_width`); the weights of a window sum to one.
    """
    n = len(nodes)
    means = np.asarray(means, dtype=float)
    if periodic:
        means = wrap_angle(means)
    if len(z) == 1 and width == 2 and z[0] == 0.0:
        return _interpolation_stencil(nodes, means, periodic)
    ext = _extended(nodes, periodic)
    offset = n if periodic else 0  # the index in ``ext`` of the first original node
    points = means[..., None] + sigma * z  # (..., k)
    if periodic:
        # The unwrapped points lie within a few sigma of [-pi, pi): inside ext's range.
        lower = np.searchsorted(ext, points, side="right") - 1
    else:
        points = np.minimum(np.maximum(points, nodes[0]), nodes[-1])
        lower = np.minimum(np.maximum(np.searchsorted(nodes, points, side="right") - 1, 0), n - 2)
    left, right = ext[lower], ext[lower + 1]
    frac = (points - left) / (right - left)
    start = lower.min(axis=-1)
    if not periodic:
        start = np.minimum(np.maximum(start, 0), n - width)
    elif width >= n:
        # The window is the whole circle: each node's place is its own index (the rule
        # may then reach a node from both sides, and the counts below add both).
        start = np.zeros_like(start)
        lower = np.mod(lower - offset, n)
        offset = 0
    slot = lower - start[..., None]  # the node's place in the window, 0 .. width - 2
    slot_hi = np.mod(slot + 1, n) if periodic and width >= n else slot + 1
    if slot.size and int(slot_hi.max()) > width - 1:
        raise ValueError(f"width {width} is too narrow for the rule (see stencil_width)")
    # Each quadrature point adds to the two nodes of its cell: one weighted count over
    # the flattened windows (bincount sums repeated slots, unlike fancy assignment).
    rows = np.arange(start.size).reshape(start.shape)[..., None] * width
    flat = np.concatenate([(rows + slot).ravel(), (rows + slot_hi).ravel()])
    parts = np.concatenate([((1.0 - frac) * c).ravel(), (frac * c).ravel()])
    counts = np.bincount(flat, weights=parts, minlength=start.size * width)
    weight: FloatArray = np.asarray(counts, dtype=float).reshape(*means.shape, width)
    places = np.arange(width)
    index = start[..., None] + places
    if periodic:
        index = np.mod(index - offset, n)
    return index, weight


def _interpolation_stencil(
    nodes: FloatArray, means: FloatArray, periodic: bool
) -> tuple[IntArray, FloatArray]:
    """The one-point rule (the mean itself) in a window of two: the interpolation
    weights of the mean's cell (the lookahead's heading, each step; fewer numpy calls)."""
    n = len(nodes)
    if periodic:
        # Below the first node the cell is (last node - 2 pi, first node).
        lower = np.searchsorted(nodes, means, side="right") - 1
        left = np.where(lower < 0, nodes[-1] - 2.0 * math.pi, nodes[np.maximum(lower, 0)])
        upper = lower + 1
        right = np.where(upper >= n, nodes[0] + 2.0 * math.pi, nodes[np.minimum(upper, n - 1)])
        index = np.stack([np.mod(lower, n), np.mod(upper, n)], axis=-1)
    else:
        means = np.minimum(np.maximum(means, nodes[0]), nodes[-1])
        lower = np.minimum(np.maximum(np.searchsorted(nodes, means, side="right") - 1, 0), n - 2)
        left, right = nodes[lower], nodes[lower + 1]
        index = np.stack([lower, lower + 1], axis=-1)
    frac = (means - left) / (right - left)
    return index, np.stack([1.0 - frac, frac], axis=-1)
