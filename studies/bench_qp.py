"""Time per control step of the successive-linearisation CEC on every QP backend.

One full episode (240 steps, seed 10, common random numbers) per controller of the
``sqp`` family that is installed here: RTI on every backend, full SQP on OSQP and
Clarabel. Per step it reports the median / p95 / max of the whole step as the controller
interface measured it (``step``), of the QP build (filling the numeric arrays and handing
them to the solver: ``build``) and of the solver's own time (``solve``), in milliseconds,
plus the solver's own reported time, the rest of the step (Python) and the episode total.
The solver set-up is done when the controller is built and shown apart (``setup``). For
the compiled fill's targets, the same controllers also run with ``fill="numpy"`` (the QP
filled by numpy and gathered by the backend) as same-run baselines::

    python -m studies.bench_qp
    python -m studies.bench_qp rti-osqp rti-clarabel --seed 10
    python -m studies.bench_qp rti-osqp --scenario obstacles-none   # or a TOML file

``--scenario`` (a built-in name or a scenario file; default ``course``) sets the problem
the controllers are built on and the plant noise (its scale and, where it sets one, its
noise mode); the ``fill=numpy`` baseline rows run on the same scenario. The targets are
set on the course problem.

Timings on a shared 2-core machine are noisy and inflated; compare backends run in the
same invocation.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

import numpy as np
import pandas as pd

import mpc_zoo.controllers as controllers
from mpc_zoo.cec import resolve_settings
from mpc_zoo.controllers.registry import spec
from mpc_zoo.controllers.setup import QPSetup
from mpc_zoo.scenarios import Scenario, load_scenario
from studies.bench_common import (
    bench_parser,
    controllers_or_exit,
    outcome_columns,
    print_lines,
    scenario_or_exit,
    timing_columns,
)
from studies.cli import StudyArgumentParser, add_scenario_argument

# The step-time targets (ms, whole step including the build), checked in the printout.
TARGETS: dict[str, dict[str, float]] = {
    "rti-osqp": {"median": 0.4, "p95": 0.8},
    "rti-clarabel": {"median": 1.2},
}
# The compiled fill's targets (ms, whole step), judged against the same-run baseline row
# of the same controller with ``fill="numpy"`` (the numpy fill and the backend's own gathers).
COMPILED_FILL_TARGETS: dict[str, dict[str, float]] = {
    "rti-osqp": {"median": 0.15, "p95": 0.3},
    "rti-clarabel": {"median": 0.5},
}
BASELINE_SUFFIX = " fill=numpy"
Run = tuple[str, dict[str, Any]]
"""A controller's name and the settings it is built with for one episode."""


OWN_BENCHMARK: tuple[str, ...] = (
    "rti-hpipm",
    "rti-hpipm-c",
    "sqp-hpipm",
    "rti-condensed-daqp",
    "rti-condensed-daqp-c",
)
"""The family's stage-structured and condensed rows, timed by their own benchmarks
(``studies.bench_hpipm``, ``studies.bench_condensed``) against the rows their targets
name; left out of this one's default (still timed when named)."""


def sqp_family() -> list[str]:
    """Every installed controller of the successive-linearisation family but those
    :data:`OWN_BENCHMARK` times."""
    return [
        n
        for n in controllers.available(include_benchmark=True)
        if spec(n).family == "sqp" and n not in OWN_BENCHMARK
    ]


def bench(
    name: str, seed: int = 10, scenario: Scenario | None = None, **settings: Any
) -> dict[str, float | str]:
    """One episode of ``name`` (built with ``settings``) on ``scenario`` (default: the
    course); per-step timing percentiles in milliseconds."""
    scen = scenario if scenario is not None else load_scenario("course")
    controller = controllers.make(name, problem=scen.problem, **settings)
    rollout = scen.episode(controller, seed)
    frame = rollout.to_frame()
    label = name + (BASELINE_SUFFIX if settings.get("fill") == "numpy" else "")
    if "preset" in settings:
        label += f" preset={settings['preset']}"
    row: dict[str, float | str] = {"controller": label, **timing_columns(frame)}
    setup = controller.setup
    row["compiled_fill"] = float(setup.compiled_fill) if isinstance(setup, QPSetup) else np.nan
    row["total_s"] = float(frame["step_time"].sum())
    row["setup_ms"] = 1e3 * setup.setup_time
    row["qp_iter_median"] = float(frame["iterations"].median())
    row["sqp_iter_median"] = float(
        np.median([r.info.get("sqp_iterations", np.nan) for r in rollout.results])
    )
    row.update(outcome_columns(rollout))
    return row


