"""Behaviour is pinned: every registered controller's closed loop equals the golden record.

The record (``tests/golden/closed_loop.csv``) was written before the CEC formulation was
moved into one problem object; any refactor must reproduce it. Errors must agree to 1e-6
relative, and the collision, fallback and failure counts exactly. The last bits of the
numbers depend on the CPU (``tests/golden/closed_loop.py``), so there is one record per
numerics platform, and the replay must equal one of them entirely: a change of code that
moved the numbers would have to land exactly on another CPU's figures to pass.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

import mpc_zoo.controllers as controllers
from studies.report.provenance import numerics_platform
from tests.golden.closed_loop import (
    COUNT_COLUMNS,
    FLOAT_COLUMNS,
    KEY,
    PEER_FAMILY,
    golden_cases,
    golden_files,
    run_cases,
)

RELATIVE_TOLERANCE = 1e-6


@pytest.fixture(scope="module")
def records() -> dict[str, pd.DataFrame]:
    return {
        path.name: pd.read_csv(path).set_index(list(KEY)).sort_index() for path in golden_files()
    }


@pytest.fixture(scope="module")
def replayed() -> pd.DataFrame:
    return run_cases(golden_cases()).set_index(list(KEY)).sort_index()


@pytest.mark.parametrize("record", [path.name for path in golden_files()])
def test_golden_record_covers_every_available_controller(
    records: dict[str, pd.DataFrame], record: str
) -> None:
    recorded = set(records[record].index.get_level_values("controller"))
    pinned = {
        n
        for n in controllers.available(include_benchmark=True)
        if controllers.spec(n).family != PEER_FAMILY
    }
    missing = pinned - recorded
    assert not missing, f"controllers without a golden record in {record}: {sorted(missing)}"


def differences(expected: pd.DataFrame, replayed: pd.DataFrame) -> list[str]:
    """Every value of ``replayed`` that ``expected`` does not match, one line each."""
    common = expected.index.intersection(replayed.index)
    if len(common) != len(replayed):
        return [f"{len(replayed) - len(common)} replayed cases have no row in the record"]
    expected, actual = expected.loc[common], replayed.loc[common]
    mismatches: list[str] = []
    for column in FLOAT_COLUMNS:
        close = np.isclose(actual[column], expected[column], rtol=RELATIVE_TOLERANCE, atol=0.0)
        for key in common[~close]:
            mismatches.append(
                f"{key} {column}: {actual.at[key, column]!r} != {expected.at[key, column]!r}"
            )
    for column in COUNT_COLUMNS:
        differ = actual[column].to_numpy() != expected[column].to_numpy()
        for key in common[differ]:
            mismatches.append(
                f"{key} {column}: {actual.at[key, column]} != {expected.at[key, column]}"
            )
    return mismatches


def test_a_record_that_differs_in_one_value_is_not_matched(
    records: dict[str, pd.DataFrame],
) -> None:
    record = next(iter(records.values()))
    moved = record.copy()
    moved.iloc[3, moved.columns.get_loc(FLOAT_COLUMNS[0])] *= 1 + 10 * RELATIVE_TOLERANCE
    moved.iloc[5, moved.columns.get_loc(COUNT_COLUMNS[0])] += 1
    assert differences(record, record) == []
    assert len(differences(record, moved)) == 2
    assert differences(record.iloc[1:], moved) == ["1 replayed cases have no row in the record"]


@pytest.mark.slow
def test_closed_loop_equals_the_golden_record(
    records: dict[str, pd.DataFrame], replayed: pd.DataFrame
) -> None:
    assert len(replayed) == len(golden_cases()) > 0
    found = {name: differences(record, replayed) for name, record in records.items()}
    if any(not lines for lines in found.values()):
        return
    report = [
        f"the replay matches no record (this machine's numerics platform: "
        f"{numerics_platform()}; a new platform is recorded with "
        f"python -m tests.golden.closed_loop, only where the code is known unchanged)"
    ]
    for name, lines in found.items():
        report += [f"{name}: {len(lines)} differences", *lines[:20]]
    pytest.fail("\n".join(report))
