"""The declared schemas of a study's two tables, and the casts and checks that hold them.

* the per-run table (:data:`RUN_COLUMNS`, written as ``runs.csv``): one row per
  (controller, scenario, seed) with the run's status, error message, wall time and every
  metric of :data:`mpc_zoo.metrics.METRICS`;
* the per-step table (:data:`STEP_COLUMNS`, ``steps.parquet``): ``Rollout.to_frame()``
  plus the run keys, for the successful runs.

Each column is declared with its dtype, unit and meaning (:class:`Column`);
``docs/columns.md`` is generated from these declarations (``python -m studies.columns``).
:data:`RUN_SCHEMA` and :data:`STEP_SCHEMA` are the same tables as name -> dtype. Every
write and every read goes through :func:`coerce` / :func:`check_schema`, so a table on
disk always has the declared columns and dtypes.
"""

from __future__ import annotations

from collections.abc import Mapping

import pandas as pd

from mpc_zoo.controllers.base import Status
from mpc_zoo.metrics import METRICS, Column

RUN_OK = "ok"
RUN_FAILED = "failed"

__all__ = [
    "KEY_COLUMNS",
    "OPTIONAL_RUN_COLUMNS",
    "OPTIONAL_STEP_COLUMNS",
    "RUN_COLUMNS",
    "RUN_FAILED",
    "RUN_KEY",
    "RUN_OK",
    "RUN_SCHEMA",
    "SHARED_COST_COLUMNS",
    "STATUS_CATEGORIES",
    "STEP_COLUMNS",
    "STEP_SCHEMA",
    "Column",
    "SchemaError",
    "check_schema",
    "coerce",
    "dtypes",
    "empty_table",
    "run_schema",
    "step_schema",
]


class SchemaError(ValueError):
    """A table does not have the declared columns and dtypes."""


def _nullable(dtype: str) -> str:
    # A failed run has no metrics: integer metrics must be able to hold <NA>.
    return "Int64" if dtype == "int64" else dtype


def dtypes(columns: Mapping[str, Column]) -> dict[str, str]:
    """A table's declaration as name -> dtype (what :func:`coerce` takes)."""
    return {name: column.dtype for name, column in columns.items()}


RUN_KEY = ("controller", "scenario", "seed")
"""The columns that identify one run of a study."""

KEY_COLUMNS: dict[str, Column] = {
    "controller": Column("str", "label", "the controller's registry name"),
    "scenario": Column("str", "label", "the scenario's name (`--list` shows them)"),
    "seed": Column("int64", "label", "the noise seed of the episode"),
}
"""The run keys, first in both tables."""

RUN_COLUMNS: dict[str, Column] = {
    **KEY_COLUMNS,
    "noise_mode": Column(
        "str", "label", "how the motion noise was drawn: crn, course or off (mpc_zoo.simulate)"
    ),
    "noise_scale": Column(
        "float64", "1", "the scenario's factor on the problem's noise standard deviations"
    ),
    "n_steps": Column("int64", "steps", "the episode's length"),
    "status": Column(
        "str",
        "label",
        "ok, or failed: the run produced nothing of the controller's own (an exception "
        "outside a step, which leaves the metrics empty, or every step failed)",
    ),
    "error": Column(
        "str", "text", "why the run failed, with where it was raised (empty for an ok run)"
    ),
    "first_exception": Column(
        "str",
        "text",
        "the first step that raised inside the controller, as 'step t: Type: message (at "
        "file:line)'; empty when none did (`exception_steps` counts them)",
    ),
    "wall_time": Column(
        "float64", "s", "wall time of the whole run: building the controller and the episode"
    ),
    "attempts": Column(
        "int64", "runs", "how many times the run was started (a retry after a dead worker)"
    ),
    "cold": Column(
        "bool",
        "flag",
        "the first run of its controller in the process that ran it: its times hold that "
        "process's one-off costs (imports, loading compiled code, a solver's first calls)",
    ),
    "settings": Column(
        "str", "text", "the settings the study passed the controller, as JSON ({} for none)"
    ),
    "settings_digest": Column(
        "str",
        "label",
        "fingerprint of the settings the controller resolved them to (a preset's meaning "
        "can change between versions); empty where it keeps none or was never built",
    ),
    **{
        name: Column(_nullable(metric.dtype), metric.unit, metric.description)
        for name, metric in METRICS.items()
    },
}
"""Per-run table: keys, run bookkeeping, then every core metric (ints nullable: a run that
ended before its episode has no metrics)."""

