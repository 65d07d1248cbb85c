"""The CEC problem transcribed as one parametric NLP in CasADi (multiple shooting).

The decision variables are ordered stage by stage::

    w = [x_0, u_0 | x_1, u_1, s_1 | ... | x_{T-1}, u_{T-1}, s_{T-1} | x_T, s_T]

where ``s_k`` holds one slack per obstacle for ``x_k``. The stage ordering is what
FATROP's structure detection needs (every constraint touches one stage, or two
neighbouring ones for the dynamics), and it costs IPOPT nothing. The current state and
the reference window ``r_{t+1} .. r_{t+T}`` are parameters, so the solver is built once
and only re-evaluated each step.

The map bounds are hard bounds on the positions of ``x_1 .. x_T``, given as simple
variable bounds (``lbx``/``ubx``, no constraint rows and no slack): they depend on the
current state (:func:`mpc_zoo.cec.map_bounds` widens the map to contain the current
position), and being solver inputs rather than parameters they are filled in each step
without rebuilding anything.

The costs and constraints are the symbolic ones of
:class:`mpc_zoo.cec.CECProblem`; this module only lays them out over the stages
(:class:`Layout`, :func:`symbolic_nlp`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from mpc_zoo.cec import CECProblem
from mpc_zoo.controllers.base import stage_shift_index
from mpc_zoo.model import CONTROL_DIM, STATE_DIM


@dataclass(frozen=True)
class Layout:
    """Where each stage's variables and constraints sit in the flat NLP vectors."""

    horizon: int
    n_slack: int
    x_index: np.ndarray  # (T+1, 3) indices of x_k in w
    u_index: np.ndarray  # (T, 2) indices of u_k in w
    s_index: np.ndarray  # (T, n_slack) indices of s_k (k = 1..T) in w
    pos_index: np.ndarray  # (T, 2) indices of the positions of x_1 .. x_T in w
    n_w: int
    n_g: int
    dyn_g_index: np.ndarray  # (T+1, 3) rows of g: x_0 = x (row 0), x_{k+1} = f(x_k, u_k)
    path_g_index: np.ndarray  # (T, n_path) rows of the path constraints of x_1 .. x_T
    core_g_index: np.ndarray  # (T, n_obs) rows ||p - c_j|| - r_j (hard_obstacles), else (T, 0)
    w_shift: np.ndarray  # (n_w,) w[w_shift] is w moved one stage earlier, the last repeated
    g_shift: np.ndarray  # (n_g,) the same for the constraint rows (their multipliers)


def layout(horizon: int, n_obs: int, hard_obstacles: bool = False) -> Layout:
    """Where the variables and constraint rows of a ``horizon``-stage NLP with ``n_obs``
    obstacles sit (with ``hard_obstacles``, a second, unslackened row per obstacle)."""
    n_slack = n_obs  # one slack per obstacle constraint
    # One row per obstacle (the map bounds are variable bounds), and with hard_obstacles
    # a second, unslackened one per obstacle after them: ||p - c_j|| - r_j.
    n_path = 2 * n_obs if hard_obstacles else n_obs
    x_index = np.zeros((horizon + 1, STATE_DIM), dtype=np.int64)
    u_index = np.zeros((horizon, CONTROL_DIM), dtype=np.int64)
    s_index = np.zeros((horizon, n_slack), dtype=np.int64)
    w = 0
    for k in range(horizon + 1):
        x_index[k] = np.arange(w, w + STATE_DIM)
        w += STATE_DIM
        if k < horizon:
            u_index[k] = np.arange(w, w + CONTROL_DIM)
            w += CONTROL_DIM
        if k >= 1:
            s_index[k - 1] = np.arange(w, w + n_slack)
            w += n_slack
    # Constraints, stage by stage, the dynamics first: for k = 0..T the gap
    # x_{k+1} - f(x_k, u_k) (k < T), then the path constraints of stage k (x_0 - x for
    # k = 0, the obstacles for k >= 1). FATROP's structure detection rejects the
    # problem when a stage's path constraints come before its dynamics.
    dyn = np.zeros((horizon + 1, STATE_DIM), dtype=np.int64)
    path = np.zeros((horizon, n_path), dtype=np.int64)
    g = 0
    for k in range(horizon + 1):
        if k < horizon:
            dyn[k + 1] = np.arange(g, g + STATE_DIM)
            g += STATE_DIM
        if k == 0:
            dyn[0] = np.arange(g, g + STATE_DIM)
            g += STATE_DIM
        else:
            path[k - 1] = np.arange(g, g + n_path)
            g += n_path
    pos_index = x_index[1:, :2].copy()
    return Layout(
        horizon,
        n_slack,
        x_index,
        u_index,
        s_index,
        pos_index,
        w,
        g,
        dyn,
        path,
        core_g_index=path[:, n_obs:].copy(),
        w_shift=stage_shift_index(w, [x_index, u_index, s_index]),
        g_shift=stage_shift_index(g, [dyn, path]),
    )


