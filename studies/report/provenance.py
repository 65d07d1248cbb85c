"""What made a study and where it ran: mpc_zoo's version, the git commit, the command
line, the machine and every solver library's version."""

from __future__ import annotations

import datetime as _dt
import importlib
import importlib.metadata
import os
import platform
import shlex
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import mpc_zoo
from mpc_zoo.model import Problem

LIBRARIES: tuple[str, ...] = (
    "casadi",
    "cvxpy",
    "osqp",
    "clarabel",
    "qpsolvers",
    "daqp",
    "piqp",
    "proxsuite",
    "highspy",
    "quadprog",
    "ecos",
    "scs",
    "numpy",
    "scipy",
    "pandas",
    "matplotlib",
    "dask",
    "distributed",
)
"""Packages whose versions every report states (solvers first)."""
NOT_INSTALLED = "not installed"
GENERATED_PATHS: tuple[str, ...] = ("results/", "docs/results.md", "README.md")
"""What ``python -m studies.publish`` writes into the checkout (the results, the page
written from them and the README's headline block): changes there are its output, not
changes to the code that made it (paths relative to the checkout)."""


# -- what made the study -------------------------------------------------------------------
@dataclass(frozen=True)
class Provenance:
    """The code that produced a study and how it was started."""

    version: str
    commit: str | None
    """The git commit of the checkout holding ``mpc_zoo``; None outside a git checkout."""
    dirty: bool | None
    """Whether tracked files differed from that commit; None when unknown."""
    command: str | None
    """The command line, as it could be typed again; None when not given."""


def command_text(argv: Sequence[str]) -> str:
    """``sys.argv`` as a command to type again: a ``studies`` module run as a script
    (``python -m studies.x`` makes argv[0] the module's file) is written back as ``-m``."""
    if not argv:
        return ""
    first = Path(argv[0])
    if first.suffix == ".py" and first.parent.name == "studies":
        head = ["python", "-m", f"studies.{first.stem}"]
    else:
        head = [argv[0]]
    return shlex.join([*head, *argv[1:]])


def _git(root: Path, *args: str) -> str | None:
    try:
        done = subprocess.run(
            ["git", "-C", str(root), *args],
            capture_output=True,
            text=True,
            timeout=10,
            check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return done.stdout if done.returncode == 0 else None


def checkout_root() -> Path:
    """The folder holding the ``mpc_zoo`` package imported here (a git checkout when
    installed editable)."""
    return Path(mpc_zoo.__file__).resolve().parents[1]


def _status_path(line: str) -> str:
    """The path of one ``git status --porcelain`` line (the new name of a rename)."""
    path = line[3:].split(" -> ")[-1]
    return path[1:-1] if path.startswith('"') and path.endswith('"') else path


def uncommitted_changes(
    root: Path | None = None,
    ignore: Sequence[str] = GENERATED_PATHS,
    untracked: bool = True,
) -> list[str] | None:
    """The paths that differ from the checkout's commit (``git status --porcelain``),
    leaving out those under ``ignore``; ``None`` outside a git checkout."""
    root = checkout_root() if root is None else root
    if _git(root, "rev-parse", "HEAD") is None:
        return None
    args = ["status", "--porcelain"] + ([] if untracked else ["--untracked-files=no"])
    status = _git(root, *args)
    if status is None:
        return None
    paths = [_status_path(line) for line in status.splitlines() if line.strip()]
    return [p for p in paths if not any(p == i or p.startswith(i) for i in ignore)]


def provenance(command_line: Sequence[str] | None = None, root: Path | None = None) -> Provenance:
    """mpc_zoo's version, the git commit of the checkout it was imported from (``root``),
    whether tracked files were modified, and the command line."""
    root = checkout_root() if root is None else root
    commit = _git(root, "rev-parse", "HEAD")
    # Untracked files are left out: a study writing its outputs inside the checkout would
    # otherwise make every report say "dirty". So are the published results (they are
    # what a study writes, not the code that made them).
    changes = uncommitted_changes(root, untracked=False) if commit else None
    return Provenance(
        version=mpc_zoo.__version__,
        commit=commit.strip() if commit else None,
        dirty=None if changes is None else bool(changes),
        command=command_text(command_line) if command_line is not None else None,
    )


def manifest_record(
    command_line: Sequence[str] | None, dirty: bool | None, root: Path | None = None
) -> dict[str, Any]:
    """What a published study folder's manifest states about its making: the commit and
    whether the tree was ``dirty`` (the caller's verdict), the command line, the numerics
    platform, Python, mpc_zoo's and every solver library's version, and the date."""
    made = provenance(command_line, root)
    return {
        "commit": made.commit,
        "dirty": dirty,
        "command": made.command,
        "mpc_zoo": made.version,
        "python": sys.version.split()[0],
        "numerics": numerics_platform(),
        "platform": platform.platform(),
        "libraries": library_versions(),
        "date": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M:%S UTC"),
    }


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as handle:
            for line in handle:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def numerics_platform() -> str:
    """The class of CPU numerics this machine computes with, e.g. ``x86_64-avx2``.

    The last bits of a closed loop depend on it: on x86-64 the widest vector extension
    numpy dispatches to decides its float64 kernels (SVML on AVX-512) and the kernels
    OpenBLAS picks, and the iterative solvers carry such a difference along the episode.
    """
    machine = platform.machine().lower() or "unknown"
    features: dict[str, bool] = {}
    for module in ("numpy._core._multiarray_umath", "numpy.core._multiarray_umath"):
        try:  # numpy >= 2, then numpy 1
            features = importlib.import_module(module).__cpu_features__
            break
        except (ImportError, AttributeError):
            continue
    for extension in ("AVX512F", "AVX2", "AVX"):
        if features.get(extension):
            return f"{machine}-{extension.lower()}"
    return machine


def library_versions(names: Sequence[str] = LIBRARIES) -> dict[str, str]:
    versions = {}
    for name in names:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = NOT_INSTALLED
    return versions


def qpsolvers_backends() -> list[str]:
    try:
        import qpsolvers

        return sorted(qpsolvers.available_solvers)
    except ImportError:
        return []


def environment() -> dict[str, Any]:
    """Where and with what the study ran."""
    try:
        affinity = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        affinity = os.cpu_count() or 0
    return {
        "date": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M:%S UTC"),
        "cpu": cpu_model(),
        "numerics": numerics_platform(),
        "cores": os.cpu_count() or 0,
        "usable_cores": affinity,
        "platform": platform.platform(),
        "python": sys.version.split()[0],
        "libraries": library_versions(),
        "qpsolvers_backends": qpsolvers_backends(),
    }


def course_reproduction(problem: Problem | None = None) -> tuple[float, float]:
    """Run baseline-p in the public course loop, seed 10: docs/problem.md's check figure."""
    import mpc_zoo.controllers as controllers
    from mpc_zoo.simulate import course_loop

    return course_loop(controllers.make("baseline-p", problem=problem), problem=problem, seed=10)
