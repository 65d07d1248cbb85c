"""Where a step's time goes: solver, fill/update and the rest (step - solve - build) per
warm step, pooled per controller in the summary, tabled in the report's compute section
and drawn as one stacked bar per controller."""

from __future__ import annotations

import math
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
from matplotlib.colors import to_rgb
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle

import mpc_zoo.controllers as controllers
from mpc_zoo.model import Problem
from mpc_zoo.simulate import simulate
from studies import plots, report
from studies.plots import breakdown, style
from studies.runner.summary import (
    BREAKDOWN_PARTS,
    SUMMARY_COLUMNS,
    rest_time,
    step_breakdown,
    summarise,
    time_breakdown,
)

MS = 1e-3


def _steps(solve: list[float], build: list[float], step: list[float]) -> pd.DataFrame:
    """A step table of one run, times in ms, stored as float32 as the study's steps are."""
    return pd.DataFrame(
        {
            "t": np.arange(len(step)),
            "solve_time": np.asarray(solve, dtype=np.float32) * np.float32(MS),
            "build_time": np.asarray(build, dtype=np.float32) * np.float32(MS),
            "step_time": np.asarray(step, dtype=np.float32) * np.float32(MS),
        }
    )


# -- the per-step parts --------------------------------------------------------------------
def test_parts_are_pooled_medians_of_the_warm_steps() -> None:
    # t = 0 is the cold step (100 ms of first-call work): never in the breakdown
    steps = _steps(
        solve=[90.0, 1.0, 2.0, 3.0, 4.0, 5.0],
        build=[5.0, 0.5, 0.5, 1.0, 1.0, 1.0],
        step=[100.0, 2.0, 3.5, 4.5, 6.0, 7.0],
    )
    parts = step_breakdown(steps)
    assert parts["breakdown_solve_median"] == pytest.approx(3.0 * MS, rel=1e-6)
    assert parts["breakdown_build_median"] == pytest.approx(1.0 * MS, rel=1e-6)
    # rests of the warm steps: 0.5, 1.0, 0.5, 1.0, 1.0 ms
    assert parts["breakdown_rest_median"] == pytest.approx(1.0 * MS, rel=1e-5)
    assert parts["breakdown_negative_rest_steps"] == 0
    assert rest_time(steps)[0] == pytest.approx(5.0 * MS, rel=1e-5)


def test_a_negative_rest_is_clipped_at_zero_and_counted() -> None:
    # steps 2 and 3: solver and fill exceed the step (spans on different clocks)
    steps = _steps(
        solve=[1.0, 1.0, 3.0, 2.0, 1.0],
        build=[1.0, 1.0, 1.0, 1.0, 1.0],
        step=[3.0, 2.5, 2.0, 2.5, 2.5],
    )
    parts = step_breakdown(steps)
    assert parts["breakdown_negative_rest_steps"] == 2
    # warm rests 0.5, -2.0, -0.5, 0.5 clip to 0.5, 0, 0, 0.5: median 0.25, not -0.0
    assert parts["breakdown_rest_median"] == pytest.approx(0.25 * MS, rel=1e-5)
    assert rest_time(steps).min() < 0  # the unclipped rest keeps the sign


def test_float32_rounding_of_nested_spans_is_not_a_timing_bug() -> None:
    rng = np.random.default_rng(0)
    solve = rng.uniform(0.0, 50.0, 2000)
    build = rng.uniform(0.0, 20.0, 2000)
    step = solve + build  # rest exactly 0 in float64: only float32 rounding differs
    parts = step_breakdown(_steps(list(solve), list(build), list(step)))
    assert parts["breakdown_negative_rest_steps"] == 0
    assert parts["breakdown_rest_median"] < 1e-9


def test_no_breakdown_without_the_three_times_or_a_warm_step() -> None:
    for steps in (None, _steps([1.0], [1.0], [3.0]), _steps([1.0], [1.0], [3.0]).iloc[:, :3]):
        parts = step_breakdown(steps)
        assert set(parts) == {
            *(f"breakdown_{p}_median" for p in BREAKDOWN_PARTS),
            "breakdown_negative_rest_steps",
        }
        assert all(math.isnan(v) for v in parts.values())


