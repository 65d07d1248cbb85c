"""The reference studies made by the study runner's own command lines (the shootout,
the suite, the safety, the scaling and the GPI refinement study), called in this process
as a user would type them, so that each folder, report and command line is exactly the
study's."""

from __future__ import annotations

import contextlib
import importlib
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

from studies.publish.reference import (
    QUICK_SAFETY_EPISODES,
    SAFETY_CONTROLLERS,
    SAFETY_EPISODES,
    Context,
    Made,
    PublishError,
    ReferenceStudy,
)
from studies.report.provenance import command_text
from studies.runner.folder import StudyFolder, StudyFolderError

Maker = Callable[[ReferenceStudy, Context], Made]
INTERRUPTED = 130
"""The exit status of a study CLI stopped by Ctrl-C."""


def call_main(main: Callable[[list[str]], int], argv: Sequence[str], what: str) -> None:
    """Run a CLI's ``main``; a :class:`PublishError` unless it succeeds (its argument
    errors exit through ``SystemExit``, its own message already printed)."""
    try:
        code = main(list(argv))
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 2
    if code == INTERRUPTED:  # the study said what it kept; the publication stops too
        raise KeyboardInterrupt
    if code != 0:
        raise PublishError(f"`{what}` exited with status {code}")


def cli_study(module: str, full: Sequence[str], quick: Sequence[str]) -> Maker:
    """A maker that runs ``python -m MODULE`` into the study's folder with ``full`` or
    ``quick`` arguments on top of the folder and executor ones."""

    def make(study: ReferenceStudy, ctx: Context) -> Made:
        argv = [
            "--out",
            ctx.out_argument(),
            "--name",
            study.name,
            "--force",  # the folder holds the previous publication: replace it
            "--executor",
            ctx.executor,
            "--jobs",
            str(ctx.jobs),
            *(quick if ctx.quick else full),
        ]
        command = command_text(["python", "-m", module, *argv])
        call_main(importlib.import_module(module).main, argv, command)
        return Made(study_command=command)

    return make


SHOOTOUT = cli_study("studies.solver_shootout", full=[], quick=["--quick"])
"""The shootout's defaults: every available controller, seeds 0-9, the full episode."""
QUICK_SUITE_SCENARIOS = ("course", "obstacles-none", "ref-samples-spiral")
"""The smoke run's scenarios: the course, one without obstacles and one whose reference
never repeats (GPI is skipped there, so the skipped pairs are written too)."""
SUITE = cli_study(
    "studies.suite", full=[], quick=["--quick", "--scenarios", *QUICK_SUITE_SCENARIOS]
)
"""The suite's defaults: the standard suite, every available controller but the peers,
seeds 0-4."""
_SAFETY_ARGS = ["--controllers", *SAFETY_CONTROLLERS, "--noise", "crn", "course"]
SAFETY = cli_study(
    "studies.safety",
    full=[*_SAFETY_ARGS, "--episodes", str(SAFETY_EPISODES)],
    quick=[*_SAFETY_ARGS, "--episodes", str(QUICK_SAFETY_EPISODES)],
)

SCALING = cli_study("studies.scaling", full=[], quick=["--quick"])
"""The scaling study's defaults: its CEC solvers (the stage-structured, condensed and
compiled rows among them), T 5-60 and 0-12 obstacles, seeds 0-2, 60 steps; ``--quick``
its smoke profile."""
REFINEMENT = cli_study("studies.gpi_refinement", full=[], quick=["--quick"])
"""The refinement study's defaults: its three GPI methods on five grids beside
``nlp-ipopt``, seeds 0-19; ``--quick`` the tiny MDPs on two small grids."""


@contextlib.contextmanager
def own_folder(study: ReferenceStudy, ctx: Context, identity: dict[str, Any]) -> Iterator[Path]:
    """The work folder of a study that the runner does not make (a script's log and
    tables), published as the runner publishes its own: swapped in only once complete."""
    folder = StudyFolder(ctx.out, study.name)
    try:
        partial = folder.open(identity, execution={"executor": "serial", "jobs": 1}, force=True)
    except StudyFolderError as exc:
        raise PublishError(str(exc)) from None
    try:
        yield partial
    except BaseException:
        folder.release()  # the partial folder stays; the next open starts it afresh
        raise
    folder.publish()
