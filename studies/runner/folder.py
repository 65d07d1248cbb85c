"""Each study in its own folder, published only when it has finished.

A study named ``NAME`` under the output root ``ROOT`` lives in ``ROOT/NAME/`` with a
``manifest.json`` that says which study it holds (its config as JSON). The rules:

* a folder holding a different study (another manifest, or files and no manifest) is
  refused unless ``force``: a study never overwrites another's results;
* the work happens in the sibling ``ROOT/NAME.partial/``; :meth:`StudyFolder.publish`
  swaps it in only once the study has finished, so an interrupted run leaves the
  previous results whole;
* ``resume`` continues the same study: an interrupted ``NAME.partial/`` where there is
  one, otherwise a copy of the published tables.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

MANIFEST_FILE = "manifest.json"
MANIFEST_FORMAT = 1
PARTIAL_SUFFIX = ".partial"
OLD_SUFFIX = ".old"


class StudyFolderError(ValueError):
    """The output folder cannot take this study (a user's mistake: one line, exit 2)."""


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

    @staticmethod
    def read_manifest(folder: Path) -> dict[str, Any] | None:
        """The study a folder holds; ``None`` if it has no readable manifest."""
        try:
            data = json.loads((folder / MANIFEST_FILE).read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return None
        study = data.get("study") if isinstance(data, dict) else None
        return study if isinstance(study, dict) else None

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
        (executor, jobs) is recorded but never compared."""
        check_writable(self.root)
        study = normalised(dict(study))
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
            "study": study,
            "execution": normalised(dict(execution or {})),
        }
        text = json.dumps(manifest, indent=2, sort_keys=True) + "\n"
        (self.partial / MANIFEST_FILE).write_text(text, encoding="utf-8")
        return self.partial

    def publish(self) -> Path:
        """Swap the finished ``NAME.partial`` in as ``NAME``; return the published folder."""
        if self.path.exists():
            os.replace(self.path, self._old)
        os.replace(self.partial, self.path)
        shutil.rmtree(self._old, ignore_errors=True)
        return self.path
