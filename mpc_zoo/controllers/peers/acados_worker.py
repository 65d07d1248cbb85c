"""The acados side of :mod:`mpc_zoo.controllers.peers.acados_peer`, run as a script by
the interpreter of the acados environment (:mod:`mpc_zoo.controllers.peers.acados_env`).

It imports only numpy, acados and the casadi that acados' wheel ships (never mpc_zoo,
whose casadi it would clash with): every number of the problem arrives in the setup
message. The model is written as acados' documentation recommends: discrete dynamics
(``disc_dyn_expr``, the Euler step of the unicycle), a NONLINEAR_LS cost (Gauss-Newton
Hessian) with the reference of each node as its parameter, the obstacles as soft
nonlinear constraints ``con_h_expr`` with an L1 slack cost, and the map as state bounds.

Protocol, over this process's standard input and output (everything the build or
acados prints is sent to standard error instead):

1. one line of JSON, the setup (see :func:`build_solver`); the reply is one line of JSON,
   ``{"ok": true, ...}`` with the setup times, or ``{"ok": false, "error": "..."}``;
2. then, per step, a request of ``request_size`` float64 (``x``, the references
   r_t .. r_{t+T}, the map bounds, the initial guess) and a reply of ``reply_size``
   float64 (status, iterations, acados' time, cost, the planned states and controls).
   End of input ends the process.
"""

from __future__ import annotations

import ctypes
import hashlib
import json
import os
import sys
import time
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

STATE_DIM = 3
CONTROL_DIM = 2
BUILD_VERSION = 5
"""Part of the build cache's key: bump it when the generated solver changes."""
INACTIVE_BOUND = 1e2
"""A bound that never binds: distances and positions on a map a few metres across stay far
inside it. acados takes no infinite bounds on nonlinear constraints, and a huge finite one
is no better for an interior point's scaling."""


def request_size(horizon: int) -> int:
    """float64 entries of a step request: x, r_t .. r_{t+T}, map lower and upper, the
    guessed states x_0 .. x_T and controls u_0 .. u_{T-1}, and a flag (1: a new episode,
    forget the multipliers and slacks of the last solve)."""
    return STATE_DIM + 2 * STATE_DIM * (horizon + 1) + 4 + CONTROL_DIM * horizon + 1


REPLY_HEADER: tuple[str, ...] = ("status", "sqp_iterations", "qp_iterations", "time_tot", "cost")
"""The first entries of a step reply: acados' status, its SQP iterations, the QP
iterations summed over them, its total time (s) and its cost."""


def reply_size(horizon: int) -> int:
    """float64 entries of a step reply: :data:`REPLY_HEADER`, then the planned states
    x_0 .. x_T and controls u_0 .. u_{T-1}."""
    return len(REPLY_HEADER) + STATE_DIM * (horizon + 1) + CONTROL_DIM * horizon


def _load_acados(root: Path) -> None:
    """Make acados usable: its libraries preloaded (comma-deps-acados' ``libacados.so``
    has no rpath to find its siblings), its Python interface importable, and its
    environment variables pointing at ``root``, a tree laid out like an acados source
    checkout (``include``, ``lib``, ``bin``, ``interfaces/acados_template``) made of
    links into the wheel: the generated Makefile finds the Cython sources there."""
    import acados

    install = Path(acados.DIR)
    root.mkdir(parents=True, exist_ok=True)
    # A real folder of links, not one link: the Makefile walks up from include/ with
    # "include/..", which must lead back to root.
    (root / "include").mkdir(exist_ok=True)
    for entry in (install / "include").iterdir():
        _link(root / "include" / entry.name, entry)
    for name in ("lib", "bin"):
        _link(root / name, install / name)
    (root / "interfaces" / "acados_template").mkdir(parents=True, exist_ok=True)
    _link(root / "interfaces" / "acados_template" / "acados_template", Path(acados.TEMPLATE_DIR))
    os.environ["ACADOS_SOURCE_DIR"] = str(root)
    os.environ["TERA_PATH"] = acados.TERA_PATH
    os.environ["ACADOS_PYTHON_INTERFACE_PATH"] = acados.TEMPLATE_DIR
    # The Makefile calls `cython` from this environment.
    os.environ["PATH"] = os.path.dirname(sys.executable) + os.pathsep + os.environ["PATH"]
    for library in ("libblasfeo", "libhpipm", "libqpOASES_e", "libacados"):
        ctypes.CDLL(str(install / "lib" / (library + ".so")), mode=ctypes.RTLD_GLOBAL)
    sys.path.insert(0, os.path.dirname(acados.TEMPLATE_DIR))


