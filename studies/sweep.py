"""Parameter sweeps: the cartesian product of named settings, over seeds.

    python -m studies.sweep --controllers rti-osqp --grid horizon=5,10,15,20,30 --seeds 0-4
    python -m studies.sweep --controllers rti-osqp ltv-osqp \\
        --grid horizon=5,10,20 --grid noise_scale=0,1,2 --executor dask
    python -m studies.sweep --controllers nlp-ipopt --grid preset=seed,tuned --steps 120

Each ``--grid KEY=V1,V2,...`` names one setting and its values (Python literals; commas
inside brackets stay together, so ``--grid "Q=[[1,0],[0,1]],[[10,0],[0,10]]"`` works).
Every combination of the grids is run for every controller and seed. Keys:

* ``noise_scale``: scales the plant noise (0 = noise off, 2 = doubled), on top of the
  scenario's own scale; controllers keep their model's sigma;
* ``preset``: the CEC settings preset (``seed`` or ``tuned``);
* anything else: a keyword setting of the controllers (for CEC controllers any
  ``mpc_zoo.cec.CECSettings`` field, e.g. ``horizon``, ``terminal_weight``, ``margin``).
  Every grid point is checked against the controllers before the first run: a setting
  a controller does not take, or a value it rejects, stops the sweep (exit 2).

The sweep has its own folder ``<out>/<name>/`` (``--out`` defaults to the git-ignored
``runs/``; the name to ``sweep-<controllers>_<keys>-<scenario>``) holding
``manifest.json``, ``runs.csv`` (one row per run, with a ``variant`` column and one
column per swept setting, appended as runs finish), ``summary.csv`` and the figure
``sweep.png`` / ``.pdf``: aligned error and step time against each swept setting. It is
published only when the sweep has finished; ``--resume`` runs only the missing runs, and
a folder holding another study is refused unless ``--force``. The executors are the
shootout's (serial, process, dask; ``--dask-scheduler tcp://host:port`` for an existing
cluster). ``--plugin MODULE`` imports a module of one's own that registers controllers,
as on every study. Each controller has its colour of the shootout's figures. Exit codes:
0 done, 1 every run failed, 2 bad arguments, 130 interrupted.
"""

from __future__ import annotations

import argparse
import itertools
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

import mpc_zoo.controllers as controllers
from mpc_zoo.simulate import NOISE_MODES
from studies import catalog, cli, plots
from studies.cli import UsageError
from studies.runner import (
    RUN_SCHEMA,
    RunTask,
    StudyConfig,
    StudyResult,
    freeze_settings,
    scenario,
    summarise,
)
from studies.study import Invocation, RunPlan, Study, run_cli

HELP = __doc__
SUMMARY_FILE = "summary.csv"
FIGURE_STEM = "sweep"
SCENARIO_KEYS = ("noise_scale",)
"""Grid keys that change the scenario rather than the controller."""


def split_values(text: str) -> list[str]:
    """Split on commas outside brackets and quotes."""
    parts: list[str] = []
    depth = 0
    quote = ""
    current: list[str] = []
    for char in text:
        if quote:
            quote = "" if char == quote else quote
        elif char in "'\"":
            quote = char
        elif char in "([{":
            depth += 1
        elif char in ")]}":
            depth -= 1
        elif char == "," and depth == 0:
            parts.append("".join(current))
            current = []
            continue
        current.append(char)
    parts.append("".join(current))
    return [p.strip() for p in parts]


def parse_grid(specs: Sequence[str]) -> dict[str, list[Any]]:
    """``["horizon=5,10", "noise_scale=0,1"]`` to ``{"horizon": [5, 10], ...}``."""
    grid: dict[str, list[Any]] = {}
    for spec in specs:
        key, equals, values = spec.partition("=")
        key = key.strip()
        if not equals or not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", key):
            raise UsageError(f"--grid takes KEY=V1,V2,..., got {spec!r}")
        if key in grid:
            raise UsageError(f"--grid {key} given twice")
        if key in RUN_SCHEMA and key not in SCENARIO_KEYS:
            raise UsageError(f"--grid {key}: the name clashes with a column of the run table")
        parsed = [cli.parse_value(v) for v in split_values(values) if v != ""]
        if not parsed:
            raise UsageError(f"--grid {key} has no values")
        if len({repr(v) for v in parsed}) != len(parsed):
            raise UsageError(f"--grid {key} repeats a value: {values}")
        if key == "noise_scale":
            bad = [v for v in parsed if not isinstance(v, int | float) or v < 0]
            if bad:
                raise UsageError(f"--grid noise_scale values must be numbers >= 0, got {bad}")
        grid[key] = parsed
    if not grid:
        raise UsageError("give at least one --grid KEY=V1,V2,...")
    return grid


