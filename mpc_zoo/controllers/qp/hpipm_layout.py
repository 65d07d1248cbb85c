"""HPIPM's stages of the CEC QP's stage form, and the index maps the compiled step gathers by.

:mod:`mpc_zoo.controllers.qp.stages` orders the QP's variables and rows stage by stage;
HPIPM wants per stage its dense arrays (column-major): the dynamics ``x_{k+1} = A_k x_k +
B_k u_k + b_k``, the cost blocks ``Q_k, S_k, R_k, q_k, r_k`` (HPIPM's cost has no factor
one half: CasADi's plugin halves the Hessian and the linear term), the general rows ``lg_k
<= C_k x_k + D_k u_k <= ug_k`` and the boxes. This module lays those arrays out in one
buffer (:func:`stage_offsets`) and lists, per kind, which entry of the backend's arrays
(:class:`~mpc_zoo.controllers.qp.backends.hpipm.HPIPMBackend`'s, which the compiled
fill's gathers write) goes where (:func:`stage_maps`), with the arithmetic of
``hpipm_step.c``: each dynamics row divided by minus its coefficient of ``x_{k+1}``, the
boxes' sides by their rows' coefficients.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from mpc_zoo.controllers.qp.stages import StageForm
    from mpc_zoo.controllers.qp.structure import QPLayout

FIELDS = ("A", "B", "b", "Q", "S", "R", "q", "r", "C", "D", "lg", "ug", "lbx", "ubx", "lbu", "ubu")
"""The stage arrays, in the order of the C code's offsets table."""
GATHERS = (
    "h_src",
    "h_dst",
    "g_src",
    "g_dst",
    "cd_src",
    "cd_dst",
    "ab_src",
    "ab_dst",
    "ab_row",
    "gap_coef",
    "gap_row",
    "gap_dst",
)
"""The gathers' source and destination indices (:func:`stage_maps`), in the C struct's order."""
INDEX_MAPS = ("lin_row", "lg_dst", "ug_dst", "lb_dst", "ub_dst", "shift_src", "u_pos", "s_pos")
"""The other index arrays of :func:`stage_maps`, in the C struct's order."""


@dataclass(frozen=True)
class StageLayout:
    """HPIPM's stages of a stage form, as CasADi's plugin lays them out but for the stage
    form's empty last stage: CasADi's interface counts no controls at its last stage, so the
    stage form ends with an empty one to hold the last slacks' stage as controls; HPIPM
    takes controls at its last stage, and an empty stage changes none of its numbers (the
    same iterates, a few per cent less time). Every variable is boxed, those the QP does not
    bound by +-:data:`~mpc_zoo.controllers.qp.backends.hpipm.INFINITY`, as the plugin boxes
    them: boxing only the bounded ones gives the same QP but other iterates (the closed loop
    leaves ``rti-hpipm``'s at the solver's tolerance, 3e-4 in the controls over the course
    problem's episode at seed 10) for a few per cent of the solve time."""

    N: int
    """HPIPM's horizon: stages 0 .. N."""
    nx: list[int]
    """States per stage (N + 1)."""
    nu: list[int]
    """Controls per stage, the slacks among them."""
    ng: list[int]
    """General rows (the obstacle rows) per stage."""
    nbx: list[int]
    """Boxed states per stage."""
    nbu: list[int]
    """Boxed controls per stage."""
    idxbx: list[list[int]]
    """Per stage, the boxed states' indices in its x."""
    idxbu: list[list[int]]
    """Per stage, the boxed controls' indices in its u."""


def stage_layout(form: StageForm) -> StageLayout:
    """The plugin's stages of ``form``, without an empty last stage."""
    N, nx, nu, ng = form.N, list(form.nx), list(form.nu), list(form.ng)
    if N > 0 and nx[N] == nu[N] == ng[N] == 0:
        N -= 1
        nx, nu, ng = nx[: N + 1], nu[: N + 1], ng[: N + 1]
    return StageLayout(
        N,
        nx,
        nu,
        ng,
        nbx=nx,
        nbu=nu,
        idxbx=[list(range(v)) for v in nx],
        idxbu=[list(range(v)) for v in nu],
    )


def stage_offsets(lay: StageLayout) -> tuple[np.ndarray, int]:
    """Each stage array's offset in the step's data buffer, (len(FIELDS), N + 1) in the
    C code's field order, and the buffer's size. The arrays are column-major, of HPIPM's
    shapes: ``A_k`` (nx[k+1], nx[k]), ``B_k`` (nx[k+1], nu[k]) and ``b_k`` for k < N only,
    ``S_k`` (nu[k], nx[k]), ``C_k`` (ng[k], nx[k]), ``D_k`` (ng[k], nu[k]), the boxes
    ``lbx_k``, ``ubx_k`` (nbx[k]) and ``lbu_k``, ``ubu_k`` (nbu[k])."""
    N, nx, nu, ng = lay.N, lay.nx, lay.nu, lay.ng
    offsets = np.zeros((len(FIELDS), N + 1), dtype=np.int64)
    size = 0
    for k in range(N + 1):
        nxn = nx[k + 1] if k < N else 0
        sizes = {
            "A": nxn * nx[k],
            "B": nxn * nu[k],
            "b": nxn,
            "Q": nx[k] * nx[k],
            "S": nu[k] * nx[k],
            "R": nu[k] * nu[k],
            "q": nx[k],
            "r": nu[k],
            "C": ng[k] * nx[k],
            "D": ng[k] * nu[k],
            "lg": ng[k],
            "ug": ng[k],
            "lbx": lay.nbx[k],
            "ubx": lay.nbx[k],
            "lbu": lay.nbu[k],
            "ubu": lay.nbu[k],
        }
        for f, name in enumerate(FIELDS):
            offsets[f, k] = size
            size += sizes[name]
    return offsets, size


