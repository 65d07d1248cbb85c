"""The peer toolkits on their own problem: in the shootout each peer runs on its own preset
beside its project counterpart built with the same preset, in a section of their own;
the main tables, the summary and the figures hold the project's controllers only.

The peer here is a stand-in: the project's RTI under the family ``peer`` with the peers'
default preset, paired with ``rti-osqp``, so that both sides of the pair solve the same
problem with the same solver (same settings digest, same errors) while the study's own
``rti-osqp`` row solves the project's default problem."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pandas as pd
import pytest

import mpc_zoo.controllers as controllers
from mpc_zoo.controllers.peers.common import PEER_DEFAULT_PRESET
from mpc_zoo.controllers.sqp import SQPController
from mpc_zoo.model import Problem
from studies import solver_shootout
from studies.peers import versus
from studies.report import VERSUS_HEADING
from studies.runner import StudyConfig
from tests.test_exports import check_exports

PEER = "peer-fake"
COUNTERPART = f"rti-osqp@{PEER_DEFAULT_PRESET}"


class FakePeer(SQPController):
    """The project's RTI standing in for a toolkit: it defaults to the peers' preset, as
    every peer does."""

    def __init__(
        self, problem: Problem | None = None, preset: Any = PEER_DEFAULT_PRESET, **settings: Any
    ) -> None:
        super().__init__(problem, preset, **settings)


FAKE_SPEC = controllers.ControllerSpec(
    name=PEER,
    factory="tests.test_peer_section:FakePeer",
    description="a stand-in peer toolkit (the project's RTI)",
    family="peer",
    requires=("osqp",),
    settings={"mode": "rti", "backend": "osqp"},
)
MISSING_SPEC = controllers.ControllerSpec(
    name="test-not-installed",
    factory="mpc_zoo.controllers.sqp:SQPController",
    description="a counterpart whose package is missing",
    family="sqp",
    requires=("no_such_module_here",),
    install_hint="pip install no-such-module",
)


@pytest.fixture
def fake_peer(monkeypatch: pytest.MonkeyPatch) -> Iterator[str]:
    controllers.register(FAKE_SPEC, overwrite=True)
    monkeypatch.setattr(versus, "PAIRS", (*versus.PAIRS, (PEER, "rti-osqp", None)))
    yield PEER
    controllers.unregister(PEER, missing_ok=True)


def _section(report: str, heading: str) -> str:
    """The text of a ``## `` section, up to the next one."""
    start = report.index(heading)
    end = report.find("\n## ", start + len(heading))
    return report[start : end if end >= 0 else len(report)]


def _controllers_in(table: Path) -> list[str]:
    return list(pd.read_csv(table)["controller"])


def test_the_counterparts_come_from_the_versus_pairs() -> None:
    assert solver_shootout.counterparts_of("peer-dompc") == ["nlp-ipopt"]
    assert solver_shootout.counterparts_of("peer-acados-rti") == [
        "rti-osqp",
        "rti-osqp qp_tol=1e-7",
    ]
    assert solver_shootout.counterparts_of("nlp-ipopt") == []
    row, name, settings = solver_shootout.counterpart_run("rti-osqp qp_tol=1e-7", "tuned-sigma")
    assert row == "rti-osqp@tuned-sigma+qp_tol=1e-7" and name == "rti-osqp"
    assert settings == {"preset": "tuned-sigma", "qp_tol": 1e-7}


def test_a_counterpart_already_on_the_peers_preset_is_its_own_row(fake_peer: str) -> None:
    own = solver_shootout.plan_peers(StudyConfig(controllers=("rti-osqp", fake_peer)))
    assert [(p.peer, p.preset, p.project) for p in own.pairs] == [
        (fake_peer, PEER_DEFAULT_PRESET, COUNTERPART)
    ]
    assert dict(own.extra) == {COUNTERPART: ("rti-osqp", {"preset": PEER_DEFAULT_PRESET})}
    same = StudyConfig(controllers=("rti-osqp", fake_peer), preset=PEER_DEFAULT_PRESET)
    shared = solver_shootout.plan_peers(same)
    assert [(p.peer, p.project) for p in shared.pairs] == [(fake_peer, "rti-osqp")]
    assert not shared.extra
    assert solver_shootout.with_counterparts(same) is same  # nothing to add


