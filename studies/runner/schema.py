"""The declared schemas of a study's two tables, and the casts and checks that hold them.

* the per-run table (:data:`RUN_SCHEMA`): one row per (controller, scenario, seed) with
  the run's status, error message, wall time and every metric of
  :data:`mpc_zoo.metrics.METRIC_COLUMNS`;
* the per-step table (:data:`STEP_SCHEMA`): ``Rollout.to_frame()`` plus the run keys.

Every write and every read goes through :func:`coerce` / :func:`check_schema`, so a table
on disk always has the declared columns and dtypes.
"""

from __future__ import annotations

from collections.abc import Mapping

import pandas as pd

from mpc_zoo.controllers.base import Status
from mpc_zoo.metrics import METRIC_COLUMNS

RUN_OK = "ok"
RUN_FAILED = "failed"


class SchemaError(ValueError):
    """A table does not have the declared columns and dtypes."""


def _nullable(dtype: str) -> str:
    # A failed run has no metrics: integer metrics must be able to hold <NA>.
    return "Int64" if dtype == "int64" else dtype


RUN_KEY = ("controller", "scenario", "seed")
"""The columns that identify one run of a study."""

RUN_SCHEMA: dict[str, str] = {
    "controller": "str",
    "scenario": "str",
    "seed": "int64",
    "noise_mode": "str",
    "noise_scale": "float64",
    "n_steps": "int64",
    "status": "str",
    "error": "str",
    "wall_time": "float64",
    "attempts": "int64",
    "settings": "str",
    "settings_digest": "str",
    **{name: _nullable(dtype) for name, dtype in METRIC_COLUMNS.items()},
}
"""Per-run table: keys, run bookkeeping, then every core metric (ints nullable).
``settings`` are the overrides the study asked for; ``settings_digest`` identifies the
settings the controller resolved them to (a preset's meaning can change between
versions), "" where it keeps none or the run failed."""

STATUS_CATEGORIES = [s.value for s in Status]

STEP_SCHEMA: dict[str, str] = {
    "controller": "str",
    "scenario": "str",
    "seed": "int64",
    "t": "int64",
    "x": "float64",
    "y": "float64",
    "theta": "float64",
    "ref_x": "float64",
    "ref_y": "float64",
    "ref_theta": "float64",
    "v": "float64",
    "omega": "float64",
    "next_x": "float64",
    "next_y": "float64",
    "next_theta": "float64",
    "pos_error": "float64",
    "rot_error": "float64",
    "clearance": "float64",
    "status": "category",
    "solve_time": "float64",
    "build_time": "float64",
    "step_time": "float64",
    "iterations": "int64",
    "clipped": "bool",
    "solver_status": "str",
    "solver_reported_time": "float64",
    "state_flag": "str",
}
"""Per-step table: the run keys and ``Rollout.to_frame()``'s columns."""

OPTIONAL_STEP_COLUMNS: dict[str, object] = {
    "solver_reported_time": float("nan"),
    "state_flag": "",
}
"""Step columns a table may lack, with the value that stands for "not recorded": step
tables written before the rollout recorded them (a resumed study, an older results
folder) and rollouts of a version without them read back as not measured, not as an
error."""


OPTIONAL_RUN_COLUMNS: dict[str, object] = {"settings_digest": ""}
"""Run columns a table may lack (tables written before they were recorded)."""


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
