"""The CEC QP condensed: the states eliminated through the dynamics, a dense QP left.

The sparse QP (:mod:`mpc_zoo.controllers.qp.structure`) has the variables ``z = (u, x,
s)`` and the dynamics as equality rows ``E x + E_u u = b`` (``E`` lower block
bidiagonal: ``x_{i+1} - A_i x_i - B_i u_i``). Solving them for the states,
``x = M u + x_b`` with ``[M | x_b] = E^{-1} [-E_u | b]`` (one triangular solve), leaves a
dense QP in the controls and slacks only::

    min 1/2 u' H_uu u + f_u' u + 1/2 s' diag(h_s) s + f_s' s
    s.t. bounds on s and on u,   lower_g <= G_u u + G_s s <= upper_g

with ``H_uu = P_uu + M' P_xx M``, ``f_u = q_u + M' (P_xx x_b + q_x)``, the single-entry
rows of a control or slack as its bounds (the control bounds, the slack signs and caps)
and every other inequality row mapped onto ``(u, s)``: ``G_u = A_gu + A_gx M``, its sides
shifted by ``A_gx x_b``. The CEC cost couples no state with a control or slack and gives
the slacks no curvature, which :func:`cec_layout` checks.

:class:`Condenser` lays out, once, every number a condense reads as dense blocks of one
buffer, each block a gather from the QP's values (:class:`Block`; a structural zero reads
with sign 0), so that the compiled fill (:mod:`mpc_zoo.controllers.qp.compiled_fill`)
writes them in C through a backend's gathers and the numpy path runs the same gathers
(:meth:`Condenser.load`). A condense is then one triangular solve and three small dense
products.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import blas

from mpc_zoo.controllers.base import stage_shift_index
from mpc_zoo.controllers.qp.structure import (
    FloatArray,
    IndexArray,
    QPData,
    QPLayout,
    QPStructure,
    qp_layout,
)

STATE_DIM = 3
CONTROL_DIM = 2
INFINITY = 1e30
"""Infinite row sides as the gathers write them (DAQP's infinity)."""
FORTRAN_BLOCKS: tuple[str, ...] = ("E", "Eu")
"""The blocks stored column by column (what BLAS's triangular solve reads)."""
TRSM_BLOCK = 1000
"""Most right-hand-side entries of one triangular solve call. OpenBLAS splits a solve of
1024 or more over threads, which on these sizes costs far more than the solve (measured
on a loaded 2-core machine: 2.3 ms for the 45 x 31 right-hand side in one call, 24 us in
two calls of 16 and 15 columns)."""


def cec_layout(structure: QPStructure) -> QPLayout:
    """The CEC layout (:func:`qp_layout`) ``structure`` was built on, read back from its
    sizes and checked against its pattern: the equality rows are the dynamics rows,
    touching controls and states only, their states a lower-triangular block with its
    diagonal; ``P`` couples no state with a control or slack, nor a slack with anything;
    every control and slack has a single-entry row (its bounds). Another shape is a
    ValueError."""
    n_eq = int(np.count_nonzero(structure.equality))
    horizon, rest = divmod(n_eq, STATE_DIM)
    if horizon == 0 or rest:
        raise ValueError("not a CEC QP: its equality rows are not 3 dynamics rows per stage")
    n_obs, rest = divmod(structure.n - (STATE_DIM + CONTROL_DIM) * horizon, horizon)
    if n_obs < 0 or rest:
        raise ValueError("not a CEC QP: its variables are not (u, x, s) stage by stage")
    sized = [
        lay
        for lay in (qp_layout(horizon, n_obs, base_rows=base) for base in (False, True))
        if lay.m == structure.m
    ]
    if not sized or not np.array_equal(np.flatnonzero(structure.equality), sized[0].D.ravel()):
        raise ValueError("not a CEC QP: its equality rows are not the dynamics rows")
    lay = sized[0]
    kind = np.zeros(structure.n, dtype=int)  # 0 control, 1 state, 2 slack
    kind[lay.X.ravel()], kind[lay.S.ravel()] = 1, 2
    state_pos = np.full(structure.n, -1)
    state_pos[lay.X.ravel()] = np.arange(lay.X.size)
    rows, cols = structure.A_rows, structure.A_cols
    in_dyn = structure.equality[rows]
    if np.any(kind[cols[in_dyn]] == 2):
        raise ValueError("not a CEC QP: a dynamics row touches a slack")
    on_state = in_dyn & (kind[cols] == 1)
    r, c = rows[on_state], state_pos[cols[on_state]]
    if np.any(c > r) or np.setdiff1d(np.arange(n_eq), r[c == r]).size:
        raise ValueError("not a CEC QP: the dynamics' states are not lower triangular")
    pr, pc = kind[structure.P_rows], kind[structure.P_cols]
    if np.any((pr == 1) != (pc == 1)) or np.any((pr == 2) | (pc == 2)):
        raise ValueError("not a CEC QP: its cost couples a state, or has a slack term")
    counts = np.bincount(rows, minlength=structure.m)
    single = ~in_dyn & (counts[rows] == 1) & (kind[cols] != 1)
    if np.setdiff1d(np.concatenate([lay.U.ravel(), lay.S.ravel()]), cols[single]).size:
        raise ValueError("not a CEC QP: a control or slack has no bound row")
    return lay


@dataclass
class DenseQP:
    """The condensed QP (views into the condenser's buffers, rewritten by every
    :meth:`Condenser.condense`). Constraints are ordered slacks' bounds, controls'
    bounds, then the rows of ``G``; infinite sides are +-:data:`INFINITY`."""

    H_uu: FloatArray
    f_u: FloatArray
    h_s: FloatArray
    """The slacks' curvature (P's diagonal raised to the condenser's floor)."""
    f_s: FloatArray
    G_u: FloatArray
    G_s: FloatArray
    upper: FloatArray
    lower: FloatArray
    M: FloatArray
    """The states' response to the controls, ``x = M u + x_b``."""
    x_b: FloatArray


@dataclass(frozen=True)
class Block:
    """One dense block of the condenser's buffer as a gather from the QP's values:
    ``dest[k] = clip(sign[k] * source[index[k]], lower, upper)``, ``source`` one of "P",
    "A", "q", "lu" (as :class:`~mpc_zoo.controllers.qp.backends.base.Gather` reads them);
    sign 0 writes a structural zero."""

    source: str
    index: IndexArray
    sign: FloatArray
    dest: FloatArray
    lower: float = -math.inf
    upper: float = math.inf


def _dense(
    size: int, flat: IndexArray, index: IndexArray, sign: float = 1.0
) -> tuple[IndexArray, FloatArray]:
    """Index and sign of a dense block of ``size`` entries whose entries ``flat`` read
    ``index`` (times ``sign``), every other one a structural zero (sign 0)."""
    idx = np.zeros(size, dtype=np.int64)
    signs = np.zeros(size)
    idx[flat] = index
    signs[flat] = sign
    return idx, signs


class Condenser:
    """The dense QP in ``(u, s)`` of one CEC :class:`QPStructure`, for any values.

    The slacks' curvature is ``pd_floor`` and every diagonal entry of ``P`` below it is
    raised to it (the regularisation
    :data:`~mpc_zoo.controllers.qp.backends.qpsolvers.PD_REGULARISATION` gives DAQP on the
    sparse QP: the same QP), so that the condensed Hessian is positive definite."""

    def __init__(self, structure: QPStructure, pd_floor: float) -> None:
        lay = cec_layout(structure)
        self.layout, self.structure, self.pd_floor = lay, structure, float(pd_floor)
        n, m = structure.n, structure.m
        self.u_index, self.x_index, self.s_index = lay.U.ravel(), lay.X.ravel(), lay.S.ravel()
        nu, nx, ns = self.u_index.size, self.x_index.size, self.s_index.size
        self.n_u, self.n_x, self.n_s = nu, nx, ns
        u_pos, x_pos, s_pos = (np.full(n, -1) for _ in range(3))
        x_pos[self.x_index], u_pos[self.u_index] = np.arange(nx), np.arange(nu)
        s_pos[self.s_index] = np.arange(ns)
        w_pos = np.full(n, -1)  # the variables' bounds in constraint order: slacks, controls
        w_pos[self.s_index], w_pos[self.u_index] = np.arange(ns), ns + np.arange(nu)
        rows, cols = structure.A_rows, structure.A_cols
        counts = np.bincount(rows, minlength=m)
        free = ~structure.equality[rows] & (counts[rows] == 1) & (x_pos[cols] < 0)
        single = np.flatnonzero(free)
        _, first = np.unique(w_pos[cols[single]], return_index=True)
        k_bound = single[first]  # one bound row per variable, in (s, u) order
        bound_rows = rows[k_bound]
        general = np.setdiff1d(np.flatnonzero(~structure.equality), bound_rows)
        self.general_rows, self.n_g = general, general.size
        ng = general.size
        self.n_constraints = ns + nu + ng
        g_pos, d_pos = np.full(m, -1), np.full(m, -1)
        g_pos[general], d_pos[lay.D.ravel()] = np.arange(ng), np.arange(nx)

        def in_block(row_pos: IndexArray, col_pos: IndexArray) -> IndexArray:
            return np.flatnonzero((row_pos[rows] >= 0) & (col_pos[cols] >= 0))

        def c_order(k: IndexArray, row_pos: IndexArray, col_pos: IndexArray, width: int):
            return row_pos[rows[k]] * width + col_pos[cols[k]]

        def f_order(k: IndexArray, row_pos: IndexArray, col_pos: IndexArray, height: int):
            return col_pos[cols[k]] * height + row_pos[rows[k]]

        k_gx, k_gs = in_block(g_pos, x_pos), in_block(g_pos, s_pos)
        k_gu = in_block(g_pos, u_pos)  # none in the CEC QP: its rows on a control are bounds
        k_e, k_eu = in_block(d_pos, x_pos), in_block(d_pos, u_pos)
        ones = np.ones(ns + nu + ng)
        sides = np.concatenate([bound_rows, general]).astype(np.int64)
        # (name, source, shape, (index, sign)); E and -E_u in Fortran order (for BLAS), b
        # right after -E_u so that [-E_u | b] is one array. Blocks of one source that
        # follow each other are one gather.
        specs = [
            ("Agx", "A", (ng, nx), _dense(ng * nx, c_order(k_gx, g_pos, x_pos, nx), k_gx)),
            ("Gs", "A", (ng, ns), _dense(ng * ns, c_order(k_gs, g_pos, s_pos, ns), k_gs)),
            ("Gu", "A", (ng, nu), _dense(ng * nu, c_order(k_gu, g_pos, u_pos, nu), k_gu)),
            ("coef", "A", (ns + nu,), (k_bound, ones[: ns + nu])),
            ("E", "A", (nx, nx), _dense(nx * nx, f_order(k_e, d_pos, x_pos, nx), k_e)),
            ("Eu", "A", (nx, nu), _dense(nx * nu, f_order(k_eu, d_pos, u_pos, nx), k_eu, -1.0)),
            ("b", "lu", (nx,), (lay.D.ravel().astype(np.int64), ones[:nx])),
            ("upper", "lu", (ns + nu + ng,), (m + sides, ones)),
            ("lower", "lu", (ns + nu + ng,), (sides, ones)),
            ("Pxx", "P", (nx, nx), self._cost_block(x_pos, nx)),
            ("Puu", "P", (nu, nu), self._cost_block(u_pos, nu)),
            (
                "q",
                "q",
                (nx + nu + ns,),
                (
                    np.concatenate([self.x_index, self.u_index, self.s_index]).astype(np.int64),
                    np.ones(nx + nu + ns),
                ),
            ),
        ]
        if not k_gu.size:
            specs = [spec for spec in specs if spec[0] != "Gu"]
        self._buffer = np.zeros(sum(int(np.prod(spec[2])) for spec in specs))
        self.views: dict[str, FloatArray] = {}
        self.offsets: dict[str, int] = {}
        self.blocks: list[Block] = []
        start = 0
        for name, source, shape, (index, sign) in specs:
            size = int(np.prod(shape))
            segment = self._buffer[start : start + size]
            self.views[name] = segment.reshape(shape, order="F" if name in FORTRAN_BLOCKS else "C")
            self.offsets[name] = start
            last = self.blocks[-1] if self.blocks else None
            if last is not None and last.source == source:
                self.blocks[-1] = Block(
                    source,
                    np.concatenate([last.index, index]),
                    np.concatenate([last.sign, sign]),
                    self._buffer[start - last.dest.size : start + size],
                    last.lower,
                    last.upper,
                )
            else:
                # the row sides' infinities as DAQP's; every other value is finite
                bound = INFINITY if source == "lu" else math.inf
                self.blocks.append(Block(source, index, sign, segment, -bound, bound))
            start += size
        self._RHS = self._buffer[self.offsets["Eu"] : self.offsets["b"] + nx].reshape(
            (nx, nu + 1), order="F"
        )
        width = max(1, TRSM_BLOCK // nx)
        self._chunks = [slice(j, min(j + width, nu + 1)) for j in range(0, nu + 1, width)]
        self._diag = np.concatenate(
            [
                self.offsets[name] + np.arange(size) * (size + 1)
                for name, size in (("Pxx", nx), ("Puu", nu))
            ]
        )
        q = self.views["q"]
        self._q_x, self._q_u, self._q_s = q[:nx], q[nx : nx + nu], q[nx + nu :]
        self._h_s = np.full(ns, self.pd_floor)
        self._H = np.zeros((nu, nu))
        self._f = np.zeros(nu)
        self._Gu = np.zeros((ng, nu))
        self.constraint_shift = self._constraint_shift(bound_rows)

    def _cost_block(self, pos: IndexArray, size: int) -> tuple[IndexArray, FloatArray]:
        """The gather of P's triplets inside one block into its dense square (both
        triangles)."""
        s = self.structure
        k = np.flatnonzero((pos[s.P_rows] >= 0) & (pos[s.P_cols] >= 0))
        r, c = pos[s.P_rows[k]], pos[s.P_cols[k]]
        off = r != c
        flat = np.concatenate([r * size + c, c[off] * size + r[off]])
        return _dense(size * size, flat, np.concatenate([k, k[off]]))

    def _constraint_shift(self, bound_rows: IndexArray) -> IndexArray:
        """For each constraint (in :class:`DenseQP`'s order), the index of the same
        constraint one stage later (the last stage repeated)."""
        lay = self.layout
        row_shift = stage_shift_index(self.structure.m, [lay.UB, lay.O, lay.MB, lay.SP, lay.OB])
        order = np.concatenate([bound_rows, self.general_rows])
        position = np.full(self.structure.m, -1)
        position[order] = np.arange(order.size)
        shifted = position[row_shift[order]]
        return np.where(shifted >= 0, shifted, np.arange(order.size))

    @property
    def buffer(self) -> FloatArray:
        """The one buffer every block is a view of (what the gathers write)."""
        return self._buffer

    def pattern(self, name: str) -> np.ndarray:
        """Where the block ``name`` (a key of :attr:`views`) can be non-zero: the entries
        its gather reads (a structural zero has sign 0), in the view's shape and order."""
        view = self.views[name]
        start = self.offsets[name]
        signs = np.zeros(self._buffer.size)
        for block in self.blocks:
            offset = (block.dest.ctypes.data - self._buffer.ctypes.data) // self._buffer.itemsize
            signs[offset : offset + block.dest.size] = block.sign
        flat = signs[start : start + view.size] != 0
        return flat.reshape(view.shape, order="F" if name in FORTRAN_BLOCKS else "C")

    def load(self, data: QPData) -> None:
        """Write the blocks from ``data`` in numpy (what the compiled fill does in C)."""
        sources = {"P": data.P_vals, "A": data.A_vals, "q": data.q}
        if any(block.source == "lu" for block in self.blocks):
            sources["lu"] = np.concatenate([data.l, data.u])
        for block in self.blocks:
            values = sources[block.source][block.index] * block.sign
            np.minimum(np.maximum(values, block.lower), block.upper, out=block.dest)

    def condense(self) -> DenseQP:
        """The dense QP of the values the gathers last wrote."""
        nu, ns = self.n_u, self.n_s
        v, buf = self.views, self._buffer
        buf[self._diag] = np.maximum(buf[self._diag], self.pd_floor)
        E, RHS = v["E"], self._RHS
        # [M | x_b] = E^{-1} [-E_u | b], in place
        for chunk in self._chunks:
            RHS[:, chunk] = blas.dtrsm(1.0, E, RHS[:, chunk], side=0, lower=1, overwrite_b=1)
        M = RHS[:, :nu]
        # M' [P_xx M | P_xx x_b + q_x]: the Hessian's and the gradient's state terms at once
        PMX = v["Pxx"] @ RHS
        PMX[:, nu] += self._q_x
        Z = M.T @ PMX
        np.add(v["Puu"], Z[:, :nu], out=self._H)
        np.add(self._q_u, Z[:, nu], out=self._f)
        AMX = v["Agx"] @ RHS
        Gu = AMX[:, :nu]
        if "Gu" in v:  # none in the CEC QP: its rows on a control are bounds
            Gu = np.add(v["Gu"], Gu, out=self._Gu)
        upper, lower = v["upper"], v["lower"]
        n_w = ns + nu
        upper[n_w:] -= AMX[:, nu]
        lower[n_w:] -= AMX[:, nu]
        upper[:n_w] /= v["coef"]
        lower[:n_w] /= v["coef"]
        return DenseQP(
            H_uu=self._H,
            f_u=self._f,
            h_s=self._h_s,
            f_s=self._q_s,
            G_u=Gu,
            G_s=v["Gs"],
            upper=upper,
            lower=lower,
            M=M,
            x_b=RHS[:, nu],
        )

    def expand(self, u: FloatArray, s: FloatArray, dense: DenseQP) -> FloatArray:
        """The sparse QP's ``z`` of a solution ``(u, s)`` of ``dense``: the states
        ``x = M u + x_b``."""
        z = np.empty(self.structure.n)
        z[self.u_index] = u
        z[self.s_index] = s
        z[self.x_index] = dense.M @ u + dense.x_b
        return z