def _verdict(row: pd.Series) -> str:
    """``"median 0.350 ms <= 0.4 ms: met; p95 0.912 ms > 0.8 ms: MISSED"`` for a
    controller with targets, "" for one without."""
    target = TARGETS.get(str(row.name))
    if not target:
        return ""
    parts = []
    for key, limit in target.items():
        value = float(row[f"step_{key}"])
        met = value <= limit
        parts.append(
            f"{key} {value:.3f} ms {'<=' if met else '>'} {limit:g} ms: "
            + ("met" if met else "MISSED")
        )
    return "; ".join(parts)


def compiled_fill_target_lines(table: pd.DataFrame) -> list[str]:
    """The compiled fill's targets, each with met or MISSED and the same-run baseline row."""
    lines = []
    for name, target in COMPILED_FILL_TARGETS.items():
        if name not in table.index:
            continue
        row = table.loc[name]
        base_name = name + BASELINE_SUFFIX
        base = table.loc[base_name] if base_name in table.index else None
        parts = []
        for key, limit in target.items():
            value = float(row[f"step_{key}"])
            met = value <= limit
            text = f"{key} {value:.3f} ms {'<=' if met else '>'} {limit:g} ms: " + (
                "met" if met else "MISSED"
            )
            if base is not None:
                before = float(base[f"step_{key}"])
                text += f" (same-run{BASELINE_SUFFIX} {before:.3f} ms, ratio {value / before:.2f})"
            parts.append(text)
        lines.append(f"target (compiled fill) {name}: " + "; ".join(parts))
    return lines


def scenario_line(scen: Scenario) -> str:
    """The header line naming the scenario the rows ran on."""
    noise = scen.noise_for("crn")
    line = (
        f"scenario {scen.name}: {scen.problem.n_steps} steps, noise {noise}, "
        f"plant noise scale {scen.noise_scale:g}"
    )
    if scen.name != "course":
        line += "; the targets below are set on the course problem"
    return line


def build_parser() -> StudyArgumentParser:
    parser = bench_parser("studies.bench_qp", __doc__)
    parser.add_argument("controllers", nargs="*", help="default: the whole sqp family")
    parser.add_argument("--seed", type=int, default=10)
    add_scenario_argument(parser)
    parser.add_argument(
        "--no-baseline",
        action="store_true",
        help=f"skip the same-run baseline rows ({BASELINE_SUFFIX.strip()}) of the compiled "
        "fill's targets",
    )
    parser.add_argument(
        "--also-preset",
        action="append",
        default=[],
        metavar="PRESET",
        help="also run every controller with this CEC preset, in the same run (e.g. "
        "sigma-margin, the fixed two-step margin)",
    )
    return parser


def planned_runs(
    args: argparse.Namespace, parser: StudyArgumentParser
) -> tuple[Scenario, list[Run]]:
    """The scenario and the episodes the arguments ask for: each controller as registered,
    then with each ``--also-preset``, then the ``fill=numpy`` baselines; a one-line error
    and exit 2 for a bad argument, before any episode runs."""
    names = args.controllers or sqp_family()
    controllers_or_exit(parser, names)
    if args.seed < 0:
        parser.error(f"--seed must be >= 0, got {args.seed}")
    scen = scenario_or_exit(parser, args.scenario)
    runs: list[Run] = [(name, {}) for name in names]
    for preset in args.also_preset:
        try:
            resolve_settings(preset)
        except ValueError as exc:
            parser.error(f"--also-preset: {exc}")
        runs += [(name, {"preset": preset}) for name in names]
    if not args.no_baseline:
        runs += [(name, {"fill": "numpy"}) for name in names if name in COMPILED_FILL_TARGETS]
    return scen, runs


def run_table(runs: list[Run], seed: int, scen: Scenario) -> pd.DataFrame:
    """One episode per run, in order (progress on stderr): the table, a row per run."""
    rows = []
    for index, (name, settings) in enumerate(runs, start=1):
        rows.append(bench(name, seed, scen, **settings))
        print(
            f"  [{index}/{len(runs)}] {rows[-1]['controller']}: done", file=sys.stderr, flush=True
        )
    return pd.DataFrame(rows).set_index("controller")


def print_report(table: pd.DataFrame, scen: Scenario, seed: int) -> None:
    """The scenario line, the table and every target with its verdict."""
    with pd.option_context("display.width", 250, "display.max_columns", 40):
        print(scenario_line(scen))
        print(f"time per step in ms over one episode (seed {seed}); total_s = sum of steps")
        print(table.to_string(float_format=lambda v: f"{v:.3f}"))
    verdicts = {name: _verdict(row) for name, row in table.iterrows()}
    print_lines(f"target {name}: {text}" for name, text in verdicts.items() if text)
    print_lines(compiled_fill_target_lines(table))


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    scen, runs = planned_runs(args, parser)
    print_report(run_table(runs, args.seed, scen), scen, args.seed)
    return 0


if __name__ == "__main__":
    sys.exit(main())
