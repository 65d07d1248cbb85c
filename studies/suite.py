"""The scenario suite: every controller on every scenario of a suite, scored as
qpbenchmark scores QP solvers over a test set.

```bash
python -m studies.suite                                   # standard suite, seeds 0-4
python -m studies.suite --quick                           # 1 seed, 40 steps, quick-tagged
python -m studies.suite --scenarios course ref-square my.toml --controllers nlp-ipopt rti-osqp
```

For each (controller, scenario) the runs over the seeds give a *success rate* (episodes
with no collision, no failed step and no run failure), the mean aligned error and the
median / p95 step time. The aggregate, per controller:

* its success rate over all its episodes;
* the **shifted geometric mean over scenarios** of its aligned error *relative to the
  best controller on that scenario* (``r = e / e_best``), ``SGM = prod(r + s)^(1/n) - s``
  with shift ``s = ERROR_SHIFT``; the same for the median and the p95 step time with
  ``s = TIME_SHIFT`` (qpbenchmark's shift for its runtime ratios). A scenario where every
  run of the controller failed counts with the worst ratio any controller had there.

A controller that cannot take a scenario by design (GPI's time-periodic MDP on a
reference that never repeats) is *skipped* there with its reason, never counted as a
failure of the method. Everything goes to its own study folder (``<out>/suite-<suite>/``):
the run and step tables, ``per_scenario.csv``, ``aggregate.csv``, ``scenarios.csv``,
``skipped.csv``, a heat map, a sheet of trajectory thumbnails and ``suite.md``.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

import mpc_zoo.controllers as controllers
from mpc_zoo.fileio import replaced_atomically
from mpc_zoo.model import reference
from mpc_zoo.scenarios import (
    DEFAULT_SUITE,
    QUICK_TAG,
    Scenario,
    ScenarioError,
    load_scenario,
    suite_scenarios,
    suites,
)
from mpc_zoo.simulate import NOISE_MODES
from studies.cli import (
    StudyArgumentParser,
    UsageError,
    add_execution_arguments,
    add_folder_arguments,
    check_before_running,
    check_controllers,
    check_name,
    configure_logging,
    failure_verdict,
    interrupted,
    open_folder,
    parse_controller_settings,
    preset_receivers,
    resolve_executor,
    seeds_from_arg,
    split_names,
)
from studies.runner import RUN_OK, RunStore, RunTask, StudyConfig, freeze_settings, run_tasks

KIND = "suite"
DEFAULT_SEEDS = tuple(range(5))
QUICK_SEEDS = (0,)
QUICK_STEPS = 40
ERROR_SHIFT = 1.0
"""Shift of the shifted geometric mean of aligned-error ratios (ratios are >= 1)."""
TIME_SHIFT = 10.0
"""Shift of the shifted geometric mean of step-time ratios (qpbenchmark's value)."""
PERIODIC_FAMILIES = ("gpi",)
"""Families whose controllers need a periodic reference (a time-periodic MDP)."""
COMMAND = ("python", "-m", "studies.suite")

PER_SCENARIO_FILE = "per_scenario.csv"
AGGREGATE_FILE = "aggregate.csv"
SCENARIOS_FILE = "scenarios.csv"
SKIPPED_FILE = "skipped.csv"
REPORT_FILE = "suite.md"
HEATMAP_STEM = "heatmap"
THUMBNAILS_STEM = "thumbnails"


# -- planning ----------------------------------------------------------------------------
@dataclass(frozen=True)
class Skip:
    """A (controller, scenario) pair not run, and why."""

    controller: str
    scenario: str
    reason: str


@dataclass(frozen=True)
class SuitePlan:
    """What a suite study runs: its scenarios, the runs, and the pairs it skips."""

    config: StudyConfig
    suite: str
    scenarios: tuple[Scenario, ...]
    tasks: tuple[RunTask, ...]
    skipped: tuple[Skip, ...]

    def identity(self) -> dict[str, Any]:
        """What makes two suite studies the same (for the folder's manifest)."""
        return {
            "suite": self.suite,
            "scenarios": {s.name: s.to_dict() for s in self.scenarios},
            "skipped": [(s.controller, s.scenario) for s in self.skipped],
        }


def skip_reason(controller: str, scenario: Scenario) -> str:
    """Why ``controller`` cannot take ``scenario`` by design; "" when it can."""
    family = controllers.spec(controller).family
    if family in PERIODIC_FAMILIES and not scenario.periodic:
        return (
            f"{family} solves a time-periodic MDP and this reference never repeats "
            "(no period in steps)"
        )
    return ""


def plan_suite(config: StudyConfig, scenarios: Sequence[Scenario], suite: str) -> SuitePlan:
    """Every run: scenarios outermost (in order), then controllers, then seeds."""
    names = config.controller_names()
    tasks: list[RunTask] = []
    skipped: list[Skip] = []
    seen: set[str] = set()
    for scen in scenarios:
        if scen.name in seen:
            raise UsageError(f"scenario name {scen.name!r} appears twice in this suite")
        seen.add(scen.name)
        for name in names:
            reason = skip_reason(name, scen)
            if reason:
                skipped.append(Skip(name, scen.name, reason))
                continue
            settings = freeze_settings(config.controller_settings(name))
            tasks += [
                RunTask(
                    spec=controllers.spec(name),
                    settings=settings,
                    scenario=scen.name,
                    problem=scen.problem,
                    noise_mode=scen.noise_mode or config.noise_mode,
                    noise_scale=scen.noise_scale,
                    seed=seed,
                    n_steps=config.n_steps,
                    with_steps=config.write_steps,
                )
                for seed in config.seeds
            ]
    return SuitePlan(config, suite, tuple(scenarios), tuple(tasks), tuple(skipped))


# -- scoring -----------------------------------------------------------------------------
def shifted_geometric_mean(values: Sequence[float] | np.ndarray, shift: float) -> float:
    """``prod(v + shift)^(1/n) - shift``; NaN for no values."""
    arr = np.asarray(values, dtype=float)
    if arr.size == 0:
        return math.nan
    return float(np.exp(np.mean(np.log(arr + shift))) - shift)


def per_scenario_table(runs: pd.DataFrame, skipped: Sequence[Skip] = ()) -> pd.DataFrame:
    """One row per (scenario, controller): runs, successes, mean aligned error, safety,
    median and p95 step time (ms, the median over the seeds), the ratios to the best
    controller on the scenario, and for skipped pairs the reason."""
    rows: list[dict[str, Any]] = []
    for (scen, name), group in runs.groupby(["scenario", "controller"], sort=False):
        ok = group[group["status"] == RUN_OK]
        collisions = ok["collision_steps"].astype(float)
        failed_steps = ok["n_failed"].astype(float)
        success = (collisions == 0) & (failed_steps == 0)
        rows.append(
            {
                "scenario": scen,
                "controller": name,
                "runs": len(group),
                "run_failures": int((group["status"] != RUN_OK).sum()),
                "successes": int(success.sum()),
                "success_rate": float(success.sum()) / len(group),
                "aligned_error": float(ok["aligned_error_trans"].mean()) if len(ok) else math.nan,
                "aligned_error_std": float(ok["aligned_error_trans"].std(ddof=1))
                if len(ok) > 1
                else math.nan,
                "collision_steps": int(collisions.sum()),
                "failed_steps": int(failed_steps.sum()),
                "step_median_ms": 1e3 * float(ok["step_time_median"].median())
                if len(ok)
                else math.nan,
                "step_p95_ms": 1e3 * float(ok["step_time_p95"].median()) if len(ok) else math.nan,
                "first_error": str(group.loc[group["status"] != RUN_OK, "error"].iloc[0])
                if (group["status"] != RUN_OK).any()
                else "",
                "skipped": "",
            }
        )
    rows += [
        {"scenario": s.scenario, "controller": s.controller, "runs": 0, "skipped": s.reason}
        for s in skipped
    ]
    table = pd.DataFrame(rows)
    if table.empty:
        return table
    for column, ratio in (
        ("aligned_error", "error_ratio"),
        ("step_median_ms", "step_median_ratio"),
        ("step_p95_ms", "step_p95_ratio"),
    ):
        best = table.groupby("scenario")[column].transform("min")
        table[ratio] = table[column] / best
    return table


def aggregate_table(per_scenario: pd.DataFrame, order: Sequence[str] | None = None) -> pd.DataFrame:
    """Per controller: success rate over its episodes and the shifted geometric means of
    its ratios to the best over scenarios (a scenario with no successful run counts with
    the worst ratio seen there; skipped scenarios do not count)."""
    rows = []
    scored = per_scenario[per_scenario["skipped"] == ""]
    worst = {
        column: scored.groupby("scenario")[column].max()
        for column in ("error_ratio", "step_median_ratio", "step_p95_ratio")
    }
    names = list(order) if order is not None else list(dict.fromkeys(per_scenario["controller"]))
    for name in names:
        mine = scored[scored["controller"] == name]
        skipped = per_scenario[
            (per_scenario["controller"] == name) & (per_scenario["skipped"] != "")
        ]
        runs = int(mine["runs"].sum())
        row: dict[str, Any] = {
            "controller": name,
            "family": controllers.spec(name).family if name in controllers.registered() else "",
            "scenarios": len(mine),
            "skipped": len(skipped),
            "runs": runs,
            "success_rate": float(mine["successes"].sum()) / runs if runs else math.nan,
        }
        for column, shift in (
            ("error_ratio", ERROR_SHIFT),
            ("step_median_ratio", TIME_SHIFT),
            ("step_p95_ratio", TIME_SHIFT),
        ):
            values = mine.set_index("scenario")[column]
            filled = values.fillna(worst[column].reindex(values.index))
            row[f"{column}_sgm"] = shifted_geometric_mean(filled.dropna().to_numpy(), shift)
        rows.append(row)
    return pd.DataFrame(rows)


def scenario_table(scenarios: Sequence[Scenario], n_steps: int | None) -> pd.DataFrame:
    """One row per scenario: what it is."""
    return pd.DataFrame(
        [
            {
                "scenario": s.name,
                "reference": s.problem.reference.kind,
                "period_steps": s.problem.reference_period,
                "obstacles": len(s.problem.obstacles),
                "dt": s.problem.dt,
                "n_steps": s.problem.n_steps if n_steps is None else n_steps,
                "noise_scale": s.noise_scale,
                "sigma_xy": s.problem.sigma[0],
                "noise_mode": s.noise_mode or "",
                "description": s.description,
            }
            for s in scenarios
        ]
    )


# -- figures -----------------------------------------------------------------------------
def plot_heatmap(per_scenario: pd.DataFrame, order: Sequence[str], path: Path) -> Path:
    """Controllers x scenarios, colour = aligned-error ratio to the best (log scale);
    x marks a collision or a failed step/run, grey hatching a skipped pair."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    scenarios = list(dict.fromkeys(per_scenario["scenario"]))
    table = per_scenario.set_index(["controller", "scenario"])
    ratios = np.full((len(order), len(scenarios)), np.nan)
    for i, name in enumerate(order):
        for j, scen in enumerate(scenarios):
            if (name, scen) in table.index:
                ratios[i, j] = table.loc[(name, scen), "error_ratio"]
    finite = ratios[np.isfinite(ratios)]
    vmax = max(2.0, float(finite.max())) if finite.size else 2.0
    fig, ax = plt.subplots(
        figsize=(max(6.0, 0.32 * len(scenarios) + 2.5), max(3.0, 0.32 * len(order) + 1.8))
    )
    ax.set_facecolor("0.9")
    image = ax.imshow(
        np.ma.masked_invalid(ratios), cmap="viridis_r", norm=LogNorm(1.0, vmax), aspect="auto"
    )
    for i, name in enumerate(order):
        for j, scen in enumerate(scenarios):
            if (name, scen) not in table.index:
                continue
            row = table.loc[(name, scen)]
            if row["skipped"]:
                ax.add_patch(
                    plt.Rectangle(
                        (j - 0.5, i - 0.5), 1, 1, fill=False, hatch="///", ec="0.55", lw=0
                    )
                )
                continue
            if math.isfinite(ratios[i, j]):
                dark = ratios[i, j] > math.sqrt(vmax)  # the dark end of viridis_r
                ax.text(
                    j,
                    i + 0.3,
                    f"{ratios[i, j]:.2g}",
                    ha="center",
                    va="center",
                    fontsize=5,
                    color="white" if dark else "black",
                )
            if row["collision_steps"] > 0 or row["failed_steps"] > 0 or row["run_failures"] > 0:
                ax.plot(j, i - 0.1, marker="x", color="red", markersize=6, mew=1.6)
    ax.set_xticks(range(len(scenarios)), scenarios, rotation=70, ha="right", fontsize=7)
    ax.set_yticks(range(len(order)), list(order), fontsize=8)
    ax.set_xlabel("scenario")
    ax.set_ylabel("controller")
    bar = fig.colorbar(image, ax=ax, fraction=0.03, pad=0.01)
    bar.set_label("aligned error / best [-]")
    ax.set_title(
        "Aligned error relative to the best controller on each scenario\n"
        "x: a collision or a failed step or run; hatched: skipped by design",
        fontsize=8,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def representatives(order: Sequence[str]) -> list[str]:
    """The first controller of each family, in study order (the thumbnails' lines)."""
    chosen: dict[str, str] = {}
    for name in order:
        family = controllers.spec(name).family if name in controllers.registered() else name
        chosen.setdefault(family, name)
    return list(chosen.values())


def plot_thumbnails(
    steps: pd.DataFrame,
    scenarios: Sequence[Scenario],
    order: Sequence[str],
    seed: int,
    path: Path,
    n_steps: int | None = None,
) -> Path:
    """One small map per scenario: obstacles, the reference over the episode, and the
    path of one representative controller per family on ``seed``."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle

    lines = representatives(order)
    colours = {name: plt.get_cmap("tab10")(i % 10) for i, name in enumerate(lines)}
    columns = min(6, len(scenarios))
    rows = math.ceil(len(scenarios) / columns)
    fig, axes = plt.subplots(
        rows, columns, figsize=(2.1 * columns, 2.2 * rows + 0.6), squeeze=False
    )
    seed_steps = steps[steps["seed"] == seed] if not steps.empty else steps
    for ax, scen in zip(axes.ravel(), scenarios, strict=False):
        problem = scen.problem
        length = problem.n_steps if n_steps is None else n_steps
        for obstacle in problem.obstacles:
            ax.add_patch(Circle(obstacle.center, obstacle.radius, fc="0.75", ec="0.3", lw=0.5))
        ref = reference(problem, np.arange(length + 1))
        ax.plot(ref[:, 0], ref[:, 1], ls="--", lw=0.6, color="0.4")
        mine = (
            seed_steps[seed_steps["scenario"] == scen.name] if not seed_steps.empty else seed_steps
        )
        for name in lines:
            run = mine[mine["controller"] == name] if not mine.empty else mine
            if not run.empty:
                ax.plot(run["next_x"], run["next_y"], lw=0.8, color=colours[name])
        ax.plot(*problem.x0[:2], marker="o", ms=3, color="black")
        (x0, y0), (x1, y1) = problem.map_min, problem.map_max
        ax.set_xlim(x0, x1)
        ax.set_ylim(y0, y1)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(scen.name, fontsize=7)
    for ax in axes.ravel()[len(scenarios) :]:
        ax.axis("off")
    handles = [plt.Line2D([], [], color=colours[n], lw=1.2, label=n) for n in lines]
    handles.append(plt.Line2D([], [], color="0.4", ls="--", lw=0.8, label="reference"))
    fig.legend(handles=handles, loc="lower center", ncol=min(len(handles), 6), fontsize=7)
    fig.suptitle(f"Closed-loop paths, seed {seed} (each panel spans its map)", fontsize=9)
    fig.tight_layout(rect=(0, 0.05, 1, 0.97))
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


# -- report ------------------------------------------------------------------------------
def _number(value: Any, digits: int = 2) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def _markdown(frame: pd.DataFrame, columns: Sequence[tuple[str, str, int]]) -> list[str]:
    header = "| " + " | ".join(title for _, title, _ in columns) + " |"
    rule = "| " + " | ".join("---" for _ in columns) + " |"
    body = [
        "| "
        + " | ".join(_number(row[c], d) if d >= 0 else f"`{row[c]}`" for c, _, d in columns)
        + " |"
        for _, row in frame.iterrows()
    ]
    return [header, rule, *body]


AGGREGATE_COLUMNS = (
    ("controller", "controller", -1),
    ("family", "family", 0),
    ("success_rate", "success rate", 2),
    ("error_ratio_sgm", f"aligned error / best (SGM, shift {ERROR_SHIFT:g})", 2),
    ("step_median_ratio_sgm", f"median step time / best (SGM, shift {TIME_SHIFT:g})", 2),
    ("step_p95_ratio_sgm", f"p95 step time / best (SGM, shift {TIME_SHIFT:g})", 2),
    ("scenarios", "scenarios", 0),
    ("skipped", "skipped", 0),
)
SCENARIO_COLUMNS = (
    ("controller", "controller", -1),
    ("success_rate", "success", 2),
    ("aligned_error", "aligned error", 1),
    ("aligned_error_std", "± std", 1),
    ("error_ratio", "/ best", 2),
    ("collision_steps", "collision steps", 0),
    ("failed_steps", "failed steps", 0),
    ("run_failures", "failed runs", 0),
    ("step_median_ms", "step median [ms]", 3),
    ("step_p95_ms", "step p95 [ms]", 3),
)


def write_report(
    path: Path,
    plan: SuitePlan,
    per_scenario: pd.DataFrame,
    aggregate: pd.DataFrame,
    figures: dict[str, Path],
    elapsed_s: float,
    command_line: Sequence[str],
) -> Path:
    config = plan.config
    length = (
        "each scenario's own episode length"
        if config.n_steps is None
        else f"{config.n_steps} steps per episode"
    )
    lines = [
        f"# mpc_zoo scenario suite `{plan.suite}`",
        "",
        f"Command: `{' '.join(command_line)}`",
        "",
        f"{len(plan.scenarios)} scenarios, seeds {', '.join(map(str, config.seeds))}, "
        f"{length}, "
        f"noise mode `{config.noise_mode}` unless a scenario fixes its own; "
        f"{len(plan.tasks)} runs, {len(plan.skipped)} controller/scenario pairs skipped; "
        f"{elapsed_s:.0f} s with executor `{config.executor}` ({config.jobs} job(s)).",
        "",
        "## Aggregate",
        "",
        "Success: an episode with no collision, no failed step and no failed run. Ratios are "
        "to the best controller on each scenario (aligned error; median and p95 step time, "
        "each the median over the seeds), combined over scenarios by the shifted geometric "
        "mean `SGM = prod(r + s)^(1/n) - s` with the shift `s` in the header. A scenario on "
        "which every run of a controller failed counts with the worst ratio seen there; "
        "skipped pairs do not count. Timings are wall-clock on a shared machine.",
        "",
        *_markdown(aggregate, AGGREGATE_COLUMNS),
        "",
    ]
    for title, figure in figures.items():
        lines += [f"![{title}]({figure.name})", ""]
    if plan.skipped:
        lines += ["## Skipped (by design, not failures)", ""]
        lines += [f"- `{s.controller}` on `{s.scenario}`: {s.reason}" for s in plan.skipped]
        lines.append("")
    lines += ["## Per scenario", ""]
    descriptions = {s.name: s for s in plan.scenarios}
    for scen, table in per_scenario[per_scenario["skipped"] == ""].groupby("scenario", sort=False):
        info = descriptions[str(scen)]
        lines += [
            f"### `{scen}`",
            "",
            f"{info.description} (reference `{info.problem.reference.kind}`, "
            f"{len(info.problem.obstacles)} obstacle(s), dt {info.problem.dt:g} s, "
            f"plant noise x{info.noise_scale:g}).",
            "",
            *_markdown(table, SCENARIO_COLUMNS),
            "",
        ]
        failed = table[table["first_error"] != ""]
        lines += [
            f"- `{r.controller}` failed runs, first: {r.first_error}" for r in failed.itertuples()
        ]
        if not failed.empty:
            lines.append("")
    with replaced_atomically(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


# -- command line ------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    parser = StudyArgumentParser(
        prog="python -m studies.suite",
        description="Every controller on every scenario of a suite, scored over the suite.",
    )
    parser.add_argument(
        "--suite", default=DEFAULT_SUITE, help=f"built-in suite (default {DEFAULT_SUITE})"
    )
    parser.add_argument(
        "--scenarios",
        nargs="+",
        metavar="NAME_OR_PATH",
        default=None,
        help="run these scenarios instead of the whole suite (built-in names or TOML files)",
    )
    parser.add_argument(
        "--controllers",
        nargs="+",
        metavar="NAME",
        help="controllers (space or comma separated; default: every available one)",
    )
    parser.add_argument("--seeds", default=None, help="seeds, e.g. 0-4 or 3,5,8 (default 0-4)")
    parser.add_argument("--noise", default="crn", choices=NOISE_MODES, help="noise mode")
    parser.add_argument(
        "--steps", type=int, default=None, help="episode length (default: each scenario's)"
    )
    parser.add_argument(
        "--quick",
        action="store_true",
        help=f"smoke run: seed {QUICK_SEEDS[0]}, {QUICK_STEPS} steps, the scenarios tagged "
        f"{QUICK_TAG!r} (all when none is), in its own folder (<name>-quick)",
    )
    parser.add_argument(
        "--set", nargs="+", default=[], metavar="CONTROLLER:KEY=VALUE", help="controller settings"
    )
    parser.add_argument(
        "--preset", default=None, help="settings preset for every family that knows it"
    )
    parser.add_argument("--no-plots", action="store_true", help="tables and report only")
    parser.add_argument("--list", action="store_true", help="list the suite's scenarios")
    add_folder_arguments(parser, default_name="suite-<suite>")
    add_execution_arguments(parser)
    return parser


def selected_scenarios(args: argparse.Namespace) -> list[Scenario]:
    try:
        if args.scenarios:
            return [load_scenario(name) for name in args.scenarios]
        scenarios = suite_scenarios(args.suite)
    except ScenarioError as exc:
        raise UsageError(str(exc)) from None
    if args.quick:  # the smoke run: one scenario per varied dimension, where tagged
        tagged = [s for s in scenarios if QUICK_TAG in s.tags]
        return tagged or scenarios
    return scenarios


def plan_from_args(args: argparse.Namespace) -> SuitePlan:
    if args.suite not in suites():
        raise UsageError(f"--suite {args.suite!r}: suites: {', '.join(suites())}")
    scenarios = selected_scenarios(args)
    names = split_names(args.controllers)
    if names is not None:
        check_controllers(names)
    elif not controllers.available():
        raise UsageError("no controller is available here")
    chosen = names if names is not None else controllers.available()
    preset_receivers(chosen, args.preset)
    settings = parse_controller_settings(args.set, allowed=chosen)
    seeds = seeds_from_arg(args.seeds) if args.seeds is not None else None
    if seeds is None:
        seeds = list(QUICK_SEEDS if args.quick else DEFAULT_SEEDS)
    n_steps = args.steps if args.steps is not None else (QUICK_STEPS if args.quick else None)
    name = args.name or f"{KIND}-{args.suite if not args.scenarios else 'custom'}"
    if args.noise != "crn" and args.name is None:
        name += f"-{args.noise}-noise"
    if args.quick and args.name is None:
        name += "-quick"
    try:
        config = StudyConfig(
            controllers=tuple(names) if names is not None else None,
            seeds=tuple(seeds),
            noise_mode=args.noise,
            n_steps=n_steps,
            settings=settings,
            preset=args.preset,
            executor=resolve_executor(args.executor, args.jobs),
            jobs=args.jobs,
            out_dir=args.out,
            name=check_name(name),
            kind=KIND,
            run_timeout_s=args.run_timeout,
            dask_scheduler=args.dask_scheduler,
        )
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    return plan_suite(config, scenarios, args.suite if not args.scenarios else "custom")


def listing(suite: str) -> str:
    lines = [f"suite {suite}:"]
    lines += [f"    {s.name:24s} {s.description}" for s in suite_scenarios(suite)]
    return "\n".join(lines)


def write_outputs(
    plan: SuitePlan,
    runs: pd.DataFrame,
    steps: pd.DataFrame,
    out_dir: Path,
    elapsed_s: float,
    command_line: Sequence[str],
    make_plots: bool = True,
) -> dict[str, Path]:
    """The tables, figures and report of a finished suite study."""
    order = list(plan.config.controller_names())
    per_scenario = per_scenario_table(runs, plan.skipped)
    aggregate = aggregate_table(per_scenario, order)
    written = {
        "per_scenario": out_dir / PER_SCENARIO_FILE,
        "aggregate": out_dir / AGGREGATE_FILE,
        "scenarios": out_dir / SCENARIOS_FILE,
        "skipped": out_dir / SKIPPED_FILE,
    }
    per_scenario.to_csv(written["per_scenario"], index=False)
    aggregate.to_csv(written["aggregate"], index=False)
    scenario_table(plan.scenarios, plan.config.n_steps).to_csv(written["scenarios"], index=False)
    pd.DataFrame(
        [vars(s) for s in plan.skipped], columns=["controller", "scenario", "reason"]
    ).to_csv(written["skipped"], index=False)
    figures: dict[str, Path] = {}
    if make_plots and not per_scenario.empty:
        figures["Aligned error relative to the best, per scenario"] = plot_heatmap(
            per_scenario, order, out_dir / f"{HEATMAP_STEM}.png"
        )
        if not steps.empty:
            seed = int(plan.config.seeds[0])
            figures[f"Trajectories, seed {seed}"] = plot_thumbnails(
                steps,
                plan.scenarios,
                order,
                seed,
                out_dir / f"{THUMBNAILS_STEM}.png",
                plan.config.n_steps,
            )
    written.update({f"figure:{k}": v for k, v in figures.items()})
    written["report"] = write_report(
        out_dir / REPORT_FILE, plan, per_scenario, aggregate, figures, elapsed_s, command_line
    )
    return written


def main(argv: Sequence[str] | None = None) -> int:
    configure_logging()
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.list:
        try:
            print(listing(args.suite))
        except ScenarioError as exc:
            parser.error(str(exc))
        return 0
    try:
        plan = plan_from_args(args)
        config = plan.config
        check_before_running(config, plan.tasks)
        folder = open_folder(
            config, resume=args.resume, force=args.force, extra_identity=plan.identity()
        )
    except UsageError as exc:
        parser.error(str(exc))  # one line, exit 2
    except KeyboardInterrupt:
        return interrupted(None)
    start = time.perf_counter()
    store = RunStore(folder.partial, write_steps=config.write_steps)
    try:
        runs, steps, _, n_new = run_tasks(
            list(plan.tasks), config, store=store, resume=args.resume, progress=True
        )
        written = write_outputs(
            plan,
            runs,
            steps,
            folder.partial,
            time.perf_counter() - start,
            [*COMMAND, *(sys.argv[1:] if argv is None else argv)],
            make_plots=not args.no_plots,
        )
    except KeyboardInterrupt:
        return interrupted(store)
    published = folder.publish()
    print(
        f"{len(runs)} runs ({n_new} new) over {len(plan.scenarios)} scenarios, "
        f"{len(plan.skipped)} pairs skipped, in {time.perf_counter() - start:.1f} s; "
        f"report {published / written['report'].name}"
    )
    return failure_verdict(runs) if len(runs) else 0


if __name__ == "__main__":
    sys.exit(main())