class TerminalTerm(Protocol):
    """An extra cost on x_T beside the problem's own terms, with parameters of its own
    (appended to ``p`` after the reference window, written by the controller each step)."""

    @property
    def n_parameters(self) -> int:
        """How many parameters the term reads."""
        ...

    def symbolic(self, x: Any, r: Any, parameters: Any) -> Any:
        """The cost of x_T against its reference r_{t+T}, given the term's parameters."""
        ...


@dataclass
class SymbolicNLP:
    """The NLP in CasADi's terms: variables ``w``, parameters ``p`` (the state and the
    reference window r_{t+1} .. r_{t+T}), objective and constraints."""

    w: Any
    p: Any
    cost: Any
    g: Any


def symbolic_nlp(
    problem: CECProblem, lay: Layout, extra: TerminalTerm | None = None
) -> SymbolicNLP:
    """Lay the shared problem's symbolic costs and constraints out over the stages of
    ``lay``: for k = 0..T the dynamics gap x_{k+1} - f(x_k, u_k) (k < T), then stage k's
    path rows (x_0 - x for k = 0, the obstacles for k >= 1). An ``extra`` terminal term is
    added to the cost of x_T, its parameters after the reference window in ``p``."""
    import casadi as ca

    T = lay.horizon
    n_extra = 0 if extra is None else extra.n_parameters
    w = ca.SX.sym("w", lay.n_w)
    p = ca.SX.sym("p", STATE_DIM + STATE_DIM * T + n_extra)
    x_now = p[:STATE_DIM]
    refs = ca.reshape(p[STATE_DIM : STATE_DIM * (T + 1)], STATE_DIM, T)  # column i: r_{t+i+1}

    def x(k: int) -> Any:
        return w[int(lay.x_index[k, 0]) : int(lay.x_index[k, 0]) + STATE_DIM]

    def u(k: int) -> Any:
        return w[int(lay.u_index[k, 0]) : int(lay.u_index[k, 0]) + CONTROL_DIM]

    def s(k: int) -> Any:  # slacks of x_k, k = 1..T
        if lay.n_slack == 0:  # an obstacle-free problem has no slacks
            return w[0:0]
        return w[int(lay.s_index[k - 1, 0]) : int(lay.s_index[k - 1, 0]) + lay.n_slack]

    cost: Any = 0
    g_parts: list[Any] = []
    for k in range(T + 1):
        if k < T:
            cost += problem.control_cost_symbolic(k, u(k))
            g_parts.append(problem.dynamics_gap_symbolic(x(k), u(k), x(k + 1)))
        if k == 0:
            g_parts.append(x(0) - x_now)
            continue
        r_k = refs[:, k - 1]
        cost += problem.stage_state_cost_symbolic(k - 1, x(k), s(k), r_k)
        terminal = problem.terminal_cost_symbolic(x(k), r_k) if k == T else None
        if terminal is not None:
            cost += terminal
        if k == T and extra is not None:
            cost += extra.symbolic(x(k), r_k, p[STATE_DIM * (T + 1) :])
        path = problem.obstacle_constraints_symbolic(k - 1, x(k), s(k))
        if lay.core_g_index.shape[1]:
            path += problem.obstacle_core_symbolic(x(k))
        if path:  # the map bounds of x_k are variable bounds, set per step
            g_parts.append(ca.vertcat(*path))
    g = ca.vertcat(*g_parts)
    if g.shape[0] != lay.n_g:
        raise RuntimeError(f"the NLP has {g.shape[0]} constraint rows, its layout {lay.n_g}")
    return SymbolicNLP(w=w, p=p, cost=cost, g=g)
