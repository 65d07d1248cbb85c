"""``docs/results.md`` and the README's headline, written from the committed result files.

Every figure the README and ``docs/`` quote comes from a file under ``results/`` through
this module, never by hand, so that a figure cannot drift from the file behind it: a test
(``tests/test_results_page.py``) checks that the committed page and the README's block
equal what this module writes from the committed files. ``python -m studies.publish``
regenerates the files and then calls :func:`write_results_page` and
:func:`write_readme_headline`; ``python -m studies.report.results_page`` rewrites the page
and the block from the files as they are (no study is run).

Each section names its source file and the command that regenerates it. A study whose
file is missing is "not yet published" with that command; a column missing from a file
drops that column of the table (a cell whose value is missing is a dash), so that a
table written by an older or newer study still renders.

    python -m studies.report.results_page              # results/ -> docs/results.md, README
"""

from __future__ import annotations

import argparse
import math
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd

from mpc_zoo.fileio import replaced_atomically
from studies.report.tables import (
    NOT_MEASURED,
    format_count,
    format_number,
    markdown_table,
)
from studies.runner.folder import MANIFEST_FILE

HEADLINE_START = "<!-- headline:start -->"
HEADLINE_END = "<!-- headline:end -->"
"""The markers of the README's generated block; everything between them is
:func:`render_headline`'s output."""

PUBLISH_COMMAND = "python -m studies.publish"
PAGE_COMMAND = "python -m studies.report.results_page"
PEER_FAMILY = "peer"
"""The registry family of the peer toolkits, which the headline leaves to the peers'
section: they run on their own preset, so their rows solve another problem."""


@dataclass(frozen=True)
class Source:
    """One published study: the folder ``publish`` writes under ``results/`` (its name is
    also the name ``--only`` takes) and the table a section is built from."""

    name: str
    table: str

    def path(self, results_dir: Path) -> Path:
        return results_dir / self.name / self.table

    @property
    def command(self) -> str:
        return f"{PUBLISH_COMMAND} --only {self.name}"


SHOOTOUT = Source("shootout-course", "summary.csv")
PEERS = Source("peers-versus", "summary.csv")
SUITE = Source("suite-standard", "aggregate.csv")
SAFETY = Source("safety-headline", "summary.csv")
BENCHMARKS = Source("benchmarks", "benchmarks.csv")


# -- tables whose columns may be missing -------------------------------------------------
Row = Mapping[str, Any]


@dataclass(frozen=True)
class Column:
    """One column of a rendered table, made from the file's columns ``keys``; shown when
    the file has at least one of them (``cell`` sees a missing one as None)."""

    header: str
    keys: tuple[str, ...]
    cell: Callable[[Row], str]


def _value(row: Row, key: str) -> Any:
    value = row.get(key)
    # pandas reads an empty cell as NaN (a float); a text column is then mixed
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return None
    return value


def _text(row: Row, *keys: str) -> str:
    """The first of ``keys`` the row has a value for, as text; a dash for none."""
    for key in keys:
        value = _value(row, key)
        if value is not None:
            return str(value)
    return NOT_MEASURED


def _code(row: Row, key: str) -> str:
    value = _value(row, key)
    return NOT_MEASURED if value is None else f"`{value}`"


def _number(key: str, digits: int = 2) -> Callable[[Row], str]:
    """The column ``key`` as the report writes numbers (``digits`` decimals below 10, one
    fewer above)."""
    return lambda row: format_number(_float(_value(row, key)), digits)


def _fixed(key: str, decimals: int = 2) -> Callable[[Row], str]:
    """The column ``key`` to ``decimals`` places: errors are compared across rows to the
    second decimal, which a significant-digit rule would drop above 10."""
    return lambda row: _decimals(_value(row, key), decimals)


def _decimals(value: Any, decimals: int = 2) -> str:
    number = _float(value)
    return NOT_MEASURED if number is None else f"{number:.{decimals}f}"


def _spread(row: Row, mean: str, std: str) -> str:
    """``mean ± std`` to two decimals; the spread a dash where it was not measured."""
    if _float(_value(row, mean)) is None:
        return NOT_MEASURED
    return f"{_decimals(_value(row, mean))} ± {_decimals(_value(row, std))}"


