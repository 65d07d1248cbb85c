"""The benchmark table: every benchmark script's log, and its rows as one CSV.

Each script (``studies.bench_qp``, ``bench_nlp``, ``bench_cvxpy``, ``bench_gpi``) runs
as typed, its printed log kept as ``<script>.txt``; ``benchmarks.csv`` holds one row per
timed row of every script, from the values the script printed its tables from
(:func:`studies.publish.capture.recording`):

``benchmark``, ``command``, ``row`` (the script's row name), ``controller`` (the row's
registry controller, or ``gpi preset=NAME`` for an MDP build), ``median_ms``,
``p95_ms``, ``max_ms``, ``baseline`` (the same-run baseline row, "" for none),
``baseline_median_ms``, ``ratio`` (median / the baseline's: below 1 is faster than the
baseline), ``target`` (the script's target for the row, "" for none) and ``met``.
"""

from __future__ import annotations

import importlib
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from types import ModuleType
from typing import Any

import numpy as np
import pandas as pd

from studies.publish.capture import Recorder, printed, recording
from studies.publish.reference import GPI_BENCH_PRESETS, Context, Made, ReferenceStudy, gpi_label
from studies.publish.runs import call_main, own_folder
from studies.report.provenance import command_text

CSV_FILE = "benchmarks.csv"
COLUMNS = (
    "benchmark",
    "command",
    "row",
    "controller",
    "median_ms",
    "p95_ms",
    "max_ms",
    "baseline",
    "baseline_median_ms",
    "ratio",
    "target",
    "met",
)
Rows = list[dict[str, Any]]


@dataclass(frozen=True)
class Benchmark:
    """One benchmark script: its arguments per profile, the functions whose results hold
    its rows, and how they become rows of :data:`COLUMNS`."""

    module: str
    full: tuple[str, ...]
    quick: tuple[str, ...]
    recorded: tuple[str, ...]
    rows: Callable[[Recorder, ModuleType], Rows]

    @property
    def name(self) -> str:
        return self.module.rpartition(".")[2]


def limits(values: Mapping[str, float], targets: Mapping[str, float]) -> tuple[str, bool | None]:
    """``("median <= 0.15 ms; p95 <= 0.3 ms", met)`` for ``targets`` on ``values``."""
    if not targets:
        return "", None
    text = "; ".join(f"{key} <= {limit:g} ms" for key, limit in targets.items())
    return text, all(values[key] <= limit for key, limit in targets.items())


def row(
    row_name: str,
    controller: str,
    stats: Mapping[str, float],
    baseline: str = "",
    baseline_median: float = math.nan,
    targets: Mapping[str, float] | None = None,
) -> dict[str, Any]:
    """A row of :data:`COLUMNS` but the script's columns (``benchmark``, ``command``)."""
    target, met = limits(stats, targets or {})
    ratio = stats["median"] / baseline_median if baseline else math.nan
    return {
        "row": row_name,
        "controller": controller,
        "median_ms": stats["median"],
        "p95_ms": stats.get("p95", math.nan),
        "max_ms": stats.get("max", math.nan),
        "baseline": baseline,
        "baseline_median_ms": baseline_median if baseline else math.nan,
        "ratio": ratio,
        "target": target,
        "met": met,
    }


def ms_stats(seconds: Sequence[float] | np.ndarray) -> dict[str, float]:
    values = 1e3 * np.asarray(seconds, dtype=float)
    return {
        "median": float(np.median(values)),
        "p95": float(np.percentile(values, 95)),
        "max": float(np.max(values)),
    }


# -- each script's rows ---------------------------------------------------------------------
def qp_rows(recorder: Recorder, script: ModuleType) -> Rows:
    table = {r["controller"]: r for r in recorder.results("bench")}
    out = []
    for label, r in table.items():
        stats = {k: r[f"step_{k}"] for k in ("median", "p95", "max")}
        base = table.get(label + script.BASELINE_SUFFIX)
        targets = script.COMPILED_FILL_TARGETS.get(label) or script.TARGETS.get(label)
        out.append(
            row(
                label,
                label.split()[0],
                stats,
                baseline=label + script.BASELINE_SUFFIX if base else "",
                baseline_median=base["step_median"] if base else math.nan,
                targets=targets,
            )
        )
    return out


def nlp_rows(recorder: Recorder, script: ModuleType) -> Rows:
    table = {r["controller"]: r for r in recorder.results("summarise")}
    out = []
    for label, r in table.items():
        stats = {"median": r["median_ms"], "p95": r["p95_ms"], "max": r["max_ms"]}
        sx = f"{label} (sx)"
        target = script.COMPILED_NLP_TARGETS.get(label)
        out.append(
            row(
                label,
                label.split()[0],
                stats,
                baseline=sx if sx in table else "",
                baseline_median=table[sx]["median_ms"] if sx in table else math.nan,
                targets={"median": target} if target is not None else None,
            )
        )
    return out


