"""Continuous-value GPI against CEC (nlp-ipopt) and the grid GPI (gpi-lookahead).

On the course scenario, seeds 0..N-1 with common random numbers, each row runs one
episode per seed: ``nlp-ipopt``, ``gpi-lookahead`` and ``gpi-continuous``
(:mod:`mpc_zoo.controllers.gpi_continuous`, registered here from its spec). It prints,
per row, the mean aligned error with its standard error, the paired difference against
nlp-ipopt with its standard error and the ratio of the means, the realised discounted
cost under the shared (tuned) weights from t = 0 (the metrics' ``shared_discounted_cost``
where the metrics have it, else computed here from the episode's states and controls
with :func:`mpc_zoo.model.stage_cost`, which the output says), its average over start
times where the metrics have it, and the step times over every step of every episode
(median, p95, max, and the median's ratio to nlp-ipopt's). For gpi-continuous it prints
the build time and the traced peak memory of building and solving its value (as
measured when it was built: now, or when the cache entry was written) and the targets,
each met or MISSED::

    python -m studies.bench_gpi_continuous              # seeds 0-99
    python -m studies.bench_gpi_continuous --seeds 20
    python -m studies.bench_gpi_continuous --cold       # rebuild the value, no cache

The targets (course scenario): aligned error at most 1.10 x nlp-ipopt's, the shared
discounted cost at most nlp-ipopt's (the paired difference and its standard error shown
either way), build at most 60 s and 4 GiB, median step at most 1 ms. Timings on a shared
2-core machine are noisy and inflated; compare rows of the same invocation.
"""

from __future__ import annotations

import resource
import sys
from dataclasses import dataclass, field, replace

import numpy as np
import pandas as pd

import mpc_zoo.controllers as controllers
from mpc_zoo.controllers.provisional import GPI_CONTINUOUS_SPEC
from mpc_zoo.model import error_state, stage_cost
from mpc_zoo.presets import COST_WEIGHTS
from mpc_zoo.scenarios import Scenario
from mpc_zoo.simulate import Rollout
from studies.bench_common import (
    bench_parser,
    controllers_or_exit,
    course_note,
    print_lines,
    run_table,
    scenario_or_exit,
    standard_error,
)
from studies.cli import StudyArgumentParser, add_scenario_argument

GPI_CONTINUOUS = GPI_CONTINUOUS_SPEC.name
BASELINE = "nlp-ipopt"
ROWS = (BASELINE, "gpi-lookahead", GPI_CONTINUOUS)
ERROR_RATIO_TARGET = 1.10
BUILD_TIME_TARGET = 60.0
"""Seconds."""
PEAK_MEMORY_TARGET = 4.0 * 2**30
"""Bytes."""
STEP_MEDIAN_TARGET = 1e-3
"""Seconds."""


@dataclass
class RowResult:
    """Per-seed figures of one row, and its set-up."""

    aligned: list[float] = field(default_factory=list)
    shared_cost: list[float] = field(default_factory=list)
    shared_cost_avg: list[float] = field(default_factory=list)
    step_times: list[np.ndarray] = field(default_factory=list)
    collisions: int = 0
    failed: int = 0
    cost_source: str = "metrics"
    setup: dict[str, float] = field(default_factory=dict)


def discounted_shared_cost(rollout: Rollout) -> float:
    """The realised discounted cost from t = 0 under the tuned weights (``gamma`` the
    problem's where the preset leaves it), from the episode's states and controls."""
    weights = {k: v for k, v in COST_WEIGHTS["tuned"].stage_fields().items() if v is not None}
    problem = replace(rollout.problem, **weights)
    n = rollout.n_steps
    errors = error_state(problem, np.arange(n), rollout.states[:n])
    discounts = problem.gamma ** np.arange(n)
    return float(np.sum(discounts * stage_cost(problem, errors, rollout.controls)))


def run_row(name: str, seeds: range, scen: Scenario, cold: bool) -> RowResult:
    """One episode per seed of controller ``name`` (built once)."""
    controllers.register(GPI_CONTINUOUS_SPEC, overwrite=True)
    settings = {"cache": False} if cold and name == GPI_CONTINUOUS else {}
    controller = controllers.make(name, problem=scen.problem, **settings)
    result = RowResult(setup=controller.setup.as_row())
    for seed in seeds:
        rollout = scen.episode(controller, seed)
        metrics = rollout.metrics()
        result.aligned.append(float(metrics["aligned_error_trans"]))
        if "shared_discounted_cost" in metrics:
            result.shared_cost.append(float(metrics["shared_discounted_cost"]))
            if "shared_discounted_cost_avg" in metrics:
                result.shared_cost_avg.append(float(metrics["shared_discounted_cost_avg"]))
        else:
            result.cost_source = "computed here"
            result.shared_cost.append(discounted_shared_cost(rollout))
        result.step_times.append(np.array([r.step_time for r in rollout.results]))
        result.collisions += int(metrics["collision_steps"])
        result.failed += int(metrics["n_failed"])
    return result


def _verdict(met: bool) -> str:
    return "met" if met else "MISSED"


