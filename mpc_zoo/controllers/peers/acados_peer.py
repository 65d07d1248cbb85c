"""The CEC problem written in acados: SQP_RTI or SQP, PARTIAL_CONDENSING_HPIPM, a
Gauss-Newton (NONLINEAR_LS) cost, run in acados' own interpreter.

acados' wheel brings a casadi of its own (and its blasfeo and hpipm libraries have the
file names of casadi's), so acados runs in a separate environment
(:mod:`~mpc_zoo.controllers.peers.acados_env`) and this controller drives a worker
process there (:mod:`~mpc_zoo.controllers.peers.acados_worker`): the setup (the shared
problem's numbers) goes once as JSON, then each step is one fixed-size request of float64
(the state, the reference window, the map bounds, the initial guess) and one reply (the
plan). The generated and compiled solver is cached per machine, keyed by a hash of the
setup, like the project's compiled NLP: the set-up's ``compile_time``
(:class:`~mpc_zoo.controllers.setup.PeerSetup`) is the code generation and compilation
(0 when the build was reused), its ``setup_time`` everything up to the first step, the
worker's start included.

The problem is the shared one (:class:`~mpc_zoo.cec.CECProblem`'s numbers):
the state cost as the squared residuals ``(p - r, 1 - cos(theta - alpha))`` weighted by
``w_i blockdiag(Q, q)``, the control cost ``gamma^i R``, the obstacle constraints softened
by an L1 slack cost of ``slack_penalty * gamma^i`` per node, the widened map box as
state bounds on x_1 .. x_T. The differences are the method's, not the problem's:
Gauss-Newton drops the constraint curvature and the heading term's second-order part,
and SQP_RTI makes one Gauss-Newton step a step (as ``rti-osqp`` does), so its plan is
close to, not at, the optimum. The warm start is the previous plan shifted by a stage,
the multipliers acados keeps from its last solve.

Times: ``solve_time`` is the round trip to the worker (what a user of this process
waits for), ``solver_reported_time`` acados' own ``time_tot`` inside it.
"""

from __future__ import annotations

import hashlib
import io
import json
import subprocess
import tempfile
import weakref
from pathlib import Path
from typing import IO, Any, ClassVar, cast

import numpy as np

from mpc_zoo import cec
from mpc_zoo.cache import cache_dir, exclusive
from mpc_zoo.cec import Nominal
from mpc_zoo.controllers.base import ControllerError
from mpc_zoo.controllers.peers import acados_env, acados_worker
from mpc_zoo.controllers.peers.common import (
    PEER_DEFAULT_PRESET,
    PEER_TOLERANCE,
    PeerController,
    PeerSolution,
    PeerSolveError,
)
from mpc_zoo.controllers.planning import StepTimes
from mpc_zoo.controllers.qp.backends.osqp import OSQPBackend
from mpc_zoo.model import CONTROL_DIM, STATE_DIM, FloatArray, Problem

MODES: dict[str, str] = {"rti": "SQP_RTI", "sqp": "SQP"}
"""This controller's modes and acados' NLP solver types."""

GLOBALIZATIONS: tuple[str, ...] = ("FIXED_STEP", "MERIT_BACKTRACKING")
"""acados' SQP step strategies (full steps, or a line search on an L1 merit function)."""

ACADOS_STATUS: dict[int, str] = {
    -1: "worker error",
    0: "ACADOS_SUCCESS",
    1: "ACADOS_FAILURE",
    2: "ACADOS_MAXITER",
    3: "ACADOS_MINSTEP",
    4: "ACADOS_QP_FAILURE",
    5: "ACADOS_READY",
}


