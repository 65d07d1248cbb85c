"""The CEC QP in the stage form of an OCP QP solver (HPIPM's, through CasADi's conic).

The sparse QP (:mod:`mpc_zoo.controllers.qp.structure`) has the variables ``z = (u, x,
s)`` block by block. An OCP QP solver wants them stage by stage, ``[x_0 u_0 x_1 u_1 ...
x_N u_N]``, its rows ``[gap_0 lincon_0 gap_1 lincon_1 ... lincon_N]`` (``gap_k``: the
dynamics rows that close ``x_{k+1}``, with ``x_{k+1}``'s coefficients a diagonal;
``lincon_k``: the rows on stage ``k``'s variables only) and every variable boxed. The
CEC QP maps onto that with ``N = T + 1`` stages:

- stage 0: no state (``x_0`` is the measured state, folded into the first dynamics rows'
  sides), the controls ``u_0``;
- stage ``k`` in ``1..T``: the state ``x_k``, the controls ``u_k`` (none at ``k = T``)
  and the obstacle slacks ``s_{k-1}`` as further "controls", since the obstacle rows
  couple ``x_k`` with ``s_{k-1}``; the obstacle rows are that stage's ``lincon``;
- stage ``T + 1``: empty, so that the last slacks have a stage with controls (CasADi's
  HPIPM interface counts no controls at the last stage).

The single-entry rows (control bounds, map bounds, slack signs and caps) become the
variables' boxes, their sides divided by the row's coefficient; a variable without one
is boxed by +-``infinity``. :class:`StageForm` computes the permutations once; a solve
only gathers values (numpy fancy indexing, or the compiled fill through gathers).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mpc_zoo.controllers.qp.condense import CONTROL_DIM, STATE_DIM, cec_layout
from mpc_zoo.controllers.qp.structure import FloatArray, IndexArray, QPData, QPStructure


@dataclass(frozen=True)
class StageForm:
    """Index maps between the CEC QP and its stage form (``N + 1`` stages)."""

    N: int
    nx: list[int]
    nu: list[int]
    ng: list[int]
    order: IndexArray
    """``order[j]``: the QP variable at stage-form position ``j``."""
    rows: IndexArray
    """``rows[i]``: the QP row of the stage form's constraint ``i`` (dynamics, stage rows)."""
    H_rows: IndexArray
    H_cols: IndexArray
    H_src: IndexArray
    """The full symmetric Hessian's entries in CSC order, as indices into P's triplets."""
    A_rows: IndexArray
    A_cols: IndexArray
    A_src: IndexArray
    """The constraint matrix's entries in CSC order, as indices into A's triplets."""
    box_k: IndexArray
    """A's triplets of the single-entry rows (their coefficients)."""
    box_rows: IndexArray
    """The QP rows of those triplets."""
    box_var: IndexArray
    """The stage-form position of the variable each of them bounds."""

    @property
    def n(self) -> int:
        return int(self.order.size)

    @property
    def na(self) -> int:
        return int(self.rows.size)

    def boxes(
        self, data: QPData, infinity: float, coef: FloatArray | None = None
    ) -> tuple[FloatArray, FloatArray]:
        """The variables' boxes of ``data`` (stage-form order), sides clipped to
        +-``infinity``; ``coef`` the bound rows' coefficients (read from ``data`` if None)."""
        if coef is None:
            coef = data.A_vals[self.box_k]
        lower = np.full(self.n, -infinity)
        upper = np.full(self.n, infinity)
        lower[self.box_var] = data.l[self.box_rows] / coef
        upper[self.box_var] = data.u[self.box_rows] / coef
        np.clip(lower, -infinity, infinity, out=lower)
        np.clip(upper, -infinity, infinity, out=upper)
        return lower, upper

    def expand(self, w: FloatArray) -> FloatArray:
        """The QP's ``z`` of a stage-form point ``w``."""
        z = np.empty(self.n)
        z[self.order] = w
        return z