@pytest.mark.parametrize("name", ["baseline-p", "rti-osqp", "nlp-fatrop", "ltv-osqp"])
def test_real_controllers_nest_their_spans(name: str) -> None:
    """The rollouts' own per-step times: solver and fill are spans inside the step."""
    if name not in controllers.available():
        pytest.skip(f"{name} is not installed here")
    frame = simulate(controllers.make(name), seed=0, n_steps=25).to_frame()
    parts = step_breakdown(frame)
    assert parts["breakdown_negative_rest_steps"] == 0
    assert parts["breakdown_rest_median"] > 0  # every step has some Python around it
    if name == "baseline-p":  # no solver, no problem to fill: all of it is the rest
        assert parts["breakdown_solve_median"] == 0 and parts["breakdown_build_median"] == 0
        step = frame.loc[frame["t"] > 0, "step_time"].median()
        assert parts["breakdown_rest_median"] == pytest.approx(step, rel=1e-6)
    else:
        assert parts["breakdown_solve_median"] > 0


# -- the summary ---------------------------------------------------------------------------
def _study(names: list[str], seeds: list[int]) -> tuple[pd.DataFrame, pd.DataFrame]:
    runs, steps = [], []
    for name in names:
        for seed in seeds:
            rollout = simulate(controllers.make(name), seed=seed, n_steps=15)
            key = {"controller": name, "scenario": "course", "seed": seed}
            runs.append({**key, "status": "ok", "n_steps": 15, "wall_time": 0.1,
                         **rollout.metrics()})  # fmt: skip
            steps.append(rollout.to_frame().assign(**key))
    return pd.DataFrame(runs), pd.concat(steps, ignore_index=True)


def test_summary_breakdown_pools_the_warm_steps_of_successful_runs_only() -> None:
    runs, steps = _study(["baseline-p"], [0, 1, 2])
    runs.loc[runs["seed"] == 2, "status"] = "failed"
    # the failed run's steps would make every rest negative: they must not count
    failed = steps["seed"] == 2
    steps.loc[failed, "solve_time"] = steps.loc[failed, "step_time"] * 3
    row = summarise(runs, steps).loc["baseline-p"]
    kept = steps[(steps["seed"] < 2) & (steps["t"] > 0)]
    assert row["breakdown_negative_rest_steps"] == 0
    assert row["breakdown_rest_median"] == pytest.approx(float(np.median(rest_time(kept))))
    for column in SUMMARY_COLUMNS:
        if column.startswith("breakdown_"):
            assert not column.endswith("_mean"), column  # medians: no spread column owed


def test_summary_without_steps_has_no_breakdown() -> None:
    runs, _ = _study(["baseline-p"], [0])
    row = summarise(runs).loc["baseline-p"]
    assert math.isnan(row["breakdown_rest_median"])
    assert time_breakdown(summarise(runs)).empty


def _summary(**parts_ms: tuple[float, float, float, float]) -> pd.DataFrame:
    """Per controller (solve, build, rest, negative steps), times in ms; step median = sum."""
    rows = {}
    for name, (solve, build, rest, negative) in parts_ms.items():
        rows[name.replace("_", "-")] = {
            "breakdown_solve_median": solve * MS,
            "breakdown_build_median": build * MS,
            "breakdown_rest_median": rest * MS,
            "breakdown_negative_rest_steps": negative,
            "step_time_median": (solve + build + rest) * MS,
        }
    frame = pd.DataFrame.from_dict(rows, orient="index")
    frame.index.name = "controller"
    return frame


SHOOTOUT_LIKE = _summary(
    rti_osqp=(0.11, 0.23, 0.05, 0),
    nlp_fatrop=(0.47, 0.02, 0.03, 0),
    ltv_osqp=(6.05, 0.34, 0.08, 0),
    gpi=(0.045, 0.0, 0.002, 0),
    baseline_p=(0.0, 0.0, 0.02, 0),
)


