"""A study's tables on disk: the runs CSV, the steps table and its per-run parts.

Rows are appended to ``runs.csv`` (one flushed write a row) as runs finish; each run's
steps go to their own part file under ``steps.parts/``, merged into one ``steps.parquet``
by :meth:`RunStore.finalize`. Parquet needs pyarrow; without it the steps are
gzip-compressed CSV (``steps.csv.gz``). Step floats are stored in single precision.

Reading back for ``--resume`` trusts nothing: :meth:`RunStore.load_for_resume` keeps
only the rows that read cleanly and, when steps are written, whose steps are complete;
each damaged file is reported in one warning line and its runs are redone.
"""

from __future__ import annotations

import csv
import importlib.util
import io
import logging
import os
import re
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pandas as pd

from mpc_zoo.fileio import replaced_atomically
from studies.runner.schema import (
    OPTIONAL_RUN_COLUMNS,
    RUN_FAILED,
    RUN_KEY,
    RUN_OK,
    check_schema,
    coerce,
    empty_table,
    run_schema,
    step_schema,
)
from studies.runner.tasks import RunOutcome

log = logging.getLogger("studies.runner")

RUNS_FILE = "runs.csv"
STEPS_STEM = "steps"
DAMAGED_SUFFIX = ".damaged"
"""Appended to a steps file that cannot be read: kept for inspection, never read again."""


class StoreIntegrityError(RuntimeError):
    """The tables a study is about to publish do not agree with each other."""


def has_parquet() -> bool:
    return importlib.util.find_spec("pyarrow") is not None


def _safe(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text)


def _short(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}"[:160]


