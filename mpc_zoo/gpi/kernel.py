"""The 1-D transition kernels of GPI's MDP.

The noise is diagonal, so the transition kernel is a product of 1-D kernels, one per
axis: the indices of ``k`` neighbouring grid points (a contiguous window around the
mean, wrapped for the heading) and their weights (:func:`axis_weights`). Two 1-D kernels
are offered:

``"gaussian"``
    the Gaussian density of the noise evaluated at the window's grid points, normalised
    to sum to one.
``"smoothed"`` (default)
    the Gaussian noise integrated against the piecewise-linear "hat" basis of the grid,
    ``w_j = E[phi_j(mean + w)]``, renormalised over the window. It is a Gaussian around
    the mean too, but it also preserves the mean when the noise is much smaller than the
    grid spacing (here sigma_theta = 0.004 rad against a spacing of ~0.3 rad), where the
    density rule degenerates into rounding to the nearest point: a small control then
    never changes the grid state and the policy cannot see it.

:func:`dense_rows` scatters such a stencil into dense rows, for the solvers that
contract the kernels as matrices.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray
from scipy.special import ndtr

from mpc_zoo.gpi.settings import KERNELS
from mpc_zoo.model import FloatArray, wrap_angle

IndexArray = NDArray[np.uint16]
"""Grid indices of a stored stencil (the grid axes have at most 65535 points)."""
WeightArray = NDArray[np.float32]
"""Weights of a stored stencil."""


def _node_coord(nodes: FloatArray, j: NDArray[np.intp], periodic: bool) -> FloatArray:
    """Coordinate of (unwrapped) node index ``j``: periodic copies shifted by 2 pi."""
    n = len(nodes)
    if periodic:
        return nodes[np.mod(j, n)] + 2.0 * math.pi * np.floor_divide(j, n)
    # np.minimum/np.maximum rather than np.clip: the same numbers, with less overhead
    # for the lookahead's small arrays (here and below).
    return nodes[np.minimum(np.maximum(j, 0), n - 1)]


def axis_weights(
    nodes: FloatArray,
    means: FloatArray,
    sigma: float,
    k: int,
    periodic: bool,
    kernel: str,
) -> tuple[NDArray[np.intp], FloatArray]:
    """Indices ``(..., k)`` and normalised weights ``(..., k)`` of a 1-D transition.

    ``means`` may have any shape. Non-periodic axes clip the mean to the grid range;
    the periodic axis (heading) wraps it to [-pi, pi).
    """
    # The lookahead calls this every step on a few dozen means, so it counts numpy calls:
    # indices that are in range by construction are not clipped again.
    n = len(nodes)
    means = np.asarray(means, dtype=float)
    if periodic:
        means = wrap_angle(means)
        # Below the first node the bracket is (last node - 2 pi, first node).
        lower = np.searchsorted(nodes, means, side="right") - 1
    else:
        means = np.minimum(np.maximum(means, nodes[0]), nodes[-1])
        lower = np.searchsorted(nodes, means, side="right") - 1
        lower = np.minimum(np.maximum(lower, 0), n - 2)
    if k % 2 == 1:
        if periodic:
            left = _node_coord(nodes, lower, periodic)
            right = _node_coord(nodes, lower + 1, periodic)
        else:  # lower is in [0, n - 2]
            left, right = nodes[lower], nodes[lower + 1]
        centre = np.where(means - left <= right - means, lower, lower + 1)
        start = centre - k // 2
    else:
        start = lower - k // 2 + 1
    if not periodic:
        start = np.minimum(np.maximum(start, 0), n - k)
    # The window and the node beyond each end (the hat basis reads its neighbours).
    extended = start[..., None] + np.arange(-1, k + 1)
    extended_coords = _node_coord(nodes, extended, periodic)
    window = extended[..., 1:-1]
    coords = extended_coords[..., 1:-1]
    sig = max(float(sigma), 1e-12)
    m = means[..., None]
    if kernel == "gaussian":
        logw = -0.5 * ((coords - m) / sig) ** 2
        w = np.exp(logw - logw.max(axis=-1, keepdims=True))
    elif kernel == "smoothed":
        w = _hat_expectations(n, window, extended_coords, m, sig, periodic)
    else:
        raise ValueError(f"kernel must be one of {KERNELS}, got {kernel!r}")
    total = w.sum(axis=-1, keepdims=True)
    # A mean far beyond a truncated window can leave no mass: fall back to the nearest.
    empty = total[..., 0] <= 1e-300
    if np.any(empty):
        nearest = np.argmin(np.abs(coords - m), axis=-1)
        w[empty] = 0.0
        w[empty, nearest[empty]] = 1.0
        total = w.sum(axis=-1, keepdims=True)
    w = w / total
    index = np.mod(window, n) if periodic else window
    return index, w


def _hat_expectations(
    n: int,
    window: NDArray[np.intp],
    extended_coords: FloatArray,
    mean: FloatArray,
    sigma: float,
    periodic: bool,
) -> FloatArray:
    """``E[phi_j(mean + w)]`` for the hat basis ``phi_j`` of each window node, from the
    coordinates of the window and of the node beyond each end (``k + 2``)."""
    k = window.shape[-1]
    # The Gaussian's density and distribution at those nodes, evaluated once: node j's
    # hat reads them at j - 1, j and j + 1, so the neighbours share them.
    z = (extended_coords - mean) / sigma
    pdf = np.exp(-0.5 * z * z) / math.sqrt(2.0 * math.pi)
    cdf = ndtr(z)
    prev, coords, nxt = (
        extended_coords[..., :k],
        extended_coords[..., 1:-1],
        extended_coords[..., 2:],
    )
    pdf_a, pdf_b, pdf_c = pdf[..., :k], pdf[..., 1:-1], pdf[..., 2:]
    cdf_a, cdf_b, cdf_c = cdf[..., :k], cdf[..., 1:-1], cdf[..., 2:]
    with np.errstate(divide="ignore", invalid="ignore"):
        rise = ((mean - prev) * (cdf_b - cdf_a) + sigma * (pdf_a - pdf_b)) / (coords - prev)
        fall = ((nxt - mean) * (cdf_c - cdf_b) - sigma * (pdf_b - pdf_c)) / (nxt - coords)
    if not periodic:
        # The end nodes' basis functions stay 1 beyond the grid (partition of unity).
        # Their neighbour beyond the grid is the node itself, so these are the only
        # entries whose division above was by zero.
        rise = np.where(window == 0, cdf_b, rise)
        fall = np.where(window == n - 1, 1.0 - cdf_b, fall)
    return np.maximum(rise + fall, 0.0)


def dense_rows(index: IndexArray, weight: WeightArray, n: int) -> FloatArray:
    """Scatter a 1-D stencil (..., m, k) into dense rows (..., m, n)."""
    out = np.zeros((*index.shape[:-1], n))
    np.put_along_axis(out, index.astype(np.intp), weight.astype(float), axis=-1)
    return out
