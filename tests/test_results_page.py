"""docs/results.md and the README's headline are what the generator writes from the
committed result files; the generator on a planted results folder: tables from the
files, missing columns dropped, missing studies "not yet published"."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest

from studies.report import results_page as page

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "results"
README = ROOT / "README.md"
RESULTS_PAGE = ROOT / "docs" / "results.md"
REGENERATE = "python -m studies.report.results_page (or python -m studies.publish)"


def test_the_committed_results_page_is_what_the_generator_writes() -> None:
    committed = RESULTS_PAGE.read_text(encoding="utf-8")
    assert committed == page.render_results_page(RESULTS, RESULTS_PAGE.parent), (
        f"docs/results.md differs from the committed result files: run {REGENERATE}"
    )


def test_the_readme_headline_is_what_the_generator_writes() -> None:
    block = page.readme_headline(README.read_text(encoding="utf-8"))
    assert block == page.render_headline(RESULTS, README.parent).strip("\n"), (
        f"the README's headline block differs from the committed result files: run {REGENERATE}"
    )


def _plant_shootout(results: Path) -> None:
    folder = results / page.SHOOTOUT.name
    folder.mkdir(parents=True)
    pd.DataFrame(
        {
            "controller": ["nlp-ipopt", "peer-dompc", "my-plugin"],
            "runs": [10, 10, 10],
            "failed_runs": [0, 0, 1],
            "aligned_error_trans_mean": [22.4, 24.5, 30.0],
            "aligned_error_trans_std": [0.71, 2.58, float("nan")],
            # no course_error_trans_mean: that column is dropped
            "collision_steps_total": [0, 0, 3],
            "step_time_median": [0.00181, 0.0183, 0.0005],
            "step_time_p95": [0.00419, 0.021, float("nan")],
        }
    ).to_csv(folder / page.SHOOTOUT.table, index=False)


def test_a_planted_summary_makes_the_headline(tmp_path: Path) -> None:
    results = tmp_path / "results"
    _plant_shootout(results)
    headline = page.render_headline(results)
    assert "| `nlp-ipopt` | 10 | 22.40 ± 0.71 | 0 | 0 | 1.81 / 4.19 |" in headline
    # a controller the registry does not know is the project's; its missing values dashes
    assert f"| `my-plugin` | 10 | 30.00 ± {page.NOT_MEASURED} | 3 | 1 | 0.5 / –" in headline
    # the peers solve their own preset: never in the headline's table
    assert "peer-dompc" not in headline
    assert "| course error |" not in headline
    assert "[`results/shootout-course/summary.csv`](results/shootout-course/summary.csv)" in (
        headline
    )
    assert "python -m studies.publish --only shootout-course" in headline


def test_the_page_says_what_is_not_yet_published(tmp_path: Path) -> None:
    results = tmp_path / "results"
    _plant_shootout(results)
    text = page.render_results_page(results)
    assert text.startswith("# Results\n")
    for source in (page.PEERS, page.SUITE, page.SAFETY, page.BENCHMARKS, page.SCALING):
        assert f"Not yet published: run `python -m studies.publish --only {source.name}`." in text
    # the page lives in docs/: its links go up to results/
    assert "(../results/shootout-course/summary.csv)" in text
    assert page.render_headline(results, tmp_path / "docs") in text
    assert "Not yet published: run `python -m studies.publish --only gpi-refinement-course`." in (
        text
    )


def test_the_other_tables_render_from_their_files(tmp_path: Path) -> None:
    results = tmp_path / "results"
    (results / page.SAFETY.name).mkdir(parents=True)
    pd.DataFrame(
        {
            "controller": ["rti-osqp"],
            "part": ["course-crn-noise"],
            "episodes": [1000],
            "collision_episodes": [0],
            "episode_upper": [0.002991],
            "expected_collision_steps_per_1000": [0.218],
            "aligned_error_mean": [23.25],
            "aligned_error_std": [0.97],
        }
    ).to_csv(page.SAFETY.path(results), index=False)
    (results / page.BENCHMARKS.name).mkdir(parents=True)
    pd.DataFrame(
        {
            "benchmark": ["bench_qp"],
            "command": ["python -m studies.bench_qp rti-osqp"],
            "row": ["rti-osqp"],
            "controller": ["rti-osqp"],
            "median_ms": [0.263],
            "p95_ms": [0.71],
            "max_ms": [2.1],
            "baseline": ["rti-osqp numpy fill"],
            "baseline_median_ms": [0.64],
            "ratio": [0.41],
            "target": ["median <= 0.4 ms"],
            "met": [True],
        }
    ).to_csv(page.BENCHMARKS.path(results), index=False)
    (results / page.PEERS.name).mkdir(parents=True)
    pd.DataFrame(
        {
            "peer": ["peer-dompc", "peer-acados-rti"],
            "project": ["nlp-ipopt", "rti-osqp"],
            "preset": ["tuned-sigma", "tuned-sigma"],
            "target": [0.4, 0.8],
            "status": ["compared", "unavailable"],
            "reason": ["", "peer-acados-rti: acados is not installed"],
            "project_median_ms": [1.74, float("nan")],
            "peer_median_ms": [7.65, float("nan")],
            "time_ratio": [0.227, float("nan")],
            "met": [True, None],
            "project_error": [21.94, float("nan")],
            "peer_error": [24.53, float("nan")],
            "error_difference": [-2.59, float("nan")],
            "error_difference_se": [0.8, float("nan")],
            "error_equal_or_lower": [True, None],
        }
    ).to_csv(page.PEERS.path(results), index=False)
    text = page.render_results_page(results)
    assert "| `rti-osqp` | course-crn-noise | 0 in 1000 (<= 0.299 %) | 0.218 | 23.25 ± 0.97 |" in (
        text
    )
    assert (
        "| bench_qp | rti-osqp | `python -m studies.bench_qp rti-osqp` | 0.263 / 0.71 / 2.1 "
        "| rti-osqp numpy fill (0.64 ms) | 0.41 | median <= 0.4 ms | met |" in text
    )
    assert (
        "| `nlp-ipopt` | `peer-dompc` | `tuned-sigma` | 1.74 / 7.65 | 0.227 | <= 0.4 | met "
        "| 21.94 / 24.53 | -2.59 ± 0.80 (equal or lower) |" in text
    )
    # a pair that did not run has no figures: a line under the table says why
    assert "peer-acados-rti` |" not in text
    assert (
        "Not compared: `rti-osqp` against `peer-acados-rti`: "
        "peer-acados-rti: acados is not installed." in text
    )


def test_the_readme_block_is_replaced_and_nothing_else(tmp_path: Path) -> None:
    results = tmp_path / "results"
    _plant_shootout(results)
    readme = tmp_path / "README.md"
    readme.write_text(
        f"# title\n\nbefore\n\n{page.HEADLINE_START}\nold figures\n{page.HEADLINE_END}\n\nafter\n",
        encoding="utf-8",
    )
    page.write_readme_headline(readme, results)
    text = readme.read_text(encoding="utf-8")
    assert text.startswith("# title\n\nbefore\n\n")
    assert text.endswith(f"{page.HEADLINE_END}\n\nafter\n")
    assert "old figures" not in text
    assert page.readme_headline(text) == page.render_headline(results).strip("\n")
    page.write_readme_headline(readme, results)  # a second write changes nothing
    assert readme.read_text(encoding="utf-8") == text


def test_a_readme_without_its_block_is_refused(tmp_path: Path) -> None:
    readme = tmp_path / "README.md"
    readme.write_text("# title\n", encoding="utf-8")
    with pytest.raises(page.HeadlineBlockError):
        page.write_readme_headline(readme, tmp_path / "results")
    assert readme.read_text(encoding="utf-8") == "# title\n"


def test_write_results_page_links_from_where_the_page_lies(tmp_path: Path) -> None:
    results = tmp_path / "results"
    _plant_shootout(results)
    target = tmp_path / "site" / "pages" / "results.md"
    page.write_results_page(results, target)
    assert "(../../results/shootout-course/summary.csv)" in target.read_text(encoding="utf-8")


def _plant_scaling(results: Path) -> None:
    folder = results / page.SCALING.name
    folder.mkdir(parents=True)
    pd.DataFrame(
        {
            "controller": ["rti-osqp", "rti-osqp", "nlp-ipopt"],
            "family": ["sqp", "sqp", "cec-nlp"],
            "axis": ["horizon", "obstacles", "horizon"],
            "points": [21, 12, 21],
            "b": [1.0412, 0.318, 1.87],
            "b_se": [0.05, float("nan"), 0.11],
        }
    ).to_csv(page.SCALING.path(results), index=False)
    (folder / "report.md").write_text("# Scaling\n", encoding="utf-8")


def _plant_refinement(results: Path, report: str) -> None:
    folder = results / page.REFINEMENT.name
    folder.mkdir(parents=True)
    pd.DataFrame(
        {
            "method": ["continuous", "cec"],
            "grid": ["41x41x24", "-"],
            "controller": ["gpi-continuous", "nlp-ipopt"],
            "n_states": [4034400, 0],
            "runs": [20, 20],
            "failed_runs": [1, 0],
            "step_median_ms": [0.61, 18.7],
            "aligned_error_trans_mean": [23.81, 22.4],
            "aligned_error_trans_se": [0.21, 0.18],
            "error_ratio_to_cec": [1.063, 1.0],
            "shared_discounted_cost_mean": [8.9, 8.2],
            "shared_discounted_cost_se": [0.1, 0.12],
            "shared_discounted_cost_vs_cec": [0.7, 0.0],
            "shared_discounted_cost_vs_cec_se": [0.05, 0.0],
            "build_s": [12.5, float("nan")],
            "solve_s": [30.25, float("nan")],
            "peak_memory_gib": [1.25, float("nan")],
        }
    ).to_csv(page.REFINEMENT.path(results), index=False)
    (folder / "report.md").write_text(report, encoding="utf-8")


def test_the_scaling_and_refinement_sections_render_from_their_folders(tmp_path: Path) -> None:
    results = tmp_path / "results"
    _plant_scaling(results)
    finding = "The lowest shared cost of a GPI row is `continuous` on 41x41x24 (8.900)."
    _plant_refinement(
        results,
        "# GPI refinement\n\n## Results\n\n" + finding + "\n\n| method |\n| --- |\n",
    )
    text = page.render_results_page(results)
    # one row per controller, an exponent per axis (no standard error where the fit has none)
    assert "| `rti-osqp` | sqp | 1.04 ± 0.05 | 0.32 | 21 | 12 |" in text
    assert f"| `nlp-ipopt` | cec-nlp | 1.87 ± 0.11 | {page.NOT_MEASURED} | 21 | " in text
    assert "(../results/scaling-course/report.md)" in text
    assert (
        "| `continuous` | 41x41x24 | 4,034,400 | 23.81 ± 0.21 | 1.063 | 8.90 ± 0.10 "
        "| +0.70 ± 0.05 | 42.8 | 1.25 | 0.61 | 20 (1 failed) |" in text
    )
    dash = page.NOT_MEASURED
    assert f"| `cec` | - | {dash} | 22.40 ± 0.18 | 1.000 | 8.20 ± 0.12 | {dash} | {dash} |" in text
    # the study report's own finding, quoted above the table
    assert finding in text
    assert "(../results/gpi-refinement-course/report.md)" in text


def test_a_report_without_its_finding_still_gives_the_table(tmp_path: Path) -> None:
    results = tmp_path / "results"
    _plant_refinement(results, "# GPI refinement\n\nno results heading\n")
    text = page.render_results_page(results)
    assert "| `continuous` | 41x41x24 |" in text and "no results heading" not in text
    (results / page.REFINEMENT.name / "report.md").unlink()
    text = page.render_results_page(results)
    assert "| `continuous` | 41x41x24 |" in text
    assert "gpi-refinement-course/report.md" not in text