def _float(value: Any) -> float | None:
    """A number read back as a float (counts too), None where it is not one."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        return None
    return number if math.isfinite(number) else None


def _ms(value: Any) -> str:
    """Seconds as milliseconds with three significant digits (a dash when missing)."""
    seconds = _float(value)
    return NOT_MEASURED if seconds is None else _significant(seconds * 1e3)


def _significant(value: Any) -> str:
    """Three significant digits: step times span 0.02 to 300 ms across the rows."""
    number = _float(value)
    return NOT_MEASURED if number is None else f"{number:.3g}"


def _pair(first: str, second: str) -> str:
    return NOT_MEASURED if first == second == NOT_MEASURED else f"{first} / {second}"


def render_table(frame: pd.DataFrame, columns: Sequence[Column]) -> str:
    """``frame`` as a Markdown table of those ``columns`` the file has."""
    shown = [c for c in columns if any(k in frame.columns for k in c.keys)]
    if not shown:
        return "The file has none of the columns this page shows."
    records = frame.to_dict("records")
    if not records:
        return "The file has no rows."
    rows = [[c.cell(record) for c in shown] for record in records]
    return markdown_table([c.header for c in shown], rows)


# -- the sections ------------------------------------------------------------------------
HEADLINE_COLUMNS: tuple[Column, ...] = (
    Column("controller", ("controller",), lambda r: _code(r, "controller")),
    Column("episodes", ("runs",), lambda r: format_count(_value(r, "runs"))),
    Column(
        "aligned error",
        ("aligned_error_trans_mean",),
        lambda r: _spread(r, "aligned_error_trans_mean", "aligned_error_trans_std"),
    ),
    Column("course error", ("course_error_trans_mean",), _fixed("course_error_trans_mean")),
    Column(
        "collision steps",
        ("collision_steps_total",),
        lambda r: format_count(_value(r, "collision_steps_total")),
    ),
    Column("failed runs", ("failed_runs",), lambda r: format_count(_value(r, "failed_runs"))),
    Column(
        "step median / p95 [ms]",
        ("step_time_median", "step_time_p95"),
        lambda r: _pair(_ms(_value(r, "step_time_median")), _ms(_value(r, "step_time_p95"))),
    ),
)

SUITE_COLUMNS: tuple[Column, ...] = (
    Column("controller", ("controller",), lambda r: _code(r, "controller")),
    Column("family", ("family",), lambda r: _text(r, "family")),
    Column("success rate", ("success_rate",), _number("success_rate", 3)),
    Column("aligned error / best (SGM)", ("error_ratio_sgm",), _number("error_ratio_sgm", 3)),
    Column(
        "median step / best (SGM)",
        ("step_median_ratio_sgm",),
        _number("step_median_ratio_sgm", 1),
    ),
    Column("p95 step / best (SGM)", ("step_p95_ratio_sgm",), _number("step_p95_ratio_sgm", 1)),
    Column("runs", ("runs",), lambda r: format_count(_value(r, "runs"))),
    Column("scenarios", ("scenarios",), lambda r: format_count(_value(r, "scenarios"))),
    Column("skipped", ("skipped",), lambda r: format_count(_value(r, "skipped"))),
)


def _collision_episodes(row: Row) -> str:
    """``0 in 2000 (<= 0.150 %)``: the count, the episodes, the one-sided 95 % bound."""
    count, episodes = _float(_value(row, "collision_episodes")), _float(_value(row, "episodes"))
    if count is None:
        return NOT_MEASURED
    text = f"{int(count)}" if episodes is None else f"{int(count)} in {int(episodes)}"
    bound = _float(_value(row, "episode_upper"))
    return text if bound is None else f"{text} (<= {100 * bound:.3f} %)"


SAFETY_COLUMNS: tuple[Column, ...] = (
    Column("controller", ("controller",), lambda r: _code(r, "controller")),
    Column("part", ("part",), lambda r: _text(r, "part")),
    Column(
        "episodes with a collision (95 % bound)",
        ("collision_episodes",),
        _collision_episodes,
    ),
    Column(
        "collision steps",
        ("collision_steps",),
        lambda r: format_count(_value(r, "collision_steps")),
    ),
    Column(
        "expected collision steps per 1000",
        ("expected_collision_steps_per_1000",),
        _number("expected_collision_steps_per_1000", 3),
    ),
    Column("smallest clearance [m]", ("min_clearance",), _number("min_clearance", 3)),
    Column(
        "aligned error",
        ("aligned_error_mean",),
        lambda r: _spread(r, "aligned_error_mean", "aligned_error_std"),
    ),
)


def _met(row: Row) -> str:
    value = _value(row, "met")
    if value is None:
        return NOT_MEASURED
    if isinstance(value, str):
        truth = value.strip().lower()
        if truth in ("true", "false"):
            return "met" if truth == "true" else "MISSED"
        return value
    return "met" if bool(value) else "MISSED"


def _baseline(row: Row) -> str:
    """The same-run baseline row's name and its median step, ``numpy fill (0.371 ms)``."""
    name, median = _value(row, "baseline"), _float(_value(row, "baseline_median_ms"))
    if name is None:
        return NOT_MEASURED
    return str(name) if median is None else f"{name} ({_significant(median)} ms)"


