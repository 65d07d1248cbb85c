"""``python -m studies.publish``: the command line, from arguments to the reference set.

Everything that can be refused is checked before anything is written: the study names,
the tree (uncommitted changes, unless ``--allow-dirty``), the output folder and the
executor. A refusal is one line and exit 2, with nothing written or deleted.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

from studies.cli import StudyArgumentParser, UsageError, configure_logging, resolve_executor
from studies.publish.catalog import NAMES, REFERENCE_STUDIES
from studies.publish.currency import stale_folders
from studies.publish.manifest import annotate
from studies.publish.reference import PUBLISH_COMMAND, Context, PublishError, ReferenceStudy
from studies.report.provenance import GENERATED_PATHS, checkout_root, uncommitted_changes
from studies.runner.config import DEFAULT_OUT_ROOT

RESULTS_DIR = "results"
QUICK_OUT = f"{DEFAULT_OUT_ROOT}/publish-quick"
"""Where ``--quick`` writes unless ``--out`` says otherwise: git-ignored, so that a smoke
run never replaces the reference set."""


def build_parser() -> argparse.ArgumentParser:
    parser = StudyArgumentParser(
        prog="python -m studies.publish",
        description="Regenerate the reference set under results/ from the current code: "
        + ", ".join(NAMES)
        + "; then docs/results.md from it.",
        epilog="Exit codes: 0 done, 1 a study failed (or --check found stale folders), "
        "2 bad input (nothing written), 130 interrupted.",
    )
    parser.add_argument(
        "--only", nargs="+", metavar="NAME", help=f"these studies only ({', '.join(NAMES)})"
    )
    parser.add_argument(
        "--quick",
        action="store_true",
        help="smoke profile (a few minutes): few seeds, steps and episodes, a subset of the "
        "suite, benchmarks with few repeats, the scaling and refinement studies' --quick; "
        f"written to {QUICK_OUT}/ unless --out",
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help=f"output root (default: the checkout's {RESULTS_DIR}/)",
    )
    parser.add_argument(
        "--executor",
        default="auto",
        choices=("auto", "serial", "process", "dask"),
        help="the study runner's executor (auto: process when --jobs > 1)",
    )
    parser.add_argument(
        "--jobs", type=int, default=os.cpu_count() or 1, help="parallel runs (default: cores)"
    )
    parser.add_argument(
        "--allow-dirty",
        action="store_true",
        help="run from a tree with uncommitted changes; every manifest says so",
    )
    parser.add_argument(
        "--check",
        action="store_true",
        help="run nothing: list the folders under --out that no longer describe today's code",
    )
    parser.add_argument("--list", action="store_true", help="list the reference studies")
    return parser


def selected(names: Sequence[str] | None) -> list[ReferenceStudy]:
    """The studies ``--only`` names, in the order they are made; all without it."""
    if names is None:
        return list(REFERENCE_STUDIES)
    wanted = [n.strip() for value in names for n in value.split(",") if n.strip()]
    unknown = [n for n in wanted if n not in NAMES]
    if unknown or not wanted:
        named = ", ".join(unknown) or "(none given)"
        raise UsageError(f"--only: unknown study {named}; studies: {', '.join(NAMES)}")
    return [s for s in REFERENCE_STUDIES if s.name in wanted]


def output_root(out: Path | None, quick: bool, root: Path) -> Path:
    if out is not None:
        return out
    return root / (QUICK_OUT if quick else RESULTS_DIR)


def check_out(out: Path) -> None:
    """A :class:`UsageError` unless ``out`` is, or can become, a folder this process can
    write; creates nothing (the probe file in the nearest existing folder is removed)."""
    for parent in (out, *out.parents):
        if not parent.exists():
            continue
        if not parent.is_dir():
            raise UsageError(f"--out {out}: {parent} is a file, not a folder")
        try:
            with tempfile.TemporaryFile(dir=parent, prefix=".publish-check-"):
                pass
        except OSError as exc:
            why = exc.strerror or exc
            raise UsageError(f"--out {out}: cannot write in {parent} ({why})") from None
        return


def outputs(root: Path, out: Path) -> tuple[str, ...]:
    """The paths, relative to the checkout, that a publication into ``out`` writes:
    :data:`~studies.report.provenance.GENERATED_PATHS` and ``out`` itself when it lies
    inside the checkout."""
    try:
        inside = out.resolve().relative_to(root.resolve()).as_posix()
    except ValueError:
        return GENERATED_PATHS
    return GENERATED_PATHS if inside == "." else (*GENERATED_PATHS, f"{inside}/")


def check_tree(
    root: Path, allow_dirty: bool, ignore: Sequence[str] = GENERATED_PATHS
) -> bool | None:
    """Whether the tree is dirty (``None``: not a git checkout); a :class:`UsageError`
    for a dirty or unknown tree unless ``allow_dirty``. The publication's own outputs
    (``ignore``) do not count, so a second run after a first is allowed."""
    changes = uncommitted_changes(root, ignore)
    if changes is None:
        if not allow_dirty:
            raise UsageError(
                f"{root} is not a git checkout, so the results could not name their commit; "
                "--allow-dirty to publish anyway"
            )
        return None
    if changes and not allow_dirty:
        more = f" and {len(changes) - 1} more" if len(changes) > 1 else ""
        raise UsageError(
            f"the tree has uncommitted changes ({changes[0]}{more}); commit them, or "
            "--allow-dirty to mark every manifest as made from a dirty tree"
        )
    return bool(changes)


def write_pages(out: Path, root: Path) -> str:
    """Write the results page from ``out`` (``docs/results.md`` and the README's
    headline for the checkout's results, else ``out/results.md``); what was done."""
    try:
        from studies.report import results_page
    except ModuleNotFoundError as exc:
        if exc.name != "studies.report.results_page":
            raise
        return "note: studies.report.results_page is not there; no results page written"
    if out.resolve() != (root / RESULTS_DIR).resolve():
        results_page.write_results_page(out, out / "results.md")
        return f"results page {out / 'results.md'}"
    results_page.write_results_page(out, root / "docs" / "results.md")
    done = f"results page {root / 'docs' / 'results.md'}"
    write_headline = getattr(results_page, "write_readme_headline", None)
    if write_headline is not None:
        try:
            write_headline(root / "README.md", out)
            done += " and the README's headline"
        except ValueError as exc:  # a README without the headline block
            done += f" (README headline not written: {exc})"
    return done


def publish(studies: Sequence[ReferenceStudy], ctx: Context) -> list[str]:
    """Make each study's folder and record its publication; the failures, one line each."""
    failures = []
    for index, study in enumerate(studies, start=1):
        label = f"[{index}/{len(studies)}] {study.name}"
        what = study.summary if not ctx.quick else "smoke profile (few seeds, steps, episodes)"
        print(f"{label}: {what}", flush=True)
        start = time.perf_counter()
        try:
            made = study.make(study, ctx)
            annotate(ctx.out / study.name, study, ctx, made)
        except PublishError as exc:
            failures.append(f"{study.name}: {exc}")
            print(f"{label}: FAILED: {exc}", file=sys.stderr, flush=True)
            continue
        print(f"{label}: published in {time.perf_counter() - start:.0f} s", flush=True)
    return failures


def list_studies() -> int:
    """``--list``: each reference study with what it holds."""
    width = max(len(s.name) for s in REFERENCE_STUDIES)
    for study in REFERENCE_STUDIES:
        print(f"{study.name:<{width}}  {study.summary}")
    return 0


def run_publication(studies: Sequence[ReferenceStudy], ctx: Context, root: Path) -> int:
    """Publish ``studies`` into ``ctx.out``, then the results page: the exit status (0
    done, 1 a study failed, 130 interrupted)."""
    start = time.perf_counter()
    try:
        failures = publish(studies, ctx)
        note = write_pages(ctx.out, root)
    except KeyboardInterrupt:
        print("interrupted: the folders published so far are complete", file=sys.stderr)
        return 130
    print(
        f"{len(studies) - len(failures)} of {len(studies)} studies published under {ctx.out} "
        f"in {time.perf_counter() - start:.0f} s; {note}"
    )
    for line in failures:
        print(f"failed: {line}", file=sys.stderr)
    return 1 if failures else 0


def run_check(out: Path, studies: Sequence[ReferenceStudy]) -> int:
    lines = stale_folders(out, studies)
    for line in lines:
        print(line)
    if not lines:
        print(f"{out}: every reference folder describes today's code")
    return 1 if lines else 0


def main(argv: Sequence[str] | None = None) -> int:
    configure_logging()
    parser = build_parser()
    args = parser.parse_args(argv)
    root = checkout_root()
    if args.list:
        return list_studies()
    try:
        studies = selected(args.only)
        out = output_root(args.out, args.quick, root)
        if args.check:
            return run_check(out, studies)
        dirty = check_tree(root, args.allow_dirty, outputs(root, out))
        check_out(out)
        executor = resolve_executor(args.executor, args.jobs)
    except UsageError as exc:
        parser.error(str(exc))  # one line, exit 2
    command = (*PUBLISH_COMMAND, *(sys.argv[1:] if argv is None else argv))
    ctx = Context(out, args.quick, executor, args.jobs, command, dirty)
    return run_publication(studies, ctx, root)