def column_dtype(values: Sequence[Any]) -> str:
    """The run-table dtype of a swept setting's column."""
    if all(isinstance(v, bool) for v in values):
        return "str"  # booleans read back from CSV as text; keep them text throughout
    if all(isinstance(v, int) and not isinstance(v, bool) for v in values):
        return "int64"
    if all(isinstance(v, int | float) and not isinstance(v, bool) for v in values):
        return "float64"
    return "str"


def _cell(value: Any, dtype: str) -> Any:
    return repr(value) if dtype == "str" and not isinstance(value, str) else value


def variant_label(point: Mapping[str, Any]) -> str:
    return ",".join(f"{k}={v}" if isinstance(v, str) else f"{k}={v!r}" for k, v in point.items())


def sweep_tasks(
    config: StudyConfig, grid: Mapping[str, Sequence[Any]]
) -> tuple[list[RunTask], dict[str, str]]:
    """Every (controller, grid point, seed) run, and the tag columns' schema."""
    scen = scenario(config.scenario)
    noise_mode = scen.noise_for(config.noise_mode)
    dtypes = {k: column_dtype(v) for k, v in grid.items()}
    tag_schema = {"variant": "str", **{k: d for k, d in dtypes.items() if k not in SCENARIO_KEYS}}
    tasks: list[RunTask] = []
    for name in config.controller_names():
        for values in itertools.product(*grid.values()):
            point = dict(zip(grid, values, strict=True))
            settings = config.controller_settings(name)
            settings.update({k: v for k, v in point.items() if k not in SCENARIO_KEYS})
            noise_scale = scen.noise_scale * float(point.get("noise_scale", 1.0))
            swept = [(k, _cell(v, dtypes[k])) for k, v in point.items() if k not in SCENARIO_KEYS]
            tags = (("variant", variant_label(point)), *swept)
            tasks.extend(
                RunTask(
                    spec=controllers.spec(name),
                    settings=freeze_settings(settings),
                    scenario=scen.name,
                    problem=scen.problem,
                    noise_mode=noise_mode,
                    noise_scale=noise_scale,
                    seed=seed,
                    n_steps=config.n_steps,
                    tags=tags,
                    with_steps=False,
                    plugins=config.plugins,
                )
                for seed in config.seeds
            )
    return tasks, tag_schema


def sweep_summary(runs: pd.DataFrame, grid: Mapping[str, Sequence[Any]]) -> pd.DataFrame:
    return summarise(runs, by=["controller", *grid])


def _value_key(value: Any, dtype: str) -> Any:
    """A swept value as its run-table cell compares: numbers as floats, the rest as the
    text the column holds (a list such as a weight matrix is stored as its repr)."""
    cell = _cell(value, dtype)
    return float(cell) if dtype in ("int64", "float64") else str(cell)


def grid_positions(values: Sequence[Any], cells: Sequence[Any]) -> list[int]:
    """The place in the grid ``values`` of each run-table cell of ``cells``; a cell the
    grid does not hold (a hand-edited table) goes after them, in order of appearance."""
    dtype = column_dtype(values)
    places = {_value_key(v, dtype): i for i, v in enumerate(values)}
    positions = []
    for cell in cells:
        key = float(cell) if dtype in ("int64", "float64") else str(cell)
        positions.append(places.setdefault(key, len(places)))
    return positions


def line_markers(name: str) -> list[str]:
    """Markers for the lines of one controller: its own first (the shootout's), then
    the other shapes, one per combination of the other swept settings."""
    own = plots.controller_style(name).marker
    return [own, *(m for m in plots.MARKER_SHAPES if m != own)]


