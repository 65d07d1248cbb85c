"""What the benchmark command lines (``studies.bench_*``) share: their parser, the checks
made before the first episode, and the lines they print around their tables.

Each check refuses a bad argument as the study CLIs do, in one line with exit 2
(:class:`studies.cli.StudyArgumentParser`), before anything is timed.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

from mpc_zoo.scenarios import Scenario, load_scenario
from studies.cli import StudyArgumentParser, UsageError, check_controllers

OFF_COURSE_NOTE = "; the targets are set on the course problem"
"""Appended to a benchmark's scenario line when it runs on another scenario than the
course: its targets are figures of the course problem."""


def bench_parser(module: str, doc: str) -> StudyArgumentParser:
    """The parser of ``python -m MODULE``, described by the first line of ``doc`` (the
    module's docstring)."""
    return StudyArgumentParser(prog=f"python -m {module}", description=doc.splitlines()[0])


def scenario_or_exit(parser: StudyArgumentParser, name: str) -> Scenario:
    """The scenario ``--scenario`` names (a built-in name or a TOML file); a one-line
    error and exit 2 where it does not load."""
    try:
        return load_scenario(name)
    except ValueError as exc:
        parser.error(str(exc))


def controllers_or_exit(parser: StudyArgumentParser, names: Sequence[str]) -> None:
    """A one-line error and exit 2 unless every name is a controller installed here."""
    try:
        check_controllers(names)
    except UsageError as exc:
        parser.error(str(exc))


def course_note(scenario: Scenario, note: str = OFF_COURSE_NOTE) -> str:
    """``note`` for a run on another scenario than the course, "" on the course."""
    return "" if scenario.name == "course" else note


def print_lines(lines: Iterable[str], indent: str = "") -> None:
    """Each line (a target and its verdict) on its own, after ``indent``."""
    for line in lines:
        print(f"{indent}{line}")