def _csc(rows: IndexArray, cols: IndexArray) -> IndexArray:
    """The order that sorts triplets by column, then row (CasADi's nonzero order)."""
    return np.lexsort((rows, cols)).astype(np.intp)


def stage_form(structure: QPStructure) -> StageForm:
    """The stage form of a CEC :class:`QPStructure`; a ValueError where a row that is
    neither a dynamics row nor a single-entry row spans two stages, or a variable has
    two single-entry rows."""
    lay = cec_layout(structure)
    T, n_obs = lay.U.shape[0], lay.S.shape[1]
    order_parts: list[IndexArray] = [lay.U[0]]
    nx, nu = [0], [CONTROL_DIM]
    for k in range(1, T + 1):
        order_parts.append(lay.X[k - 1])
        if k < T:
            order_parts.append(lay.U[k])
        order_parts.append(lay.S[k - 1])
        nx.append(STATE_DIM)
        nu.append((CONTROL_DIM if k < T else 0) + n_obs)
    nx.append(0)
    nu.append(0)
    order = np.concatenate(order_parts).astype(np.intp)
    n, m = structure.n, structure.m
    position = np.empty(n, dtype=np.intp)
    position[order] = np.arange(n)
    stage_of = np.repeat(np.arange(T + 2), np.array(nx) + np.array(nu))[position]

    rows, cols = structure.A_rows, structure.A_cols
    counts = np.bincount(rows, minlength=m)
    single = ~structure.equality & (counts == 1)
    box_k = np.flatnonzero(single[rows]).astype(np.intp)
    box_var = position[cols[box_k]]
    if np.unique(box_var).size != box_var.size:
        raise ValueError("not a stage QP: a variable has two single-entry rows")
    general = np.flatnonzero(~structure.equality & ~single)
    k_gen = np.flatnonzero(~structure.equality[rows] & ~single[rows])
    lo = np.full(m, T + 2)
    hi = np.full(m, -1)
    np.minimum.at(lo, rows[k_gen], stage_of[cols[k_gen]])
    np.maximum.at(hi, rows[k_gen], stage_of[cols[k_gen]])
    if np.any(lo[general] != hi[general]):
        raise ValueError("not a stage QP: a constraint row spans two stages")
    row_stage = lo
    ng = np.bincount(row_stage[general], minlength=T + 2).astype(int).tolist()
    row_parts: list[IndexArray] = []
    for k in range(T + 2):
        if k < T:
            row_parts.append(lay.D[k])
        row_parts.append(general[row_stage[general] == k])
    row_order = np.concatenate(row_parts).astype(np.intp)
    row_pos = np.full(m, -1, dtype=np.intp)
    row_pos[row_order] = np.arange(row_order.size)

    k_a = np.flatnonzero(row_pos[rows] >= 0)
    a_rows, a_cols = row_pos[rows[k_a]], position[cols[k_a]]
    a_order = _csc(a_rows, a_cols)
    off = structure.P_rows != structure.P_cols
    h_rows = np.concatenate([position[structure.P_rows], position[structure.P_cols[off]]])
    h_cols = np.concatenate([position[structure.P_cols], position[structure.P_rows[off]]])
    h_src = np.concatenate([np.arange(structure.nnz_P), np.flatnonzero(off)])
    h_order = _csc(h_rows, h_cols)
    return StageForm(
        N=T + 1,
        nx=nx,
        nu=nu,
        ng=ng,
        order=order,
        rows=row_order,
        H_rows=h_rows[h_order],
        H_cols=h_cols[h_order],
        H_src=h_src[h_order].astype(np.intp),
        A_rows=a_rows[a_order],
        A_cols=a_cols[a_order],
        A_src=k_a[a_order].astype(np.intp),
        box_k=box_k,
        box_rows=rows[box_k].astype(np.intp),
        box_var=box_var.astype(np.intp),
    )
