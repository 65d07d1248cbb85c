"""The import contracts of ``pyproject.toml`` (``[tool.importlinter]``): the layers (the
studies above the library, the controllers above the problem statement, the controller
families above the registry and the contract) and no import cycle in any package. Kept
today, and broken by a planted upward import or cycle, so the check itself is shown to
work."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LINT = (
    "import sys; from importlinter.cli import lint_imports_command; "
    "sys.exit(lint_imports_command())"
)

pytest.importorskip("importlinter")


def lint(where: Path) -> subprocess.CompletedProcess[str]:
    """``lint-imports`` on the packages found from ``where`` (its copy comes first on the
    path: the interpreter puts the working folder ahead of the installed project)."""
    return subprocess.run(
        [sys.executable, "-c", LINT], cwd=where, capture_output=True, text=True, timeout=300
    )


def copy_of_the_project(tmp_path: Path) -> Path:
    for name in ("mpc_zoo", "studies"):
        shutil.copytree(ROOT / name, tmp_path / name, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy2(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    return tmp_path


def plant(path: Path, line: str) -> None:
    path.write_text(path.read_text(encoding="utf-8") + f"\n{line}  # planted\n", encoding="utf-8")


def test_the_import_contracts_are_kept() -> None:
    out = lint(ROOT)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "0 broken" in out.stdout


@pytest.mark.parametrize(
    ("module", "planted", "expected"),
    [
        # the problem statement reaching up into the controllers
        (
            "mpc_zoo/cec/settings.py",
            "import mpc_zoo.controllers.base",
            "mpc_zoo.cec.settings -> mpc_zoo.controllers.base",
        ),
        # one controller family importing another
        (
            "mpc_zoo/controllers/sqp.py",
            "import mpc_zoo.controllers.nlp",
            "mpc_zoo.controllers.sqp -> mpc_zoo.controllers.nlp",
        ),
        # one study importing another
        ("studies/sweep.py", "import studies.suite", "studies.sweep -> studies.suite"),
        # a cycle inside the runner (store imports schema)
        ("studies/runner/schema.py", "import studies.runner.store", "No import cycle"),
    ],
    ids=["upward", "family-to-family", "study-to-study", "cycle"],
)
def test_a_planted_import_breaks_a_contract(
    tmp_path: Path, module: str, planted: str, expected: str
) -> None:
    root = copy_of_the_project(tmp_path)
    plant(root / module, planted)
    out = lint(root)
    assert out.returncode != 0
    assert expected in out.stdout and "BROKEN" in out.stdout, out.stdout
