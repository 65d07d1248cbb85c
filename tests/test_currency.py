"""The published results describe today's code (reruns nothing).

For every reference folder under ``results/``: each controller's recorded settings
digest is what today's code resolves for it, and every controller today's code puts in
the study has its rows (peers included, resolved without their toolkits). A mismatch
names the folder, the controllers and ``python -m studies.publish --only NAME``.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import warnings
from pathlib import Path

import pandas as pd
import pytest

import mpc_zoo.controllers as controllers
from mpc_zoo import cec
from studies.publish import REFERENCE_STUDIES, by_name, stale_folders
from studies.publish.currency import folder_problems, unpublished
from studies.publish.digests import entry_digest
from studies.publish.manifest import CONTROLLERS_KEY, PROFILE_KEY, controller_records, table_rows
from studies.publish.reference import Made, ReferenceStudy, qualified
from studies.report.provenance import checkout_root
from studies.runner.folder import MANIFEST_FILE

RESULTS = checkout_root() / "results"


def test_the_committed_reference_folders_are_current() -> None:
    # Every committed folder must describe today's code. A reference study with no folder
    # yet is not a stale one: docs/results.md says "not yet published" for it, and
    # `python -m studies.publish --check` lists it.
    stale = stale_folders(RESULTS, require_all=False)
    assert not stale, "stale published results:\n" + "\n".join(stale)
    missing = unpublished(RESULTS)
    if missing:
        warnings.warn(f"reference studies not yet published: {missing}", stacklevel=1)


def test_a_missing_reference_folder_is_stale_only_where_every_study_is_required(
    tmp_path: Path,
) -> None:
    assert stale_folders(tmp_path, require_all=False) == []
    assert len(stale_folders(tmp_path)) == len(unpublished(tmp_path)) == len(REFERENCE_STUDIES)
    # a study whose folder is there is checked whether or not the others are published
    publish_fake(tmp_path, by_name("scaling-course"), profile="quick")
    [line] = stale_folders(tmp_path, require_all=False)
    assert "scaling-course: made with the 'quick' profile" in line


def table_path(folder: Path, study: ReferenceStudy) -> Path:
    """The file of the study's first row table in ``folder`` (a part named ``part``)."""
    return folder / study.tables[0].pattern.replace("*", "part")


def publish_fake(results: Path, study: ReferenceStudy, profile: str = "full") -> Path:
    """A folder of ``study`` as today's code would publish it, without running it: a row
    per controller in its table (with today's digest in run tables) and the manifest."""
    folder = results / study.name
    table = study.tables[0]
    path = table_path(folder, study)
    path.parent.mkdir(parents=True)
    rows = []
    for entry in study.entries():
        # a qualified label is the label column's value, then COLUMN=VALUE per qualifier
        first, *cells = entry.label.split(" ") if table.qualifiers else [entry.label]
        values = dict(cell.split("=", 1) for cell in cells)
        rows.append({table.label: first, **values, "settings_digest": entry_digest(entry)})
    frame = pd.DataFrame(rows)
    columns = [table.label, *table.qualifiers, *([table.digest] if table.digest else [])]
    frame[columns].to_csv(path, index=False)
    records = controller_records(
        study.entries(), table_rows(folder, study.tables), Made("fake"), check_runs=True
    )
    manifest = {"name": study.name, PROFILE_KEY: profile, CONTROLLERS_KEY: records}
    (folder / MANIFEST_FILE).write_text(json.dumps(manifest), encoding="utf-8")
    return folder


@pytest.mark.parametrize(
    "name",
    ["safety-headline", "peers-versus", "benchmarks", "scaling-course", "gpi-refinement-course"],
)
def test_a_fresh_publication_is_current(tmp_path: Path, name: str) -> None:
    study = by_name(name)
    folder = publish_fake(tmp_path, study)
    assert folder_problems(folder, study) == []
    assert stale_folders(tmp_path, [study]) == []


