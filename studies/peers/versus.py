"""Each peer toolkit next to the project's controller of the same method, in one run.

Pairs (peer, project): do-mpc and rockit with IPOPT against ``nlp-ipopt``, rockit with
FATROP against ``nlp-fatrop``, acados SQP_RTI against ``rti-osqp`` (at its real-time QP
tolerance and at 1e-7) and acados SQP against ``sqp-osqp``. Timing: full episodes at one
seed (10 by default), ``repeats`` per controller, run round-robin over all the
controllers so that the machine's slow spells hit all alike; the median step time pools
every step but each episode's first (cold) one. Accuracy: the aligned tracking error
over ``accuracy_seeds`` (one episode each). Ratios are project / peer (below 1: the
project is faster). The targets: ``nlp-ipopt`` at most 0.4x ``peer-dompc`` and
``peer-rockit-ipopt``, ``nlp-fatrop`` at most 0.5x ``peer-rockit-fatrop``, ``rti-osqp``
at most 0.8x ``peer-acados-rti``, each at equal or lower aligned error.

    python -m studies.peers.versus                       # seed 10, seeds 0-9
    python -m studies.peers.versus --repeats 1 --accuracy-seeds 0-2
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

import mpc_zoo.controllers as controllers
from mpc_zoo.controllers.peers.common import PEER_DEFAULT_PRESET
from mpc_zoo.model import FloatArray
from mpc_zoo.simulate import simulate
from studies import catalog
from studies.cli import parse_seeds, parse_value

PAIRS: tuple[tuple[str, str, float | None], ...] = (
    ("peer-dompc", "nlp-ipopt", 0.4),
    ("peer-rockit-ipopt", "nlp-ipopt", 0.4),
    ("peer-rockit-fatrop", "nlp-fatrop", 0.5),
    ("peer-acados-rti", "rti-osqp", 0.8),
    # The same RTI with OSQP solving each QP to 1e-7 rather than its real-time 1e-4:
    # acados' HPIPM is an interior-point method whose 1e-4 is far more accurate than
    # ADMM's, so this row compares the two RTIs at matched QP accuracy.
    ("peer-acados-rti", "rti-osqp qp_tol=1e-7", 0.8),
    ("peer-acados-sqp", "sqp-osqp", None),
)
"""(peer, project counterpart, the most the counterpart's median may be of the peer's).

