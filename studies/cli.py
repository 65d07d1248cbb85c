"""What every study command line shares: the argument readers, the usage error, the
checks made before the first run and the study folder's life cycle.

A user's mistake is a :class:`UsageError`: the CLIs print it as one line and exit 2,
before any run starts. Exit codes of every study CLI: 0 done (some runs may have
failed: a line says how many), 1 every run failed, 2 bad arguments, 130 interrupted.
"""

from __future__ import annotations

import argparse
import ast
import logging
import os
import re
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NoReturn

import pandas as pd

import mpc_zoo.controllers as controllers
from mpc_zoo.presets import describe_presets
from mpc_zoo.validation import MAX_EPISODE_STEPS, MAX_EPISODES
from studies.runner import (
    DASK_INSTALL_HINT,
    DEFAULT_OUT_ROOT,
    EXECUTORS,
    RUN_FAILED,
    RunStore,
    RunTask,
    SchedulerUnreachable,
    SettingsError,
    StudyConfig,
    StudyFolder,
    StudyFolderError,
    check_scheduler,
    check_settings,
    check_writable,
    dask_available,
    preset_names,
    takes_preset,
)
from studies.runner.folder import OLD_SUFFIX, PARTIAL_SUFFIX
from studies.runner.summary import raised_steps_line

DEFAULT_RUN_TIMEOUT_S = 1800.0


class UsageError(ValueError):
    """Bad command-line input: reported with exit code 2."""


