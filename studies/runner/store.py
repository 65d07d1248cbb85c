"""A study's tables on disk: the runs CSV, the steps table and its per-run parts."""

from __future__ import annotations

import importlib.util
import os
import re
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pandas as pd

from mpc_zoo.fileio import replaced_atomically
from studies.runner.schema import (
    RUN_FAILED,
    RUN_KEY,
    RUN_OK,
    SchemaError,
    check_schema,
    coerce,
    empty_table,
    run_schema,
    step_schema,
)
from studies.runner.tasks import RunOutcome


def has_parquet() -> bool:
    return importlib.util.find_spec("pyarrow") is not None


def _safe(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text)


class RunStore:
    """The on-disk tables of one study: ``<name>_runs.csv`` and ``<name>_steps.parquet``.

    Rows are appended to the CSV (one flushed write a row) as runs finish; each run's steps
    go to their own part file, merged into one table by :meth:`finalize`. Parquet needs
    pyarrow; without it the steps are gzip-compressed CSV. Step floats are stored in
    single precision."""

    def __init__(
        self,
        out_dir: Path | str,
        name: str,
        tags: Mapping[str, str] | None = None,
        write_steps: bool = True,
    ) -> None:
        self.out_dir = Path(out_dir)
        self.name = name
        self.tags = dict(tags or {})
        self.write_steps = write_steps
        self.run_schema = run_schema(self.tags)
        self.step_schema = step_schema(self.tags)
        self.key = (*RUN_KEY, *self.tags)
        suffix = ".parquet" if has_parquet() else ".csv.gz"
        self.runs_path = self.out_dir / f"{name}_runs.csv"
        self.steps_path = self.out_dir / f"{name}_steps{suffix}"
        self.parts_dir = self.out_dir / f"{name}_steps.parts"
        self._suffix = suffix

    # reading
    def load_runs(self) -> pd.DataFrame:
        if not self.runs_path.exists() or self.runs_path.stat().st_size == 0:
            return empty_table(self.run_schema)
        # An interrupted write can leave a torn last line: skip it, the run is redone.
        raw = pd.read_csv(self.runs_path, dtype=str, keep_default_na=False, on_bad_lines="skip")
        if list(raw.columns) != list(self.run_schema):
            raise SchemaError(
                f"{self.runs_path} has columns {list(raw.columns)}, not this study's schema; "
                "move it away or run without --resume"
            )
        raw = raw.replace("", np.nan)
        numeric_keys = [k for k in self.key if self.run_schema[k] != "str"]
        raw = raw.dropna(subset=[*numeric_keys, "status"])
        raw = raw[raw["status"].isin([RUN_OK, RUN_FAILED])]
        table = coerce(raw, self.run_schema)
        return table.drop_duplicates(subset=list(self.key), keep="last").reset_index(drop=True)

    def _read_steps_file(self, path: Path) -> pd.DataFrame:
        frame = pd.read_parquet(path) if path.suffix == ".parquet" else pd.read_csv(path)
        return coerce(frame, self.step_schema)

    def load_steps(self) -> pd.DataFrame:
        frames = []
        if self.steps_path.exists():
            frames.append(self._read_steps_file(self.steps_path))
        if self.parts_dir.exists():
            # Only finished parts: a file still being written (or left by a killed worker)
            # has a temporary name with another suffix.
            parts = sorted(p for p in self.parts_dir.iterdir() if p.name.endswith(self._suffix))
            frames.extend(self._read_steps_file(p) for p in parts)
        if not frames:
            return empty_table(self.step_schema)
        steps = pd.concat(frames, ignore_index=True)
        return steps.drop_duplicates(subset=[*self.key, "t"], keep="last").reset_index(drop=True)

    # writing
    def reset(self) -> None:
        """Start afresh: remove this study's tables (not other files in ``out_dir``)."""
        for path in (self.runs_path, self.steps_path):
            path.unlink(missing_ok=True)
        if self.parts_dir.exists():
            for part in self.parts_dir.iterdir():
                part.unlink()
            self.parts_dir.rmdir()

    def rewrite_runs(self, table: pd.DataFrame) -> None:
        """Replace the run table atomically (temporary file, then rename)."""
        check_schema(table, self.run_schema)
        with replaced_atomically(self.runs_path) as tmp:
            table.to_csv(tmp, index=False)

    def append(self, outcome: RunOutcome) -> None:
        self.out_dir.mkdir(parents=True, exist_ok=True)
        row = coerce(pd.DataFrame([outcome.row]), self.run_schema)
        new_file = not self.runs_path.exists() or self.runs_path.stat().st_size == 0
        text = row.to_csv(index=False, header=new_file)
        with open(self.runs_path, "a", encoding="utf-8") as handle:
            handle.write(text)
            handle.flush()
            os.fsync(handle.fileno())
        if self.write_steps and outcome.steps is not None:
            steps = coerce(outcome.steps, self.step_schema)
            stem = _safe("__".join(str(v) for v in (row.iloc[0][k] for k in self.key)))
            with replaced_atomically(self.parts_dir / f"{stem}{self._suffix}") as tmp:
                self._write_steps_file(steps, tmp)

    def _write_steps_file(self, steps: pd.DataFrame, path: Path) -> None:
        # Stored as float32 (7 significant digits: 0.1 um in position, 0.1 us in time)
        # to halve the committed table; read back as the schema's float64. Metrics are
        # computed in float64 from the rollout, never from this file.
        compact = steps.astype(
            {c: "float32" for c, d in self.step_schema.items() if d == "float64"}
        )
        if self._suffix == ".parquet":
            compact.to_parquet(path, index=False, compression="zstd", compression_level=15)
        else:
            compact.to_csv(path, index=False, compression="gzip", float_format="%.7g")

    def finalize(self, keep_keys: pd.DataFrame | None = None) -> pd.DataFrame:
        """Merge the step parts into one table (only runs in ``keep_keys``), drop the parts."""
        if not self.write_steps:
            return empty_table(self.step_schema)
        steps = self.load_steps()
        if keep_keys is not None:
            keys = keep_keys[list(self.key)].drop_duplicates()
            steps = steps.merge(keys, on=list(self.key), how="inner")
            steps = coerce(steps, self.step_schema)
        with replaced_atomically(self.steps_path) as tmp:
            self._write_steps_file(steps, tmp)
        if self.parts_dir.exists():
            for part in self.parts_dir.iterdir():
                part.unlink()
            self.parts_dir.rmdir()
        return steps