RUN_SCHEMA: dict[str, str] = dtypes(RUN_COLUMNS)
""":data:`RUN_COLUMNS` as name -> dtype."""

STATUS_CATEGORIES = [s.value for s in Status]


def _step_time(what: str) -> str:
    return f"{what}, in seconds (the report shows milliseconds)"


STEP_COLUMNS: dict[str, Column] = {
    **KEY_COLUMNS,
    "t": Column("int64", "steps", "the step index t, from 0"),
    "x": Column("float64", "m", "x position of the state x_t the step measured"),
    "y": Column("float64", "m", "y position of x_t"),
    "theta": Column("float64", "rad", "heading of x_t"),
    "ref_x": Column("float64", "m", "x position of the reference r_t of step t"),
    "ref_y": Column("float64", "m", "y position of r_t"),
    "ref_theta": Column("float64", "rad", "heading of r_t"),
    "v": Column("float64", "m/s", "linear speed of the applied control u_t"),
    "omega": Column("float64", "rad/s", "turn rate of the applied control u_t"),
    "next_x": Column("float64", "m", "x position of the next state x_{t+1}, noise included"),
    "next_y": Column("float64", "m", "y position of x_{t+1}"),
    "next_theta": Column("float64", "rad", "heading of x_{t+1}"),
    "pos_error": Column(
        "float64",
        "m",
        "|p_{t+1} - r_{t+1}|: the next position against the next reference (the aligned "
        "error; the row's ref_x, ref_y are r_t, one step earlier)",
    ),
    "rot_error": Column("float64", "rad", "|wrap(theta_{t+1} - alpha_{t+1})|"),
    "clearance": Column(
        "float64", "m", "signed distance of x_{t+1} to the nearest obstacle's edge (< 0: inside)"
    ),
    "status": Column(
        "category",
        "label",
        "ok (the solver's control, clipped into U where needed), fallback (the solver failed, "
        "its previous plan applied) or failed (the safe control applied)",
    ),
    "solve_time": Column("float64", "s", _step_time("time inside the numerical solver")),
    "build_time": Column(
        "float64", "s", _step_time("time building or filling the problem in this step")
    ),
    "step_time": Column(
        "float64",
        "s",
        _step_time("wall time of the whole step call (holds build_time and solve_time)"),
    ),
    "iterations": Column(
        "int64", "iterations", "solver iterations of the step (-1: the solver reports none)"
    ),
    "clipped": Column(
        "bool",
        "flag",
        "the interface changed the control: clipped into U (status kept) or, non-finite or "
        "malformed, replaced by the safe control (status failed)",
    ),
    "solver_status": Column("str", "text", "the solver's own word for its outcome"),
    "solver_reported_time": Column(
        "float64",
        "s",
        _step_time("the solver's own account of its time, on its own clock (NaN: none)"),
    ),
    "state_flag": Column(
        "str",
        "label",
        "the controller's verdict on x_t: in_obstacle, outside_map, or empty for a possible state",
    ),
    "exception": Column(
        "str",
        "text",
        "the exception the step raised inside the controller, as 'Type: message (at "
        "file:line)' (the step is failed); empty when none",
    ),
}
"""Per-step table: the run keys and ``Rollout.to_frame()``'s columns. Row t holds x_t, r_t
and u_t, and what they led to: x_{t+1} and the errors and clearance measured there.
Positions are p_t = (x, y) of x_t, r_t = (rx, ry, alpha)."""

STEP_SCHEMA: dict[str, str] = dtypes(STEP_COLUMNS)
""":data:`STEP_COLUMNS` as name -> dtype."""

OPTIONAL_STEP_COLUMNS: dict[str, object] = {
    "solver_reported_time": float("nan"),
    "state_flag": "",
    "exception": "",
}
"""Step columns a table may lack, with the value that stands for "not recorded": step
tables written before the rollout recorded them (a resumed study, an older results
folder) and rollouts of a version without them read back as not measured, not as an
error."""


OPTIONAL_RUN_COLUMNS: dict[str, object] = {
    "settings_digest": "",
    "first_exception": "",
    "exception_steps": pd.NA,
    "cold": False,
    "shared_discounted_cost": float("nan"),
    "shared_discounted_cost_avg": float("nan"),
}
"""Run columns a table may lack (tables written before they were recorded), with the
value that stands for "not recorded". A successful run always records
``shared_discounted_cost``, so NaN there in a successful row means its table predates the
column: the summary gives no mean over such rows (:mod:`studies.runner.summary`) and
``--reuse`` reruns them (:mod:`studies.runner.reuse`)."""

