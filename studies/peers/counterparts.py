"""The shootout's peer rows: each peer toolkit of a study beside its project counterpart
(:data:`studies.peers.versus.PAIRS`) built with the peer's preset.

The peer toolkits (registry family ``peer``) run on a preset of their own, the project's
controllers on theirs, so their rows solve different problems and never share a table.
Each peer in a study brings its counterpart, run as ``NAME@PRESET`` on the same seeds
(a variant, :mod:`studies.variants`) unless the study runs that controller on that preset
already; the report's "Versus the toolkits" section and ``versus_summary.csv`` set the
two side by side.
"""

from __future__ import annotations

import dataclasses
import inspect
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

import mpc_zoo.controllers as controllers
from mpc_zoo.controllers.peers.common import PEER_DEFAULT_PRESET
from studies.peers import versus
from studies.report import PeerPair, Versus
from studies.runner import StudyConfig
from studies.variants import VARIANT_SEPARATOR, Variant, register_variant

PEER_FAMILY = "peer"
"""The registry family of the peer toolkits (mpc_zoo.controllers.peers)."""


def is_peer(name: str) -> bool:
    """Whether ``name`` is a peer toolkit's (a name no longer registered is not)."""
    try:
        return controllers.spec(name).family == PEER_FAMILY
    except controllers.UnknownControllerError:
        return False


def counterparts_of(peer: str) -> list[str]:
    """The project rows ``peers.versus`` compares ``peer`` with, as its labels: a
    registered name, then ``key=value`` settings (``"rti-osqp qp_tol=1e-7"``)."""
    return list(dict.fromkeys(project for name, project, _ in versus.PAIRS if name == peer))


def counterpart_run(label: str, preset: str) -> tuple[str, str, dict[str, Any]]:
    """A counterpart label built with ``preset``: its row label (``nlp-ipopt@tuned-sigma``,
    ``rti-osqp@tuned-sigma+qp_tol=1e-7``), the registered controller and its settings."""
    name, settings = versus.label_settings(label, preset)
    assignments = label.split()[1:]
    row = f"{name}{VARIANT_SEPARATOR}{preset}" + "".join(f"+{a}" for a in assignments)
    return row, name, settings


def peer_preset(config: StudyConfig, peer: str) -> str:
    """The preset ``peer`` is built with in ``config``: the study's (``--preset``,
    ``--set``), else its registry entry's, else its factory's default."""
    given = config.controller_settings(peer).get("preset")
    given = given if given is not None else controllers.spec(peer).settings.get("preset")
    if given is None:
        try:
            default = inspect.signature(controllers.spec(peer).load()).parameters["preset"]
            given = default.default
        except Exception:  # not importable here, or no preset: the peers' own default
            given = PEER_DEFAULT_PRESET
    return str(given if isinstance(given, str) else PEER_DEFAULT_PRESET)


@dataclass(frozen=True)
class PeerPlan:
    """The peers of a study, each with its counterparts, and the counterpart rows that
    run for the comparison only."""

    pairs: tuple[PeerPair, ...] = ()
    extra: Mapping[str, tuple[str, dict[str, Any]]] = field(default_factory=dict)
    """Row label -> (registered controller, settings) of each counterpart that runs
    under a label of its own (``NAME@PRESET``)."""

    @property
    def peers(self) -> list[str]:
        return list(dict.fromkeys(p.peer for p in self.pairs))

    def labels(self) -> list[str]:
        """Every row of the comparison, peers and counterparts, in the pairs' order."""
        rows = [label for p in self.pairs for label in (p.peer, p.project) if label]
        return list(dict.fromkeys(rows))


def _missing_note(name: str) -> str:
    known = name in controllers.registered()
    hint = controllers.spec(name).install_hint if known else "not registered here"
    hint = hint or "a package it needs is missing"
    return f"its counterpart `{name}` is not installed here ({hint})"


def plan_peers(config: StudyConfig) -> PeerPlan:
    """Each peer of ``config`` with its counterparts on the peer's preset. A counterpart
    that the study runs with exactly those settings already is that row; another runs as
    ``NAME@PRESET``; one not installed here is named with its install hint."""
    names = config.controller_names()
    installed = set(controllers.available(include_benchmark=True))
    pairs: list[PeerPair] = []
    extra: dict[str, tuple[str, dict[str, Any]]] = {}
    for peer in (n for n in names if is_peer(n)):
        preset = peer_preset(config, peer)
        labels = counterparts_of(peer)
        if not labels:
            note = "no project counterpart is recorded for it (`peers.versus.PAIRS`)"
            pairs.append(PeerPair(peer, preset, None, note))
        for label in labels:
            row, name, settings = counterpart_run(label, preset)
            if name not in installed:
                pairs.append(PeerPair(peer, preset, None, _missing_note(name)))
            elif name in names and config.controller_settings(name) == settings:
                pairs.append(PeerPair(peer, preset, name))
            else:
                pairs.append(PeerPair(peer, preset, row))
                extra[row] = (name, settings)
    return PeerPlan(tuple(pairs), extra)


def with_counterparts(config: StudyConfig, registered: list[str] | None = None) -> StudyConfig:
    """``config`` with the counterpart rows its peers need (:func:`plan_peers`), each
    registered as a variant of its controller (the study's settings record its preset).
    The names registered now are appended to ``registered``, for the caller to remove
    once the study is written (so that a later study in the process never lists them)."""
    names = config.controller_names()
    plan = plan_peers(config)
    rows = [row for row in plan.extra if row not in names]
    if not rows:
        return config
    for row in rows:
        name, settings = plan.extra[row]
        known = row in controllers.registered()
        register_variant(name, Variant(row.partition(VARIANT_SEPARATOR)[2], settings))
        if registered is not None and not known:
            registered.append(row)
    settings = {**config.settings, **{row: plan.extra[row][1] for row in rows}}
    return dataclasses.replace(config, controllers=(*names, *rows), settings=settings)


def ran_here(plan: PeerPlan, rows: Sequence[str] | pd.Index) -> tuple[PeerPair, ...]:
    """The plan's pairs, a counterpart without rows in this study's tables (a study
    configured without :func:`with_counterparts`) named as such."""
    held = set(rows)
    return tuple(
        dataclasses.replace(
            pair, project=None, note=f"its counterpart `{pair.project}` did not run in this study"
        )
        if pair.project is not None and pair.project not in held
        else pair
        for pair in plan.pairs
    )


def write_versus_summary(versus_rows: Versus, path: Path) -> Path:
    """The summary's columns for the peers and their counterparts, with the preset each
    was built with and the peer each is compared with (one row per pair side)."""
    rows = []
    for pair in versus_rows.pairs:
        for label, role in ((pair.peer, "peer"), (pair.project, "project")):
            if label is None or label not in versus_rows.summary.index:
                continue
            rows.append(
                {"controller": label, "role": role, "preset": pair.preset, "peer": pair.peer}
                | versus_rows.summary.loc[label].to_dict()
            )
    columns = ["controller", "role", "preset", "peer", *versus_rows.summary.columns]
    table = pd.DataFrame(rows, columns=columns).drop_duplicates(["controller", "peer"])
    table.to_csv(path, index=False)
    return path
