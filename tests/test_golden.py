"""Behaviour is pinned: every registered controller's closed loop equals the golden record.

The record (``tests/golden/closed_loop.csv``) was written before the CEC formulation was
moved into one problem object; any refactor must reproduce it. Errors must agree to 1e-6
relative, and the collision, fallback and failure counts exactly.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

import mpc_zoo.controllers as controllers
from tests.golden.closed_loop import (
    COUNT_COLUMNS,
    FLOAT_COLUMNS,
    GOLDEN_FILE,
    KEY,
    PEER_FAMILY,
    golden_cases,
    run_cases,
)

RELATIVE_TOLERANCE = 1e-6


@pytest.fixture(scope="module")
def golden() -> pd.DataFrame:
    return pd.read_csv(GOLDEN_FILE).set_index(list(KEY)).sort_index()


@pytest.fixture(scope="module")
def replayed() -> pd.DataFrame:
    return run_cases(golden_cases()).set_index(list(KEY)).sort_index()


def test_golden_record_covers_every_available_controller(golden: pd.DataFrame) -> None:
    recorded = set(golden.index.get_level_values("controller"))
    pinned = {
        n
        for n in controllers.available(include_benchmark=True)
        if controllers.spec(n).family != PEER_FAMILY
    }
    missing = pinned - recorded
    assert not missing, f"controllers without a golden record: {sorted(missing)}"


@pytest.mark.slow
def test_closed_loop_equals_the_golden_record(golden: pd.DataFrame, replayed: pd.DataFrame) -> None:
    common = golden.index.intersection(replayed.index)
    assert len(common) == len(replayed), "every replayed case must have a golden row"
    expected, actual = golden.loc[common], replayed.loc[common]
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
    assert not mismatches, f"{len(mismatches)} differences:\n" + "\n".join(mismatches[:40])