def _seed(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise ValueError(f"{text.strip()!r} is not a seed (write e.g. 0-9 or 3,5,8)") from None


def parse_seeds(text: str) -> list[int]:
    """``"0-19"``, ``"3,5,8"`` or ``"10"`` to a list of seeds; a ValueError that says
    what is wrong (not a number, a reversed range) otherwise."""
    seeds: list[int] = []
    for part in text.split(","):
        if "-" in part.strip()[1:]:
            lo_text, hi_text = part.strip().split("-", 1)
            lo, hi = _seed(lo_text), _seed(hi_text)
            if hi < lo:
                raise ValueError(f"the range {lo}-{hi} is reversed (did you mean {hi}-{lo}?)")
            # Checked before the list is made: a slip such as 0-1000000000 would fill
            # the memory first.
            if len(seeds) + hi - lo + 1 > MAX_EPISODES:
                raise ValueError(f"at most {MAX_EPISODES} seeds, got {len(seeds) + hi - lo + 1}")
            seeds.extend(range(lo, hi + 1))
        else:
            seeds.append(_seed(part))
    if len(seeds) > MAX_EPISODES:
        raise ValueError(f"at most {MAX_EPISODES} seeds, got {len(seeds)}")
    return seeds


def seeds_from_arg(text: str) -> list[int]:
    """``--seeds`` (``0-9``, ``3,5,8``) as a list, or a :class:`UsageError`."""
    try:
        return parse_seeds(text)
    except ValueError as exc:
        raise UsageError(f"--seeds {text}: {exc}") from None


_NON_FINITE = frozenset({"nan", "inf", "infinity"})


def parse_value(text: str) -> Any:
    """A command-line setting's value: a Python literal (``10``, ``0.5``, ``[1, 2]``,
    ``True``) where it reads as one, ``nan`` and ``inf`` (any case and sign) as floats,
    so that the setting's own check names them, else the text itself (``osqp``)."""
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        if text.strip().lower().lstrip("+-") in _NON_FINITE:
            return float(text)
        return text


def parse_settings(pairs: Sequence[str]) -> dict[str, Any]:
    """``["horizon=10", "preset=seed"]`` to ``{"horizon": 10, "preset": "seed"}``."""
    settings: dict[str, Any] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep:
            raise ValueError(f"--set takes key=value, got {pair!r}")
        settings[key] = parse_value(value)
    return settings


def parse_controller_settings(
    pairs: Sequence[str], allowed: Sequence[str] | None = None, scope: str = "study"
) -> dict[str, dict[str, Any]]:
    """``["rti-osqp:horizon=10", ...]`` to ``{"rti-osqp": {"horizon": 10}}``; with
    ``allowed``, a setting for a controller outside it is a :class:`UsageError`."""
    settings: dict[str, dict[str, Any]] = {}
    for pair in pairs:
        target, colon, assignment = pair.partition(":")
        key, equals, value = assignment.partition("=")
        if not colon or not equals or not target or not key:
            raise UsageError(f"--set takes CONTROLLER:KEY=VALUE, got {pair!r}")
        settings.setdefault(target, {})[key] = parse_value(value)
    stray = [n for n in settings if allowed is not None and n not in allowed]
    if stray:
        raise UsageError(f"--set names controller(s) not in this {scope}: {', '.join(stray)}")
    return settings


def split_names(values: Sequence[str] | None, option: str = "--controllers") -> list[str] | None:
    """``--controllers a b,c`` to ``["a", "b", "c"]``; ``None`` when the option was not
    given. Given but naming nothing (``--controllers ""``) is a :class:`UsageError`: an
    empty selection must not read as "every controller"."""
    if values is None:
        return None
    names = [n.strip() for value in values for n in value.split(",") if n.strip()]
    if not names:
        raise UsageError(f"{option}: empty list")
    return names


def check_controllers(names: Sequence[str]) -> None:
    """A :class:`UsageError` unless every name is registered and installed here."""
    known = controllers.registered()
    installed = controllers.available(include_benchmark=True)
    unknown = [n for n in names if n not in known]
    if unknown:
        failures = controllers.plugin_failures()
        broken = f"; plugin(s) that failed to load: {', '.join(failures)}" if failures else ""
        raise UsageError(
            f"unknown controller(s): {', '.join(unknown)}; available: {', '.join(installed)}"
            f"{broken} (a controller of your own: --plugin MODULE)"
        )
    missing = [n for n in names if n not in installed]
    if missing:
        hints = [
            f"{n} ({controllers.spec(n).install_hint or 'a required package is missing'})"
            for n in missing
        ]
        raise UsageError(f"controller(s) not installed here: {'; '.join(hints)}")


def add_plugin_argument(parser: argparse.ArgumentParser) -> None:
    """``--plugin MODULE`` (repeatable), the same on every study that runs controllers."""
    parser.add_argument(
        "--plugin",
        action="append",
        default=[],
        metavar="MODULE",
        help="import MODULE first: a module of yours that registers controllers with "
        "mpc_zoo.controllers.register (its folder on PYTHONPATH); repeat for several",
    )


def load_plugins(modules: Sequence[str]) -> tuple[str, ...]:
    """Import each ``--plugin`` module (registering its controllers); the modules, in
    order and once each, for the study's config. One that cannot be imported is a
    :class:`UsageError` naming it."""
    loaded: list[str] = []
    for module in modules:
        module = module.strip()
        try:
            controllers.load_plugin(module)
        except controllers.PluginError as exc:
            raise UsageError(f"--plugin {module}: {exc.reason}") from None
        loaded.append(module)
    return tuple(dict.fromkeys(loaded))


def resolve_executor(executor: str, jobs: int) -> str:
    """The executor ``--executor`` and ``--jobs`` ask for ("auto": process pool when there
    is more than one job), checked: a bad combination is a :class:`UsageError`."""
    if jobs < 1:
        raise UsageError(f"--jobs must be >= 1, got {jobs}")
    if executor == "auto":
        executor = "process" if jobs > 1 else "serial"
    if executor == "dask" and not dask_available():
        raise UsageError(f"--executor dask needs dask.distributed: `{DASK_INSTALL_HINT}`")
    return executor


def check_numbers(args: argparse.Namespace) -> None:
    """The numeric options every study CLI shares, named as the user typed them (the
    config would name its own fields)."""
    steps = getattr(args, "steps", None)
    if steps is not None and steps < 1:
        raise UsageError(f"--steps must be a positive number of steps, got {steps}")
    if steps is not None and steps > MAX_EPISODE_STEPS:
        raise UsageError(f"--steps must be at most {MAX_EPISODE_STEPS}, got {steps}")
    timeout = getattr(args, "run_timeout", None)
    if timeout is not None and not timeout > 0:
        raise UsageError(f"--run-timeout must be > 0 seconds, got {timeout:g}")


def add_scenario_argument(parser: argparse.ArgumentParser) -> None:
    """``--scenario NAME_OR_PATH``, the same on every study and benchmark."""
    from mpc_zoo.scenarios import builtin_names

    parser.add_argument(
        "--scenario",
        default="course",
        metavar="NAME_OR_PATH",
        help="a built-in scenario name or a TOML file (default %(default)s); built-in: "
        + ", ".join(builtin_names()),
    )


def add_execution_arguments(parser: argparse.ArgumentParser) -> None:
    """The options every study CLI shares: how many runs at once, and where."""
    parser.add_argument(
        "--jobs", type=int, default=os.cpu_count() or 1, help="parallel runs (default: cores)"
    )
    parser.add_argument(
        "--executor",
        default="auto",
        choices=("auto", *EXECUTORS),
        help="auto: process when --jobs > 1, else serial; dask needs " + DASK_INSTALL_HINT,
    )
    parser.add_argument(
        "--dask-scheduler",
        default=None,
        metavar="ADDRESS",
        help="existing dask scheduler, e.g. tcp://host:8786 (default: a LocalCluster)",
    )
    parser.add_argument(
        "--run-timeout",
        type=float,
        default=DEFAULT_RUN_TIMEOUT_S,
        help="seconds after which a dask run is recorded failed (default %(default)g)",
    )


class StudyArgumentParser(argparse.ArgumentParser):
    """An argument parser whose errors are one line (the message and where to look),
    not the usage block: every study CLI speaks in one-line errors."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


class _StderrHandler(logging.Handler):
    """Writes each record as one ``warning:`` line to whatever ``sys.stderr`` is now
    (not the stream of the moment it was made, which a test harness may have closed)."""

    def emit(self, record: logging.LogRecord) -> None:
        print(f"{record.levelname.lower()}: {record.getMessage()}", file=sys.stderr)


def configure_logging() -> None:
    """The runner's warnings (damaged files on resume) and the registry's (a plugin that
    failed to load) as one ``warning:`` line each."""
    for name in ("studies.runner", "mpc_zoo.controllers"):
        logger = logging.getLogger(name)
        if not any(isinstance(h, _StderrHandler) for h in logger.handlers):
            logger.addHandler(_StderrHandler(logging.WARNING))


def add_folder_arguments(parser: argparse.ArgumentParser, default_name: str) -> None:
    """Where a study's folder goes and what may happen to one already there."""
    parser.add_argument(
        "--out",
        type=Path,
        default=Path(DEFAULT_OUT_ROOT),
        help=f"output root (default {DEFAULT_OUT_ROOT}/, git-ignored; the committed "
        "reference results are written with --out results)",
    )
    parser.add_argument(
        "--name", default=None, help=f"the study's folder under --out (default {default_name})"
    )
    parser.add_argument(
        "--resume",
        action="store_true",
        help="continue this study: run only the runs missing from its folder",
    )
    parser.add_argument(
        "--force",
        action="store_true",
        help="replace a folder that holds a different study",
    )


SHARED_CONFIG_OPTIONS: dict[str, str] = {
    "preset": "preset",
    "jobs": "jobs",
    "out": "out_dir",
    "run_timeout": "run_timeout_s",
    "dask_scheduler": "dask_scheduler",
}
"""The options every study shares (``--preset``, ``--jobs``, ``--out``, ``--run-timeout``,
``--dask-scheduler``), by their argument name, and the :class:`StudyConfig` field each
sets."""


def study_config(args: argparse.Namespace, **fields: Any) -> StudyConfig:
    """A :class:`StudyConfig` of ``fields``, with each shared option the study has read from
    ``args`` (:data:`SHARED_CONFIG_OPTIONS`) unless ``fields`` names it; a value the config
    refuses is a :class:`UsageError`."""
    shared = {
        field: getattr(args, option)
        for option, field in SHARED_CONFIG_OPTIONS.items()
        if hasattr(args, option)
    }
    try:
        return StudyConfig(**{**shared, **fields})
    except ValueError as exc:
        raise UsageError(str(exc)) from None


def check_name(name: str) -> str:
    """A study's folder name, checked: one path component, and not one of the names
    the folder's own work-in-progress and swap siblings take."""
    if not re.fullmatch(r"[A-Za-z0-9_][A-Za-z0-9_.-]*", name):
        raise UsageError(f"--name {name!r}: use letters, digits, '_', '.', '-' only")
    if name.endswith((PARTIAL_SUFFIX, OLD_SUFFIX)):
        raise UsageError(f"--name {name!r}: may not end in {PARTIAL_SUFFIX} or {OLD_SUFFIX}")
    return name


def open_folder(
    config: StudyConfig,
    resume: bool,
    force: bool,
    extra_identity: Mapping[str, Any] | None = None,
) -> StudyFolder:
    """The study's folder, checked (another study there is refused) and prepared; its
    work folder is ``folder.partial``."""
    folder = StudyFolder(config.out_dir, config.name)
    try:
        folder.open(
            {**config.identity(), **dict(extra_identity or {})},
            execution=config.execution(),
            resume=resume,
            force=force,
        )
    except StudyFolderError as exc:
        raise UsageError(str(exc)) from None
    return folder


def check_before_running(
    config: StudyConfig, tasks: Sequence[RunTask], writes: bool = True
) -> None:
    """Everything that can be checked before the first run: the output root (when the
    study ``writes``), the settings each controller gets, the dask scheduler."""
    try:
        check_settings(tasks)
    except SettingsError as exc:
        raise UsageError(str(exc)) from None
    if config.executor == "dask" and config.dask_scheduler is not None:
        try:
            check_scheduler(config.dask_scheduler)
        except (ValueError, SchedulerUnreachable) as exc:
            raise UsageError(str(exc)) from None
    if writes:  # last: it creates the output root when all else is right
        try:
            check_writable(config.out_dir)
        except StudyFolderError as exc:
            raise UsageError(str(exc)) from None


def preset_receivers(names: Sequence[str], preset: str | None) -> list[str]:
    """The controllers a study's ``--preset`` goes to; a name none knows is a
    :class:`UsageError`, and the CLI tells which controllers got it when not all did."""
    if preset is None:
        return []
    receivers = [n for n in names if takes_preset(n, preset)]
    if not receivers:
        known = sorted({p for n in names for p in (preset_names(n) or ())})
        raise UsageError(
            f"--preset {preset!r}: no controller of this study knows it"
            + (f"; presets: {describe_presets(known)}" if known else "")
        )
    if len(receivers) < len(names):
        print(
            f"preset {preset!r} given to {', '.join(receivers)}; the others keep their default",
            file=sys.stderr,
        )
    return receivers


def failure_verdict(runs: pd.DataFrame) -> int:
    """Print what failed (runs, and steps that raised inside an otherwise successful run);
    the exit status: 1 when every run failed, else 0."""
    raised = raised_steps_line(runs)
    if raised:
        print(raised, file=sys.stderr)
    failed = runs[runs["status"] == RUN_FAILED]
    if failed.empty:
        return 0
    first = failed.iloc[0]
    where = f"{first['controller']} seed {first['seed']}: {first['error']}"
    if len(failed) == len(runs):
        print(f"all {len(runs)} runs failed, first: {where}", file=sys.stderr)
        return 1
    print(f"{len(failed)} of {len(runs)} runs failed, first: {where}", file=sys.stderr)
    return 0


def interrupted(store: RunStore | None) -> int:
    """Say what an interrupted study kept; the exit status 130 (SIGINT)."""
    if store is None:
        print("interrupted; nothing was written", file=sys.stderr)
    else:
        try:
            kept = len(store.load_runs())
        except Exception:  # whatever the tables hold, the message must come out
            kept = 0
        print(
            f"interrupted: {kept} run(s) kept in {store.directory}; "
            "continue with --resume (the previous results are untouched)",
            file=sys.stderr,
        )
    return 130
