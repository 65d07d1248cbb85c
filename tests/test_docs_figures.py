"""Every measured figure in the README and ``docs/`` comes from a committed file.

A page states figures in two ways:

* written by the generator from the committed result files: ``docs/results.md`` as a
  whole and the README's headline block (their own tests check that the committed text
  is what the generator writes);
* by hand, in a section that names where its figures come from: a file or folder of
  today's tree (``results/...``, ``tests/golden/...``) or a commit of the history (where
  a superseded study folder lives, ``git show COMMIT:results/...``).

A figure is a number with a unit of time (``ms``, ``us``, ``s``, ``min``), a percentage
or a ratio (``0.8x``), outside code. The pages that define the problem and the columns
state parameters and definitions, not measurements, and are not scanned.
"""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
GENERATED_PAGES = ("docs/results.md", "docs/columns.md")
"""Written whole by a generator (``studies.report.results_page``, ``studies.columns``)."""
DEFINITION_PAGES = ("docs/problem.md",)
"""The problem's statement: its numbers are parameters."""
GENERATED_BLOCKS = re.compile(r"<!-- (\w+):begin -->.*?<!-- \1:end -->", re.DOTALL)
CODE = re.compile(r"```.*?```|`[^`\n]*`", re.DOTALL)
FIGURE = re.compile(r"(?<![\w.\-/])\d+(?:\.\d+)?\s?(?:ms|us|µs|s|min|%|x)(?![\w])")
PATH = re.compile(r"(?<![\w/])((?:results|tests/golden)/[\w./\-]+)")
COMMIT = re.compile(r"(?<![\w/])([0-9a-f]{7,40})(?![\w])")


def pages() -> list[Path]:
    found = [ROOT / "README.md", ROOT / "CONTRIBUTING.md", *sorted((ROOT / "docs").glob("*.md"))]
    skipped = {ROOT / p for p in (*GENERATED_PAGES, *DEFINITION_PAGES)}
    return [p for p in found if p not in skipped]


def sections(text: str) -> list[tuple[str, str]]:
    """The page as (heading, body) pairs, generated blocks taken out."""
    text = GENERATED_BLOCKS.sub("", text)
    parts = re.split(r"^(#{1,6} .*)$", text, flags=re.MULTILINE)
    return [("(top)", parts[0]), *zip(parts[1::2], parts[2::2], strict=True)]


def _history_available() -> bool:
    out = subprocess.run(
        ["git", "rev-parse", "--is-shallow-repository"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=False,
    )
    return out.returncode == 0 and out.stdout.strip() == "false"


def looks_like_commit(word: str) -> bool:
    return any(c.isdigit() for c in word) and any(c.isalpha() for c in word)


def is_commit(word: str) -> bool:
    if not looks_like_commit(word):
        return False
    out = subprocess.run(
        ["git", "cat-file", "-e", f"{word}^{{commit}}"], cwd=ROOT, capture_output=True
    )
    return out.returncode == 0


def sources(body: str, check_commits: bool) -> list[str]:
    """The committed files and commits a section cites."""
    cited = [p for p in PATH.findall(body) if (ROOT / p.rstrip(".")).exists()]
    for word in COMMIT.findall(body):
        if check_commits and is_commit(word):
            cited.append(word)
        elif not check_commits and looks_like_commit(word):
            cited.append(word)  # a shallow clone cannot resolve it; its form must do
    return cited


def unsourced(path: Path, check_commits: bool) -> list[str]:
    """The sections of ``path`` that state figures and cite no committed source."""
    problems = []
    for heading, body in sections(path.read_text(encoding="utf-8")):
        figures = FIGURE.findall(CODE.sub("", body))
        if figures and not sources(body, check_commits):
            problems.append(f"{heading.strip()}: {', '.join(figures[:5])}")
    return problems


@pytest.mark.parametrize("path", pages(), ids=lambda p: str(p.relative_to(ROOT)))
def test_every_section_with_figures_cites_a_committed_source(path: Path) -> None:
    problems = unsourced(path, _history_available())
    assert not problems, (
        f"{path.relative_to(ROOT)}: sections state figures without naming the committed "
        "file (results/..., tests/golden/...) or commit they come from:\n  " + "\n  ".join(problems)
    )


def test_a_typed_figure_without_a_source_is_found(tmp_path: Path) -> None:
    page = tmp_path / "page.md"
    page.write_text(
        "# Speed\n\nThe step takes 0.21 ms.\n\n"
        "## Sourced\n\n0.3 ms (`results/benchmarks/benchmarks.csv`).\n\n"
        "## Code only\n\n`--timeout 30 s` is an option.\n\n"
        "<!-- headline:begin -->\n12 ms\n<!-- headline:end -->\n",
        encoding="utf-8",
    )
    assert unsourced(page, check_commits=False) == ["# Speed: 0.21 ms"]


def test_a_commit_that_is_not_in_the_history_is_no_source() -> None:
    if not _history_available():
        pytest.skip("a shallow clone: commits cannot be resolved")
    assert sources("made at deadbee1", check_commits=True) == []
    # A short hash of digits only reads as a number, not a commit: take the newest
    # commit whose short hash has a letter.
    hashes = subprocess.run(
        ["git", "log", "--format=%h", "-n", "50"], cwd=ROOT, capture_output=True, text=True
    ).stdout.split()
    commit = next(h for h in hashes if not h.isdigit())
    assert sources(f"made at {commit}", check_commits=True) == [commit]