def plot_sweep(
    summary: pd.DataFrame, grid: Mapping[str, Sequence[Any]], out_dir: Path, stem: str
) -> list[Path]:
    """Per swept setting: aligned error (mean +/- std over seeds) and median step time.

    One line per controller and combination of the other swept settings: each
    controller in its colour of every other figure (:func:`studies.plots.controller_style`),
    the combinations of one controller told apart by their markers."""
    table = summary.reset_index()
    keys = list(grid)
    with plt_context():
        import matplotlib.pyplot as plt
        from matplotlib.ticker import LogLocator, NullFormatter, ScalarFormatter

        fig, axes = plt.subplots(2, len(keys), figsize=(4.2 * len(keys), 6.0), squeeze=False)
        for column, key in enumerate(keys):
            values = list(grid[key])
            numeric = column_dtype(values) in ("int64", "float64")
            others = [k for k in keys if k != key]
            lines_of: dict[str, int] = {}
            for group_key, group in table.groupby(["controller", *others], sort=False):
                group_key = group_key if isinstance(group_key, tuple) else (group_key,)
                name = str(group_key[0])
                line = lines_of.get(name, 0)
                lines_of[name] = line + 1
                if group["aligned_error_trans_mean"].isna().all():
                    continue  # every run of this line failed: the summary CSV says why
                label = name + "".join(
                    f", {k}={v}" for k, v in zip(others, group_key[1:], strict=True)
                )
                group = group.assign(_pos=grid_positions(values, list(group[key])))
                group = group.sort_values("_pos")
                x = group[key].to_numpy(dtype=float) if numeric else group["_pos"].to_numpy()
                style = plots.controller_style(name)
                markers = line_markers(name)
                drawn = {
                    **style.marker_kwargs(4.0),
                    "marker": markers[line % len(markers)],
                    "label": label,
                }
                axes[0, column].errorbar(
                    x,
                    group["aligned_error_trans_mean"],
                    yerr=group["aligned_error_trans_std"],
                    capsize=3,
                    **drawn,
                )
                axes[1, column].plot(x, group["step_time_median"] * 1e3, **drawn)
                solve = group["solve_time_median"].to_numpy(dtype=float) * 1e3
                if np.any(solve > plots.TIME_FLOOR_S * 1e3):
                    axes[1, column].plot(x, solve, **{**drawn, "ls": ":", "ms": 3.0, "label": None})
            for row in range(2):
                ax = axes[row, column]
                ax.set_xlabel(plots.setting_label(key))
                if not numeric:
                    ax.set_xticks(range(len(values)), [str(v) for v in values])
            axes[0, column].set_ylabel("aligned position error, sum [m]")
            axes[0, column].set_title(f"error against {key} (bars: std over seeds)")
            axes[1, column].set_ylabel("time per step [ms]")
            axes[1, column].set_yscale("log")
            axes[1, column].yaxis.set_major_locator(LogLocator(base=10.0, subs=(1.0, 2.0, 5.0)))
            axes[1, column].yaxis.set_major_formatter(ScalarFormatter())
            axes[1, column].yaxis.set_minor_formatter(NullFormatter())
            axes[1, column].set_title(
                f"step (solid) and solve (dotted) time vs {key}\n(median over seeds of run medians)"
            )
            axes[0, column].legend(fontsize=7)
        fig.tight_layout()
        return plots.save(fig, out_dir, stem)


def plt_context() -> Any:
    import matplotlib.pyplot as plt

    return plt.rc_context(plots.STYLE)


def default_name(names: Sequence[str], grid: Mapping[str, Any]) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", "-".join(names) + "_" + "-".join(grid))


@dataclass(frozen=True)
class SweepPlan(RunPlan):
    """A sweep's runs: every controller at every grid point, over the seeds."""

    grid: Mapping[str, list[Any]] = field(default_factory=dict)


