"""The base of every study command, and :func:`run_cli`, the one sequence that runs one.

A study declares what is particular to it (:class:`Study`): its catalog entry (name, one
line, command: :mod:`studies.catalog`), the options it adds, how the options become a
plan (its config and runs; any mistake a :class:`~studies.cli.UsageError`), how the plan
runs, what it writes into its folder and the lines it prints at the end. :func:`run_cli`
owns the rest, the same for every study:

1. the arguments are read; a bad one is one line and exit 2. An option that answers
   without running (``--list``) prints its answer, exit 0.
2. The plan, everything that can be checked before the first run (the settings, the
   output root, the dask scheduler) and the study folder (another study there is
   refused): a mistake is one line and exit 2, with nothing run and nothing written.
3. The runs, into a store in the folder's work copy (``<name>.partial/``), then the
   tables, figures and report. Ctrl-C says how many runs were kept and exits 130 (the
   previous results untouched, ``--resume`` continues); a damaged store is one line and
   exit 1, never published.
4. The folder is published, the study prints its closing lines, and the exit code is 1
   when every run failed, else 0 (a line says how many failed).
"""

from __future__ import annotations

import argparse
import sys
import time
from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Generic, Protocol, TypeVar

import pandas as pd

from studies.catalog import Entry
from studies.cli import (
    StudyArgumentParser,
    UsageError,
    check_before_running,
    configure_logging,
    failure_verdict,
    interrupted,
    open_folder,
)
from studies.runner import (
    RunStore,
    RunTask,
    StoreIntegrityError,
    StudyConfig,
    StudyFolder,
    run_study,
)

EXIT_CODES = "Exit codes: 0 done, 1 every run failed, 2 bad arguments, 130 interrupted."


class Plan(Protocol):
    """What a study runs, made from its arguments before anything runs."""

    @property
    def config(self) -> StudyConfig:
        """The study's config: its folder (``out_dir``, ``name``), what identifies it in
        the folder's manifest, and how it executes."""
        ...

    @property
    def tasks(self) -> Sequence[RunTask]:
        """Every run, in the study's order."""
        ...

    def identity(self) -> Mapping[str, Any]:
        """What else identifies the study in its folder's manifest (beside the config's)."""
        ...


@dataclass(frozen=True)
class RunPlan:
    """A plan of runs on one config: ``tags`` are the extra key columns of its run table
    (a sweep's swept settings), ``extra`` what else identifies it."""

    config: StudyConfig
    tasks: tuple[RunTask, ...]
    tags: Mapping[str, str] = field(default_factory=dict)
    extra: Mapping[str, Any] = field(default_factory=dict)

    def identity(self) -> Mapping[str, Any]:
        return self.extra


class HasRuns(Protocol):
    """What a study's run step returns: at least the run table (the exit code's source)."""

    @property
    def runs(self) -> pd.DataFrame: ...


PlanT = TypeVar("PlanT", bound=Plan)
ResultT = TypeVar("ResultT", bound=HasRuns)


@dataclass
class Invocation:
    """One invocation of a study command (``call`` in the steps): the arguments, the study
    folder, the store being written (what Ctrl-C reports) and the clock."""

    args: argparse.Namespace
    command_line: list[str]
    """The command that started the study, as the report states it."""
    folder: StudyFolder | None = None
    store: RunStore | None = None
    start: float = field(default_factory=time.perf_counter)

    @property
    def work(self) -> Path:
        """Where the study writes: its folder's work copy, published at the end."""
        if self.folder is None:
            raise RuntimeError("this study writes no folder")
        return self.folder.partial

    @property
    def resume(self) -> bool:
        return bool(getattr(self.args, "resume", False))

    @property
    def retry_failed(self) -> bool:
        return bool(getattr(self.args, "retry_failed", False))

    def open_store(self, directory: Path | None = None, **options: Any) -> RunStore | None:
        """A run store in ``directory`` (default: the work copy), the one an interrupted
        study reports; None for a study that writes no folder."""
        if self.folder is None:
            return None
        self.store = RunStore(self.work if directory is None else directory, **options)
        return self.store

    def elapsed(self) -> float:
        return time.perf_counter() - self.start


