"""Each study in its own folder, published only when it has finished.

A study named ``NAME`` under the output root ``ROOT`` lives in ``ROOT/NAME/`` with a
``manifest.json`` that says which study it holds (its config as JSON, seeds written as
ranges such as ``0-9``). The rules:

* a folder holding a different study (another manifest, or files and no manifest) is
  refused unless ``force``: a study never overwrites another's results;
* the work happens in the sibling ``ROOT/NAME.partial/``; :meth:`StudyFolder.publish`
  swaps it in only once the study has finished, so an interrupted run leaves the
  previous results whole;
* ``resume`` continues the same study: an interrupted ``NAME.partial/`` where there is
  one, otherwise a copy of the published tables;
* one writer at a time: :meth:`StudyFolder.open` takes an exclusive lock on the file
  ``ROOT/.NAME.lock`` (the OS's ``flock``) before it touches either folder, and holds it
  until :meth:`StudyFolder.publish` or the process ends. A second study into the same
  folder is refused (:class:`StudyFolderBusy`) with the holder's pid, host and start
  time, which the lock file holds. The OS drops the lock of a process that dies, even by
  ``kill -9``, so a lock file left behind is stale by construction and the next study
  simply takes it over.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
import socket
import sys
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

from studies.runner.seeds import compact_seeds, expand_seeds

MANIFEST_FILE = "manifest.json"
MANIFEST_FORMAT = 1
PARTIAL_SUFFIX = ".partial"
OLD_SUFFIX = ".old"
LOCK_SUFFIX = ".lock"
"""The lock file of study ``NAME`` is ``ROOT/.NAME.lock``: hidden, and never the name of
another study's folder (a study's name cannot start with a dot)."""

_log = logging.getLogger(__name__)

_HELD: dict[Path, int] = {}
"""The study locks this process holds: lock file -> its open descriptor. A process that
opens the same folder again (a resumed study in the same interpreter) keeps its lock
rather than being refused by itself."""


class StudyFolderError(ValueError):
    """The output folder cannot take this study (a user's mistake: one line, exit 2)."""


class StudyFolderBusy(StudyFolderError):
    """Another process is writing the study folder now (one line naming it, exit 2)."""


def _holder_record() -> dict[str, Any]:
    return {
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "started": datetime.now().astimezone().isoformat(timespec="seconds"),
        "command": " ".join(sys.argv),
    }


def _describe_holder(fd: int) -> str:
    """Who holds the lock on ``fd``, from what it wrote into the lock file."""
    try:
        record = json.loads(os.pread(fd, 65536, 0).decode("utf-8"))
        return f"pid {int(record['pid'])} on {record['host']}, started {record['started']}"
    except (OSError, ValueError, KeyError, TypeError):
        # The holder has the lock but has not written its record yet (or wrote another).
        return "another process"


def _acquire(lock_path: Path, folder: Path) -> None:
    """Take the exclusive lock ``lock_path`` for ``folder``, or raise
    :class:`StudyFolderBusy` naming its holder; nothing to do if this process holds it."""
    if lock_path in _HELD:
        return
    try:
        import fcntl
    except ImportError:  # not POSIX: no lock, as before there was one
        return
    while True:
        fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _describe_holder(fd)
            os.close(fd)
            raise StudyFolderBusy(
                f"{folder} is being written by another study ({holder}; lock {lock_path}); "
                "wait for it to finish, or use --name for another folder"
            ) from None
        except OSError as exc:  # a file system without locks (some network mounts)
            os.close(fd)
            _log.warning(
                "cannot lock %s (%s): a second study writing %s at the same time would "
                "not be refused",
                lock_path,
                exc.strerror or exc,
                folder,
            )
            return
        # The holder before us unlinks the file as it releases it: a lock taken on the
        # unlinked file guards nothing, so take the one on the path's current file.
        try:
            current = os.stat(lock_path)
        except FileNotFoundError:
            current = None
        if current is not None and os.path.samestat(os.fstat(fd), current):
            break
        os.close(fd)
    record = (json.dumps(_holder_record()) + "\n").encode("utf-8")
    os.ftruncate(fd, 0)
    os.pwrite(fd, record, 0)
    _HELD[lock_path] = fd


def _release(lock_path: Path) -> None:
    """Drop this process's lock ``lock_path`` (if it holds it) and remove the file."""
    fd = _HELD.pop(lock_path, None)
    if fd is None:
        return
    # Unlinked while still locked, so that a process waiting on the old file sees that
    # it is gone (the check in _acquire) instead of locking a file nobody else opens.
    with contextlib.suppress(OSError):
        lock_path.unlink()
    os.close(fd)


def normalised(value: Any) -> Any:
    """``value`` as it reads back from JSON (tuples become lists, keys text)."""
    return json.loads(json.dumps(value, sort_keys=True, default=repr))


def check_writable(root: Path, option: str = "--out") -> None:
    """A :class:`StudyFolderError` unless ``root`` is (or can become) a writable folder."""
    for parent in (root, *root.parents):
        if parent.exists():
            if not parent.is_dir():
                raise StudyFolderError(f"{option} {root}: {parent} is a file, not a folder")
            break
    try:
        root.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=root, prefix=".write-check-"):
            pass
    except OSError as exc:
        raise StudyFolderError(
            f"{option} {root}: cannot write there ({exc.strerror or exc})"
        ) from None