def _copy(tmp_path: Path, study: ReferenceStudy) -> Path:
    """A temporary copy of the committed folder where it is current, else a fresh fake."""
    committed = RESULTS / study.name
    if committed.is_dir() and not folder_problems(committed, study):
        return Path(shutil.copytree(committed, tmp_path / study.name))
    return publish_fake(tmp_path, study)


def test_a_changed_default_horizon_makes_the_folder_stale(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    study = by_name("safety-headline")
    folder = _copy(tmp_path, study)
    assert folder_problems(folder, study) == []
    default = cec.PRESETS[cec.DEFAULT_PRESET]
    changed = dataclasses.replace(default, horizon=default.horizon + 1)
    monkeypatch.setitem(cec.PRESETS, cec.DEFAULT_PRESET, changed)
    [line] = stale_folders(tmp_path, [study])
    assert str(folder) in line
    for name in ("nlp-ipopt", "nlp-fatrop", "rti-osqp", "ltv-osqp"):
        assert f"{name} (recorded" in line
    assert "gpi-lookahead (recorded" not in line  # GPI has settings of its own
    assert "regenerate with `python -m studies.publish --only safety-headline`" in line


def test_a_changed_registry_entry_makes_only_its_rows_stale(tmp_path: Path) -> None:
    study = by_name("peers-versus")
    folder = publish_fake(tmp_path, study)
    entry = controllers.spec("peer-rockit-ipopt")
    changed = dataclasses.replace(entry, settings={**entry.settings, "horizon": 9})
    controllers.register(changed, overwrite=True)
    try:
        problems = folder_problems(folder, study)
    finally:
        controllers.register(entry, overwrite=True)
    [changed_line] = problems
    assert "peer-rockit-ipopt (recorded" in changed_line
    assert "nlp-ipopt" not in changed_line


def test_a_new_controller_without_rows_makes_the_folder_stale(tmp_path: Path) -> None:
    study = by_name("safety-headline")
    folder = publish_fake(tmp_path, study)
    manifest = json.loads((folder / MANIFEST_FILE).read_text())
    del manifest[CONTROLLERS_KEY]["rti-osqp"]
    (folder / MANIFEST_FILE).write_text(json.dumps(manifest))
    runs = table_path(folder, study)
    table = pd.read_csv(runs)
    table[table["controller"] != "rti-osqp"].to_csv(runs, index=False)
    [line] = stale_folders(tmp_path, [study])
    assert "no rows for rti-osqp" in line


def test_runs_with_another_digest_than_the_manifest_make_it_stale(tmp_path: Path) -> None:
    study = by_name("safety-headline")
    folder = publish_fake(tmp_path, study)
    runs = table_path(folder, study)
    table = pd.read_csv(runs, dtype=str)
    table.loc[table["controller"] == "nlp-fatrop", "settings_digest"] = "0123456789abcdef"
    table.to_csv(runs, index=False)
    [line] = stale_folders(tmp_path, [study])
    assert "runs recorded other settings digests for nlp-fatrop (0123456789abcdef)" in line


def test_an_unavailable_controller_needs_no_rows_but_a_current_digest(tmp_path: Path) -> None:
    study = by_name("peers-versus")
    folder = publish_fake(tmp_path, study)
    manifest = json.loads((folder / MANIFEST_FILE).read_text())
    manifest[CONTROLLERS_KEY]["peer-dompc"]["unavailable"] = "missing do_mpc"
    (folder / MANIFEST_FILE).write_text(json.dumps(manifest))
    timings = table_path(folder, study)
    table = pd.read_csv(timings)
    table[table["controller"] != "peer-dompc"].to_csv(timings, index=False)
    assert folder_problems(folder, study) == []
    manifest[CONTROLLERS_KEY]["peer-dompc"]["digest"] = "0000000000000000"
    (folder / MANIFEST_FILE).write_text(json.dumps(manifest))
    assert "peer-dompc (recorded '0000000000000000'" in " ".join(folder_problems(folder, study))


def test_a_smoke_run_and_a_stray_folder_are_stale(tmp_path: Path) -> None:
    study = by_name("benchmarks")
    publish_fake(tmp_path, study, profile="quick")
    (tmp_path / "safety" / "old-study").mkdir(parents=True)
    lines = stale_folders(tmp_path, [study])
    assert any("made with the 'quick' profile" in line for line in lines)
    assert any(f"{tmp_path / 'safety'}: not one of the reference studies" in line for line in lines)


def test_failed_runs_record_no_digest_and_old_tables_are_stale(tmp_path: Path) -> None:
    study = by_name("safety-headline")
    folder = publish_fake(tmp_path, study)
    runs = table_path(folder, study)
    table = pd.read_csv(runs, dtype=str)
    failed = table[table["controller"] == "rti-osqp"].assign(settings_digest="")
    pd.concat([table, failed]).to_csv(runs, index=False)
    assert folder_problems(folder, study) == []
    table.drop(columns="settings_digest").to_csv(runs, index=False)
    [line] = stale_folders(tmp_path, [study])
    assert "runs recorded other settings digests for nlp-ipopt (none recorded)" in line


def test_each_cell_of_a_qualified_table_is_its_own_row(tmp_path: Path) -> None:
    study = by_name("scaling-course")
    folder = publish_fake(tmp_path, study)
    labels = {e.label for e in study.entries()}
    assert {qualified("rti-osqp", {"horizon": t}) for t in (5, 15, 60)} <= labels
    runs = table_path(folder, study)
    table = pd.read_csv(runs, dtype=str)
    # the T = 60 runs of rti-osqp recorded the settings of T = 5
    at_60 = (table["controller"] == "rti-osqp") & (table["horizon"] == "60")
    at_5 = (table["controller"] == "rti-osqp") & (table["horizon"] == "5")
    table.loc[at_60, "settings_digest"] = table.loc[at_5, "settings_digest"].iloc[0]
    table.to_csv(runs, index=False)
    [line] = stale_folders(tmp_path, [study])
    assert "runs recorded other settings digests for rti-osqp horizon=60 (" in line
    assert "horizon=5 (" not in line and "horizon=15 (" not in line


def test_the_refinement_rows_are_its_methods_on_its_grids() -> None:
    study = by_name("gpi-refinement-course")
    labels = [e.label for e in study.entries()]
    assert "gpi-continuous grid=51x51x30" in labels and labels[-1] == "nlp-ipopt grid=-"
    [tiny] = [e for e in study.profile_entries(quick=True) if e.label == "gpi grid=7x7x6"]
    assert tiny.settings == {"preset": "tiny", "n_x": 7, "n_y": 7, "n_theta": 6}
    assert study.profile_entries(quick=False) == study.entries()


def _factory_module(name: str) -> str:
    return controllers.spec(name).factory.partition(":")[0]


GATES = sorted(
    {
        _factory_module(n)
        for n in controllers.registered(include_benchmark=True)
        if _factory_module(n).endswith("_gate")
    }
)


@pytest.mark.parametrize("gate", GATES)
def test_a_gated_row_resolves_its_settings_where_its_gate_refuses_to_import(
    monkeypatch: pytest.MonkeyPatch, gate: str
) -> None:
    """A row behind an import gate (its toolkit or toolchain missing here: listed as
    unavailable) still resolves its settings, so a published folder that holds it stays
    checkable on such a machine (found when CI had no cvxpygen: ``ltv-cvxpygen``)."""
    import importlib
    import sys

    from studies.publish.digests import digest

    names = [
        n for n in controllers.registered(include_benchmark=True) if _factory_module(n) == gate
    ]
    real = importlib.import_module

    def refusing(name: str, *args: object, **kwargs: object) -> object:
        if name == gate:
            raise ImportError(f"unavailable: {gate} refused by the test")
        return real(name, *args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.delitem(sys.modules, gate, raising=False)
    monkeypatch.setattr(importlib, "import_module", refusing)
    for name in names:
        assert isinstance(digest(name), str)