class _Worker:
    """The worker process: its pipes, and its error log (its standard error)."""

    def __init__(self, python: Path, setup: dict[str, Any], lock: Path) -> None:
        # Kept open as long as the worker runs (closed by _close_worker).
        self.log: IO[bytes] = tempfile.TemporaryFile()  # noqa: SIM115
        self.process = subprocess.Popen(
            [str(python), str(Path(acados_worker.__file__).resolve())],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=self.log,
        )
        assert self.process.stdin is not None and self.process.stdout is not None
        self._in = self.process.stdin
        # Popen's pipes are buffered readers (bufsize -1), which readinto needs.
        self._out = cast(io.BufferedReader, self.process.stdout)
        # One build per setup on this machine: the first worker builds, the others wait
        # here and then load its library.
        with exclusive(lock):
            self._in.write((json.dumps(setup) + "\n").encode())
            self._in.flush()
            line = self._out.readline()
        if not line:
            self.close()
            raise ControllerError(f"the acados worker ended during setup: {self.log_tail()}")
        self.reply: dict[str, Any] = json.loads(line)
        if not self.reply.get("ok"):
            self.close()
            raise ControllerError(f"acados setup failed: {self.reply.get('error')}")
        horizon = int(setup["horizon"])
        self._reply = bytearray(8 * acados_worker.reply_size(horizon))

    def call(self, request: FloatArray) -> FloatArray:
        """One step: send the request, wait for the reply."""
        try:
            self._in.write(request.tobytes())
            self._in.flush()
            view = memoryview(self._reply)
            got = 0
            while got < len(self._reply):
                n = self._out.readinto(view[got:])
                if not n:
                    raise PeerSolveError(f"the acados worker ended: {self.log_tail()}", "worker")
                got += n
        except OSError as exc:  # a broken pipe: the worker is gone
            raise PeerSolveError(f"the acados worker is gone: {exc}", "worker") from exc
        return np.frombuffer(self._reply, dtype=np.float64).copy()

    def log_tail(self, lines: int = 5) -> str:
        self.log.seek(0)
        text = self.log.read().decode(errors="replace").strip().splitlines()
        return " | ".join(text[-lines:]) or "no output"

    def close(self) -> None:
        _close_worker(self.process, self.log)


def _close_worker(process: subprocess.Popen[bytes], log: IO[bytes]) -> None:
    """End of input ends the worker; one that does not end in time is killed."""
    if process.poll() is None:
        try:
            if process.stdin is not None:
                process.stdin.close()
            process.wait(timeout=5)
        except (OSError, subprocess.TimeoutExpired):
            process.kill()
            process.wait()
    log.close()


