"""Closed-loop simulation of one episode with reproducible noise.

Noise modes:

``"crn"`` (default)
    common random numbers: the whole noise sequence is drawn up front from
    ``numpy.random.default_rng(seed)``, so every controller meets the same noise.
``"course"``
    exactly the public course loop: ``np.random.seed(seed)``, then per step
    ``normal(0, sigma_xy, 2)`` and ``normal(0, sigma_theta, 1)``. It is drawn from a
    private legacy ``RandomState`` (the same stream) so the global state is left alone.
``"off"``
    no noise.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal

import numpy as np
from numpy.typing import ArrayLike

from mpc_zoo.metrics import rollout_metrics
from mpc_zoo.model import FloatArray, Problem, reference, signed_distance, step, wrap_angle

if TYPE_CHECKING:  # the controller interface and pandas load on use, not on import
    import pandas as pd

    from mpc_zoo.controllers.base import Controller, StepResult
    from mpc_zoo.controllers.setup import Setup

NoiseMode = Literal["crn", "course", "off"]
NOISE_MODES: tuple[str, ...] = ("crn", "course", "off")


def noise_sequence(
    problem: Problem, seed: int, n_steps: int, mode: str = "crn", scale: float = 1.0
) -> FloatArray:
    """The motion noise ``w_0 .. w_{n-1}``, shape ``(n_steps, 3)``."""
    if mode not in NOISE_MODES:
        raise ValueError(f"noise mode must be one of {NOISE_MODES}, got {mode!r}")
    if not np.isfinite(scale) or scale < 0:
        raise ValueError(f"noise scale must be >= 0, got {scale!r}")
    sigma = problem.sigma_array * scale
    if mode == "off" or scale == 0.0:
        return np.zeros((n_steps, 3))
    if mode == "crn":
        rng = np.random.default_rng(seed)
        return rng.standard_normal((n_steps, 3)) * sigma
    legacy = np.random.RandomState(seed)
    draws = np.empty((n_steps, 3))
    for t in range(n_steps):  # the course's draw order, step by step
        draws[t, :2] = legacy.normal(0.0, 1.0, 2)
        draws[t, 2] = legacy.normal(0.0, 1.0, 1)[0]
    return draws * sigma


@dataclass
class Rollout:
    """One closed-loop episode: ``states[t]`` is ``x_t`` for ``t = 0 .. N``."""

    problem: Problem
    controller_name: str
    seed: int
    noise_mode: str
    noise_scale: float
    states: FloatArray
    references: FloatArray
    controls: FloatArray
    noise: FloatArray
    setup: Setup
    """The controller's set-up record as the episode ended."""
    results: list[StepResult] = field(default_factory=list)
    wall_time: float = 0.0

    @property
    def n_steps(self) -> int:
        return int(self.controls.shape[0])

    def to_frame(self) -> pd.DataFrame:
        """One row per step ``t``: the state x_t, the control u_t, what the controller said.

        Row t holds what step t saw and what it led to: ``x``, ``y``, ``theta`` are x_t
        and ``ref_x``, ``ref_y``, ``ref_theta`` are r_t, while ``next_*`` are x_{t+1} and
        ``pos_error``, ``rot_error`` and ``clearance`` are measured at x_{t+1}, the errors
        against r_{t+1} (the aligned error). Times are in seconds. ``state_flag`` is the
        controller's verdict on x_t ("" when possible, else "in_obstacle" or
        "outside_map"); ``solver_reported_time`` is the solver's own account of its time,
        on its own clock (NaN where it reports none); ``exception`` is the exception the
        step raised ("Type: message (at file:line)", "" when none).
        ``docs/columns.md`` gives every column's unit and meaning.
        """
        import pandas as pd

        from mpc_zoo.controllers.base import Status

        n = self.n_steps
        nxt = self.states[1 : n + 1]
        ref_next = self.references[1 : n + 1]
        frame = pd.DataFrame(
            {
                "t": np.arange(n, dtype=np.int64),
                "x": self.states[:n, 0],
                "y": self.states[:n, 1],
                "theta": self.states[:n, 2],
                "ref_x": self.references[:n, 0],
                "ref_y": self.references[:n, 1],
                "ref_theta": self.references[:n, 2],
                "v": self.controls[:, 0],
                "omega": self.controls[:, 1],
                "next_x": nxt[:, 0],
                "next_y": nxt[:, 1],
                "next_theta": nxt[:, 2],
                "pos_error": np.linalg.norm(nxt[:, :2] - ref_next[:, :2], axis=1),
                "rot_error": np.abs(wrap_angle(nxt[:, 2] - ref_next[:, 2])),
                "clearance": signed_distance(self.problem, nxt),
                "status": pd.Categorical(
                    [str(r.status) for r in self.results], categories=[s.value for s in Status]
                ),
                "solve_time": [r.solve_time for r in self.results],
                "build_time": [r.build_time for r in self.results],
                "step_time": [r.step_time for r in self.results],
                "iterations": np.array([r.iterations for r in self.results], dtype=np.int64),
                "clipped": np.array([r.clipped for r in self.results], dtype=bool),
                "solver_status": [r.solver_status for r in self.results],
                # getattr: results from controllers written before these fields existed
                "state_flag": [getattr(r, "state_flag", "") for r in self.results],
                "solver_reported_time": np.array(
                    [getattr(r, "solver_reported_time", np.nan) for r in self.results],
                    dtype=np.float64,
                ),
                "exception": [getattr(r, "exception", "") for r in self.results],
            }
        )
        return frame

    def metrics(self) -> dict[str, float]:
        return rollout_metrics(self)