def stage_maps(form: StageForm, layout: QPLayout, lay: StageLayout) -> dict[str, np.ndarray]:
    """The gathers from the backend's arrays into the step's data buffer, per kind (see
    ``hpipm_step.c``), the warm start's shift, and the positions of the controls and
    slacks, for HPIPM's stages ``lay``; a ValueError where the stage form does not fit
    HPIPM's stages."""
    N, nx, nu, ng = form.N, form.nx, form.nu, form.ng
    offsets, _ = stage_offsets(lay)
    off = {name: offsets[f] for f, name in enumerate(FIELDS)}
    widths = np.array(nx) + np.array(nu)
    start = np.concatenate([[0], np.cumsum(widths)])
    n = form.n
    stage_of = np.repeat(np.arange(N + 1), widths)
    local = np.arange(n) - start[stage_of]
    is_x = local < np.array(nx)[stage_of]
    # the rows: per stage k < N its dynamics rows (closing x_{k+1}), then its own rows
    row_stage, row_local, row_gap = [], [], []
    for k in range(N + 1):
        nxn = nx[k + 1] if k < N else 0
        row_stage += [k] * (nxn + ng[k])
        row_local += [*range(nxn), *range(ng[k])]
        row_gap += [True] * nxn + [False] * ng[k]
    if len(row_stage) != form.na:
        raise ValueError("the stage form's rows do not match its stage sizes")
    maps: dict[str, list[int]] = {name: [] for name in (*GATHERS, *INDEX_MAPS)}
    # the Hessian: Q, R and S (u rows, x columns); the transposed S entries are dropped
    for e, (r, c) in enumerate(zip(form.H_rows, form.H_cols, strict=True)):
        k = int(stage_of[r])
        if stage_of[c] != k:
            raise ValueError("the stage form's Hessian couples two stages")
        i, j, nxk, nuk = int(local[r]), int(local[c]), nx[k], nu[k]
        if is_x[r] and is_x[c]:
            dst = off["Q"][k] + i + j * nxk
        elif not is_x[r] and not is_x[c]:
            dst = off["R"][k] + (i - nxk) + (j - nxk) * nuk
        elif not is_x[r]:
            dst = off["S"][k] + (i - nxk) + j * nuk
        else:
            continue
        maps["h_src"].append(e)
        maps["h_dst"].append(int(dst))
    for j in range(n):
        k = int(stage_of[j])
        dst = off["q"][k] + local[j] if is_x[j] else off["r"][k] + local[j] - nx[k]
        maps["g_src"].append(j)
        maps["g_dst"].append(int(dst))
    gap_index = np.cumsum(row_gap) - 1
    coef = np.full(int(sum(row_gap)), -1)
    for e, (r, c) in enumerate(zip(form.A_rows, form.A_cols, strict=True)):
        k, i, kc, j = row_stage[r], row_local[r], int(stage_of[c]), int(local[c])
        if row_gap[r]:
            nxn = nx[k + 1]
            if kc == k:
                name = "A" if is_x[c] else "B"
                dst = off[name][k] + i + (j if is_x[c] else j - nx[k]) * nxn
                maps["ab_src"].append(e)
                maps["ab_dst"].append(int(dst))
                maps["ab_row"].append(int(gap_index[r]))
            elif kc == k + 1 and is_x[c] and j == i:
                coef[gap_index[r]] = e
            else:
                raise ValueError("a dynamics row of the stage form reaches past x_{k+1}'s diagonal")
        else:
            if kc != k:
                raise ValueError("a stage row of the stage form spans two stages")
            name = "C" if is_x[c] else "D"
            dst = off[name][k] + i + (j if is_x[c] else j - nx[k]) * ng[k]
            maps["cd_src"].append(e)
            maps["cd_dst"].append(int(dst))
    if np.any(coef < 0):
        raise ValueError("a dynamics row of the stage form has no coefficient of x_{k+1}")
    for r in range(form.na):
        k, i = row_stage[r], row_local[r]
        if row_gap[r]:
            maps["gap_row"].append(r)
            maps["gap_dst"].append(int(off["b"][k] + i))
        else:
            maps["lin_row"].append(r)
            maps["lg_dst"].append(int(off["lg"][k] + i))
            maps["ug_dst"].append(int(off["ug"][k] + i))
    maps["gap_coef"] = coef.tolist()
    for var in form.box_var:
        k, j = int(stage_of[var]), int(local[var])
        if is_x[var]:
            b = lay.idxbx[k].index(j)
            lo, hi = off["lbx"][k] + b, off["ubx"][k] + b
        else:
            b = lay.idxbu[k].index(j - nx[k])
            lo, hi = off["lbu"][k] + b, off["ubu"][k] + b
        maps["lb_dst"].append(int(lo))
        maps["ub_dst"].append(int(hi))
    position = np.empty(n, dtype=np.int64)
    position[form.order] = np.arange(n)
    # the plugin's warm start: the last solution in the QP's order, shifted by one stage
    # (the layout's var_shift), back in the stage form's order
    maps["shift_src"] = position[np.asarray(layout.var_shift)[form.order]].tolist()
    maps["u_pos"] = position[np.asarray(layout.U)].ravel().tolist()
    maps["s_pos"] = position[np.asarray(layout.S)].ravel().tolist()
    return {name: int32(values) for name, values in maps.items()}


def int32(values: Any) -> np.ndarray:
    """``values`` flattened to a contiguous int32 array (what the C struct points at)."""
    return np.ascontiguousarray(np.asarray(values, dtype=np.int64).ravel(), dtype=np.int32)