class Study(ABC, Generic[PlanT, ResultT]):
    """One study command; :func:`run_cli` runs it. Subclasses set :attr:`entry` and
    implement :meth:`add_arguments` and :meth:`plan`; the other steps have defaults."""

    entry: ClassVar[Entry]
    """Its name, module and one line (the built-in studies' come from the catalog)."""
    description: ClassVar[str | None] = None
    """The text ``--help`` shows above the options (default: the entry's line)."""
    epilog: ClassVar[str | None] = EXIT_CODES
    raw_help: ClassVar[bool] = False
    """Whether ``--help`` keeps the description's line breaks."""
    writes: ClassVar[bool] = True
    """Whether the study has a folder; one that has none prints and keeps nothing."""

    @property
    def command(self) -> tuple[str, ...]:
        return ("python", "-m", self.entry.module)

    def parser(self) -> argparse.ArgumentParser:
        parser = StudyArgumentParser(
            prog=" ".join(self.command),
            description=self.description or _sentence(self.entry.summary),
            epilog=self.epilog,
            formatter_class=argparse.RawDescriptionHelpFormatter
            if self.raw_help
            else argparse.HelpFormatter,
        )
        self.add_arguments(parser)
        return parser

    @abstractmethod
    def add_arguments(self, parser: argparse.ArgumentParser) -> None:
        """The study's options (the readers of :mod:`studies.cli`)."""

    def answer(self, args: argparse.Namespace) -> str | None:
        """The text of an option that answers without running (``--list``), else None."""
        return None

    @abstractmethod
    def plan(self, args: argparse.Namespace) -> PlanT:
        """What the arguments ask for, checked: any mistake is a UsageError."""

    def check(self, plan: PlanT, args: argparse.Namespace) -> None:
        """Everything that can be checked before the first run."""
        check_before_running(plan.config, plan.tasks, writes=self.writes)

    def open(self, plan: PlanT, args: argparse.Namespace) -> StudyFolder:
        """The study's folder, checked and prepared (its work copy ``folder.partial``)."""
        return open_folder(
            plan.config, resume=args.resume, force=args.force, extra_identity=plan.identity()
        )

    def schema_tags(self, plan: PlanT) -> Mapping[str, str]:
        """The extra key columns of the run table and their dtypes."""
        return {}

    def run(self, plan: PlanT, call: Invocation) -> ResultT:
        """The runs, appended to a store in the work copy as they finish (resumed with
        ``--resume``). The default runs the plan's tasks on its config."""
        tags = self.schema_tags(plan)
        store = call.open_store(tags=tags, write_steps=plan.config.write_steps)
        result = run_study(
            plan.config,
            store=store,
            resume=call.resume,
            retry_failed=call.retry_failed,
            progress=True,
            tasks=plan.tasks,
            schema_tags=tags,
        )
        return result  # type: ignore[return-value]  # a study returning another overrides

    def write(self, plan: PlanT, result: ResultT, call: Invocation) -> dict[str, Path]:
        """The tables, figures and report, written into ``call.work`` from the tables;
        the files by role (``"report"``, ...)."""
        return {}

    def finish(
        self, plan: PlanT, result: ResultT, call: Invocation, written: Mapping[str, Path]
    ) -> None:
        """The closing lines (``written``: the files where the published folder has them)."""

    def verdict(self, result: ResultT) -> int:
        """The exit code: 1 when every run failed, else 0 (the failures named)."""
        return failure_verdict(result.runs) if len(result.runs) else 0

    def cleanup(self) -> None:
        """Undo what the study changed in this process (names it registered)."""


def _sentence(line: str) -> str:
    return f"{line[:1].upper()}{line[1:]}."


def run_cli(study: Study[Any, Any], argv: Sequence[str] | None = None) -> int:
    """Run ``study`` from the command line ``argv`` (default ``sys.argv[1:]``); the exit
    code (the module docstring says which)."""
    configure_logging()
    parser = study.parser()
    args = parser.parse_args(argv)
    try:
        return _run(study, parser, args, argv)
    finally:
        study.cleanup()


def _run(
    study: Study[Any, Any],
    parser: argparse.ArgumentParser,
    args: argparse.Namespace,
    argv: Sequence[str] | None,
) -> int:
    try:
        answer = study.answer(args)
    except UsageError as exc:
        parser.error(str(exc))
    if answer is not None:
        print(answer)
        return 0
    given = sys.argv[1:] if argv is None else list(argv)
    call = Invocation(args, [*study.command, *given])
    try:
        plan = study.plan(args)
        study.check(plan, args)
        if study.writes:
            call.folder = study.open(plan, args)
    except UsageError as exc:
        parser.error(str(exc))  # one line, exit 2
    except KeyboardInterrupt:
        return interrupted(None)
    call.start = time.perf_counter()
    try:
        result = study.run(plan, call)
        written = study.write(plan, result, call)
    except KeyboardInterrupt:
        return interrupted(call.store)
    except StoreIntegrityError as exc:  # never published: the tables would disagree
        print(f"error: {exc}", file=sys.stderr)
        return 1
    if call.folder is not None:
        published = call.folder.publish()
        written = {k: published / v.relative_to(call.work) for k, v in written.items()}
        written["folder"] = published
    study.finish(plan, result, call, written)
    return study.verdict(result)