def _link(path: Path, target: Path) -> None:
    if path.is_symlink() and path.resolve() == target.resolve():
        return
    if path.is_symlink():
        path.unlink()
    path.symlink_to(target)


def _scalar(value: Any) -> float:
    """acados' statistics come as a number or a one-element array, by field."""
    return float(np.asarray(value, dtype=float).ravel()[0])


def _block_diag(*blocks: np.ndarray) -> np.ndarray:
    size = sum(b.shape[0] for b in blocks)
    out = np.zeros((size, size))
    i = 0
    for b in blocks:
        out[i : i + b.shape[0], i : i + b.shape[0]] = b
        i += b.shape[0]
    return out


class Solver:
    """One acados OCP solver for the setup's problem, and one step of it."""

    def __init__(self, setup: dict[str, Any]) -> None:
        self.setup = setup
        self.horizon = int(setup["horizon"])
        self.solver, self.compile_time = build_solver(setup)
        self._set_stage_data()

    def _set_stage_data(self) -> None:
        """Per-node weights, slack costs and margins (the generated code holds one value
        for all nodes): acados charges ``0.5 * ||y||_W^2``, hence the factor 2."""
        s, T = self.setup, self.horizon
        Q = np.array(s["Q"])
        R = np.array(s["R"])
        q = float(s["q"])
        state_weights = np.array(s["state_weights"])  # of x_1 .. x_T
        discounts = np.array(s["discounts"])  # of u_0 .. u_{T-1}
        slack_weights = np.array(s["slack_weights"])  # per slack of x_1 .. x_T
        margins = np.array(s["margins"])  # of x_1 .. x_T
        radii = np.array(s["radii"])
        n_obs = radii.shape[0]
        solver = self.solver
        solver.cost_set(0, "W", 2.0 * discounts[0] * R)
        for k in range(1, T):
            W = _block_diag(
                state_weights[k - 1] * Q, np.array([[state_weights[k - 1] * q]]), discounts[k] * R
            )
            solver.cost_set(k, "W", 2.0 * W)
        solver.cost_set(T, "W", 2.0 * state_weights[T - 1] * _block_diag(Q, np.array([[q]])))
        if n_obs:
            # Node 0 is the fixed current state: its obstacle rows never bind.
            solver.constraints_set(0, "lh", np.full(n_obs, -INACTIVE_BOUND))
            solver.cost_set(0, "zl", np.full(n_obs, slack_weights[0]))
            for k in range(1, T + 1):
                solver.constraints_set(k, "lh", radii + margins[k - 1])
                solver.cost_set(k, "zl", np.full(n_obs, slack_weights[k - 1]))

    def step(self, request: np.ndarray) -> np.ndarray:
        T, solver = self.horizon, self.solver
        n = STATE_DIM * (T + 1)
        x = request[:STATE_DIM]
        references = request[STATE_DIM : STATE_DIM + n].reshape(T + 1, STATE_DIM)
        offset = STATE_DIM + n
        lower, upper = request[offset : offset + 2], request[offset + 2 : offset + 4]
        offset += 4
        guess_states = request[offset : offset + n].reshape(T + 1, STATE_DIM)
        guess_controls = request[offset + n : offset + n + CONTROL_DIM * T].reshape(T, CONTROL_DIM)
        if request[-1] != 0.0:
            solver.reset()
        solver.set(0, "lbx", x)
        solver.set(0, "ubx", x)
        for k in range(T + 1):
            solver.set(k, "p", references[k])
            solver.set(k, "x", guess_states[k])
            if k < T:
                solver.set(k, "u", guess_controls[k])
            if k >= 1:
                solver.constraints_set(k, "lbx", lower)
                solver.constraints_set(k, "ubx", upper)
        status = solver.solve()
        reply = np.empty(reply_size(T))
        sqp_iterations = int(_scalar(solver.get_stats("sqp_iter")))
        # qp_iter holds one entry per SQP iteration, after a leading 0.
        qp_iterations = np.asarray(solver.get_stats("qp_iter"), dtype=float).ravel()
        header = (
            status,
            sqp_iterations,
            float(np.sum(qp_iterations[1 : sqp_iterations + 1])),
            _scalar(solver.get_stats("time_tot")),
            _scalar(solver.get_cost()),
        )
        h = len(REPLY_HEADER)
        reply[:h] = header
        states = np.array([solver.get(k, "x") for k in range(T + 1)])
        controls = np.array([solver.get(k, "u") for k in range(T)])
        reply[h : h + n] = states.ravel()
        reply[h + n :] = controls.ravel()
        return reply


