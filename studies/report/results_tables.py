"""The tables of ``docs/results.md``: each as columns read from a committed result file.

A column of a rendered table is made from one or more of the file's columns; it is shown
when the file has at least one of them, and a cell whose value is missing is a dash, so
that a table written by an older or newer study still renders
(:mod:`studies.report.results_page` puts the tables on the page).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import pandas as pd

from studies.report.tables import (
    NOT_MEASURED,
    format_count,
    format_number,
    markdown_table,
)

PEER_FAMILY = "peer"
"""The registry family of the peer toolkits, which the headline leaves to the peers'
section: they run on their own preset, so their rows solve another problem."""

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


HEADLINE_COLUMNS: tuple[Column, ...] = (
    Column("controller", ("controller",), lambda r: _code(r, "controller")),
    Column("episodes", ("runs",), lambda r: format_count(_value(r, "runs"))),
    Column(
        "aligned error",
        ("aligned_error_trans_mean",),
        lambda r: _spread(r, "aligned_error_trans_mean", "aligned_error_trans_std"),
    ),
    # shown only for a file made since the shared cost is recorded
    Column(
        "shared disc. cost",
        ("shared_discounted_cost_mean",),
        lambda r: _spread(r, "shared_discounted_cost_mean", "shared_discounted_cost_std"),
    ),
    Column(
        "shared disc. cost, start avg",
        ("shared_discounted_cost_avg_mean",),
        lambda r: _spread(r, "shared_discounted_cost_avg_mean", "shared_discounted_cost_avg_std"),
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
    # shown only for a file made since the shared cost is recorded
    Column(
        "shared cost / best (SGM)",
        ("shared_cost_ratio_sgm",),
        _number("shared_cost_ratio_sgm", 3),
    ),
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
    # shown only for a file made since the shared cost is recorded
    Column(
        "shared disc. cost",
        ("shared_cost_mean",),
        lambda r: _spread(r, "shared_cost_mean", "shared_cost_std"),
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


def peers_table(frame: pd.DataFrame) -> str:
    """The compared pairs as a table, each pair not compared as a line with its reason."""
    if "status" not in frame.columns:
        return render_table(frame, PEER_COLUMNS)
    ran = frame["status"].fillna("") == COMPARED
    parts = [render_table(frame[ran], PEER_COLUMNS)] if ran.any() else []
    for row in frame[~ran].to_dict("records"):
        pair = f"{_code(row, 'project')} against {_code(row, 'peer')}"
        parts.append(f"Not compared: {pair}: {_text(row, 'reason', 'status')}.")
    return "\n\n".join(parts) if parts else "The file has no rows."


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


def headline_table(frame: pd.DataFrame) -> str:
    """The course shootout's summary as a table, the peers' rows left out."""
    if "controller" in frame.columns:
        frame = frame[[not _is_peer(r) for r in frame.to_dict("records")]]
    return render_table(frame, HEADLINE_COLUMNS)


def _estimate(row: Row, value: str, error: str) -> str:
    """``1.28 ± 0.32``: a fitted exponent and its standard error (the error left out where
    the fit has none)."""
    b, se = _float(_value(row, value)), _float(_value(row, error))
    if b is None:
        return NOT_MEASURED
    return f"{b:.2f}" if se is None else f"{b:.2f} ± {se:.2f}"


SCALING_AXES: tuple[tuple[str, str], ...] = (("horizon", "T"), ("obstacles", "1 + n"))
"""The scaling study's axes (its ``axis`` column) and the variable each is fitted in."""


def _exponent_column(axis: str, variable: str) -> Column:
    return Column(
        f"b in {variable}",
        (f"b_{axis}",),
        lambda r: _estimate(r, f"b_{axis}", f"b_se_{axis}"),
    )


def _points_column(axis: str, variable: str) -> Column:
    return Column(
        f"runs fitted in {variable}",
        (f"points_{axis}",),
        lambda r: format_count(_value(r, f"points_{axis}")),
    )


