"""Time per step of the full-NLP CEC: IPOPT and FATROP built once, against IPOPT rebuilt
every step (as the public course solutions did), all in the same run.

One full episode (240 steps, seed 10, crn noise) per controller::

    python -m studies.bench_nlp
    python -m studies.bench_nlp --seed 10 --controllers nlp-ipopt nlp-fatrop nlp-ipopt-rebuild
    python -m studies.bench_nlp --no-jit     # without the rows compiled to C (jit=True)

Per controller it prints the controller time per step (the interface's ``step_time``:
solve, warm start and Python overhead) as median / p95 / max and the first step apart,
the solver's own time, the one-off build (``setup_time``) or, for the rebuild entry, the
per-step build, the iterations, and the ratio of the rebuild entry's median to each
median. Targets (2-core machine): IPOPT median <= 2 ms, p95 <= 5 ms; FATROP median <=
0.6 ms; IPOPT >= 10x faster than rebuild.
"""

from __future__ import annotations

import argparse
import shutil
import sys

import numpy as np
import pandas as pd

import mpc_zoo.controllers as controllers
from mpc_zoo.simulate import simulate

DEFAULT_CONTROLLERS = ("nlp-ipopt", "nlp-fatrop", "nlp-ipopt-rebuild")
REBUILD = "nlp-ipopt-rebuild"


def bench(name: str, seed: int, noise: str, jit: bool = False) -> dict[str, float | str]:
    """One episode of ``name``; timings in milliseconds."""
    ctrl = controllers.make(name, jit=True) if jit else controllers.make(name)
    setup_ms = 1e3 * ctrl.setup_info.get("setup_time", float("nan"))
    rollout = simulate(ctrl, seed=seed, noise=noise)
    frame = rollout.to_frame()
    step_ms = 1e3 * frame["step_time"].to_numpy()
    solve_ms = 1e3 * frame["solve_time"].to_numpy()
    build_ms = 1e3 * frame["build_time"].to_numpy()
    metrics = rollout.metrics()
    rest = step_ms[1:]  # the first step starts cold; it is reported apart
    return {
        "controller": name + (" (jit)" if jit else ""),
        "first_ms": float(step_ms[0]),
        "median_ms": float(np.median(rest)),
        "p95_ms": float(np.percentile(rest, 95)),
        "max_ms": float(np.max(rest)),
        "solve_median_ms": float(np.median(solve_ms[1:])),
        "build_once_ms": setup_ms if name != REBUILD else 0.0,
        "build_per_step_median_ms": float(np.median(build_ms)),
        "iter_median": float(np.median(frame["iterations"])),
        "iter_max": float(np.max(frame["iterations"])),
        "first_iter": float(frame["iterations"].iloc[0]),
        "n_not_ok": float(metrics["n_fallback"] + metrics["n_failed"]),
        "aligned_error_trans": float(metrics["aligned_error_trans"]),
        "collision_steps": float(metrics["collision_steps"]),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--controllers", nargs="+", default=list(DEFAULT_CONTROLLERS))
    parser.add_argument("--seed", type=int, default=10)
    parser.add_argument("--noise", default="crn")
    parser.add_argument(
        "--no-jit",
        action="store_true",
        help="skip the extra rows with the NLP compiled to C (jit=True, needs gcc)",
    )
    args = parser.parse_args(argv)
    rows = [bench(name, args.seed, args.noise) for name in args.controllers]
    if not args.no_jit and shutil.which("gcc") is not None:
        rows += [
            bench(name, args.seed, args.noise, jit=True)
            for name in args.controllers
            if name != REBUILD
        ]
    table = pd.DataFrame(rows).set_index("controller")
    if REBUILD in table.index:
        table["rebuild_over_this"] = table.loc[REBUILD, "median_ms"] / table["median_ms"]
    with pd.option_context("display.width", 200, "display.max_columns", 30):
        print(f"seed {args.seed}, noise {args.noise}, 240 steps; times in ms (step 0 apart)")
        print(table.T.to_string(float_format=lambda v: f"{v:.4g}"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