BENCHMARK_COLUMNS: tuple[Column, ...] = (
    Column("benchmark", ("benchmark",), lambda r: _text(r, "benchmark")),
    Column("row", ("row", "what"), lambda r: _text(r, "row", "what")),
    Column("command", ("command",), lambda r: _code(r, "command")),
    Column(
        "median / p95 / max [ms]",
        ("median_ms", "p95_ms", "max_ms"),
        lambda r: " / ".join(_significant(_value(r, k)) for k in ("median_ms", "p95_ms", "max_ms")),
    ),
    Column("same-run baseline", ("baseline",), _baseline),
    Column("ratio to it", ("ratio",), _number("ratio", 2)),
    Column("target", ("target",), lambda r: _text(r, "target")),
    Column("met", ("met",), _met),
)


def _paired(row: Row) -> str:
    """``-0.12 ± 0.05 (equal or lower)``: project minus peer over common seeds, its
    standard error, and the comparison's verdict where the file has it."""
    mean = _float(_value(row, "error_difference"))
    if mean is None:
        return NOT_MEASURED
    text = f"{mean:+.2f} ± {_decimals(_value(row, 'error_difference_se'))}"
    verdict = _value(row, "error_equal_or_lower")
    if verdict is None:
        return text
    lower = verdict.strip().lower() == "true" if isinstance(verdict, str) else bool(verdict)
    return f"{text} ({'equal or lower' if lower else 'HIGHER'})"


PEER_COLUMNS: tuple[Column, ...] = (
    Column("project", ("project",), lambda r: _code(r, "project")),
    Column("peer", ("peer",), lambda r: _code(r, "peer")),
    Column("preset", ("preset",), lambda r: _code(r, "preset")),
    Column(
        "step median [ms], project / peer",
        ("project_median_ms", "peer_median_ms"),
        lambda r: _pair(
            _significant(_value(r, "project_median_ms")), _significant(_value(r, "peer_median_ms"))
        ),
    ),
    Column("time ratio project / peer", ("time_ratio",), _number("time_ratio", 3)),
    Column(
        "target",
        ("target",),
        lambda r: NOT_MEASURED if _value(r, "target") is None else f"<= {_text(r, 'target')}",
    ),
    Column("met", ("met",), _met),
    Column(
        "aligned error, project / peer",
        ("project_error", "peer_error"),
        lambda r: _pair(_decimals(_value(r, "project_error")), _decimals(_value(r, "peer_error"))),
    ),
    Column("project - peer (paired)", ("error_difference",), _paired),
    Column("peer setup [s]", ("peer_setup_s",), _number("peer_setup_s", 2)),
)

COMPARED = "compared"
"""The ``status`` of a pair the comparison ran; any other (``unavailable``) is listed
below the table with its ``reason``, since it has no figures."""


