"""The Bellman operator of GPI's MDP: Q-values of a whole time step by batched products.

One backup computes the Q-values of every grid state and control at one ``t`` with
three batched matrix products over the separable kernel (:class:`QOperator`): the
heading stencil only reaches a few neighbouring headings, so the two position products
run over those (6 of 10 on the seed grid) rather than over all 11 turn rates, and the
last product, over the heading, leaves the controls adjacent in memory so that the
minimum over them is one contiguous reduction. The control cost rides along in that
last product as an extra column. The products run a few headings at a time, so each
chunk's Q-values are reduced while they are still in cache.

The operator keeps values in the solver's layout, ``(n_t, n_theta, n_y, n_x)``, in which
the batched products need no large transposes; the public layout of
:class:`~mpc_zoo.gpi.solver.Solution` is ``(n_t, n_x, n_y, n_theta)``
(:func:`to_solver_layout`, :func:`to_public_layout`).
"""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mpc_zoo.gpi.kernel import IndexArray, WeightArray, dense_rows
from mpc_zoo.gpi.tables import MDPTables
from mpc_zoo.model import FloatArray


def to_solver_layout(array: NDArray[Any]) -> NDArray[Any]:
    """``(n_t, n_x, n_y, n_theta)`` (the public layout) to ``(n_t, n_theta, n_y, n_x)``
    (the solver's), as a contiguous copy; swapping axes 1 and 3 converts either way."""
    return np.ascontiguousarray(array.transpose(0, 3, 2, 1))


to_public_layout = to_solver_layout
"""The solver's layout back to the public one (the same axis swap)."""


def cyclic_windows(reach: NDArray[np.bool_]) -> tuple[NDArray[np.intp], int]:
    """The smallest cyclic window holding every True entry of each row of ``reach``
    (shape ``(..., n)``): its start per row, and the widest window's width."""
    n = reach.shape[-1]
    counts = np.concatenate([np.zeros((*reach.shape[:-1], 1), int), reach, reach], axis=-1)
    counts = np.cumsum(counts, axis=-1)
    starts = np.arange(n)[:, None]
    widths = np.arange(1, n + 1)[None, :]
    # held[..., s, w - 1]: entries inside the window of width w starting at s
    held = counts[..., starts + widths] - counts[..., starts]
    covers = held == reach.sum(axis=-1)[..., None, None]
    width = np.argmax(covers.any(axis=-2), axis=-1) + 1  # a full-width window always covers
    start = np.argmax(np.take_along_axis(covers, (width - 1)[..., None, None], axis=-1)[..., 0], -1)
    return start, int(width.max())


class _Stencils:
    """Dense blocks of one axis's 1-D kernels, filled per time step from the stencil.

    Scattering the ``k`` weights of each row into a reused buffer costs a fraction of the
    product they feed, and keeps the solver's memory at the size of the tables instead of
    a dense copy for every time step (about 356 MB for the "fine" grid).
    """

    def __init__(
        self, index: IndexArray, weight: WeightArray, n: int, order: tuple[int, ...]
    ) -> None:
        """``index``/``weight``: ``(n_t, *rows, k)``; the dense block ``(*rows, n)`` is
        stored with its axes permuted by ``order``."""
        n_t = index.shape[0]
        block = (*index.shape[1:-1], n)
        self.buffer = np.zeros(tuple(block[axis] for axis in order))
        # Element strides of the permuted buffer, per axis of the unpermuted block.
        strides = [0] * len(block)
        for position, axis in enumerate(order):
            strides[axis] = self.buffer.strides[position] // self.buffer.itemsize
        flat = index.astype(np.int64) * strides[-1]  # the column: the stencil's node
        for axis, (size, stride) in enumerate(zip(block[:-1], strides[:-1], strict=True)):
            shape = [1] * index.ndim
            shape[axis + 1] = size
            flat += (np.arange(size) * stride).reshape(shape)
        dtype = np.int32 if self.buffer.size < 2**31 else np.int64
        self.flat_index = flat.reshape(n_t, -1).astype(dtype)
        self.weight = weight.reshape(n_t, -1)  # float32: exact in the float64 buffer

    def at(self, t: int) -> FloatArray:
        """The dense blocks of time step ``t`` (overwritten by the next call)."""
        flat = self.buffer.reshape(-1)
        flat.fill(0.0)
        flat[self.flat_index[t]] = self.weight[t]
        return self.buffer