def build_solver(setup: dict[str, Any]) -> tuple[Any, float]:
    """The acados solver of the setup, generated and compiled into ``setup["build_dir"]``
    unless a build of the same setup is already there. The setup holds the problem's
    numbers (dt, horizon, weights, margins, obstacles, control bounds), the solver type
    (``SQP_RTI`` or ``SQP``) and its iteration limit and tolerance. The solver is acados'
    Cython interface (``create_cython_solver``), which its documentation offers for
    "faster interaction with the solver" than the ctypes one: a step sets about 80
    fields, at some 50 us each through ctypes and under 1 us through Cython. Returns the
    solver and the seconds spent generating and compiling (0 when the build was reused)."""
    build_dir = Path(setup["build_dir"])
    _load_acados(build_dir.parent / "acados-root")
    import casadi as ca
    from acados_template import AcadosModel, AcadosOcp, AcadosOcpSolver

    T = int(setup["horizon"])
    dt = float(setup["dt"])
    centers = np.array(setup["centers"], dtype=float).reshape(-1, 2)
    n_obs = centers.shape[0]

    x = ca.SX.sym("x", STATE_DIM)
    u = ca.SX.sym("u", CONTROL_DIM)
    r = ca.SX.sym("r", STATE_DIM)  # the reference of this node's state
    model = AcadosModel()
    model.name = "mpc_zoo_unicycle"
    model.x, model.u, model.p = x, u, r
    # The Euler-discretised unicycle of the problem statement (mpc_zoo.model.step); the
    # peer's tests check that acados' plans follow mpc_zoo's own rollout.
    model.disc_dyn_expr = x + dt * ca.vertcat(u[0] * ca.cos(x[2]), u[0] * ca.sin(x[2]), u[1])
    # Residuals whose weighted squares are the shared state cost: Q on the position
    # error, q on (1 - cos(heading error)), R on the control.
    state_residual = ca.vertcat(x[0] - r[0], x[1] - r[1], 1.0 - ca.cos(x[2] - r[2]))
    model.cost_y_expr_0 = u
    model.cost_y_expr = ca.vertcat(state_residual, u)
    model.cost_y_expr_e = state_residual
    if n_obs:
        distances = ca.vertcat(
            *[ca.sqrt((x[0] - cx) ** 2 + (x[1] - cy) ** 2) for cx, cy in centers.tolist()]
        )
        model.con_h_expr = distances
        model.con_h_expr_e = distances

    ocp = AcadosOcp()
    ocp.model = model
    ocp.dims.N = T
    cost = ocp.cost
    cost.cost_type_0 = cost.cost_type = cost.cost_type_e = "NONLINEAR_LS"
    # Placeholders: the weights of each node are set after creation (Solver).
    cost.W_0, cost.W, cost.W_e = np.eye(2), np.eye(5), np.eye(3)
    cost.yref_0, cost.yref, cost.yref_e = np.zeros(2), np.zeros(5), np.zeros(3)
    constraints = ocp.constraints
    constraints.x0 = np.zeros(STATE_DIM)
    constraints.lbu = np.array(setup["u_lower"], dtype=float)
    constraints.ubu = np.array(setup["u_upper"], dtype=float)
    constraints.idxbu = np.arange(CONTROL_DIM)
    # The map: bounds on the positions of x_1 .. x_T, set every step.
    constraints.idxbx = constraints.idxbx_e = np.array([0, 1])
    constraints.lbx = constraints.lbx_e = np.full(2, -INACTIVE_BOUND)
    constraints.ubx = constraints.ubx_e = np.full(2, INACTIVE_BOUND)
    if n_obs:
        constraints.lh = constraints.lh_e = np.zeros(n_obs)
        constraints.uh = constraints.uh_e = np.full(n_obs, INACTIVE_BOUND)
        # Soft lower bounds, the exact L1 penalty: linear slack cost zl, no quadratic one.
        constraints.idxsh = constraints.idxsh_e = np.arange(n_obs)
        zeros = np.zeros(n_obs)
        cost.zl = cost.zl_e = np.ones(n_obs)
        cost.zu = cost.zu_e = cost.Zl = cost.Zl_e = cost.Zu = cost.Zu_e = zeros
    ocp.parameter_values = np.zeros(STATE_DIM)

    options = ocp.solver_options
    # The dynamics are discrete: tf only sets acados' time steps, and acados scales each
    # stage cost by its time step, so a step of 1 leaves the weights as given.
    options.tf = float(T)
    options.integrator_type = "DISCRETE"
    options.nlp_solver_type = setup["nlp_solver_type"]
    options.qp_solver = "PARTIAL_CONDENSING_HPIPM"
    options.hessian_approx = "GAUSS_NEWTON"
    options.print_level = 0
    # HPIPM's own default tolerances are so tight that it stopped at its 50-iteration
    # limit in nearly every QP here; the setup gives those of the project's counterpart.
    qp_tol = float(setup["qp_tol"])
    options.qp_solver_tol_stat = options.qp_solver_tol_eq = qp_tol
    options.qp_solver_tol_ineq = options.qp_solver_tol_comp = qp_tol
    if setup["nlp_solver_type"] == "SQP":
        options.globalization = setup.get("globalization", "FIXED_STEP")
        options.nlp_solver_max_iter = int(setup["max_iter"])
        tol = float(setup["tol"])
        options.nlp_solver_tol_stat = options.nlp_solver_tol_eq = tol
        options.nlp_solver_tol_ineq = options.nlp_solver_tol_comp = tol

    build_dir.mkdir(parents=True, exist_ok=True)
    ocp.code_export_directory = str(build_dir / "c_generated_code")
    json_file = str(build_dir / "acados_ocp.json")
    stamp = build_dir / "setup.sha256"
    digest = hashlib.sha256(json.dumps(setup, sort_keys=True).encode()).hexdigest()
    fresh = not (stamp.exists() and stamp.read_text() == digest)
    start = time.perf_counter()
    if fresh:
        AcadosOcpSolver.generate(ocp, json_file=json_file)
        AcadosOcpSolver.build(ocp.code_export_directory, with_cython=True, verbose=False)
        stamp.write_text(digest)
    compile_time = time.perf_counter() - start if fresh else 0.0
    # create_cython_solver imports the built module by its path relative to the working
    # folder.
    os.chdir(build_dir)
    sys.path.insert(0, str(build_dir))
    solver = AcadosOcpSolver.create_cython_solver(json_file)
    return solver, compile_time