SHARED_COST_COLUMNS: tuple[str, ...] = ("shared_discounted_cost", "shared_discounted_cost_avg")
"""The cost under the weights the default controllers plan with
(:data:`mpc_zoo.metrics.METRICS`): optional run columns, NaN in tables made before them."""


def run_schema(extra: Mapping[str, str] | None = None) -> dict[str, str]:
    """The per-run schema with ``extra`` tag columns (a sweep's settings) after the keys."""
    if not extra:
        return dict(RUN_SCHEMA)
    clash = set(extra) & set(RUN_SCHEMA)
    if clash:
        raise ValueError(f"tag columns clash with the run schema: {sorted(clash)}")
    head = {k: RUN_SCHEMA[k] for k in RUN_KEY}
    rest = {k: v for k, v in RUN_SCHEMA.items() if k not in RUN_KEY}
    return {**head, **dict(extra), **rest}


def step_schema(extra: Mapping[str, str] | None = None) -> dict[str, str]:
    if not extra:
        return dict(STEP_SCHEMA)
    head = {k: STEP_SCHEMA[k] for k in RUN_KEY}
    rest = {k: v for k, v in STEP_SCHEMA.items() if k not in RUN_KEY}
    return {**head, **dict(extra), **rest}


def coerce(frame: pd.DataFrame, schema: Mapping[str, str]) -> pd.DataFrame:
    """``frame`` with exactly the schema's columns, in order, cast to the declared dtypes.

    Missing columns are an error (a table from another schema is not silently padded),
    except the :data:`OPTIONAL_STEP_COLUMNS` and :data:`OPTIONAL_RUN_COLUMNS`, filled
    with their "not recorded" value."""
    optional = {**OPTIONAL_STEP_COLUMNS, **OPTIONAL_RUN_COLUMNS}
    padded = {c: optional[c] for c in schema if c not in frame.columns and c in optional}
    if padded:
        frame = frame.assign(**padded)
    missing = [c for c in schema if c not in frame.columns]
    if missing:
        raise SchemaError(f"table is missing columns {missing}")
    out = pd.DataFrame(index=frame.index)
    for name, dtype in schema.items():
        column = frame[name]
        if dtype == "str":
            out[name] = column.astype(object).where(column.notna(), "").astype("str")
        elif dtype == "category":
            out[name] = pd.Categorical(column.astype(str), categories=STATUS_CATEGORIES)
        elif dtype == "bool":
            if column.dtype == object or pd.api.types.is_string_dtype(column):
                column = column.astype(str).str.lower().map({"true": True, "false": False})
            out[name] = column.astype(bool)
        elif dtype == "Int64":
            out[name] = pd.to_numeric(column, errors="coerce").astype("Int64")
        else:
            out[name] = pd.to_numeric(column, errors="raise").astype(dtype)
    return out.reset_index(drop=True)


def check_schema(frame: pd.DataFrame, schema: Mapping[str, str]) -> None:
    """Raise :class:`SchemaError` unless ``frame`` has exactly the declared columns/dtypes."""
    problems: list[str] = []
    if list(frame.columns) != list(schema):
        extra = [c for c in frame.columns if c not in schema]
        missing = [c for c in schema if c not in frame.columns]
        problems.append(f"columns differ (missing {missing}, unexpected {extra})")
    for name, dtype in schema.items():
        if name not in frame.columns:
            continue
        actual = frame[name].dtype
        ok = (
            isinstance(actual, pd.CategoricalDtype)
            if dtype == "category"
            else pd.api.types.is_string_dtype(actual)
            and not isinstance(actual, pd.CategoricalDtype)
            if dtype == "str"
            else str(actual) == dtype
        )
        if not ok:
            problems.append(f"{name}: expected {dtype}, got {actual}")
    if "status" in schema and schema["status"] == "str" and "status" in frame.columns:
        bad = set(frame["status"]) - {RUN_OK, RUN_FAILED}
        if bad:
            problems.append(f"status holds {sorted(bad)}; allowed: ok, failed")
    if problems:
        raise SchemaError("; ".join(problems))


def empty_table(schema: Mapping[str, str]) -> pd.DataFrame:
    return coerce(pd.DataFrame({name: [] for name in schema}), schema)
