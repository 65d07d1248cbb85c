"""Per-run metrics, as "How results are scored" in ``docs/problem.md`` lists them.

This module reads an episode through the small :class:`Episode` protocol, so that it
depends on the model alone (``simulate`` imports it, never the other way round).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

from mpc_zoo.model import (
    FloatArray,
    Problem,
    error_state,
    noise_floor,
    outside_map,
    signed_distance,
    stage_cost,
    step,
    wrap_angle,
)
from mpc_zoo.risk import step_collision_probability

if TYPE_CHECKING:
    from mpc_zoo.controllers.base import StepResult
    from mpc_zoo.controllers.setup import Setup


class Episode(Protocol):
    """What :func:`rollout_metrics` reads of an episode (a :class:`~mpc_zoo.simulate.Rollout`)."""

    @property
    def problem(self) -> Problem: ...
    @property
    def noise_mode(self) -> str: ...
    @property
    def noise_scale(self) -> float: ...
    @property
    def states(self) -> FloatArray: ...
    @property
    def references(self) -> FloatArray: ...
    @property
    def controls(self) -> FloatArray: ...
    @property
    def results(self) -> Sequence[StepResult]: ...
    @property
    def setup(self) -> Setup: ...
    @property
    def n_steps(self) -> int: ...


@dataclass(frozen=True)
class Column:
    """One column of a table: its dtype, its unit and what it means.

    ``unit`` is a physical unit ("m", "rad", "s", "m/s", "rad/s", "MB") or a word for
    what is counted or held: "steps", "runs", "iterations", "1" (a number without a unit:
    a ratio, a weight, a cost), "flag" (true or false), "label" (a name or key), "text".
    """

    dtype: str
    unit: str
    description: str


def _time(what: str) -> str:
    return f"{what}, in seconds (the report shows milliseconds)"


METRICS: dict[str, Column] = {
    "course_error_trans": Column(
        "float64",
        "m",
        "sum over the steps of |p_{t+1} - r_t|, the position of x_{t+1} against the reference "
        "of step t: the translational error the public course loop reports",
    ),
    "course_error_rot": Column(
        "float64",
        "rad",
        "sum over the steps of |wrap(theta_{t+1} - alpha_t)|: the course loop's rotational error",
    ),
    "aligned_error_trans": Column(
        "float64",
        "m",
        "sum over the steps of |p_{t+1} - r_{t+1}|, position and reference at the same time: "
        "the tracking error",
    ),
    "aligned_error_rot": Column(
        "float64", "rad", "sum over the steps of |wrap(theta_{t+1} - alpha_{t+1})|"
    ),
    "rms_pos_error": Column(
        "float64", "m", "root mean square over the steps of |p_{t+1} - r_{t+1}|"
    ),
    "max_pos_error": Column("float64", "m", "largest |p_{t+1} - r_{t+1}| of the run"),
    "discounted_cost": Column(
        "float64",
        "1",
        "sum over the steps of gamma^t times the stage cost of (e_t, u_t) with the problem's "
        "weights Q, q and R (docs/problem.md)",
    ),
    "collision_steps": Column(
        "int64", "steps", "steps whose next state x_{t+1} lies inside an obstacle"
    ),
    "max_penetration": Column(
        "float64", "m", "deepest reach of x_{t+1} into an obstacle (0 without a collision)"
    ),
    "min_clearance": Column(
        "float64",
        "m",
        "smallest signed distance of x_{t+1} to an obstacle's edge (negative: inside)",
    ),
    "expected_collision_steps": Column(
        "float64",
        "steps",
        "sum over the steps of the exact probability that the noise puts x_{t+1} inside an "
        "obstacle given x_t and u_t (NaN where the position noise is not isotropic, 0 "
        "without noise)",
    ),
    "outside_map_steps": Column("int64", "steps", "steps whose x_{t+1} lies outside the map"),
    "impossible_state_steps": Column(
        "int64",
        "steps",
        "steps whose current state x_t the controller flagged as impossible (inside an "
        "obstacle or outside the map)",
    ),
    "controls_outside_u": Column(
        "int64",
        "steps",
        "steps whose control the interface changed: clipped into U (the status is kept, "
        "it is no fallback) or, non-finite or malformed, replaced by the safe control "
        "(a failed step)",
    ),
    "n_ok": Column(
        "int64",
        "steps",
        "steps with status ok: the solver's control applied (clipped where needed)",
    ),
    "n_fallback": Column(
        "int64", "steps", "steps with status fallback: the solver failed, its previous plan applied"
    ),
    "n_failed": Column(
        "int64",
        "steps",
        "steps with status failed: the safe control applied, because the step raised an "
        "exception or returned a non-finite or malformed control",
    ),
    "exception_steps": Column(
        "int64", "steps", "steps that raised an exception inside the controller, each a failed step"
    ),
    "step_time_first": Column(
        "float64", "s", _time("wall time of the first (cold) step's whole step call")
    ),
    "step_time_median": Column("float64", "s", _time("median step time over every step")),
    "step_time_p95": Column("float64", "s", _time("95th percentile of the step time")),
    "step_time_max": Column("float64", "s", _time("largest step time")),
    "step_time_mean": Column("float64", "s", _time("mean step time")),
    "solve_time_median": Column(
        "float64", "s", _time("median time inside the numerical solver per step")
    ),
    "solve_time_p95": Column("float64", "s", _time("95th percentile of the solve time")),
    "solve_time_max": Column("float64", "s", _time("largest solve time")),
    "solver_reported_time_median": Column(
        "float64",
        "s",
        _time("median of the solver's own account of its time, on its own clock (NaN: none)"),
    ),
    "build_time_median": Column(
        "float64", "s", _time("median time per step building or filling the problem")
    ),
    "build_time_total": Column("float64", "s", _time("build time summed over the steps")),
    "iterations_mean": Column(
        "float64",
        "iterations",
        "mean solver iterations per step, over the steps that report them (NaN: none does)",
    ),
    "iterations_max": Column(
        "int64", "iterations", "most solver iterations of a step (-1: no step reports them)"
    ),
    "setup_time": Column(
        "float64",
        "s",
        "the controller's one-off setup as it reported it (building an NLP, compiling, solving "
        "or loading an MDP); 0 where it reports none",
    ),
    "peak_memory_mb": Column(
        "float64",
        "MB",
        "peak memory of the one-off setup as the controller reported it, in 2^20 bytes; 0 "
        "where it reports none",
    ),
    "noise_floor": Column(
        "float64",
        "m",
        "aligned translational error the motion noise alone causes over this run's length "
        "(docs/problem.md); 0 without noise",
    ),
}
"""Every metric :func:`rollout_metrics` returns: dtype, unit and meaning. p_t is the
position of x_t, r_t = (rx, ry, alpha) the reference at step t."""

METRIC_COLUMNS: dict[str, str] = {name: column.dtype for name, column in METRICS.items()}
"""Every metric :func:`rollout_metrics` returns, with its dtype (the study schema)."""


def rollout_metrics(rollout: Episode) -> dict[str, float]:
    """Compute every metric of :data:`METRIC_COLUMNS` for one rollout.

    ``impossible_state_steps`` counts the steps whose current state the controller
    flagged (inside an obstacle or outside the map); ``solver_reported_time_median`` is
    the median of the solver's own reported times (NaN when it reports none), kept apart
    from the measured spans. ``exception_steps`` counts the steps that raised inside the
    controller and ``controls_outside_u`` those whose control was clipped or replaced
    (a clipped control keeps its status: it is no fallback). ``noise_floor`` is the floor
    for this run's own length.
    ``expected_collision_steps`` sums, over the steps, the exact probability that the
    plant's noise puts x_{t+1} inside an obstacle given x_t and u_t
    (:func:`mpc_zoo.risk.step_collision_probability`): the same expectation as
    ``collision_steps`` with far less spread (NaN where the position noise is not
    isotropic, 0 without noise).
    """
    from mpc_zoo.controllers.base import Status  # loaded already when a rollout exists

    problem = rollout.problem
    n = rollout.n_steps
    states = rollout.states
    refs = rollout.references
    nxt = states[1 : n + 1]

    # Course error compares x_{t+1} with r_t; aligned error with r_{t+1}.
    course_trans = np.linalg.norm(nxt[:, :2] - refs[:n, :2], axis=1)
    course_rot = np.abs(wrap_angle(nxt[:, 2] - refs[:n, 2]))
    aligned_trans = np.linalg.norm(nxt[:, :2] - refs[1 : n + 1, :2], axis=1)
    aligned_rot = np.abs(wrap_angle(nxt[:, 2] - refs[1 : n + 1, 2]))

    errors = error_state(problem, np.arange(n), states[:n])
    discounts = problem.gamma ** np.arange(n)
    discounted = float(np.sum(discounts * stage_cost(problem, errors, rollout.controls)))

    clearance = signed_distance(problem, nxt)
    statuses = [r.status for r in rollout.results]
    step_times = np.array([r.step_time for r in rollout.results])
    solve_times = np.array([r.solve_time for r in rollout.results])
    build_times = np.array([r.build_time for r in rollout.results])
    iterations = np.array([r.iterations for r in rollout.results if r.iterations >= 0])
    reported_times = np.array(
        [getattr(r, "solver_reported_time", np.nan) for r in rollout.results], dtype=float
    )
    reported_times = reported_times[np.isfinite(reported_times)]

    return {
        "course_error_trans": float(course_trans.sum()),
        "course_error_rot": float(course_rot.sum()),
        "aligned_error_trans": float(aligned_trans.sum()),
        "aligned_error_rot": float(aligned_rot.sum()),
        "rms_pos_error": float(np.sqrt(np.mean(aligned_trans**2))),
        "max_pos_error": float(aligned_trans.max()),
        "discounted_cost": discounted,
        "collision_steps": int(np.sum(clearance < 0.0)),
        "max_penetration": float(max(0.0, -clearance.min())),
        "min_clearance": float(clearance.min()),
        "expected_collision_steps": _expected_collision_steps(rollout),
        "outside_map_steps": int(np.sum(outside_map(problem, nxt))),
        "impossible_state_steps": int(
            sum(bool(getattr(r, "state_flag", "")) for r in rollout.results)
        ),
        "controls_outside_u": int(sum(r.clipped for r in rollout.results)),
        "n_ok": int(sum(s == Status.OK for s in statuses)),
        "n_fallback": int(sum(s == Status.FALLBACK for s in statuses)),
        "n_failed": int(sum(s == Status.FAILED for s in statuses)),
        "exception_steps": int(sum(bool(getattr(r, "exception", "")) for r in rollout.results)),
        "step_time_first": float(step_times[0]),
        "step_time_median": float(np.median(step_times)),
        "step_time_p95": float(np.percentile(step_times, 95)),
        "step_time_max": float(step_times.max()),
        "step_time_mean": float(step_times.mean()),
        "solve_time_median": float(np.median(solve_times)),
        "solve_time_p95": float(np.percentile(solve_times, 95)),
        "solve_time_max": float(solve_times.max()),
        "solver_reported_time_median": float(np.median(reported_times))
        if reported_times.size
        else float("nan"),
        "build_time_median": float(np.median(build_times)),
        "build_time_total": float(build_times.sum()),
        "iterations_mean": float(iterations.mean()) if iterations.size else float("nan"),
        "iterations_max": int(iterations.max()) if iterations.size else -1,
        "setup_time": float(rollout.setup.setup_time),
        "peak_memory_mb": float(rollout.setup.peak_memory or 0.0) / 2**20,
        "noise_floor": noise_floor(problem, n) * rollout.noise_scale
        if rollout.noise_mode != "off"
        else 0.0,
    }


def _expected_collision_steps(rollout: Episode) -> float:
    problem = rollout.problem
    sigma_x, sigma_y = (s * rollout.noise_scale for s in problem.sigma[:2])
    if rollout.noise_mode == "off" or sigma_x == sigma_y == 0.0:
        return 0.0
    if sigma_x != sigma_y:
        return float("nan")
    n = rollout.n_steps
    predicted = step(problem, rollout.states[:n], rollout.controls)  # x_{t+1} without noise
    probability = step_collision_probability(
        problem.obstacle_centers, problem.obstacle_radii, predicted, sigma_x
    )
    return float(probability.sum())


def percentiles(values: np.ndarray) -> dict[str, float]:
    """Median, p95 and max: the figures every benchmark prints."""
    values = np.asarray(values, dtype=float)
    return {
        "median": float(np.median(values)),
        "p95": float(np.percentile(values, 95)),
        "max": float(values.max()),
    }