def test_time_breakdown_shares_add_up_and_follow_the_order() -> None:
    summary = SHOOTOUT_LIKE.copy()
    summary.loc["nlp-ipopt"] = math.nan  # a controller without a breakdown is left out
    table = time_breakdown(summary, order=["gpi", "nlp-ipopt", "rti-osqp", "not-here"])
    assert list(table.index) == ["gpi", "rti-osqp"]
    shares = table[[f"{p}_share" for p in BREAKDOWN_PARTS]].sum(axis=1)
    assert np.allclose(shares, 1.0)
    rti = table.loc["rti-osqp"]
    assert rti["build_ms"] == pytest.approx(0.23)
    assert rti["build_share"] == pytest.approx(0.23 / 0.39)
    assert rti["total_ms"] == pytest.approx(0.39)


# -- the report ----------------------------------------------------------------------------
def _cells(text: str, name: str) -> dict[str, str]:
    lines = text.splitlines()
    header_index = next(i for i, line in enumerate(lines) if "| fill/update [ms] |" in line)
    header = [c.strip() for c in lines[header_index].strip("|").split("|")]
    for line in lines[header_index + 2 :]:
        if not line.startswith("|"):
            break
        cells = [c.strip() for c in line.strip("|").split("|")]
        if cells[0] == f"`{name}`":
            return dict(zip(header, cells, strict=True))
    raise AssertionError(f"no row for {name}")


def test_breakdown_table_in_ms_and_shares_with_dashes_for_absent_parts() -> None:
    text = report.breakdown_table(SHOOTOUT_LIKE)
    assert text is not None
    rti = _cells(text, "rti-osqp")
    assert (rti["solver [ms]"], rti["fill/update [ms]"], rti["rest [ms]"]) == (
        "0.11",
        "0.23",
        "0.05",
    )
    assert (rti["solver share"], rti["fill/update share"], rti["rest share"]) == (
        "28 %",
        "59 %",
        "13 %",
    )
    assert rti["step median [ms]"] == "0.39"
    assert rti["steps with rest < 0"] == "0"
    baseline = _cells(text, "baseline-p")  # no solver, nothing to fill: dashes, not 0
    assert baseline["solver [ms]"] == baseline["fill/update [ms]"] == report.NOT_MEASURED
    assert baseline["rest share"] == "100 %"
    assert _cells(text, "gpi")["fill/update share"] == report.NOT_MEASURED


def test_a_negative_rest_is_reported_as_a_timing_bug() -> None:
    summary = _summary(rti_clarabel=(0.3, 0.1, 0.0, 7), rti_osqp=(0.11, 0.23, 0.05, 0))
    lines = report.breakdown_lines(summary)
    text = "\n".join(lines)
    assert _cells(text, "rti-clarabel")["steps with rest < 0"] == "7 **(timing bug)**"
    assert _cells(text, "rti-osqp")["steps with rest < 0"] == "0"
    bug = [line for line in lines if line.startswith("**Timing bug")]
    assert bug == ["**Timing bug: steps whose solver and fill exceed the step**: "
                   "`rti-clarabel` (7)."]  # fmt: skip


def test_no_breakdown_section_for_a_summary_without_one() -> None:
    summary = pd.DataFrame({"step_time_median": [1e-3]}, index=pd.Index(["x"], name="controller"))
    assert report.breakdown_table(summary) is None
    assert report.breakdown_lines(summary) == []


def _report_summary(**overrides: Any) -> pd.DataFrame:
    rows = {}
    for name, parts in SHOOTOUT_LIKE.iterrows():
        row: dict[str, Any] = {
            column: 1 if dtype.startswith("int") else 1.0
            for column, dtype in SUMMARY_COLUMNS.items()
        }
        row.update(parts.to_dict(), **overrides)
        rows[name] = row
    frame = pd.DataFrame.from_dict(rows, orient="index")
    frame.index.name = "controller"
    return frame


