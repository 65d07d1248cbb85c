"""The study commands, one table: each one's name, module and line.

``python -m studies`` lists it; every built-in :class:`~studies.study.Study` takes its
entry from here (its ``--help`` line and its command), so that the list and the commands
cannot disagree. Importing this module imports no study.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Entry:
    """One study command: ``python -m <module>``."""

    name: str
    module: str
    summary: str
    """What it does, in one line."""

    @property
    def command(self) -> str:
        return f"python -m {self.module}"


CATALOG: tuple[Entry, ...] = (
    Entry(
        "shootout",
        "studies.solver_shootout",
        "every controller side by side on one scenario: tables, figures and a report",
    ),
    Entry(
        "suite",
        "studies.suite",
        "every controller on every scenario of a suite, scored over the suite",
    ),
    Entry(
        "safety",
        "studies.safety",
        "collision risk over many episodes, with exact confidence bounds",
    ),
    Entry(
        "frontier",
        "studies.frontier",
        "collision risk against tracking error across a safety study's variants",
    ),
    Entry(
        "sweep",
        "studies.sweep",
        "the cartesian product of named settings, over seeds",
    ),
    Entry(
        "scaling",
        "studies.scaling",
        "how each method's step time grows with the horizon and the obstacle count",
    ),
    Entry(
        "gpi_refinement",
        "studies.gpi_refinement",
        "GPI's accuracy, objective, build time and memory against its grid, beside CEC",
    ),
    Entry(
        "tracking",
        "studies.tracking",
        "closed-loop error and safety over a range of seeds: a table, nothing written",
    ),
    Entry(
        "versus",
        "studies.peers.versus",
        "each peer toolkit timed beside its project counterpart, in one run",
    ),
    Entry(
        "agreement",
        "studies.peers.agreement",
        "a peer's plans scored against the project NLP's optima on the same states",
    ),
    Entry(
        "publish",
        "studies.publish",
        "the reference results under results/, regenerated from the current code",
    ),
)


def entry(module: str) -> Entry:
    """The catalog's entry of the command ``python -m <module>``."""
    for item in CATALOG:
        if item.module == module:
            return item
    raise KeyError(f"no study command {module!r} in the catalog")


def listing() -> str:
    """The catalog as text: name, line and command of each study command."""
    width = max(len(item.name) for item in CATALOG)
    lines = ["the study commands (each takes --help):"]
    for item in CATALOG:
        lines += [f"  {item.name:<{width}}  {item.summary}", f"  {'':<{width}}  {item.command}"]
    return "\n".join(lines)