def plan_from_args(args: argparse.Namespace) -> SweepPlan:
    """The sweep the arguments describe, every grid point checked; a UsageError else."""
    cli.check_numbers(args)
    plugins = cli.load_plugins(args.plugin)  # first: they register the names checked next
    names = cli.split_names(args.controllers) or []
    cli.check_controllers(names)
    grid = parse_grid(args.grid)
    seeds = cli.seeds_from_arg(args.seeds)
    executor = cli.resolve_executor(args.executor, args.jobs)
    settings = cli.parse_controller_settings(args.set, allowed=names, scope="sweep")
    if "preset" not in grid:
        cli.preset_receivers(names, args.preset)
    name = args.name or f"sweep-{default_name(names, grid)}-{args.scenario}"
    config = cli.study_config(
        args,
        controllers=tuple(names),
        seeds=tuple(seeds),
        scenario=args.scenario,
        noise_mode=args.noise,
        n_steps=args.steps,
        settings=settings,
        executor=executor,
        name=cli.check_name(name),
        kind="sweep",
        write_steps=False,
        plugins=plugins,
    )
    tasks, tag_schema = sweep_tasks(config, grid)
    return SweepPlan(config, tuple(tasks), tag_schema, {"grid": grid}, grid)


def build_parser() -> argparse.ArgumentParser:
    return SweepStudy().parser()


class SweepStudy(Study[SweepPlan, StudyResult]):
    """Every combination of the grids, for every controller and seed."""

    entry = catalog.entry("studies.sweep")
    description = HELP
    epilog = None  # the description states them
    raw_help = True

    def add_arguments(self, parser: argparse.ArgumentParser) -> None:
        parser.add_argument(
            "--controllers", nargs="+", required=True, metavar="NAME", help="controllers to sweep"
        )
        cli.add_plugin_argument(parser)
        parser.add_argument(
            "--grid",
            action="append",
            default=[],
            metavar="KEY=V1,V2,...",
            help="a swept setting and its values (repeat for a cartesian product)",
        )
        parser.add_argument("--seeds", default="0-4", help="seeds, e.g. 0-4 or 3,5 (default 0-4)")
        cli.add_scenario_argument(parser)
        parser.add_argument("--noise", default="crn", choices=NOISE_MODES, help="noise mode")
        parser.add_argument("--steps", type=int, default=None, help="episode length (default 240)")
        parser.add_argument(
            "--set",
            nargs="+",
            default=[],
            metavar="CONTROLLER:KEY=VALUE",
            help="fixed settings for one controller",
        )
        parser.add_argument("--preset", default=None, help="fixed settings preset (unless swept)")
        cli.add_folder_arguments(parser, default_name="sweep-<controllers>_<keys>-<scenario>")
        cli.add_execution_arguments(parser)
        parser.add_argument("--no-plots", action="store_true")

    def plan(self, args: argparse.Namespace) -> SweepPlan:
        try:
            return plan_from_args(args)
        except ValueError as exc:  # a grid point a controller or the scenario refuses
            raise UsageError(str(exc)) from None

    def schema_tags(self, plan: SweepPlan) -> Mapping[str, str]:
        return plan.tags

    def write(self, plan: SweepPlan, result: StudyResult, call: Invocation) -> dict[str, Path]:
        summary = sweep_summary(result.runs, plan.grid)
        written = {"summary": call.work / SUMMARY_FILE}
        summary.to_csv(written["summary"])
        if not call.args.no_plots and summary["aligned_error_trans_mean"].notna().any():
            written["figure"] = plot_sweep(summary, plan.grid, call.work, FIGURE_STEM)[0]
        return written

    def finish(
        self, plan: SweepPlan, result: StudyResult, call: Invocation, written: Mapping[str, Path]
    ) -> None:
        columns = ["aligned_error_trans_mean", "aligned_error_trans_std", "step_time_median"]
        columns += ["solve_time_median", "collision_steps_total", "failed_runs"]
        shown = sweep_summary(result.runs, plan.grid)[columns].copy()
        for column in ("step_time_median", "solve_time_median"):
            shown[column] *= 1e3
        shown = shown.rename(
            columns={c: f"{c} [ms]" for c in ("step_time_median", "solve_time_median")}
        )
        with pd.option_context("display.width", 200, "display.max_columns", 20):
            print(shown.to_string(float_format=lambda v: f"{v:.4g}"))
        figure = written.get("figure")
        print(
            f"{len(result.runs)} runs ({result.new_runs} new) in {call.elapsed():.1f} s with "
            f"executor {plan.config.executor}; study folder {written['folder']}"
            + (f"; figure {figure}" if figure else "")
        )


def main(argv: Sequence[str] | None = None) -> int:
    return run_cli(SweepStudy(), argv)


if __name__ == "__main__":
    raise SystemExit(main())