SCALING_COLUMNS: tuple[Column, ...] = (
    Column("controller", ("controller",), lambda r: _code(r, "controller")),
    Column("family", ("family",), lambda r: _text(r, "family")),
    *(_exponent_column(axis, variable) for axis, variable in SCALING_AXES),
    *(_points_column(axis, variable) for axis, variable in SCALING_AXES),
)
"""The scaling study's exponents, one row per controller (:func:`scaling_table`)."""


def scaling_table(frame: pd.DataFrame) -> str:
    """The scaling study's exponents (``exponents.csv``, a row per controller and axis)
    as one row per controller, an exponent per axis."""
    if not {"controller", "axis"} <= set(frame.columns):
        return render_table(frame, SCALING_COLUMNS)
    rows: dict[str, dict[str, Any]] = {}
    for record in frame.to_dict("records"):
        row = rows.setdefault(str(record["controller"]), {"controller": record["controller"]})
        if "family" in record:
            row["family"] = record["family"]
        for key in ("b", "b_se", "points"):
            if key in record:
                row[f"{key}_{record['axis']}"] = record[key]
    return render_table(pd.DataFrame(list(rows.values())), SCALING_COLUMNS)


REFINEMENT_REFERENCE = "cec"
"""The ``method`` of the refinement study's reference row, which is not paired with itself."""


def _signed(row: Row, mean: str, se: str) -> str:
    """``+2.02 ± 0.62``: a paired difference and its standard error (a dash for the
    reference row)."""
    value = _float(_value(row, mean))
    if value is None or _value(row, "method") == REFINEMENT_REFERENCE:
        return NOT_MEASURED
    error = _float(_value(row, se))
    return f"{value:+.2f}" if error is None else f"{value:+.2f} ± {error:.2f}"


def _sum(row: Row, *keys: str) -> str:
    values = [_float(_value(row, k)) for k in keys]
    numbers = [v for v in values if v is not None]
    return NOT_MEASURED if len(numbers) != len(values) else format_number(sum(numbers), 1)


def _states(row: Row) -> str:
    """The grid's states (the reference row, which has no grid, records 0: a dash)."""
    count = _float(_value(row, "n_states"))
    return NOT_MEASURED if not count else f"{int(count):,}"


def _runs(row: Row) -> str:
    runs, failed = _float(_value(row, "runs")), _float(_value(row, "failed_runs"))
    if runs is None:
        return NOT_MEASURED
    return f"{int(runs)}" + (f" ({int(failed)} failed)" if failed else "")


REFINEMENT_COLUMNS: tuple[Column, ...] = (
    Column("method", ("method",), lambda r: _code(r, "method")),
    Column("grid", ("grid",), lambda r: _text(r, "grid")),
    Column("states", ("n_states",), _states),
    Column(
        "aligned error ± se",
        ("aligned_error_trans_mean",),
        lambda r: _spread(r, "aligned_error_trans_mean", "aligned_error_trans_se"),
    ),
    Column("/ cec", ("error_ratio_to_cec",), _fixed("error_ratio_to_cec", 3)),
    Column(
        "shared cost ± se",
        ("shared_discounted_cost_mean",),
        lambda r: _spread(r, "shared_discounted_cost_mean", "shared_discounted_cost_se"),
    ),
    Column(
        "vs cec (paired)",
        ("shared_discounted_cost_vs_cec",),
        lambda r: _signed(r, "shared_discounted_cost_vs_cec", "shared_discounted_cost_vs_cec_se"),
    ),
    Column("build + solve [s]", ("build_s", "solve_s"), lambda r: _sum(r, "build_s", "solve_s")),
    Column("peak [GiB]", ("peak_memory_gib",), _number("peak_memory_gib", 2)),
    Column(
        "step median [ms]", ("step_median_ms",), lambda r: _significant(_value(r, "step_median_ms"))
    ),
    Column("runs", ("runs",), _runs),
)
"""The refinement study's table (``refinement.csv``): a row per method and grid, the
aligned error and shared cost as mean ± standard error, the shared cost paired with
the CEC reference on the same seeds."""
