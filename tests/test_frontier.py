"""The risk-against-error report (studies.frontier) on planted run tables."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from mpc_zoo.risk import clopper_pearson_upper
from studies import frontier


def _runs() -> pd.DataFrame:
    rows = []
    errors = {"rti-osqp": [20.0, 22.0, 24.0, 26.0], "rti-osqp@safer": [21.0, 22.5, 25.0, 27.5]}
    expected = {"rti-osqp": [0.0, 0.002, 0.006, 0.0], "rti-osqp@safer": [0.0, 0.001, 0.0, 0.0]}
    collisions = {"rti-osqp": [0, 0, 1, 0], "rti-osqp@safer": [0, 0, 0, 0]}
    for name in errors:
        for seed in range(4):
            rows.append(
                {
                    "controller": name,
                    "seed": seed,
                    "status": "ok",
                    "aligned_error_trans": errors[name][seed],
                    "expected_collision_steps": expected[name][seed],
                    "collision_steps": collisions[name][seed],
                }
            )
    rows.append({"controller": "rti-osqp@safer", "seed": 4, "status": "failed"})
    return pd.DataFrame(rows)


def test_each_row_carries_its_risk_and_its_paired_error() -> None:
    table = frontier.frontier_table(_runs(), reference="", part="p", target_episodes=1000)
    base, safer = (table.set_index("controller").loc[n] for n in ("rti-osqp", "rti-osqp@safer"))
    assert base.episodes == 4 and safer.episodes == 4 and safer.failed_runs == 1
    assert safer.variant == "safer" and base.variant == ""
    assert base.expected_per_1000 == pytest.approx(1000 * 0.008 / 4)
    assert base.largest_episode_share == pytest.approx(0.75)
    assert base.p_none_in_target == pytest.approx(math.exp(-1000 * 0.002))
    assert base.collision_episodes == 1
    assert base.episode_upper == pytest.approx(clopper_pearson_upper(1, 4))
    assert safer.risk_vs_default == pytest.approx(0.125)
    differences = np.array([1.0, 0.5, 1.0, 1.5])
    assert safer.error_vs_reference_pct == pytest.approx(100 * differences.mean() / 23.0)
    se = differences.std(ddof=1) / 2.0 * 100 / 23.0
    assert safer.error_vs_reference_se_pct == pytest.approx(se)
    assert base.error_vs_reference_pct == pytest.approx(0.0)


def test_a_variant_as_reference() -> None:
    table = frontier.frontier_table(_runs(), reference="safer").set_index("controller")
    assert table.loc["rti-osqp", "error_vs_reference_pct"] == pytest.approx(-100 * 1.0 / 24.0)


def test_an_unknown_reference_names_itself_and_the_variants_there() -> None:
    with pytest.raises(frontier.FrontierError, match=r"'nosuch'.*rti-osqp@nosuch.*safer"):
        frontier.frontier_table(_runs(), reference="nosuch", part="p")


def test_a_controller_whose_runs_all_failed_keeps_its_row() -> None:
    runs = pd.concat([_runs(), pd.DataFrame([{"controller": "x", "seed": 0, "status": "failed"}])])
    table = frontier.frontier_table(runs, reference="")
    row = table.set_index("controller").loc["x"]
    assert row.episodes == 0 and row.failed_runs == 1
    assert "| `x` | 0 (1 failed) |" in "\n".join(frontier.frontier_markdown(table, "", 2000))


def test_the_command_writes_its_tables_and_fails_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    part = tmp_path / "study" / "course-crn-noise"
    part.mkdir(parents=True)
    _runs().to_csv(part / "runs.csv", index=False)
    assert frontier.main([str(tmp_path / "study"), "--reference", "safer"]) == 0
    assert "### course-crn-noise" in (tmp_path / "study" / "frontier.md").read_text()
    assert len(pd.read_csv(tmp_path / "study" / "frontier.csv")) == 2
    capsys.readouterr()
    assert frontier.main([str(tmp_path / "nowhere")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"error: {tmp_path / 'nowhere'}: no such study folder"]
    assert frontier.main([str(tmp_path / "study"), "--target", "0"]) == 2
    assert "--target must be a positive" in capsys.readouterr().err