def cvxpy_rows(recorder: Recorder, script: ModuleType) -> Rows:
    table = {r["backend"]: r for r in recorder.results("bench_one") if "variant" not in r}
    plain = table.get(script.PLAIN_ROW)
    out = []
    for label, r in table.items():
        stats = {k: r[f"step_{k}_ms"] for k in ("median", "p95", "max")}
        fast = label == "ltv-osqp"  # the fast path, against problem.solve in the same run
        out.append(
            row(
                label,
                label.split()[0],
                stats,
                baseline=script.PLAIN_ROW if fast and plain else "",
                baseline_median=plain["step_median_ms"] if fast and plain else math.nan,
                targets={"median": script.TARGET_RESOLVE_MEDIAN_MS} if fast else None,
            )
        )
    if "ltv-osqp" in table:
        first = table["ltv-osqp"]
        compile_ms = first["compile_median_ms"]
        compile_ms = compile_ms if np.isfinite(compile_ms) else first["compile_ms"]
        targets = {"median": script.TARGET_COMPILE_MS}
        out.append(row("ltv-osqp compile", "ltv-osqp", {"median": compile_ms}, targets=targets))
    return out


def gpi_rows(recorder: Recorder, script: ModuleType) -> Rows:
    out = []
    for call in recorder.calls.get("report_builds", []):
        builds: list[dict[str, Any]] = call.args[0]
        for preset in dict.fromkeys(r["preset"] for r in builds):
            mine = [r for r in builds if r["preset"] == preset]
            fast = [r["total_s"] for r in mine if r["solver"] == "fast"]
            previous = [r["total_s"] for r in mine if r["solver"] == "previous"]
            seed_grid = mine[0]["grid"] == script.SEED_GRID
            out.append(
                row(
                    f"gpi build + solve, cold ({preset})",
                    gpi_label(preset),
                    ms_stats(fast),
                    baseline="previous solver" if previous else "",
                    baseline_median=1e3 * float(np.median(previous)) if previous else math.nan,
                    targets={"median": 1e3 * script.TARGET_SEED_GRID_S} if seed_grid else None,
                )
            )
    times: dict[str, list[np.ndarray]] = {}
    for call in recorder.calls.get("lookahead_episode", []):
        times.setdefault(call.args[0], []).append(call.result[0])
    if "fast" in times:
        previous_times = times.get("previous")
        out.append(
            row(
                "gpi-lookahead per step",
                "gpi-lookahead",
                ms_stats(np.concatenate(times["fast"])),
                baseline="per-candidate lookahead (previous)" if previous_times else "",
                baseline_median=ms_stats(np.concatenate(previous_times))["median"]
                if previous_times
                else math.nan,
                targets={"median": script.TARGET_LOOKAHEAD_MS},
            )
        )
    return out


_GPI_PRESETS = ("--presets", *GPI_BENCH_PRESETS)
BENCHMARKS: tuple[Benchmark, ...] = (
    Benchmark("studies.bench_qp", (), ("rti-osqp", "rti-clarabel"), ("bench",), qp_rows),
    Benchmark(
        "studies.bench_nlp",
        (),
        ("--controllers", "nlp-ipopt", "nlp-fatrop", "--repeats", "1", "--no-sx"),
        ("summarise",),
        nlp_rows,
    ),
    Benchmark(
        "studies.bench_cvxpy",
        (),
        ("--backends", "ltv-osqp", "--compiles", "1"),
        ("bench_one",),
        cvxpy_rows,
    ),
    Benchmark(
        "studies.bench_gpi",
        _GPI_PRESETS,
        ("--presets", "seed", "--repeats", "1", "--episodes", "1", "--no-baseline"),
        ("report_builds", "lookahead_episode"),
        gpi_rows,
    ),
)
"""The scripts, in the order they run; full profile: each script's defaults."""


def run_benchmark(benchmark: Benchmark, ctx: Context) -> tuple[str, str, Rows]:
    """Run one script as typed: its command, its printed log and its rows."""
    script = importlib.import_module(benchmark.module)
    argv = list(benchmark.quick if ctx.quick else benchmark.full)
    command = command_text(["python", "-m", benchmark.module, *argv])
    print(f"-- {command}", flush=True)
    with recording(script, *benchmark.recorded) as recorder, printed() as log:
        call_main(script.main, argv, command)
    rows = [
        {"benchmark": benchmark.name, "command": command, **r}
        for r in benchmark.rows(recorder, script)
    ]
    return command, log.getvalue(), rows


def make(study: ReferenceStudy, ctx: Context) -> Made:
    commands = [
        command_text(["python", "-m", b.module, *(b.quick if ctx.quick else b.full)])
        for b in BENCHMARKS
    ]
    with own_folder(study, ctx, {"kind": "benchmarks", "commands": commands}) as folder:
        rows: Rows = []
        for benchmark in BENCHMARKS:
            _, log, script_rows = run_benchmark(benchmark, ctx)
            (folder / f"{benchmark.name}.txt").write_text(log, encoding="utf-8")
            rows += script_rows
        pd.DataFrame(rows, columns=list(COLUMNS)).to_csv(folder / CSV_FILE, index=False)
    return Made(study_command="; ".join(commands))