def differences(old: Mapping[str, Any], new: Mapping[str, Any]) -> list[str]:
    """The top-level fields in which two study manifests differ."""
    return sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))


@dataclass(frozen=True)
class StudyFolder:
    """The folder ``root/name`` of one study and its work-in-progress sibling."""

    root: Path
    name: str

    @property
    def path(self) -> Path:
        return self.root / self.name

    @property
    def partial(self) -> Path:
        return self.root / f"{self.name}{PARTIAL_SUFFIX}"

    @property
    def _old(self) -> Path:
        return self.root / f"{self.name}{OLD_SUFFIX}"

    @property
    def lock_path(self) -> Path:
        """The lock file that makes this process the folder's only writer (absolute, with
        links resolved: the key of :data:`_HELD` whatever the working folder)."""
        return self.root.resolve() / f".{self.name}{LOCK_SUFFIX}"

    def release(self) -> None:
        """Let another study write this folder (also done by :meth:`publish`, and by the
        OS when the process ends)."""
        _release(self.lock_path)

    @staticmethod
    def read_manifest(folder: Path) -> dict[str, Any] | None:
        """The study a folder holds; ``None`` if it has no readable manifest."""
        try:
            data = json.loads((folder / MANIFEST_FILE).read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return None
        study = data.get("study") if isinstance(data, dict) else None
        # Seeds are stored as ranges ("0-9"); the study compares them as lists.
        return expand_seeds(study) if isinstance(study, dict) else None

    def _check_same(self, folder: Path, study: Mapping[str, Any], force: bool) -> bool:
        """Whether ``folder`` holds this study; refuses another one unless ``force``."""
        if not folder.exists() or not any(folder.iterdir()):
            return False
        held = self.read_manifest(folder)
        if held == study:
            return True
        if force:
            return False
        if held is None:
            what = "files that are not a study (no readable manifest.json)"
        else:
            what = f"a different study (differs in {', '.join(differences(held, study))})"
        raise StudyFolderError(
            f"{folder} holds {what}; use --name for a new folder, or --force to replace it"
        )

    def open(
        self,
        study: Mapping[str, Any],
        execution: Mapping[str, Any] | None = None,
        resume: bool = False,
        force: bool = False,
    ) -> Path:
        """Check the folders and prepare the one to work in (``NAME.partial``).

        ``study`` identifies the study (compared with the manifests); ``execution``
        (executor, jobs) is recorded but never compared. Takes the folder's lock first:
        a folder another process is writing is :class:`StudyFolderBusy`."""
        check_writable(self.root)
        _acquire(self.lock_path, self.path)
        try:
            return self._prepare(normalised(dict(study)), execution, resume, force)
        except BaseException:
            self.release()  # refused or interrupted: this process will not write it
            raise

    def _prepare(
        self,
        study: dict[str, Any],
        execution: Mapping[str, Any] | None,
        resume: bool,
        force: bool,
    ) -> Path:
        if not self.path.exists() and self._old.exists():
            self._old.rename(self.path)  # a publish that was cut between its two renames
        shutil.rmtree(self._old, ignore_errors=True)
        published_same = self._check_same(self.path, study, force)
        partial_same = self._check_same(self.partial, study, force)
        if not (resume and partial_same):
            shutil.rmtree(self.partial, ignore_errors=True)
            self.partial.mkdir(parents=True)
            if resume and published_same:
                for item in self.path.iterdir():
                    copy = shutil.copytree if item.is_dir() else shutil.copy2
                    copy(item, self.partial / item.name)
        manifest = {
            "format": MANIFEST_FORMAT,
            "name": self.name,
            "study": compact_seeds(study),
            "execution": normalised(dict(execution or {})),
        }
        text = json.dumps(manifest, indent=2, sort_keys=True) + "\n"
        (self.partial / MANIFEST_FILE).write_text(text, encoding="utf-8")
        return self.partial

    def publish(self) -> Path:
        """Swap the finished ``NAME.partial`` in as ``NAME``; return the published folder.
        Releases the folder's lock: the study has nothing more to write."""
        if self.path.exists():
            os.replace(self.path, self._old)
        os.replace(self.partial, self.path)
        shutil.rmtree(self._old, ignore_errors=True)
        self.release()
        return self.path