def test_a_counterpart_not_installed_is_named_with_its_hint(
    fake_peer: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    controllers.register(MISSING_SPEC, overwrite=True)
    try:
        monkeypatch.setattr(versus, "PAIRS", ((fake_peer, MISSING_SPEC.name, None),))
        plan = solver_shootout.plan_peers(StudyConfig(controllers=(fake_peer,)))
    finally:
        controllers.unregister(MISSING_SPEC.name)
    (pair,) = plan.pairs
    assert pair.project is None and "pip install no-such-module" in pair.note
    assert not plan.extra


def test_the_shootout_puts_a_peer_only_beside_its_counterpart_on_its_preset(
    fake_peer: str, tmp_path: Path
) -> None:
    argv = ["--controllers", "rti-osqp", fake_peer, "--seeds", "0-1", "--steps", "8"]
    assert solver_shootout.main([*argv, "--out", str(tmp_path), "--jobs", "1"]) == 0
    folder = tmp_path / "solver_shootout-course"
    # the counterpart ran as a variant of its own, and is gone from the registry again
    assert COUNTERPART not in controllers.registered()
    runs = pd.read_csv(folder / "runs.csv")
    assert list(dict.fromkeys(runs["controller"])) == ["rti-osqp", fake_peer, COUNTERPART]
    digests = runs.groupby("controller")["settings_digest"].agg(set)
    # both sides of the pair resolve the same settings; the study's own row others
    assert digests[fake_peer] == digests[COUNTERPART] != digests["rti-osqp"]
    assert PEER_DEFAULT_PRESET in runs.loc[runs["controller"] == COUNTERPART, "settings"].iloc[0]

    # the main summary, tables and figures: the project's controllers only
    assert _controllers_in(folder / "summary.csv") == ["rti-osqp"]
    for table in ("accuracy", "compute", "reliability", "time_breakdown"):
        assert [c.strip("`") for c in _controllers_in(folder / "tables" / f"{table}.csv")] == [
            "rti-osqp"
        ], table
    report = (folder / "report.md").read_text(encoding="utf-8")
    main = report[: report.index(VERSUS_HEADING)]
    assert fake_peer not in main.split("## Accuracy and safety", 1)[1]
    figures = report[report.index("## Figures") :]
    assert fake_peer not in figures and COUNTERPART not in figures

    # the peer's own section: the peer and its counterpart on one preset, nothing else
    section = _section(report, VERSUS_HEADING)
    assert f"### On preset `{PEER_DEFAULT_PRESET}`" in section
    stem = folder / "tables" / f"versus-{PEER_DEFAULT_PRESET}"
    for part in ("accuracy", "compute", "reliability"):
        rows = [c.strip("`") for c in _controllers_in(Path(f"{stem}-{part}.csv"))]
        assert rows == [fake_peer, COUNTERPART], part
    pairs = pd.read_csv(f"{stem}-pairs.csv")
    assert list(pairs["peer"]) == [fake_peer] and list(pairs["project counterpart"]) == [
        COUNTERPART
    ]
    # the same controller on the same seeds: the paired error difference is 0
    assert pairs["aligned trans [m], project - peer"].iloc[0] == "+0.00 ± 0.00"
    assert int(pairs["common seeds"].iloc[0]) == 2
    assert "`rti-osqp`" not in section.replace(f"`{COUNTERPART}`", "")

    # every table, the section's too, has its CSV and LaTeX files
    exported = check_exports(folder / "report.md")
    assert f"versus-{PEER_DEFAULT_PRESET}-pairs" in exported and "time_breakdown" in exported

    versus_summary = pd.read_csv(folder / solver_shootout.VERSUS_SUMMARY_FILE)
    assert list(versus_summary["controller"]) == [fake_peer, COUNTERPART]
    assert set(versus_summary["preset"]) == {PEER_DEFAULT_PRESET}
    assert list(versus_summary["role"]) == ["peer", "project"]


def test_a_study_without_peers_has_no_peer_section(tmp_path: Path) -> None:
    argv = ["--controllers", "baseline-p", "--seeds", "0", "--steps", "5", "--no-plots"]
    assert solver_shootout.main([*argv, "--out", str(tmp_path), "--jobs", "1"]) == 0
    folder = tmp_path / "solver_shootout-course"
    assert VERSUS_HEADING not in (folder / "report.md").read_text(encoding="utf-8")
    assert not (folder / solver_shootout.VERSUS_SUMMARY_FILE).exists()
