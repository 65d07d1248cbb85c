"""The reference set: what each published study is, which controllers it holds, and
the tables its rows are in.

A :class:`ReferenceStudy` names its folder under ``results/`` (also the name
``--only`` takes), the controller rows today's code says it must hold
(:attr:`ReferenceStudy.entries`, the currency check's expectation), the tables those
rows are in, and the function that makes the folder. A study whose cells give one
controller several settings (the scaling study's horizons, the refinement study's grids)
labels each cell's rows apart (:attr:`RowTable.qualifiers`, :func:`qualified`).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import mpc_zoo.controllers as controllers
from studies.publish.digests import Entry

PUBLISH_COMMAND = ("python", "-m", "studies.publish")
PEER_FAMILY = "peer"
"""The registry family of the peer toolkits."""
SAFETY_CONTROLLERS = ("nlp-ipopt", "nlp-fatrop", "rti-osqp", "ltv-osqp", "gpi-lookahead")
"""The controllers of the headline safety table."""
SAFETY_EPISODES = 1000
QUICK_SAFETY_EPISODES = 2


class PublishError(RuntimeError):
    """A study of the reference set could not be made (one line naming it)."""


@dataclass(frozen=True)
class Context:
    """How this publication runs: where, which profile, which executor, and what made it."""

    out: Path
    quick: bool
    executor: str
    jobs: int
    command: tuple[str, ...]
    """The publish command line, as typed."""
    dirty: bool | None
    """Whether the tree had uncommitted changes (``None``: not a git checkout)."""

    @property
    def profile(self) -> str:
        return "quick" if self.quick else "full"

    def out_argument(self) -> str:
        """``--out`` for a study's own command line: relative to the working folder when
        inside it, so that the reports' command lines read ``--out results``."""
        try:
            return str(self.out.resolve().relative_to(Path.cwd().resolve())) or "."
        except ValueError:
            return str(self.out)


@dataclass(frozen=True)
class RowTable:
    """Where a study's controller rows are: the files matching ``pattern`` in its folder,
    their label column and (for run tables) the column of each run's settings digest."""

    pattern: str
    label: str = "controller"
    digest: str | None = None
    qualifiers: tuple[str, ...] = ()
    """Columns whose values complete a row's label, ``LABEL COLUMN=VALUE ...``
    (:func:`qualified`): one controller's rows at each setting of a cell are one entry."""


def qualified(label: str, values: Mapping[str, object]) -> str:
    """A row label with the cell's values: ``qualified("rti-osqp", {"horizon": 15})`` is
    ``"rti-osqp horizon=15"``."""
    return " ".join([label, *(f"{k}={v}" for k, v in values.items())])


RUN_TABLES = (
    RowTable("runs.csv", digest="settings_digest"),
    RowTable("*/runs.csv", digest="settings_digest"),
)


@dataclass(frozen=True)
class Made:
    """What making a study's folder tells besides the folder itself."""

    study_command: str
    """The command that made the folder's tables (a study's own CLI), or what ran."""
    unavailable: dict[str, str] = field(default_factory=dict)
    """Rows that could not run here, by label, and why (a toolkit not installed)."""


@dataclass(frozen=True)
class ReferenceStudy:
    """One folder of the reference set."""

    name: str
    summary: str
    entries: Callable[[], list[Entry]]
    make: Callable[[ReferenceStudy, Context], Made]
    tables: tuple[RowTable, ...] = RUN_TABLES
    quick_entries: Callable[[], list[Entry]] | None = None
    """The rows of the smoke profile, where they are not a part of :attr:`entries` (a
    smoke run's manifest then describes, and checks, the rows it holds)."""

    def profile_entries(self, quick: bool) -> list[Entry]:
        """The rows a publication of this profile holds."""
        return (self.quick_entries if quick and self.quick_entries else self.entries)()

    @property
    def command(self) -> str:
        """The command that regenerates this folder."""
        return " ".join([*PUBLISH_COMMAND, "--only", self.name])


# -- the rows each study holds (today's code) ----------------------------------------------
def _defaults(with_peers: bool) -> list[str]:
    names = controllers.registered(include_benchmark=False)
    return [n for n in names if with_peers or controllers.spec(n).family != PEER_FAMILY]


def shootout_entries() -> list[Entry]:
    """Every registered default controller (a peer on its own default preset)."""
    return [Entry(n, n) for n in _defaults(with_peers=True)]


def suite_entries() -> list[Entry]:
    """Every registered default controller but the peers (the suite's default)."""
    return [Entry(n, n) for n in _defaults(with_peers=False)]


