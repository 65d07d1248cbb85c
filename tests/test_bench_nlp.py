"""The NLP benchmark script runs end to end and judges the targets from its own table."""

from __future__ import annotations

import pandas as pd
import pytest

pytest.importorskip("casadi")

from studies import bench_nlp


def test_one_fatrop_episode_prints_its_table_and_target(capsys):
    assert bench_nlp.main(["--controllers", "nlp-fatrop", "--repeats", "1", "--no-sx"]) == 0
    out = capsys.readouterr().out
    assert "median_ms" in out and "p95_ms" in out and "max_ms" in out
    assert "target nlp-fatrop" in out


def test_targets_are_judged_met_or_missed():
    table = pd.DataFrame(
        {
            "median_ms": [2.5, 0.5, 25.0],
            "p95_ms": [4.0, 1.0, 30.0],
            "compiled": [1.0, 0.0, 0.0],
        },
        index=["nlp-ipopt", "nlp-fatrop", bench_nlp.REBUILD],
    )
    table["rebuild_over_this"] = table.loc[bench_nlp.REBUILD, "median_ms"] / table["median_ms"]
    lines = "\n".join(bench_nlp.target_lines(table))
    assert "median 2.500 <= 2 (MISSED)" in lines
    assert "p95 4.000 <= 5 (met)" in lines
    assert "10.0x faster >= 10x (met)" in lines
    assert "nlp-fatrop (SX virtual machine): median 0.500 <= 0.6 (met)" in lines


def test_repeats_must_be_positive():
    with pytest.raises(SystemExit):
        bench_nlp.main(["--repeats", "0"])
