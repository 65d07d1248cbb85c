"""Time per step of FATROP from CasADi's generated C (``nlp-fatrop-c``) against
``nlp-fatrop`` (the plugin on compiled NLP functions), in the same run.

Full episodes (240 steps, seed 10, crn noise), three per controller by default, run
round-robin so that the machine's slow spells hit both alike::

    python -m studies.bench_fatrop_codegen
    python -m studies.bench_fatrop_codegen --repeats 5 --seed 3
    python -m studies.bench_fatrop_codegen --scenario obstacles-none   # or a TOML file

Per controller it prints the step (the interface's ``step_time``) as median / p95 / max
over every step but each episode's first (which starts cold), the solver call's median,
the build (the first build compiles the generated solver, later ones load it from the
cache), the iterations and the tracking error; then the ratios of ``nlp-fatrop-c`` to the
same-run ``nlp-fatrop`` and whether the two closed loops applied the same controls. The
target, set on the course problem: ``nlp-fatrop-c``'s median step below ``nlp-fatrop``'s
(the row exists to be faster).

Timings on a shared 2-core machine are noisy and inflated; compare rows of one run.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import pandas as pd

import mpc_zoo.controllers as controllers
from mpc_zoo.scenarios import Scenario
from studies.bench_common import (
    add_round_robin_arguments,
    bench_parser,
    check_round_robin_arguments,
    controllers_or_exit,
    course_note,
    print_lines,
    scenario_or_exit,
)
from studies.cli import StudyArgumentParser, add_scenario_argument

BASELINE = "nlp-fatrop"
GENERATED = "nlp-fatrop-c"
"""The generated row (FATROP's nlpsol generated to C)."""
RATIO_TARGET = 1.0
"""nlp-fatrop-c's median step below this times the same-run nlp-fatrop's."""
Episode = tuple[pd.DataFrame, np.ndarray, dict[str, float]]


def episode(name: str, seed: int, scen: Scenario) -> Episode:
    """One episode of ``name`` built fresh on the scenario: its step table, its controls
    and its set-up and outcome figures."""
    ctrl = controllers.make(name, problem=scen.problem)
    rollout = scen.episode(ctrl, seed)
    metrics = rollout.metrics()
    info = {
        "setup_ms": 1e3 * float(ctrl.setup.setup_time),
        "compile_s": float(getattr(ctrl.setup, "compile_time", 0.0)),
        "not_ok": float(metrics["n_fallback"] + metrics["n_failed"]),
        "aligned_err": float(metrics["aligned_error_trans"]),
        "collisions": float(metrics["collision_steps"]),
    }
    return rollout.to_frame(), np.asarray(rollout.controls), info


def summarise(name: str, episodes: list[Episode]) -> dict[str, float | str]:
    """Step times in ms over every step but each episode's first, the solver call's
    median, the builds and the outcomes."""
    rest = pd.concat([frame.iloc[1:] for frame, _, _ in episodes])
    step_ms = 1e3 * rest["step_time"].to_numpy()
    infos = [info for _, _, info in episodes]
    return {
        "controller": name,
        "step_median": float(np.median(step_ms)),
        "step_p95": float(np.percentile(step_ms, 95)),
        "step_max": float(np.max(step_ms)),
        "first_step": 1e3 * float(np.median([f["step_time"].iloc[0] for f, _, _ in episodes])),
        "solve_median": 1e3 * float(np.median(rest["solve_time"])),
        "build_first_ms": infos[0]["setup_ms"],
        "build_later_ms": float(np.median([i["setup_ms"] for i in infos[1:]]))
        if len(infos) > 1
        else np.nan,
        "compile_s": max(i["compile_s"] for i in infos),
        "iter_median": float(np.median(rest["iterations"])),
        "iter_max": float(np.max(rest["iterations"])),
        "not_ok": sum(i["not_ok"] for i in infos),
        "collisions": sum(i["collisions"] for i in infos),
        "aligned_err": infos[0]["aligned_err"],
    }


def build_parser() -> StudyArgumentParser:
    parser = bench_parser("studies.bench_fatrop_codegen", __doc__)
    add_round_robin_arguments(parser)
    add_scenario_argument(parser)
    return parser


def check_arguments(args: argparse.Namespace, parser: StudyArgumentParser) -> Scenario:
    """The scenario; a one-line error and exit 2 for a bad argument or a row that cannot
    run here (nlp-fatrop-c without its toolchain: the reason), before any episode."""
    check_round_robin_arguments(parser, args)
    controllers_or_exit(parser, [BASELINE, GENERATED])
    return scenario_or_exit(parser, args.scenario)


def run_table(scen: Scenario, seed: int, repeats: int) -> tuple[pd.DataFrame, float]:
    """The table (a row per controller) and the largest control difference between the
    two rows' closed loops."""
    episodes: dict[str, list[Episode]] = {BASELINE: [], GENERATED: []}
    for index in range(repeats):
        for name in episodes:  # round-robin
            episodes[name].append(episode(name, seed, scen))
            print(f"  [{index + 1}/{repeats}] {name}: done", file=sys.stderr, flush=True)
    difference = max(
        float(np.max(np.abs(a[1] - b[1])))
        for a, b in zip(episodes[BASELINE], episodes[GENERATED], strict=True)
    )
    rows = [summarise(name, runs) for name, runs in episodes.items()]
    return pd.DataFrame(rows).set_index("controller"), difference


def target_lines(table: pd.DataFrame, difference: float) -> list[str]:
    """The ratios of the generated row to the same-run plugin row, the target and the
    closed loops' agreement."""
    ratios = {
        key: float(table.loc[GENERATED, f"step_{key}"]) / float(table.loc[BASELINE, f"step_{key}"])
        for key in ("median", "p95", "max")
    }
    solve = float(table.loc[GENERATED, "solve_median"]) / float(table.loc[BASELINE, "solve_median"])
    met = ratios["median"] < RATIO_TARGET
    return [
        f"ratio {GENERATED} / same-run {BASELINE}: median {ratios['median']:.3f}, p95 "
        f"{ratios['p95']:.3f}, max {ratios['max']:.3f}; solver call median {solve:.3f}",
        f"target {GENERATED} median step < {RATIO_TARGET:g} x same-run {BASELINE}: "
        f"{ratios['median']:.3f}: " + ("met" if met else "MISSED"),
        f"largest control difference between the two closed loops: {difference:.3g}",
    ]


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    scen = check_arguments(args, parser)
    table, difference = run_table(scen, args.seed, args.repeats)
    print(
        f"scenario {scen.name}, noise {scen.noise_for('crn')}, plant noise scale "
        f"{scen.noise_scale:g}" + course_note(scen)
    )
    print(
        f"seed {args.seed}, {scen.problem.n_steps} steps x {args.repeats} episodes per "
        "controller, interleaved; times in ms (each episode's first step apart)"
    )
    with pd.option_context("display.width", 250, "display.max_columns", 30):
        print(table.to_string(float_format=lambda v: f"{v:.3f}"))
    print_lines(target_lines(table, difference))
    return 0


if __name__ == "__main__":
    sys.exit(main())