def simulate(
    controller: Controller,
    problem: Problem | None = None,
    seed: int = 0,
    noise: str = "crn",
    noise_scale: float = 1.0,
    n_steps: int | None = None,
    x0: FloatArray | None = None,
) -> Rollout:
    """Run one episode of ``controller`` and return the :class:`Rollout`.

    The controller is reset first. An exception raised inside a step is that step's
    ``failed`` status (:meth:`~mpc_zoo.controllers.base.Controller.step`); the others
    (bad settings, a :class:`~mpc_zoo.controllers.base.ControllerError`) propagate: a
    study turns them into a failed row.
    """
    problem = problem if problem is not None else controller.problem
    n = problem.n_steps if n_steps is None else int(n_steps)
    if n <= 0:
        raise ValueError(f"n_steps must be > 0, got {n_steps!r}")
    w = noise_sequence(problem, seed, n, noise, noise_scale)
    controller.reset(seed=seed, problem=problem)
    states = np.empty((n + 1, 3))
    states[0] = problem.x0_array if x0 is None else np.asarray(x0, dtype=float)
    controls = np.empty((n, 2))
    results: list[StepResult] = []
    start = time.perf_counter()
    for t in range(n):
        result = controller.step(t, states[t])
        results.append(result)
        controls[t] = result.control
        states[t + 1] = step(problem, states[t], result.control, w[t])
    wall = time.perf_counter() - start
    return Rollout(
        problem=problem,
        controller_name=getattr(controller, "registry_name", controller.name),
        seed=int(seed),
        noise_mode=noise,
        noise_scale=float(noise_scale),
        states=states,
        references=reference(problem, np.arange(n + 1)),
        controls=controls,
        noise=w,
        setup=controller.setup,
        results=results,
        wall_time=wall,
    )


def course_loop(
    controller: Callable[[int, FloatArray, FloatArray], ArrayLike],
    problem: Problem | None = None,
    seed: int = 10,
) -> tuple[float, float]:
    """The public course loop, verbatim in structure: a callable
    ``controller(t, cur_state, cur_ref) -> (v, omega)``, the course's global-state noise,
    and the course's error sums. Returns ``(error_trans, error_rot)``."""
    problem = problem if problem is not None else Problem()
    sx, sth = problem.sigma[0], problem.sigma[2]
    np.random.seed(seed)  # noqa: NPY002 - the course's legacy global stream, on purpose
    cur_state = problem.x0_array
    error_trans = 0.0
    error_rot = 0.0
    for t in range(problem.n_steps):
        cur_ref = reference(problem, t)
        control = np.asarray(controller(t, cur_state, cur_ref), dtype=np.float64)
        w_xy = np.random.normal(0.0, sx, 2)  # noqa: NPY002
        w_theta = np.random.normal(0.0, sth, 1)  # noqa: NPY002
        cur_state = step(problem, cur_state, control, np.concatenate([w_xy, w_theta]))
        error_trans += float(np.linalg.norm(cur_state[:2] - cur_ref[:2]))
        error_rot += float(abs(wrap_angle(cur_state[2] - cur_ref[2])))
    return error_trans, error_rot
