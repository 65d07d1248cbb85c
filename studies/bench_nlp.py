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
(``noise-off``) overrides ``--noise``. The targets are the issue's, set on the course
problem.

Per controller it prints the controller time per step (the interface's ``step_time``:
solve, warm start and Python overhead) as median / p95 / max and the first step apart,
the solver's own time, the one-off build (``setup_time``) or, for the rebuild entry, the
per-step build, the iterations, and the ratio of the rebuild entry's median to each
median. Targets (2-core machine): IPOPT median <= 2 ms, p95 <= 5 ms; FATROP median <=
0.6 ms; IPOPT >= 10x faster than rebuild.

The registered entries evaluate the NLP's functions as compiled C when a C compiler is
found (``jit="auto"``, :mod:`mpc_zoo.controllers.nlp_codegen`; the ``compiled`` row says
which ran). The ``(sx)`` rows run the same controllers with ``jit=False``, in CasADi's SX
virtual machine, as on a machine without a compiler; the rebuild entry always does, as
the course solutions did.
"""

from __future__ import annotations

import sys

import numpy as np
import pandas as pd

import mpc_zoo.controllers as controllers
from mpc_zoo.scenarios import Scenario, load_scenario
from mpc_zoo.simulate import NOISE_MODES
from studies.cli import StudyArgumentParser, UsageError, add_scenario_argument, check_controllers

DEFAULT_CONTROLLERS = ("nlp-ipopt", "nlp-fatrop", "nlp-ipopt-rebuild")
TARGETS_17: dict[str, float] = {"nlp-fatrop": 0.35, "nlp-ipopt": 1.2}
"""Issue 17's step medians (ms)."""
REBUILD = "nlp-ipopt-rebuild"


def episode(
    name: str, seed: int, noise: str, sx: bool = False, scenario: Scenario | None = None
) -> tuple[pd.DataFrame, dict]:
    """One episode of ``name`` (with ``jit=False`` if ``sx``) on ``scenario`` (default:
    the course; its noise mode, where it sets one, overrides ``noise``), built fresh: the
    step table and the controller's ``setup_info``."""
    scen = scenario if scenario is not None else load_scenario("course")
    settings = {"jit": False} if sx else {}
    ctrl = controllers.make(name, problem=scen.problem, **settings)
    rollout = scen.episode(ctrl, seed, noise)
    frame = rollout.to_frame()
    metrics = rollout.metrics()
    info = {
        **ctrl.setup_info,
        "n_not_ok": metrics["n_fallback"] + metrics["n_failed"],
        "aligned_error_trans": metrics["aligned_error_trans"],
        "collision_steps": metrics["collision_steps"],
    }
    return frame, info


def summarise(name: str, episodes: list[tuple[pd.DataFrame, dict]]) -> dict[str, float | str]:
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


def main(argv: list[str] | None = None) -> int:
    parser = StudyArgumentParser(
        prog="python -m studies.bench_nlp", description=__doc__.splitlines()[0]
    )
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
    args = parser.parse_args(argv)
    if args.repeats < 1:
        parser.error(f"--repeats must be at least 1, got {args.repeats}")
    try:
        check_controllers(args.controllers)
    except UsageError as exc:
        parser.error(str(exc))
    try:
        scen = load_scenario(args.scenario)
    except ValueError as exc:
        parser.error(str(exc))
    noise = scen.noise_for(args.noise)
    variants = [(name, False) for name in args.controllers]
    if not args.no_sx:
        variants += [(name, True) for name in args.controllers if name != REBUILD]
    episodes: dict[tuple[str, bool], list[tuple[pd.DataFrame, dict]]] = {v: [] for v in variants}
    # Round-robin, so that a slow spell of this shared machine hits every entry alike.
    for _ in range(args.repeats):
        for name, sx in variants:
            episodes[(name, sx)].append(episode(name, args.seed, noise, sx, scen))
    rows = [
        summarise(name + (" (sx)" if sx else ""), runs) for (name, sx), runs in episodes.items()
    ]
    table = pd.DataFrame(rows).set_index("controller")
    if REBUILD in table.index:
        table["rebuild_over_this"] = table.loc[REBUILD, "median_ms"] / table["median_ms"]
    with pd.option_context("display.width", 200, "display.max_columns", 30):
        print(
            f"scenario {scen.name}, plant noise scale {scen.noise_scale:g}"
            + ("" if scen.name == "course" else "; the targets are set on the course problem")
        )
        print(
            f"seed {args.seed}, noise {noise}, {scen.problem.n_steps} steps x {args.repeats} "
            "episodes per controller, interleaved; times in ms (each episode's step 0 apart)"
        )
        print(table.T.to_string(float_format=lambda v: f"{v:.4g}"))
    for line in target_lines(table):
        print(line)
    return 0


def _verdict(value: float, limit: float, at_most: bool = True) -> str:
    met = value <= limit if at_most else value >= limit
    return "met" if met else "MISSED"


def target_lines(table: pd.DataFrame) -> list[str]:
    """The issue's targets against the registered entries' figures in ``table``."""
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
    # Issue 17: the step down to the solver's floor; beside each, this run's SX row.
    for name, limit in TARGETS_17.items():
        if name not in table.index:
            continue
        median = float(table.loc[name, "median_ms"])
        verdict = _verdict(median, limit)
        line = f"target (issue 17) {name}: median {median:.3f} <= {limit:g} ({verdict})"
        sx = f"{name} (sx)"
        if sx in table.index:
            base = float(table.loc[sx, "median_ms"])
            line += f"; same-run {sx} {base:.3f} ms, ratio {median / base:.2f}"
        lines.append(line)
    return lines


if __name__ == "__main__":
    sys.exit(main())
