"""The docs hold together: every relative link of README.md, CONTRIBUTING.md and docs/*.md
names a file that exists (and, with an anchor, a heading of it), the README stays the
short entry point, its Python example is valid, and no page speaks of how the project
was made (sessions, issue numbers, figures qualified as made under an earlier default)."""

from __future__ import annotations

import ast
import re
from pathlib import Path
from urllib.parse import unquote

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
PAGES = sorted([README, ROOT / "CONTRIBUTING.md", *(ROOT / "docs").glob("*.md")])
README_MAX_LINES = 200

FENCE = re.compile(r"^(```|~~~).*?^\1", re.MULTILINE | re.DOTALL)
INLINE_CODE = re.compile(r"`[^`\n]*`")
# [text](target) and ![alt](target); the target ends at whitespace or the closing paren
LINK = re.compile(r"!?\[[^\]\n]*\]\(\s*<?([^)\s>]+)>?[^)]*\)")
HEADING = re.compile(r"^(#{1,6})\s+(.+?)\s*#*\s*$", re.MULTILINE)
FORBIDDEN = {
    "a session": re.compile(r"\bsessions?\b", re.IGNORECASE),
    "an issue number": re.compile(r"\bissue\s*#?\s*\d+|\bissue\s*#", re.IGNORECASE),
    "a figure qualified by an earlier default": re.compile(
        r"\bprevious (?:CEC )?default\b", re.IGNORECASE
    ),
}


def _prose(text: str) -> str:
    """The text without code blocks and inline code, where a bracket is not a link."""
    return INLINE_CODE.sub("", FENCE.sub("", text))


def github_slug(heading: str) -> str:
    """The anchor GitHub gives a heading: the text without its Markdown (code ticks,
    emphasis, links reduced to their text), lower case, punctuation dropped except
    hyphens and underscores, each space a hyphen."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading)
    text = text.replace("`", "").replace("*", "")
    text = text.strip().lower()
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    """Every heading anchor of ``path``; a repeated heading gets ``-1``, ``-2``, ..."""
    seen: dict[str, int] = {}
    found: set[str] = set()
    for match in HEADING.finditer(FENCE.sub("", path.read_text(encoding="utf-8"))):
        slug = github_slug(match.group(2))
        count = seen.get(slug, 0)
        found.add(slug if count == 0 else f"{slug}-{count}")
        seen[slug] = count + 1
    return found


def relative_links(path: Path) -> list[str]:
    targets = [m.group(1) for m in LINK.finditer(_prose(path.read_text(encoding="utf-8")))]
    return [t for t in targets if not re.match(r"^[a-z][a-z0-9+.-]*:", t, re.IGNORECASE)]


def test_the_pages_are_found() -> None:
    names = {p.relative_to(ROOT).as_posix() for p in PAGES}
    assert {"README.md", "CONTRIBUTING.md", "docs/results.md", "docs/safety.md"} <= names
    assert (ROOT / "LICENSE").is_file() and (ROOT / "CITATION.cff").is_file()


@pytest.mark.parametrize("path", PAGES, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_every_relative_link_resolves(path: Path) -> None:
    broken = []
    for target in relative_links(path):
        file_part, _, anchor = target.partition("#")
        linked = (path.parent / unquote(file_part)).resolve() if file_part else path
        if not linked.exists():
            broken.append(f"{target}: no file {linked.relative_to(ROOT)}")
        elif anchor and linked.suffix == ".md" and unquote(anchor) not in anchors(linked):
            broken.append(f"{target}: no heading #{anchor} in {linked.relative_to(ROOT)}")
    assert not broken, f"{path.relative_to(ROOT)}: broken links:\n" + "\n".join(broken)


@pytest.mark.parametrize("path", PAGES, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_no_page_speaks_of_how_the_project_was_made(path: Path) -> None:
    text = path.read_text(encoding="utf-8")
    found = [
        f"{what}: {match.group(0)!r}"
        for what, pattern in FORBIDDEN.items()
        for match in pattern.finditer(text)
    ]
    assert not found, f"{path.relative_to(ROOT)} mentions " + "; ".join(found)


def test_the_readme_is_the_short_entry_point() -> None:
    lines = README.read_text(encoding="utf-8").splitlines()
    assert len(lines) <= README_MAX_LINES, f"README.md has {len(lines)} lines"


def test_the_readme_python_example_is_valid_python() -> None:
    # Running it takes half a minute (it builds controllers); its syntax is checked here.
    blocks = re.findall(r"^```python\n(.*?)^```", README.read_text(encoding="utf-8"), re.M | re.S)
    assert blocks, "the README has no Python example"
    for block in blocks:
        ast.parse(block)


@pytest.mark.parametrize(
    ("heading", "slug"),
    [
        ("Risk against error", "risk-against-error"),
        (
            "The peer toolkits, each against its project counterpart",
            "the-peer-toolkits-each-against-its-project-counterpart",
        ),
        ("`tuned` (the default): x_1's rows", "tuned-the-default-x_1s-rows"),
        ("Headline: the course shootout", "headline-the-course-shootout"),
    ],
)
def test_slugs_follow_github(heading: str, slug: str) -> None:
    assert github_slug(heading) == slug


def test_a_broken_link_is_found(tmp_path: Path) -> None:
    page = tmp_path / "page.md"
    page.write_text(
        "# Title\n\nsee [here](other.md), [there](#title), `[not](a-link.md)`\n\n"
        "```\n[nor](this.md)\n```\n",
        encoding="utf-8",
    )
    assert relative_links(page) == ["other.md", "#title"]
    assert anchors(page) == {"title"}