A counterpart may carry settings after its registered name, ``"name key=value ..."``."""


def label_settings(label: str, preset: str = PEER_DEFAULT_PRESET) -> tuple[str, dict[str, Any]]:
    """The registered controller a row label names and its settings: ``preset``, then the
    label's ``key=value`` settings (``"rti-osqp qp_tol=1e-7"``, read as ``--set`` reads
    them)."""
    name, *assignments = label.split()
    settings: dict[str, Any] = {"preset": preset}
    for assignment in assignments:
        key, _, text = assignment.partition("=")
        settings[key] = parse_value(text)
    return name, settings


def make_labelled(label: str) -> controllers.Controller:
    """The controller a row label names: a registered name, then ``key=value`` settings.

    Every row, peer or project, solves the peers' default problem (``preset`` is
    :data:`~mpc_zoo.controllers.peers.common.PEER_DEFAULT_PRESET` unless the label names
    another): the project's default has a heading-aware margin and hard obstacle rows
    that no peer writes, so its rows would solve another problem."""
    name, settings = label_settings(label)
    return controllers.make(name, **settings)


@dataclass(frozen=True)
class Timing:
    controller: str
    median_ms: float
    p95_ms: float
    solver_reported_median_ms: float
    """The solver's own account of its time (acados' time_tot), NaN where none."""
    setup_s: float
    not_ok_steps: int


def timing(name: str, step_times: list[pd.DataFrame], setups: list[float]) -> Timing:
    warm = pd.concat([frame.iloc[1:] for frame in step_times])
    reported = warm["solver_reported_time"].to_numpy(dtype=float)
    reported = reported[np.isfinite(reported)]
    return Timing(
        controller=name,
        median_ms=1e3 * float(np.median(warm["step_time"])),
        p95_ms=1e3 * float(np.percentile(warm["step_time"], 95)),
        solver_reported_median_ms=1e3 * float(np.median(reported)) if reported.size else math.nan,
        setup_s=float(np.median(setups)),
        not_ok_steps=int(sum((frame["status"] != "ok").sum() for frame in step_times)),
    )


def measure_timing(names: list[str], seed: int, repeats: int) -> dict[str, Timing]:
    """Round-robin episodes at ``seed``: every controller once, ``repeats`` times."""
    frames: dict[str, list[pd.DataFrame]] = {n: [] for n in names}
    setups: dict[str, list[float]] = {n: [] for n in names}
    for _ in range(repeats):
        for name in names:
            ctrl = make_labelled(name)
            frames[name].append(simulate(ctrl, seed=seed).to_frame())
            setups[name].append(ctrl.setup.setup_time)
            close = getattr(ctrl, "close", None)
            if callable(close):  # the acados peer's worker process
                close()
    return {n: timing(n, frames[n], setups[n]) for n in names}


def measure_accuracy(names: list[str], seeds: list[int]) -> dict[str, FloatArray]:
    """The aligned error of each controller at each of ``seeds`` (common random numbers:
    every controller meets the same noise at a seed, so errors compare seed by seed)."""
    out: dict[str, FloatArray] = {}
    for name in names:
        ctrl = make_labelled(name)
        out[name] = np.array(
            [simulate(ctrl, seed=s).metrics()["aligned_error_trans"] for s in seeds]
        )
        close = getattr(ctrl, "close", None)
        if callable(close):
            close()
    return out


def paired_difference(project: FloatArray, peer: FloatArray) -> tuple[float, float]:
    """Mean and standard error of ``project - peer`` over the seeds."""
    diff = project - peer
    sem = float(np.std(diff, ddof=1) / np.sqrt(diff.size)) if diff.size > 1 else math.nan
    return float(np.mean(diff)), sem


EQUAL_SE = 2.0
"""A paired difference above zero by at most this many of its standard errors is
seed-to-seed noise: the project's error counts as equal to the peer's."""


def equal_or_lower(mean: float, sem: float) -> bool:
    """Whether a paired difference ``project - peer`` (its mean and standard error) says
    the project's error is equal or lower: not above zero, or not by more than
    :data:`EQUAL_SE` standard errors."""
    return mean <= 0.0 or (math.isfinite(sem) and mean <= EQUAL_SE * sem)


Pair = tuple[str, str, float | None]


def installed_pairs() -> list[Pair]:
    """The pairs of :data:`PAIRS` both of whose sides are installed here; a line for each
    other one, naming what to install."""
    installed = set(controllers.available())
    pairs = [p for p in PAIRS if p[0] in installed and p[1].split()[0] in installed]
    for peer, project, _ in PAIRS:
        if (peer, project) not in {(p, q) for p, q, _ in pairs}:
            missing = [n for n in (peer, project.split()[0]) if n not in installed]
            hints = "; ".join(f"{n}: {controllers.spec(n).install_hint}" for n in missing)
            print(f"skipped {peer} vs {project}: not installed ({hints})")
    return pairs


def print_timings(
    names: list[str], times: dict[str, Timing], errors: dict[str, FloatArray]
) -> None:
    print(
        "| controller | median [ms] | p95 [ms] | solver's own [ms] | setup [s] | not ok "
        "| aligned error |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for name in names:
        t, e = times[name], errors[name]
        spread = float(np.std(e, ddof=1)) if e.size > 1 else math.nan
        print(
            f"| `{name}` | {t.median_ms:.3f} | {t.p95_ms:.3f} | "
            f"{t.solver_reported_median_ms:.3f} | {t.setup_s:.2f} | {t.not_ok_steps} | "
            f"{np.mean(e):.2f} ± {spread:.2f} |"
        )


def print_pairs(pairs: list[Pair], times: dict[str, Timing], errors: dict[str, FloatArray]) -> None:
    print(
        "\n| project vs peer | time ratio (project / peer) | target "
        "| aligned error, project - peer (paired) |"
    )
    print("| --- | --- | --- | --- |")
    for peer, project, target in pairs:
        ratio = times[project].median_ms / times[peer].median_ms
        mean, sem = paired_difference(errors[project], errors[peer])
        verdict = (
            "-" if target is None else f"<= {target}: {'met' if ratio <= target else 'MISSED'}"
        )
        error_verdict = "equal or lower" if equal_or_lower(mean, sem) else "HIGHER"
        print(
            f"| `{project}` vs `{peer}` | {ratio:.3f} | {verdict} | {mean:+.2f} ± {sem:.2f} "
            f"({error_verdict}) |"
        )


def main(argv: list[str] | None = None) -> int:
    entry = catalog.entry("studies.peers.versus")
    parser = argparse.ArgumentParser(prog=entry.command, description=__doc__.split("\n\n")[0])
    parser.add_argument("--seed", type=int, default=10, help="timing seed (default 10)")
    parser.add_argument("--repeats", type=int, default=2, help="timing episodes per controller")
    parser.add_argument("--accuracy-seeds", default="0-9", help="seeds of the aligned error")
    args = parser.parse_args(argv)
    pairs = installed_pairs()
    names = sorted({n for p in pairs for n in p[:2]})
    times = measure_timing(names, args.seed, args.repeats)
    errors = measure_accuracy(names, parse_seeds(args.accuracy_seeds))
    print(
        f"\nstep time at seed {args.seed} ({args.repeats} episodes each, round-robin, warm "
        f"steps pooled), aligned error over seeds {args.accuracy_seeds}\n"
    )
    print_timings(names, times, errors)
    print_pairs(pairs, times, errors)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
