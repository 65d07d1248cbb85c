"""Per-run metrics, as "How results are scored" in ``docs/problem.md`` lists them.

This module reads an episode through the small :class:`Episode` protocol, so that it
depends on the model alone (``simulate`` imports it, never the other way round).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Protocol

import numpy as np
from numpy.typing import ArrayLike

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
from mpc_zoo.presets import COST_WEIGHTS, DEFAULT_PRESET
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


SHARED_PRESET = DEFAULT_PRESET
"""The preset whose cost weights define the shared cost (``shared_discounted_cost``): the
default of every family, so the weights the default controllers plan with."""

FULL_HORIZON_WEIGHT = 0.99
"""The share of the infinite discounted weight ``1 / (1 - gamma)`` that a start's
remaining steps must carry to count in ``shared_discounted_cost_avg``."""


def shared_weights(problem: Problem) -> Problem:
    """``problem`` with the shared preset's cost weights (:data:`SHARED_PRESET`): each of
    ``Q``, ``R``, ``q``, ``gamma`` that the preset sets replaces the problem's, the others
    stay the problem's, as every family resolves them (``mpc_zoo.presets``)."""
    weights = COST_WEIGHTS[SHARED_PRESET].stage_fields()
    return replace(problem, **{k: v for k, v in weights.items() if v is not None})


def shared_weights_text() -> str:
    """The shared weights in words (``Q = 10 I, R = 0.05 I, q = 5, gamma the problem's``),
    for a column's description and a report's text."""
    weights = COST_WEIGHTS[SHARED_PRESET].stage_fields()
    shown = [
        f"{name} = {_matrix_text(value)}" for name, value in weights.items() if value is not None
    ]
    unset = [name for name, value in weights.items() if value is None]
    return ", ".join(shown) + (f", {' and '.join(unset)} the problem's" if unset else "")


def _matrix_text(value: object) -> str:
    """A weight as the description writes it: ``10 I`` for a multiple of the identity."""
    array = np.asarray(value, dtype=float)
    if array.ndim == 2 and np.array_equal(array, array[0, 0] * np.eye(len(array))):
        return f"{array[0, 0]:g} I"
    return f"{array.tolist()}" if array.ndim else f"{float(array):g}"


def discounted_tail_sums(costs: ArrayLike, gamma: float) -> FloatArray:
    """``V_s = sum_{t >= s} gamma^(t-s) c_t`` for every start ``s`` of the stage costs
    ``c`` (1-D), in one reverse pass of ``V_s = c_s + gamma V_{s+1}`` (a first-order
    filter, which never forms ``gamma^t`` and so never underflows on a long episode);
    ``gamma`` in (0, 1]."""
    from scipy.signal import lfilter  # only here: the metrics load without scipy.signal

    values = np.asarray(costs, dtype=float)
    if values.ndim != 1:
        raise ValueError(f"costs must be one-dimensional, got shape {values.shape}")
    if not 0.0 < gamma <= 1.0:
        raise ValueError(f"gamma must be in (0, 1], got {gamma!r}")
    if values.size == 0:
        return values.copy()
    tails = lfilter([1.0], [1.0, -float(gamma)], values[::-1])[::-1]
    return np.ascontiguousarray(tails, dtype=float)


def full_horizon_steps(gamma: float, weight: float = FULL_HORIZON_WEIGHT) -> int | None:
    """The fewest steps ``k`` whose discounted weight ``1 - gamma^k`` is at least
    ``weight`` of the infinite sum's (``gamma^k <= 1 - weight``); None for ``gamma = 1``,
    whose sum has no such horizon."""
    if not 0.0 < gamma <= 1.0:
        raise ValueError(f"gamma must be in (0, 1], got {gamma!r}")
    if not 0.0 < weight < 1.0:
        raise ValueError(f"weight must be in (0, 1), got {weight!r}")
    if gamma == 1.0:
        return None
    steps = max(1, math.ceil(math.log(1.0 - weight) / math.log(gamma)))
    while gamma**steps > 1.0 - weight:  # the logarithms' rounding, either way
        steps += 1
    while steps > 1 and gamma ** (steps - 1) <= 1.0 - weight:
        steps -= 1
    return steps


def start_averaged_cost(costs: ArrayLike, gamma: float) -> float:
    """The mean over the starts ``s`` of :func:`discounted_tail_sums`, over the starts
    with :func:`full_horizon_steps` steps or more ahead (``s <= n - H``); NaN when there
    is none (a short episode, or ``gamma = 1``)."""
    return _start_average(discounted_tail_sums(costs, gamma), gamma)


def _start_average(tails: FloatArray, gamma: float) -> float:
    horizon = full_horizon_steps(gamma)
    if horizon is None or tails.size < horizon:
        return float("nan")
    return float(tails[: tails.size - horizon + 1].mean())


_course_gamma = Problem().gamma
_course_horizon = full_horizon_steps(_course_gamma) or 0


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
        "the problem-weight cost: sum over the steps t = 0 .. n-1 of gamma^t l(e_t, u_t) with "
        "the problem's own Q, R, q and gamma (the course's Q = R = I, q = 1, gamma = 0.95 "
        "unless the scenario sets others; docs/problem.md), which no default controller "
        "plans with (shared_discounted_cost is the cost under the weights they do)",
    ),
    "shared_discounted_cost": Column(
        "float64",
        "1",
        "the shared cost, the objective the default controllers minimise: sum over the steps "
        "t = 0 .. n-1 of gamma^t l(e_t, u_t) with the shared default preset's weights "
        f"(mpc_zoo.presets.COST_WEIGHTS[{SHARED_PRESET!r}]: {shared_weights_text()}). l is "
        "the stage cost alone, "
        "p~' Q p~ + q (1 - cos th~)^2 + u' R u: a CEC horizon's terminal weight stands in "
        "for the cost beyond it, which this sum measures, and the obstacle penalties (CEC's "
        "slack, GPI's collision cost) are left out, since collisions have their own columns",
    ),
    "shared_discounted_cost_avg": Column(
        "float64",
        "1",
        "the shared cost started at every time s, sum over t >= s of gamma^(t-s) l(e_t, u_t) "
        "with shared_discounted_cost's weights, averaged over the starts s whose remaining "
        f"steps n - s carry at least {100 * FULL_HORIZON_WEIGHT:g} % of the infinite "
        f"discounted weight (gamma^(n-s) <= {1 - FULL_HORIZON_WEIGHT:g}: s <= n - "
        f"{_course_horizon} at gamma = {_course_gamma:g}), so that no start's sum is cut short "
        "by the episode's end; NaN where no start has that many steps ahead (an episode of "
        f"at most {_course_horizon - 1} steps at gamma = {_course_gamma:g}) or where gamma = 1 "
        "(an undiscounted sum has no such horizon)",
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
    ``discounted_cost`` weighs the stage cost with the problem's own weights;
    ``shared_discounted_cost`` with the shared preset's (:func:`shared_weights`), the
    objective the default controllers minimise, and ``shared_discounted_cost_avg`` is
    that sum started at every time of the episode, averaged over the starts with a full
    horizon ahead (:func:`start_averaged_cost`).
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
    # the objective the default controllers minimise, from every start at once
    shared = shared_weights(problem)
    shared_tails = discounted_tail_sums(stage_cost(shared, errors, rollout.controls), shared.gamma)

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
        "shared_discounted_cost": float(shared_tails[0]),
        "shared_discounted_cost_avg": _start_average(shared_tails, shared.gamma),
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