class RunStore:
    """The on-disk tables of one study, in its own folder ``directory``."""

    def __init__(
        self,
        directory: Path | str,
        tags: Mapping[str, str] | None = None,
        write_steps: bool = True,
    ) -> None:
        self.directory = Path(directory)
        self.tags = dict(tags or {})
        self.write_steps = write_steps
        self.run_schema = run_schema(self.tags)
        self.step_schema = step_schema(self.tags)
        self.key = (*RUN_KEY, *self.tags)
        suffix = ".parquet" if has_parquet() else ".csv.gz"
        self.runs_path = self.directory / RUNS_FILE
        self.steps_path = self.directory / f"{STEPS_STEM}{suffix}"
        self.parts_dir = self.directory / f"{STEPS_STEM}.parts"
        self._suffix = suffix

    # -- reading -------------------------------------------------------------------------
    def load_runs(self) -> pd.DataFrame:
        """The rows of the run table that read cleanly (damage is logged, not raised)."""
        table, problem = self._read_runs()
        if problem:
            log.warning("%s: %s", self.runs_path, problem)
        return table

    def _read_runs(self) -> tuple[pd.DataFrame, str]:
        """The clean rows and a description of what was dropped ("" if nothing)."""
        if not self.runs_path.exists() or self.runs_path.stat().st_size == 0:
            return empty_table(self.run_schema), ""
        text = self.runs_path.read_text(encoding="utf-8", errors="replace")
        # csv, not pandas: an error message may hold quoted newlines, and a torn row must
        # be told apart from a short one by where the file ends.
        reader = csv.reader(io.StringIO(text, newline=""))
        records = [(reader.line_num, fields) for fields in reader]
        header = records[0][1]
        body = records[1:]
        # a table written before an optional column existed reads with it "not recorded"
        expected = [c for c in self.run_schema if c in header or c not in OPTIONAL_RUN_COLUMNS]
        if header != expected:
            missing = [c for c in self.run_schema if c not in header]
            extra = [c for c in header if c not in self.run_schema]
            return empty_table(self.run_schema), (
                f"columns are not this study's (missing {missing[:3]}, unexpected {extra[:3]}); "
                f"all {len(body)} row(s) are redone"
            )
        damaged: list[str] = []
        good: list[list[str]] = []
        for index, (number, fields) in enumerate(body):
            torn = index == len(body) - 1 and not text.endswith("\n")
            if torn or len(fields) != len(header):
                damaged.append(f"line {number} torn ({len(fields)} of {len(header)} fields)")
                continue
            bad = self._bad_field(dict(zip(header, fields, strict=True)))
            if bad:
                damaged.append(f"line {number} {bad}")
                continue
            good.append(fields)
        raw = pd.DataFrame(good, columns=header, dtype=object)
        table = coerce(raw.replace("", np.nan), self.run_schema)
        table = table.drop_duplicates(subset=list(self.key), keep="last").reset_index(drop=True)
        problem = ""
        if damaged:
            shown = "; ".join(damaged[:3]) + ("; ..." if len(damaged) > 3 else "")
            problem = f"{len(damaged)} damaged row(s) ({shown}); their runs are redone"
        return table, problem

    def _bad_field(self, row: Mapping[str, str]) -> str:
        """What makes a run-table row unreadable, or "" when every field reads."""
        if row["status"] not in (RUN_OK, RUN_FAILED):
            return f"status={row['status']!r}"
        for column, dtype in self.run_schema.items():
            if column not in row:  # an optional column the table predates
                continue
            value = row[column]
            if dtype == "str":
                continue
            if dtype == "bool":  # as pandas writes it
                if value not in ("True", "False"):
                    return f"{column}={value[:20]!r}"
                continue
            if value == "":
                if dtype == "int64":  # keys and bookkeeping are never missing
                    return f"{column} empty"
                continue
            try:
                number = float(value)
            except ValueError:
                return f"{column}={value[:20]!r}"
            if dtype in ("int64", "Int64") and not number.is_integer():
                return f"{column}={value[:20]!r}"
        return ""

    def _read_steps_file(self, path: Path) -> pd.DataFrame:
        frame = pd.read_parquet(path) if path.suffix == ".parquet" else pd.read_csv(path)
        return coerce(frame, self.step_schema)

    def _step_files(self) -> list[Path]:
        files = [self.steps_path] if self.steps_path.exists() else []
        if self.parts_dir.exists():
            # Only finished parts: a file still being written (or left by a killed worker)
            # has a temporary name with another suffix.
            files += sorted(p for p in self.parts_dir.iterdir() if p.name.endswith(self._suffix))
        return files

    def load_steps(self) -> pd.DataFrame:
        """Every step row stored; an unreadable file is logged and skipped."""
        return self._load_steps(set_aside_damaged=False)[0]

    def _load_steps(self, set_aside_damaged: bool) -> tuple[pd.DataFrame, list[Path]]:
        """The step rows and the files that could not be read (with
        ``set_aside_damaged`` renamed so that they are never read again)."""
        frames = []
        damaged: list[Path] = []
        for path in self._step_files():
            try:
                frames.append(self._read_steps_file(path))
            except Exception as exc:  # truncated, garbage, another schema: redo its runs
                log.warning("%s: unreadable (%s); its runs are redone", path, _short(exc))
                damaged.append(path)
                if set_aside_damaged:
                    path.rename(path.with_name(path.name + DAMAGED_SUFFIX))
        if not frames:
            return empty_table(self.step_schema), damaged
        steps = pd.concat(frames, ignore_index=True)
        steps = steps.drop_duplicates(subset=[*self.key, "t"], keep="last")
        return steps.reset_index(drop=True), damaged

    def load_for_resume(self) -> pd.DataFrame:
        """The stored runs a resumed study may keep.

        Rows that do not read cleanly are dropped; when steps are written, so are the
        successful runs whose steps are missing or incomplete, so that the published
        steps table never lacks a run the run table lists. Each damaged file is reported
        in one warning line; the dropped runs are redone. The run table on disk is
        rewritten to the kept rows."""
        runs, problem = self._read_runs()
        if problem:
            log.warning("%s: %s", self.runs_path, problem)
        if self.write_steps and not runs.empty:
            steps, damaged = self._load_steps(set_aside_damaged=True)
            incomplete = self.incomplete_runs(runs, steps)
            if incomplete and not damaged:  # a damaged file's line has said it already
                shown = ", ".join(incomplete[:3]) + (", ..." if len(incomplete) > 3 else "")
                log.warning(
                    "%s: %d run(s) listed in %s lack complete steps (%s); they are redone",
                    self.directory,
                    len(incomplete),
                    self.runs_path.name,
                    shown,
                )
            if incomplete:
                labels = self._labels(runs)
                runs = runs[[label not in set(incomplete) for label in labels]]
                runs = runs.reset_index(drop=True)
        self.rewrite_runs(runs)
        return runs

    def _labels(self, runs: pd.DataFrame) -> list[str]:
        return ["/".join(str(v) for v in key) for key in runs[list(self.key)].itertuples(False)]

    def incomplete_runs(self, runs: pd.DataFrame, steps: pd.DataFrame) -> list[str]:
        """Labels of the successful runs in ``runs`` without exactly their steps 0..n-1."""
        ok = runs[runs["status"] == RUN_OK]
        if ok.empty:
            return []
        counts = steps.groupby(list(self.key), sort=False)["t"].nunique()
        have = {key if isinstance(key, tuple) else (key,): int(n) for key, n in counts.items()}
        labels = self._labels(ok)
        return [
            label
            for label, key, n_steps in zip(
                labels, ok[list(self.key)].itertuples(False, None), ok["n_steps"], strict=True
            )
            if have.get(tuple(key), 0) != int(n_steps)
        ]

    # -- writing -------------------------------------------------------------------------
    def reset(self) -> None:
        """Start afresh: remove this study's tables (not other files in the folder)."""
        for path in (self.runs_path, self.steps_path):
            path.unlink(missing_ok=True)
        self._remove_parts()

    def _remove_parts(self) -> None:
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
        """Record one finished run: its steps part first, then its row, so that a row on
        disk means its steps are there too (the row is the run's commit mark)."""
        self.directory.mkdir(parents=True, exist_ok=True)
        row = coerce(pd.DataFrame([outcome.row]), self.run_schema)
        if self.write_steps and outcome.steps is not None:
            steps = coerce(outcome.steps, self.step_schema)
            stem = _safe("__".join(str(v) for v in (row.iloc[0][k] for k in self.key)))
            with replaced_atomically(self.parts_dir / f"{stem}{self._suffix}") as tmp:
                self._write_steps_file(steps, tmp)
        new_file = not self.runs_path.exists() or self.runs_path.stat().st_size == 0
        text = row.to_csv(index=False, header=new_file)
        with open(self.runs_path, "a", encoding="utf-8") as handle:
            handle.write(text)
            handle.flush()
            os.fsync(handle.fileno())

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
        """Merge the step parts into one table (only runs in ``keep_keys``, in its order),
        drop the parts.

        Raises :class:`StoreIntegrityError` if a successful run of ``keep_keys`` has no
        complete steps: a steps table that silently lacks a run is never written."""
        if not self.write_steps:
            return empty_table(self.step_schema)
        steps = self.load_steps()
        if keep_keys is not None:
            # in the order of keep_keys (the study's order), each run's steps by t
            keys = keep_keys[list(self.key)].drop_duplicates().reset_index(drop=True)
            keys = keys.assign(_position=range(len(keys)))
            steps = steps.merge(keys, on=list(self.key), how="inner")
            steps = steps.sort_values(["_position", "t"], kind="stable")
            steps = coerce(steps, self.step_schema)
            incomplete = self.incomplete_runs(keep_keys, steps)
            if incomplete:
                raise StoreIntegrityError(
                    f"{self.directory}: no complete steps for {len(incomplete)} run(s) of the "
                    f"run table ({', '.join(incomplete[:3])}); rerun with --resume"
                )
        with replaced_atomically(self.steps_path) as tmp:
            self._write_steps_file(steps, tmp)
        self._remove_parts()
        return steps