CHUNK_VALUES = 2**16
"""Q-values per chunk of :meth:`QOperator.q_chunks` (512 KiB: a core's L2 cache)."""


class QOperator:
    """Q-values of every grid state and control at one time step, by three products.

    ``q_values(t, V_{t+1})`` is ``gamma E[V_{t+1}(e')] + l_u(u)`` (without the state
    cost) with shape ``(n_theta, n_v * n_omega, n_y * n_x)``, controls in the public
    order ``v * n_omega + omega``. For the "cost" rule it is computed as

    1. ``P[th, k, y', x'] = V_{t+1}[h(th, k), y', x']`` over the ``K`` headings ``h``
       that the heading stencil reaches from ``th`` (with any turn rate);
    2. the x kernel, then the y kernel, as batched matrix products per ``(th, v)``:
       ``G[th, v, k, y, x]``, the expectation over the position noise;
    3. one product per ``(th, v)`` of ``[gamma T_theta | l_u(v, .)]`` with ``[G ; 1]``,
       which sums over the heading stencil and adds the control cost in one pass.

    Under "forbid" the last product gives the plain expectations; the rule, ``gamma``
    and the control cost are then applied elementwise.
    """

    def __init__(self, tables: MDPTables) -> None:
        n_t, nx, ny, nth = tables.shape
        nv, nw = tables.control_cost.shape
        self.n_t, self.n_theta, self.n_y, self.n_x = n_t, nth, ny, nx
        self.n_v, self.n_omega, self.n_controls = nv, nw, nv * nw
        self.gamma = tables.gamma
        self.forbid = tables.forbid
        self.control_cost = tables.control_cost.astype(float)  # (v, w)
        # x kernel as (th, v, x', x) (right factor), y kernel as (th, v, y, y') (left).
        self.x_kernel = _Stencils(tables.x_index, tables.x_weight, nx, (1, 2, 3, 0))
        self.y_kernel = _Stencils(tables.y_index, tables.y_weight, ny, (1, 2, 0, 3))
        theta = dense_rows(tables.theta_index, tables.theta_weight, nth)  # (t, th, w, th')
        start, width = cyclic_windows(np.asarray((theta > 0.0).any(axis=2)))
        self.width = width
        self.headings = (start[..., None] + np.arange(width)) % nth  # (t, th, K)
        reached = np.take_along_axis(theta, self.headings[:, :, None, :], axis=-1)
        self.theta_op = np.zeros((n_t, nth, nv, nw, width + 1))
        if self.forbid:
            self.theta_op[..., :width] = reached[:, :, None]
        else:
            self.theta_op[..., :width] = self.gamma * reached[:, :, None]
            self.theta_op[..., width] = self.control_cost
        # [G ; 1]: the first K rows are refilled per step, the last carries the cost.
        self.stacked = np.zeros((nth, nv, width + 1, ny, nx))
        self.stacked[:, :, width] = 1.0
        state = tables.state_cost.astype(float).transpose(2, 1, 0)  # (th, y, x)
        unsafe = tables.unsafe.transpose(0, 2, 1)  # (t, y, x)
        self.state_cost = state[None] + tables.collision_cost * unsafe[:, None]
        self.safe = (~unsafe).astype(float)
        per_chunk = max(1, CHUNK_VALUES // (self.n_controls * ny * nx))
        self.chunks = [slice(h, min(h + per_chunk, nth)) for h in range(0, nth, per_chunk)]

    @property
    def state_shape(self) -> tuple[int, int, int, int]:
        return (self.n_t, self.n_theta, self.n_y, self.n_x)

    def q_chunks(self, t: int, v_next: FloatArray) -> Iterator[tuple[slice, FloatArray]]:
        """:meth:`q_values` a few headings at a time, ``(headings, q[headings])``: small
        enough to stay in cache between the last product and the reduction that reads it
        (the "fine" grid has 4.7 million Q-values per time step)."""
        if self.forbid:
            yield slice(None), self.q_values(t, v_next)
            return
        x_kernel, y_kernel = self.x_kernel.at(t), self.y_kernel.at(t)
        stacked = self.stacked.reshape(self.n_theta, self.n_v, self.width + 1, -1)
        for headings in self.chunks:
            self._position_expectations(t, v_next, x_kernel, y_kernel, headings)
            q = np.matmul(self.theta_op[t][headings], stacked[headings])
            yield headings, q.reshape(-1, self.n_controls, self.n_y * self.n_x)

    def q_values(self, t: int, v_next: FloatArray) -> FloatArray:
        """``gamma E[V_{t+1}] + l_u`` for every state and control (class docstring)."""
        if not self.forbid:
            self._position_expectations(t, v_next)
            stacked = self.stacked.reshape(self.n_theta, self.n_v, self.width + 1, -1)
            q = np.matmul(self.theta_op[t], stacked)  # (th, v, w, y x)
            return q.reshape(self.n_theta, self.n_controls, -1)
        safe = self.safe[(t + 1) % self.n_t]
        by_control = (self.n_theta, self.n_v, self.n_omega, self.n_y * self.n_x)
        plain = self._heading_product(t, v_next).reshape(by_control)
        kept = self._heading_product(t, v_next * safe).reshape(by_control)
        mass = self._position_mass(t, safe)  # (th, v, 1, y x): the same for every omega
        ok = mass > 1e-12
        expected = np.where(ok, kept / np.where(ok, mass, 1.0), plain)
        q = self.gamma * expected + self.control_cost[None, :, :, None]
        return q.reshape(self.n_theta, self.n_controls, -1)

    def _heading_product(self, t: int, v_next: FloatArray) -> FloatArray:
        """The plain expectations ``E[V_{t+1}]`` (the "forbid" theta operator)."""
        nth, nv, width = self.n_theta, self.n_v, self.width
        self._position_expectations(t, v_next)
        stacked = self.stacked.reshape(nth, nv, width + 1, -1)
        return np.matmul(self.theta_op[t], stacked).reshape(nth, self.n_controls, -1)

    def _position_expectations(
        self,
        t: int,
        v_next: FloatArray,
        x_kernel: FloatArray | None = None,
        y_kernel: FloatArray | None = None,
        headings: slice = slice(None),
    ) -> None:
        """``G`` (class docstring) into the first K rows of :attr:`stacked`, for the
        ``headings`` only (the kernels are time step ``t``'s, filled when not given)."""
        ny, nx, nv, width = self.n_y, self.n_x, self.n_v, self.width
        x_kernel = self.x_kernel.at(t) if x_kernel is None else x_kernel
        y_kernel = self.y_kernel.at(t) if y_kernel is None else y_kernel
        reached = v_next[self.headings[t, headings]]  # (th, K, y', x')
        reached = reached.reshape(-1, 1, width * ny, nx)
        after_x = np.matmul(reached, x_kernel[headings]).reshape(-1, nv, width, ny, nx)
        # One (y, y') block per (th, v), the same for every reached heading k.
        out = self.stacked[headings, :, :width]
        np.matmul(y_kernel[headings, :, None], after_x, out=out)

    def _position_mass(self, t: int, safe: FloatArray) -> FloatArray:
        """Probability of a safe next position, per ``(th, v, y, x)``, as (th, v, 1, y x)."""
        nth, ny, nx, nv = self.n_theta, self.n_y, self.n_x, self.n_v
        after_x = np.matmul(safe, self.x_kernel.at(t))  # (th, v, y', x)
        mass = np.matmul(self.y_kernel.at(t), after_x)  # (th, v, y, x)
        return mass.reshape(nth, nv, 1, ny * nx)


class HeadingFirstOperator:
    """The minimum over the controls of every Q-value at one time step, the heading
    stencil summed first ("cost" collision rule).

    ``Q[th, v, w] = K_y[th, v] (sum_k gamma T[th, w, k] V_{t+1}[h_k]) K_x[th, v]^T + l_u(v, w)``
    over ``(y, x)``: the heading sum comes first, one ``(y, x)`` array per turn rate, and
    is shared by every speed. The two position products then run on ``n_omega`` arrays
    per heading and speed rather than on the ``K`` headings the heading stencil reaches
    with any turn rate (13 on a 30-heading grid against 11 turn rates), and the third
    product of :class:`QOperator` is gone. Each position product is also split into
    :data:`POSITION_BLOCKS` blocks of output rows, each over only the nodes its rows'
    stencils reach (for every speed): the kernels are banded, so the blocks skip about
    half the zeros of the dense product. The sums run in another order than
    :class:`QOperator`'s, so the Q-values agree with its to rounding, not bit for bit.

    :meth:`backup` takes a range of headings and its own :class:`Workspace`, so threads
    can share the headings of one time step: every array it writes is the caller's
    (``best``, ``policy``) or the workspace's, and the products release the GIL.
    """

    def __init__(self, tables: MDPTables) -> None:
        if tables.forbid:
            raise ValueError(
                "collision_rule must be 'cost' for the heading-first operator, got 'forbid'"
            )
        n_t, nx, ny, nth = tables.shape
        nv, nw = tables.control_cost.shape
        self.n_t, self.n_theta, self.n_y, self.n_x = n_t, nth, ny, nx
        self.n_v, self.n_omega, self.n_controls = nv, nw, nv * nw
        self.control_cost = tables.control_cost.astype(float)[:, :, None, None]  # (v, w, 1, 1)
        # Per heading, a dense (v, x', x) block of the x kernel (the right factor) and a
        # (v, y, y') block of the y kernel (the left one), filled by the thread that uses it.
        self.x_flat, self.x_weight = _heading_blocks(tables.x_index, tables.x_weight, True)
        self.y_flat, self.y_weight = _heading_blocks(tables.y_index, tables.y_weight, False)
        self.x_spans = _block_spans(tables.x_index)
        self.y_spans = _block_spans(tables.y_index)
        theta = dense_rows(tables.theta_index, tables.theta_weight, nth)  # (t, th, w, th')
        start, width = cyclic_windows(np.asarray((theta > 0.0).any(axis=2)))
        self.width = width
        self.headings = (start[..., None] + np.arange(width)) % nth  # (t, th, K)
        reached = np.take_along_axis(theta, self.headings[:, :, None, :], axis=-1)
        self.theta_op = tables.gamma * reached  # (t, th, w, K)
        state = tables.state_cost.astype(float).transpose(2, 1, 0)  # (th, y, x)
        unsafe = tables.unsafe.transpose(0, 2, 1)  # (t, y, x)
        self.state_cost = state[None] + tables.collision_cost * unsafe[:, None]

    @property
    def state_shape(self) -> tuple[int, int, int, int]:
        return (self.n_t, self.n_theta, self.n_y, self.n_x)

    def workspace(self) -> Workspace:
        """Buffers for one thread's :meth:`backup` calls."""
        return Workspace(self)

    def backup(
        self,
        t: int,
        v_next: FloatArray,
        headings: range,
        work: Workspace,
        best: FloatArray,
        policy: NDArray[np.uint16] | None = None,
    ) -> None:
        """``best[th] = min_u Q[th, u]`` (``(n_theta, n_y * n_x)``, state cost not added)
        for the ``headings`` at time ``t`` from ``v_next`` (``(n_theta, n_y, n_x)``), and
        when ``policy`` is given the first minimising control ``v * n_omega + w`` there."""
        nv, nw, ny, nx, width = self.n_v, self.n_omega, self.n_y, self.n_x, self.width
        x_flat, y_flat = self.x_flat[t], self.y_flat[t]
        x_weight, y_weight = self.x_weight[t], self.y_weight[t]
        by_rate = work.by_rate.reshape(nw * ny, nx)
        after_x, q = work.after_x, work.q
        by_row = after_x.reshape(nv, nw, ny, nx)
        for th in headings:
            # The blocks of this heading (the zeros of the last heading's cleared first).
            work.x_flat[work.x_nonzero] = 0.0
            work.y_flat[work.y_nonzero] = 0.0
            work.x_nonzero, work.y_nonzero = x_flat[th], y_flat[th]
            work.x_flat[work.x_nonzero] = x_weight[th]
            work.y_flat[work.y_nonzero] = y_weight[th]
            np.take(v_next, self.headings[t, th], axis=0, out=work.reached)
            np.matmul(self.theta_op[t, th], work.reached.reshape(width, -1), out=work.by_rate)
            for (first, end), (low, high) in self.x_spans[t][th]:
                kernel = work.x_kernel[:, low:high, first:end]
                np.matmul(by_rate[:, low:high], kernel, out=after_x[:, :, first:end])
            for (first, end), (low, high) in self.y_spans[t][th]:
                kernel = work.y_kernel[:, None, first:end, low:high]
                np.matmul(kernel, by_row[:, :, low:high], out=q[:, :, first:end])
            q += self.control_cost
            flat = q.reshape(self.n_controls, ny * nx)
            flat.min(axis=0, out=best[th])
            if policy is not None:
                policy[th] = flat.argmin(axis=0)  # the first minimum, as QOperator's sweeps


class Workspace:
    """One thread's buffers for :meth:`HeadingFirstOperator.backup`."""

    def __init__(self, op: HeadingFirstOperator) -> None:
        nv, nw, ny, nx = op.n_v, op.n_omega, op.n_y, op.n_x
        self.x_kernel = np.zeros((nv, nx, nx))
        self.y_kernel = np.zeros((nv, ny, ny))
        self.x_flat = self.x_kernel.reshape(-1)
        self.y_flat = self.y_kernel.reshape(-1)
        self.x_nonzero: NDArray[np.int32] = np.zeros(0, dtype=np.int32)
        self.y_nonzero: NDArray[np.int32] = np.zeros(0, dtype=np.int32)
        self.reached = np.empty((op.width, ny, nx))
        self.by_rate = np.empty((nw, ny * nx))
        self.after_x = np.empty((nv, nw * ny, nx))
        self.q = np.empty((nv, nw, ny, nx))


POSITION_BLOCKS = 3
"""Blocks of output rows per position product of :class:`HeadingFirstOperator` (three
halve the products' arithmetic on the 51-point grids; more make them too small for BLAS)."""

Span = tuple[tuple[int, int], tuple[int, int]]
"""A block's output rows ``(first, end)`` and the nodes they reach ``(low, high)``."""


def _block_spans(index: IndexArray) -> list[list[list[Span]]]:
    """Per time and heading, each block of output rows of a position kernel (stencil
    ``(n_t, n, n_theta, n_v, k)``) with the nodes its stencils reach for any speed, as
    Python integers (the products slice with them thousands of times per sweep)."""
    n = index.shape[1]
    edges = np.linspace(0, n, POSITION_BLOCKS + 1).astype(int)
    low = index.min(axis=-1).astype(np.intp)  # (t, n, th, v)
    high = index.max(axis=-1).astype(np.intp) + 1
    blocks = [(int(a), int(c)) for a, c in itertools.pairwise(edges) if c > a]
    reach = np.stack(
        [
            np.stack([low[:, a:c].min(axis=(1, 3)), high[:, a:c].max(axis=(1, 3))], axis=-1)
            for a, c in blocks
        ],
        axis=2,
    )  # (t, th, block, 2)
    return [
        [[(block, (lo, hi)) for block, (lo, hi) in zip(blocks, row, strict=True)] for row in step]
        for step in reach.tolist()
    ]


def _heading_blocks(
    index: IndexArray, weight: WeightArray, right: bool
) -> tuple[NDArray[np.int32], WeightArray]:
    """A position kernel's stencil (``(n_t, n, n_theta, n_v, k)``) as the flat positions
    and weights, per time and heading, of its dense ``(n_v, n, n)`` block: ``(v, node,
    row)`` for the right factor (x), ``(v, row, node)`` for the left one (y)."""
    n_t, n, nth, nv, _ = index.shape
    node = index.astype(np.int32).transpose(0, 2, 3, 1, 4)  # (t, th, v, row, k)
    v = np.arange(nv, dtype=np.int32)[:, None, None] * (n * n)
    row = np.arange(n, dtype=np.int32)[None, :, None]
    flat = v + (node * n + row if right else row * n + node)
    ordered = weight.transpose(0, 2, 3, 1, 4)
    return flat.reshape(n_t, nth, -1), np.ascontiguousarray(ordered).reshape(n_t, nth, -1)