def _peers_table(frame: pd.DataFrame) -> str:
    if "status" not in frame.columns:
        return render_table(frame, PEER_COLUMNS)
    ran = frame["status"].fillna("") == COMPARED
    parts = [render_table(frame[ran], PEER_COLUMNS)] if ran.any() else []
    for row in frame[~ran].to_dict("records"):
        pair = f"{_code(row, 'project')} against {_code(row, 'peer')}"
        parts.append(f"Not compared: {pair}: {_text(row, 'reason', 'status')}.")
    return "\n\n".join(parts) if parts else "The file has no rows."


def _link(path: Path, page_dir: Path, shown: str) -> str:
    """A Markdown link to ``path`` relative to the page's folder, showing ``shown``."""
    target = Path(os.path.relpath(path, page_dir)).as_posix()
    return f"[`{shown}`]({target})"


def _shown_path(source: Source, results_dir: Path) -> str:
    """The file as the repository names it (``results/NAME/FILE``)."""
    return f"{results_dir.name}/{source.name}/{source.table}"


def _not_published(source: Source) -> str:
    return f"Not yet published: run `{source.command}`."


def _citation(source: Source, results_dir: Path, page_dir: Path) -> str:
    """Where the table comes from, how it was made (the folder's manifest, where it has
    one) and the command that makes it again."""
    link = _link(source.path(results_dir), page_dir, _shown_path(source, results_dir))
    manifest = results_dir / source.name / MANIFEST_FILE
    made = (
        f" (how it was made: {_link(manifest, page_dir, MANIFEST_FILE)})"
        if manifest.is_file()
        else ""
    )
    return f"Source: {link}{made}; regenerated by `{source.command}`."


def _section(
    source: Source,
    results_dir: Path,
    page_dir: Path,
    render: Callable[[pd.DataFrame], str],
    note: str = "",
) -> str:
    """A section's body: the table and its citation, or "not yet published"."""
    path = source.path(results_dir)
    if not path.is_file():
        return _not_published(source)
    table = render(pd.read_csv(path))
    parts = [note, table, _citation(source, results_dir, page_dir)]
    return "\n\n".join(p for p in parts if p)


def _is_peer(row: Row) -> bool:
    """A peer toolkit's row: by the table's ``family`` column where it has one, else by
    the registry (which knows the peers' names without their toolkits installed)."""
    family = _value(row, "family")
    if isinstance(family, str):
        return family == PEER_FAMILY
    import mpc_zoo.controllers as controllers  # the registry only: no solver is imported

    try:
        return controllers.spec(str(_value(row, "controller"))).family == PEER_FAMILY
    except controllers.UnknownControllerError:
        return False  # a plugin's controller that is not registered here: the project's


def _headline_table(frame: pd.DataFrame) -> str:
    if "controller" in frame.columns:
        frame = frame[[not _is_peer(r) for r in frame.to_dict("records")]]
    return render_table(frame, HEADLINE_COLUMNS)


HEADLINE_NOTE = (
    "The course scenario: every default controller of the project, common random numbers. "
    "Aligned error is x_{t+1} against r_{t+1} summed over the episode (mean ± standard "
    "deviation over episodes; the noise alone costs about 12.0), course error x_{t+1} "
    "against r_t as public write-ups quote it; step time is the whole controller call over "
    "warm steps. A count of 0 collision steps in a few episodes is not a safety claim: "
    "the safety study measures the risk over thousands of episodes."
)


def render_headline(results_dir: Path, page_dir: Path | None = None) -> str:
    """The headline table (the course shootout's summary, the peers left out) with its
    source and command; links are relative to ``page_dir`` (default: the repository
    root, ``results_dir``'s parent, where the README lies)."""
    results_dir = Path(results_dir)
    page_dir = results_dir.parent if page_dir is None else Path(page_dir)
    return _section(SHOOTOUT, results_dir, page_dir, _headline_table, HEADLINE_NOTE)