def safety_entries() -> list[Entry]:
    return [Entry(n, n) for n in SAFETY_CONTROLLERS]


def versus_entries() -> list[Entry]:
    """Both sides of every pair of ``peers.versus``, each on the peers' default preset."""
    from studies.peers import versus

    labels = dict.fromkeys(label for pair in versus.PAIRS for label in pair[:2])
    return [versus_entry(label) for label in labels]


def versus_entry(label: str) -> Entry:
    """The controller and settings a ``peers.versus`` row label names
    (``"rti-osqp qp_tol=1e-7"``), as :func:`~studies.peers.versus.make_labelled` builds it."""
    from studies.peers import versus

    name, settings = versus.label_settings(label)
    return Entry(label, name, settings)


GPI_BENCH_PRESETS = ("seed", "tuned")
"""The presets whose MDP ``bench_gpi`` builds (its default, passed explicitly)."""


def gpi_label(preset: str) -> str:
    """The row label of the MDP build of a GPI preset: ``gpi preset=seed``."""
    return f"gpi preset={preset}"


def benchmark_entries() -> list[Entry]:
    """The controllers the benchmark scripts time by default, and the GPI presets whose
    MDP ``bench_gpi`` builds."""
    from mpc_zoo.controllers.provisional import PROVISIONAL
    from studies import bench_cvxpy, bench_nlp, bench_qp

    # bench_qp: the sqp family, benchmark-only entries included, but the rows timed by
    # benchmarks of their own; the provisional rows are registered only on request, so a
    # process that registered them, such as the test session, describes the same table
    names = [
        n
        for n in controllers.registered()
        if controllers.spec(n).family == "sqp"
        and n not in PROVISIONAL
        and n not in bench_qp.OWN_BENCHMARK
    ]
    names += list(bench_nlp.DEFAULT_CONTROLLERS)
    names += [
        n
        for n in controllers.registered(include_benchmark=False)
        if n.startswith("ltv-") and n not in bench_cvxpy.OWN_BENCHMARK
    ]
    names.append("gpi-lookahead")
    entries = [Entry(n, n) for n in dict.fromkeys(names)]
    entries += [Entry(gpi_label(p), "gpi", {"preset": p}) for p in GPI_BENCH_PRESETS]
    return entries


# -- studies whose cells give a controller several settings ---------------------------------
SCALING_TABLES = (RowTable("runs.csv", digest="settings_digest", qualifiers=("horizon",)),)
"""The scaling study's runs: a row per controller and horizon (both axes' cells)."""
REFINEMENT_TABLES = (RowTable("runs.csv", digest="settings_digest", qualifiers=("grid",)),)
"""The GPI refinement study's runs: a row per controller and grid (``-`` for the CEC
reference, which has none)."""


def scaling_entries(quick: bool = False) -> list[Entry]:
    """Every default controller of ``studies.scaling`` at every horizon of its profile,
    the obstacle axis's among them; a controller not installed here is recorded as
    unavailable. The study loads the provisional rows' plugin, and so does this."""
    from studies.scaling import plan

    importlib.import_module(plan.PROVISIONAL_PLUGIN)  # as the study does
    profile = plan.QUICK if quick else plan.FULL
    names = plan.QUICK_CONTROLLERS if quick else plan.DEFAULT_CONTROLLERS
    horizons = dict.fromkeys([*profile.horizons, plan.DEFAULT_OBSTACLE_HORIZON])
    return [
        Entry(qualified(name, {"horizon": t}), name, {"horizon": t})
        for name in names
        for t in horizons
    ]


def refinement_entries(quick: bool = False) -> list[Entry]:
    """Every method of ``studies.gpi_refinement`` (by its controller) on every grid of its
    profile, with the profile's settings, and the CEC reference."""
    from studies.gpi_refinement import plan

    importlib.import_module(plan.PROVISIONAL_PLUGIN)  # registers gpi-continuous
    sizes = plan.parse_sizes([",".join(plan.QUICK_SIZES if quick else plan.DEFAULT_SIZES)])
    entries = []
    for method in plan.METHODS:
        base = plan.QUICK_SETTINGS.get(method.controller, {}) if quick else {}
        entries += [
            Entry(
                qualified(method.controller, {"grid": size.label}),
                method.controller,
                {**base, **size.settings()},
            )
            for size in sizes
        ]
    entries.append(Entry(qualified(plan.REFERENCE, {"grid": plan.NO_GRID}), plan.REFERENCE))
    return entries


def quick_scaling_entries() -> list[Entry]:
    return scaling_entries(quick=True)


def quick_refinement_entries() -> list[Entry]:
    return refinement_entries(quick=True)