class AcadosController(PeerController):
    """Receding-horizon CEC in acados (SQP_RTI or SQP, HPIPM, Gauss-Newton).

    Parameters
    ----------
    problem, preset, **cec_overrides:
        As for :class:`~mpc_zoo.controllers.nlp.NLPController`.
    mode:
        ``"rti"`` (one Gauss-Newton SQP iteration a step, acados' SQP_RTI) or ``"sqp"``
        (SQP iterations to convergence).
    max_iter:
        The SQP iteration limit (mode ``"sqp"``); reaching it counts as a failure.
    """

    name: ClassVar[str] = "peer-acados"

    def __init__(
        self,
        problem: Problem | None = None,
        preset: str | cec.CECSettings = PEER_DEFAULT_PRESET,
        mode: str = "rti",
        max_iter: int = 50,
        globalization: str = "FIXED_STEP",
        **cec_overrides: Any,
    ) -> None:
        if mode not in MODES:
            raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
        if isinstance(max_iter, bool) or int(max_iter) != max_iter or max_iter < 1:
            raise ValueError(f"max_iter must be a positive integer, got {max_iter!r}")
        if globalization not in GLOBALIZATIONS:
            raise ValueError(
                f"globalization must be one of {', '.join(GLOBALIZATIONS)}, got {globalization!r}"
            )
        self.mode = mode
        self.globalization = globalization
        self.max_iter = int(max_iter)
        self.name = f"peer-acados-{mode}"  # type: ignore[misc]
        self._worker: _Worker | None = None
        self._new_episode = True
        super().__init__(problem, preset, **cec_overrides)
        self.registry_name = self.name

    # -- building ----------------------------------------------------------------------
    def setup_message(self) -> dict[str, Any]:
        """The numbers the worker builds its solver from (all from the shared problem)."""
        problem = self.cec
        return {
            "horizon": self.settings.horizon,
            "dt": self.problem.dt,
            "Q": problem.weights.Q.tolist(),
            "R": problem.weights.R.tolist(),
            "q": float(problem.weights.q),
            "state_weights": problem.state_weights.tolist(),
            "discounts": problem.discounts.tolist(),
            "slack_weights": problem.slack_weights.tolist(),
            "margins": problem.margins.tolist(),
            "centers": problem.obstacle_centers.tolist(),
            "radii": problem.obstacle_radii.tolist(),
            "u_lower": problem.u_lower.tolist(),
            "u_upper": problem.u_upper.tolist(),
            "nlp_solver_type": MODES[self.mode],
            "max_iter": self.max_iter,
            "globalization": self.globalization,
            "tol": PEER_TOLERANCE,
            # The QP tolerance of the project's counterpart (rti-osqp, sqp-osqp).
            "qp_tol": OSQPBackend.default_tol[self.mode],
            "packages": list(acados_env.ACADOS_PACKAGES),
            "worker_build": acados_worker.BUILD_VERSION,
        }

    def build(self) -> float | None:
        reason = acados_env.unavailable_reason()
        if reason is not None:
            raise ControllerError(
                f"unavailable: {reason}; set it up with `{acados_env.SETUP_COMMAND}`"
            )
        self.close()
        setup = self.setup_message()
        key = hashlib.sha256(json.dumps(setup, sort_keys=True).encode()).hexdigest()[:16]
        build_dir = cache_dir() / "peers" / "acados" / f"{self.mode}-{key}"
        setup["build_dir"] = str(build_dir)
        worker = _Worker(acados_env.interpreter(), setup, build_dir.with_suffix(".lock"))
        self._worker = worker
        self._finalizer = weakref.finalize(self, _close_worker, worker.process, worker.log)
        horizon = self.settings.horizon
        self._request = np.zeros(acados_worker.request_size(horizon))
        return float(worker.reply["compile_time"])

    def close(self) -> None:
        """End the worker process (also done when the controller is collected)."""
        if self._worker is not None:
            self._worker.close()
            self._worker = None

    def forget_warm_start(self) -> None:
        self._new_episode = True

    # -- one step ----------------------------------------------------------------------
    def solve(self, t: int, x: FloatArray, nominal: Nominal, times: StepTimes) -> PeerSolution:
        if self._worker is None:
            raise PeerSolveError("the acados worker was closed", "closed")
        T = self.settings.horizon
        n = STATE_DIM * (T + 1)
        with times.building():
            request = self._request
            request[:STATE_DIM] = x
            request[STATE_DIM : STATE_DIM + n] = cec.horizon_references(self.problem, t, T).ravel()
            lower, upper = self.cec.map_bounds(x)
            offset = STATE_DIM + n
            request[offset : offset + 2] = lower
            request[offset + 2 : offset + 4] = upper
            offset += 4
            request[offset : offset + n] = nominal.states.ravel()
            request[offset + n : offset + n + CONTROL_DIM * T] = nominal.controls.ravel()
            request[-1] = 1.0 if self._new_episode else 0.0
        with times.solving():
            reply = self._worker.call(request)
        self._new_episode = False
        header = dict(zip(acados_worker.REPLY_HEADER, reply.tolist(), strict=False))
        h = len(acados_worker.REPLY_HEADER)
        code = int(header["status"]) if np.isfinite(header["status"]) else -1
        status = ACADOS_STATUS.get(code, f"acados status {code}")
        # QP iterations, as the project's rti/sqp controllers count theirs.
        iterations = int(header["qp_iterations"]) if np.isfinite(header["qp_iterations"]) else -1
        if np.isfinite(header["time_tot"]):
            times.add_reported(header["time_tot"])
        if code != 0:
            raise PeerSolveError(status, status, iterations)
        return PeerSolution(
            states=reply[h : h + n].reshape(T + 1, STATE_DIM),
            controls=reply[h + n :].reshape(T, CONTROL_DIM),
            status=status,
            iterations=iterations,
            cost=header["cost"],
            info={"sqp_iterations": header["sqp_iterations"]},
        )