def _read_exactly(stream: BinaryIO, size: int) -> bytes | None:
    data = bytearray()
    while len(data) < size:
        chunk = stream.read(size - len(data))
        if not chunk:
            return None
        data += chunk
    return bytes(data)


def main() -> None:
    # The protocol owns the real standard output; the build's and acados' own prints go
    # to standard error.
    protocol_out = os.fdopen(os.dup(1), "wb", buffering=0)
    os.dup2(2, 1)
    protocol_in = sys.stdin.buffer
    setup = json.loads(protocol_in.readline())
    reply: dict[str, Any]
    try:
        start = time.perf_counter()
        solver = Solver(setup)
        reply = {
            "ok": True,
            "setup_time": time.perf_counter() - start,
            "compile_time": solver.compile_time,
        }
    except Exception as exc:  # reported to the controller, which raises it as unavailable
        reply = {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
    protocol_out.write((json.dumps(reply) + "\n").encode())
    if not reply["ok"]:
        return
    n_request = 8 * request_size(solver.horizon)
    while True:
        data = _read_exactly(protocol_in, n_request)
        if data is None:
            return
        try:
            # A writable copy: acados' Cython setters take writable buffers only.
            answer = solver.step(np.frombuffer(data, dtype=np.float64).copy())
        except Exception as exc:  # one failed step is a status, not the worker's end
            print(f"step failed: {type(exc).__name__}: {exc}", file=sys.stderr)
            answer = np.full(reply_size(solver.horizon), np.nan)
            answer[0] = -1.0
        protocol_out.write(answer.astype(np.float64).tobytes())


if __name__ == "__main__":
    main()
