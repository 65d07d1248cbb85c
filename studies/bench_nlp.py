"""Time per step of the full-NLP CEC: IPOPT and FATROP built once, against IPOPT rebuilt
every step (as the public course solutions did), all in the same run.

Full episodes (240 steps, seed 10, crn noise), three per controller by default, run
round-robin across the controllers so that the machine's slow spells hit all alike::

    python -m studies.bench_nlp
    python -m studies.bench_nlp --seed 10 --controllers nlp-ipopt nlp-fatrop nlp-ipopt-rebuild
    python -m studies.bench_nlp --no-sx      # without the rows in the SX virtual machine
    python -m studies.bench_nlp --scenario obstacles-none   # or a scenario's TOML file

``--scenario`` (a built-in name or a scenario file; default ``course``) sets the problem
the controllers are built on and the plant noise scale; a scenario that sets a noise mode
(``noise-off``) overrides ``--noise``. The targets are set on the course problem.

Per controller it prints the controller time per step (the interface's ``step_time``:
solve, warm start and Python overhead) as median / p95 / max and the first step apart,
the solver's own time, the one-off build (``setup_time``) or, for the rebuild entry, the
per-step build, the iterations, and the ratio of the rebuild entry's median to each
median. Targets (2-core machine): IPOPT median <= 2 ms, p95 <= 5 ms; FATROP median <=
0.6 ms; IPOPT >= 10x faster than rebuild; with the NLP's functions compiled to C
(:data:`COMPILED_NLP_TARGETS`), FATROP median <= 0.35 ms and IPOPT median <= 1.2 ms,
each beside its same-run SX row.

The registered entries evaluate the NLP's functions as compiled C when a C compiler is
found (``jit="auto"``, :mod:`mpc_zoo.controllers.nlp_codegen`; the ``compiled`` row says
which ran). The ``(sx)`` rows run the same controllers with ``jit=False``, in CasADi's SX
virtual machine, as on a machine without a compiler; the rebuild entry always does, as
the course solutions did.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import pandas as pd

import mpc_zoo.controllers as controllers
from mpc_zoo.scenarios import Scenario, load_scenario
from mpc_zoo.simulate import NOISE_MODES
from studies.bench_common import (
    bench_parser,
    controllers_or_exit,
    course_note,
    print_lines,
    scenario_or_exit,
)
from studies.cli import StudyArgumentParser, add_scenario_argument

DEFAULT_CONTROLLERS = ("nlp-ipopt", "nlp-fatrop", "nlp-ipopt-rebuild")
COMPILED_NLP_TARGETS: dict[str, float] = {"nlp-fatrop": 0.35, "nlp-ipopt": 1.2}
"""Step medians (ms) of the registered entries, whose NLP functions run as compiled C
(the step down to the solver's own time), each judged beside the same run's SX row."""
REBUILD = "nlp-ipopt-rebuild"
Variant = tuple[str, bool]
"""A controller's name and whether it runs in the SX virtual machine (``jit=False``)."""
Episodes = list[tuple[pd.DataFrame, dict]]


def episode(
    name: str, seed: int, noise: str, sx: bool = False, scenario: Scenario | None = None
) -> tuple[pd.DataFrame, dict]:
    """One episode of ``name`` (with ``jit=False`` if ``sx``) on ``scenario`` (default:
    the course; its noise mode, where it sets one, overrides ``noise``), built fresh: the
    step table and the controller's set-up figures (``setup.as_row()``)."""
    scen = scenario if scenario is not None else load_scenario("course")
    settings = {"jit": False} if sx else {}
    ctrl = controllers.make(name, problem=scen.problem, **settings)
    rollout = scen.episode(ctrl, seed, noise)
    frame = rollout.to_frame()
    metrics = rollout.metrics()
    info = {
        **ctrl.setup.as_row(),
        "n_not_ok": metrics["n_fallback"] + metrics["n_failed"],
        "aligned_error_trans": metrics["aligned_error_trans"],
        "collision_steps": metrics["collision_steps"],
    }
    return frame, info


def summarise(name: str, episodes: Episodes) -> dict[str, float | str]:
    """Timings in milliseconds over every step of every repeat (the first step of each
    episode starts cold and is reported apart)."""
    frames = [frame for frame, _ in episodes]
    infos = [info for _, info in episodes]
    rest = pd.concat([frame.iloc[1:] for frame in frames])
    step_ms = 1e3 * rest["step_time"].to_numpy()
    per_episode = [1e3 * float(np.median(frame["step_time"].iloc[1:])) for frame in frames]
    first = infos[0]
    return {
        "controller": name,
        "compiled": float(first.get("compiled", 0.0)),
        "first_ms": 1e3 * float(np.median([frame["step_time"].iloc[0] for frame in frames])),
        "median_ms": float(np.median(step_ms)),
        "p95_ms": float(np.percentile(step_ms, 95)),
        "max_ms": float(np.max(step_ms)),
        "episode_medians_min_ms": min(per_episode),
        "episode_medians_max_ms": max(per_episode),
        "solve_median_ms": 1e3 * float(np.median(rest["solve_time"])),
        "build_once_ms": 1e3 * float(np.median([i.get("setup_time", np.nan) for i in infos]))
        if name != REBUILD
        else 0.0,
        "build_per_step_median_ms": 1e3 * float(np.median(rest["build_time"])),
        "iter_median": float(np.median(rest["iterations"])),
        "iter_max": float(np.max(rest["iterations"])),
        "first_iter": float(frames[0]["iterations"].iloc[0]),
        "n_not_ok": float(sum(i["n_not_ok"] for i in infos)),
        "aligned_error_trans": float(first["aligned_error_trans"]),
        "collision_steps": float(sum(i["collision_steps"] for i in infos)),
    }


def build_parser() -> StudyArgumentParser:
    parser = bench_parser("studies.bench_nlp", __doc__)
    parser.add_argument("--controllers", nargs="+", default=list(DEFAULT_CONTROLLERS))
    parser.add_argument("--seed", type=int, default=10)
    parser.add_argument("--noise", default="crn", choices=NOISE_MODES)
    add_scenario_argument(parser)
    parser.add_argument(
        "--repeats",
        type=int,
        default=3,
        help="episodes per controller, interleaved across controllers (default 3)",
    )
    parser.add_argument(
        "--no-sx",
        action="store_true",
        help="skip the extra rows with the NLP in CasADi's SX virtual machine (jit=False)",
    )
    return parser


def planned_variants(
    args: argparse.Namespace, parser: StudyArgumentParser
) -> tuple[Scenario, list[Variant]]:
    """The scenario and the rows the arguments ask for: each controller as registered,
    then in the SX virtual machine unless ``--no-sx``; a one-line error and exit 2 for a
    bad argument, before any episode runs."""
    if args.repeats < 1:
        parser.error(f"--repeats must be at least 1, got {args.repeats}")
    controllers_or_exit(parser, args.controllers)
    scen = scenario_or_exit(parser, args.scenario)
    variants = [(name, False) for name in args.controllers]
    if not args.no_sx:
        variants += [(name, True) for name in args.controllers if name != REBUILD]
    return scen, variants


def run_table(
    variants: list[Variant], repeats: int, seed: int, noise: str, scen: Scenario
) -> pd.DataFrame:
    """``repeats`` episodes of every variant: the table, a row per variant, with the
    rebuild entry's median over each row's where the rebuild entry ran."""
    episodes: dict[Variant, Episodes] = {v: [] for v in variants}
    # Round-robin, so that a slow spell of this shared machine hits every entry alike.
    for _ in range(repeats):
        for name, sx in variants:
            episodes[(name, sx)].append(episode(name, seed, noise, sx, scen))
    rows = [
        summarise(name + (" (sx)" if sx else ""), runs) for (name, sx), runs in episodes.items()
    ]
    table = pd.DataFrame(rows).set_index("controller")
    if REBUILD in table.index:
        table["rebuild_over_this"] = table.loc[REBUILD, "median_ms"] / table["median_ms"]
    return table


def print_report(table: pd.DataFrame, scen: Scenario, seed: int, noise: str, repeats: int) -> None:
    """The scenario and run lines, the table (a column per row) and the targets."""
    with pd.option_context("display.width", 200, "display.max_columns", 30):
        print(f"scenario {scen.name}, plant noise scale {scen.noise_scale:g}" + course_note(scen))
        print(
            f"seed {seed}, noise {noise}, {scen.problem.n_steps} steps x {repeats} "
            "episodes per controller, interleaved; times in ms (each episode's step 0 apart)"
        )
        print(table.T.to_string(float_format=lambda v: f"{v:.4g}"))
    print_lines(target_lines(table))


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    scen, variants = planned_variants(args, parser)
    noise = scen.noise_for(args.noise)
    table = run_table(variants, args.repeats, args.seed, noise, scen)
    print_report(table, scen, args.seed, noise, args.repeats)
    return 0


def _verdict(value: float, limit: float, at_most: bool = True) -> str:
    met = value <= limit if at_most else value >= limit
    return "met" if met else "MISSED"


def target_lines(table: pd.DataFrame) -> list[str]:
    """The targets against the registered entries' figures in ``table``."""
    lines = []
    if "nlp-ipopt" in table.index:
        ipopt = table.loc["nlp-ipopt"]
        lines.append(
            f"target nlp-ipopt: median {ipopt['median_ms']:.3f} <= 2 "
            f"({_verdict(ipopt['median_ms'], 2.0)}); p95 {ipopt['p95_ms']:.3f} <= 5 "
            f"({_verdict(ipopt['p95_ms'], 5.0)})"
        )
        if "rebuild_over_this" in table.columns:
            ratio = float(ipopt["rebuild_over_this"])
            lines.append(
                f"target nlp-ipopt vs {REBUILD}: {ratio:.1f}x faster >= 10x "
                f"({_verdict(ratio, 10.0, at_most=False)})"
            )
    if "nlp-fatrop" in table.index:
        fatrop = table.loc["nlp-fatrop"]
        compiled = "compiled C" if fatrop["compiled"] else "SX virtual machine"
        lines.append(
            f"target nlp-fatrop ({compiled}): median {fatrop['median_ms']:.3f} <= 0.6 "
            f"({_verdict(fatrop['median_ms'], 0.6)})"
        )
    # The compiled NLP's targets: the step down to the solver's floor; beside each, this
    # run's SX row.
    for name, limit in COMPILED_NLP_TARGETS.items():
        if name not in table.index:
            continue
        median = float(table.loc[name, "median_ms"])
        verdict = _verdict(median, limit)
        line = f"target (compiled NLP) {name}: median {median:.3f} <= {limit:g} ({verdict})"
        sx = f"{name} (sx)"
        if sx in table.index:
            base = float(table.loc[sx, "median_ms"])
            line += f"; same-run {sx} {base:.3f} ms, ratio {median / base:.2f}"
        lines.append(line)
    return lines


if __name__ == "__main__":
    sys.exit(main())