def test_the_report_shows_the_breakdown_and_its_figure_in_the_compute_section(
    tmp_path: Path,
) -> None:
    summary = _report_summary()
    figures = {
        report.BREAKDOWN_FIGURE: plots.plot_time_breakdown(summary, tmp_path)[0],
        "Other": tmp_path / "other.png",
    }
    path = report.write_report(
        tmp_path / "report.md",
        title="t",
        summary=summary,
        runs=pd.DataFrame({"controller": list(summary.index), "seed": 0, "status": "ok"}),
        config_lines=[],
        controller_info={},
        figures=figures,
        problem=Problem(n_steps=40),
        env={
            "date": "d",
            "cpu": "c",
            "cores": 2,
            "usable_cores": 2,
            "platform": "p",
            "python": "3.11",
            "libraries": {},
            "qpsolvers_backends": [],
        },
        made_by=report.Provenance(version="0", commit=None, dirty=None, command=""),
    )
    text = path.read_text(encoding="utf-8")
    compute = text[text.index("## Compute") : text.index("## Reliability")]
    figures_part = text[text.index("## Figures") :]
    assert "### Where each step's time goes" in compute
    assert "](time_breakdown.png)" in compute and "[PDF](time_breakdown.pdf)" in compute
    assert "time_breakdown" not in figures_part  # shown once, beside its table
    assert "](other.png)" in figures_part
    assert compute.index("| fill/update [ms] |") < compute.index("time_breakdown.png")


# -- the figure ----------------------------------------------------------------------------
@pytest.fixture
def saved(monkeypatch: pytest.MonkeyPatch) -> Iterator[dict[str, Figure]]:
    figures: dict[str, Figure] = {}

    def recording_save(fig: Figure, out_dir: Path, stem: str, *args: object) -> list[Path]:
        figures[stem] = fig
        return style.save(fig, out_dir, stem, *args)  # type: ignore[arg-type]

    monkeypatch.setattr(breakdown, "save", recording_save)
    yield figures


def _bars(fig: Figure) -> list[list[Rectangle]]:
    """Each panel's bar segments, in drawing order (controller by controller)."""
    return [[p for p in ax.patches if isinstance(p, Rectangle)] for ax in fig.axes]


def test_figure_stacks_the_parts_in_ms_and_as_shares(
    tmp_path: Path, saved: dict[str, Figure]
) -> None:
    written = plots.plot_time_breakdown(SHOOTOUT_LIKE, tmp_path)
    assert {p.name for p in written} == {f"time_breakdown.{f}" for f in plots.FORMATS}
    assert all(p.stat().st_size > 1000 for p in written)
    fig = saved["time_breakdown"]
    absolute, shares = _bars(fig)
    names = list(SHOOTOUT_LIKE.index)
    assert len(absolute) == len(shares) == 3 * len(names)  # one segment per part each
    for index, name in enumerate(names):
        colour = style.controller_style(name).color
        segments = absolute[3 * index : 3 * index + 3]
        expected = [SHOOTOUT_LIKE.loc[name, f"breakdown_{p}_median"] / MS for p in BREAKDOWN_PARTS]
        assert [s.get_width() for s in segments] == pytest.approx(expected)
        # stacked: each part starts where the previous ended, all on the controller's row
        assert segments[1].get_x() == pytest.approx(expected[0])
        assert segments[2].get_x() == pytest.approx(expected[0] + expected[1])
        assert len({round(s.get_y(), 6) for s in segments}) == 1
        assert all(np.allclose(s.get_edgecolor()[:3], to_rgb(colour)) for s in segments)
        widths = [s.get_width() for s in shares[3 * index : 3 * index + 3]]
        assert sum(widths) == pytest.approx(100.0)
    tick_labels = [t.get_text() for t in fig.axes[0].get_yticklabels()]
    assert tick_labels == names
    unit = re.compile(r"\[[^\]]+\]")
    for ax in fig.axes:
        assert unit.search(ax.get_xlabel()), ax.get_xlabel()
    # every bar's median step is written beside it: the fastest are readable in ms too
    texts = [t.get_text() for t in fig.axes[0].texts]
    assert "step 0.02 ms" in texts and "step 6.47 ms" in texts


def test_figure_names_timing_bugs_and_missing_breakdowns(
    tmp_path: Path, saved: dict[str, Figure]
) -> None:
    summary = _summary(rti_clarabel=(0.3, 0.1, 0.0, 7), rti_osqp=(0.11, 0.23, 0.05, 0))
    summary.loc["nlp-ipopt"] = math.nan
    plots.plot_time_breakdown(summary, tmp_path)
    notes = " ".join(t.get_text() for t in saved["time_breakdown"].texts)
    assert "rti-clarabel: rest < 0 in 7 warm steps" in notes
    assert "rti-osqp" not in notes
    assert "no breakdown measured: nlp-ipopt" in notes