def summary_row(name: str, row: RowResult, base: RowResult) -> dict[str, float | str]:
    """The printed figures of one row against the baseline row."""
    aligned, base_aligned = np.array(row.aligned), np.array(base.aligned)
    cost, base_cost = np.array(row.shared_cost), np.array(base.shared_cost)
    steps = np.concatenate(row.step_times) * 1e3
    base_steps = np.concatenate(base.step_times) * 1e3
    out: dict[str, float | str] = {
        "controller": name,
        "aligned": float(aligned.mean()),
        "aligned_se": standard_error(aligned),
        "diff_vs_base": float((aligned - base_aligned).mean()),
        "diff_se": standard_error(aligned - base_aligned),
        "ratio": float(aligned.mean() / base_aligned.mean()),
        "shared_cost": float(cost.mean()),
        "shared_cost_se": standard_error(cost),
        "cost_diff": float((cost - base_cost).mean()),
        "cost_diff_se": standard_error(cost - base_cost),
    }
    if row.shared_cost_avg:
        out["shared_cost_avg"] = float(np.mean(row.shared_cost_avg))
    out.update(
        step_median_ms=float(np.median(steps)),
        step_p95_ms=float(np.percentile(steps, 95)),
        step_max_ms=float(steps.max()),
        step_ratio=float(np.median(steps) / np.median(base_steps)),
        collisions=float(row.collisions),
        failed=float(row.failed),
    )
    return out


def target_lines(table: pd.DataFrame, row: RowResult, seeds: range) -> list[str]:
    """gpi-continuous's targets, each met or MISSED."""
    r = table.loc[GPI_CONTINUOUS]
    setup = row.setup
    build = setup.get("cold_setup_time", float("nan"))
    peak = setup.get("cold_peak_memory", float("nan"))
    where = "from the cache entry" if setup.get("loaded_from_cache") else "measured now"
    ratio, diff, se = float(r["ratio"]), float(r["cost_diff"]), float(r["cost_diff_se"])
    median = float(r["step_median_ms"]) * 1e-3
    return [
        f"target aligned error <= {ERROR_RATIO_TARGET:.2f} x {BASELINE} (seeds "
        f"{seeds.start}-{seeds.stop - 1}): ratio {ratio:.3f}, paired difference "
        f"{float(r['diff_vs_base']):+.3f} (SE {float(r['diff_se']):.3f}): "
        + _verdict(ratio <= ERROR_RATIO_TARGET),
        f"target shared discounted cost <= {BASELINE}'s: paired difference {diff:+.3f} "
        f"(SE {se:.3f}): " + _verdict(diff <= 0.0),
        f"target build <= {BUILD_TIME_TARGET:.0f} s ({where}): {build:.1f} s: "
        + _verdict(build <= BUILD_TIME_TARGET),
        f"target peak memory <= {PEAK_MEMORY_TARGET / 2**30:.0f} GiB ({where}, traced): "
        f"{peak / 2**30:.3f} GiB: " + _verdict(peak <= PEAK_MEMORY_TARGET),
        f"target median step <= {STEP_MEDIAN_TARGET * 1e3:.0f} ms: {median * 1e3:.3f} ms "
        f"(ratio to {BASELINE}'s {float(r['step_ratio']):.3f}): "
        + _verdict(median <= STEP_MEDIAN_TARGET),
    ]


def build_parser() -> StudyArgumentParser:
    parser = bench_parser("studies.bench_gpi_continuous", __doc__)
    parser.add_argument(
        "--seeds", type=int, default=100, metavar="N", help="seeds 0..N-1 (default 100)"
    )
    parser.add_argument(
        "--cold",
        action="store_true",
        help="build gpi-continuous's value now, without the cache (its build time and memory)",
    )
    add_scenario_argument(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    controllers.register(GPI_CONTINUOUS_SPEC, overwrite=True)
    controllers_or_exit(parser, list(ROWS))
    if args.seeds < 2:
        parser.error(f"--seeds must be >= 2 (standard errors), got {args.seeds}")
    scen = scenario_or_exit(parser, args.scenario)
    seeds = range(args.seeds)
    results: dict[str, RowResult] = {}

    def bench(name: str) -> dict[str, float | str]:
        results[name] = run_row(name, seeds, scen, args.cold)
        return {"controller": name}

    run_table(list(ROWS), bench, str)
    table = pd.DataFrame(
        [summary_row(name, results[name], results[BASELINE]) for name in ROWS]
    ).set_index("controller")
    print(
        f"scenario {scen.name}: {scen.problem.n_steps} steps, seeds 0-{args.seeds - 1}, "
        f"noise {scen.noise_for('crn')}" + course_note(scen)
    )
    source = results[GPI_CONTINUOUS].cost_source
    print(
        "aligned error (mean, SE), paired difference vs nlp-ipopt (SE), ratio of means; "
        f"shared discounted cost from t = 0 (tuned weights; {source}); step times in ms "
        "over every step of every episode"
    )
    with pd.option_context("display.width", 250, "display.max_columns", 40):
        print(table.to_string(float_format=lambda v: f"{v:.3f}"))
    setup = results[GPI_CONTINUOUS].setup
    nan = float("nan")
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # Linux: KiB
    print(
        f"{GPI_CONTINUOUS} set-up: value sweeps {setup.get('value_sweeps', nan):.0f}, last "
        f"sweep change {setup.get('bellman_residual', nan):.2e}, states "
        f"{setup.get('n_states', nan):.0f}, tables {setup.get('table_bytes', 0) / 2**20:.1f} MiB; "
        f"this process's max RSS {rss / 2**30:.2f} GiB"
    )
    print_lines(target_lines(table, results[GPI_CONTINUOUS], seeds))
    return 0


if __name__ == "__main__":
    sys.exit(main())