def render_results_page(results_dir: Path, page_dir: Path | None = None) -> str:
    """``docs/results.md`` from the files under ``results_dir``; links are relative to
    ``page_dir`` (default: ``docs/`` beside ``results_dir``)."""
    results_dir = Path(results_dir)
    page_dir = results_dir.parent / "docs" if page_dir is None else Path(page_dir)
    sections = [
        (
            "Headline: the course shootout",
            render_headline(results_dir, page_dir),
        ),
        (
            "The peer toolkits, each against its project counterpart",
            _section(
                PEERS,
                results_dir,
                page_dir,
                _peers_table,
                "Each pair solves one problem (both sides on the peers' preset); how the "
                "formulations differ is in [peers.md](peers.md).",
            ),
        ),
        (
            "The standard suite",
            _section(
                SUITE,
                results_dir,
                page_dir,
                lambda f: render_table(f, SUITE_COLUMNS),
                "Every default controller on the built-in `standard` scenarios. Success: "
                "an episode with no collision and no failed step; ratios are to the best "
                "controller on each scenario, as shifted geometric means (SGM).",
            ),
        ),
        (
            "Safety",
            _section(
                SAFETY,
                results_dir,
                page_dir,
                lambda f: render_table(f, SAFETY_COLUMNS),
                "Fresh seeds per noise mode; the bound is the exact one-sided "
                "Clopper-Pearson 95 % upper bound of the per-episode risk. What the "
                "figures mean: [safety.md](safety.md).",
            ),
        ),
        (
            "Benchmarks",
            _section(
                BENCHMARKS,
                results_dir,
                page_dir,
                lambda f: render_table(f, BENCHMARK_COLUMNS),
                "Milliseconds per step at one seed, each against a baseline measured in "
                "the same run. How to read them: [benchmarks.md](benchmarks.md).",
            ),
        ),
    ]
    lines = [
        "# Results",
        "",
        "Generated by `studies/report/results_page.py` from the committed files under "
        f"`{results_dir.name}/`; do not edit by hand. `{PUBLISH_COMMAND}` reruns every study "
        f"and rewrites this page; `{PAGE_COMMAND}` rewrites it from the files as they are.",
    ]
    for title, body in sections:
        lines += ["", f"## {title}", "", body]
    return "\n".join(lines) + "\n"


def write_results_page(results_dir: Path, docs_path: Path) -> None:
    """Write :func:`render_results_page` to ``docs_path`` (links relative to its folder)."""
    docs_path = Path(docs_path)
    text = render_results_page(results_dir, docs_path.parent)
    with replaced_atomically(docs_path) as tmp:
        tmp.write_text(text, encoding="utf-8")


class HeadlineBlockError(ValueError):
    """The README has no (or a broken) headline block to fill."""


def readme_headline(text: str) -> str:
    """What the README's headline block holds now (without the markers and the blank
    lines around it)."""
    start, end = text.find(HEADLINE_START), text.find(HEADLINE_END)
    if start < 0 or end < start or text.count(HEADLINE_START) != 1:
        raise HeadlineBlockError(
            f"expected one {HEADLINE_START} ... {HEADLINE_END} block in the README"
        )
    return text[start + len(HEADLINE_START) : end].strip("\n")


def with_headline(text: str, headline: str) -> str:
    """``text`` with its headline block holding ``headline``."""
    readme_headline(text)  # checks the markers
    before, _, rest = text.partition(HEADLINE_START)
    _, _, after = rest.partition(HEADLINE_END)
    return f"{before}{HEADLINE_START}\n{headline.strip(chr(10))}\n{HEADLINE_END}{after}"


def write_readme_headline(readme_path: Path, results_dir: Path) -> None:
    """Fill the README's headline block with :func:`render_headline` (links relative to
    the README's folder); the rest of the README is left as it is."""
    readme_path = Path(readme_path)
    text = readme_path.read_text(encoding="utf-8")
    new = with_headline(text, render_headline(results_dir, readme_path.parent))
    if new != text:
        with replaced_atomically(readme_path) as tmp:
            tmp.write_text(new, encoding="utf-8")


def main(argv: list[str] | None = None) -> int:
    root = Path(__file__).resolve().parents[2]
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--results", type=Path, default=root / "results")
    parser.add_argument("--page", type=Path, default=root / "docs" / "results.md")
    parser.add_argument("--readme", type=Path, default=root / "README.md")
    args = parser.parse_args(argv)
    write_results_page(args.results, args.page)
    write_readme_headline(args.readme, args.results)
    print(f"wrote {args.page} and the headline block of {args.readme}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
