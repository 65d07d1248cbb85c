"""The provisional rows: controllers that work and are measured, but are not yet in the
catalog's default tables.

They are the GPI rows of the stochastic baseline's refinement (``gpi-continuous``,
``gpi-lookahead-51``) and the hybrid ``cec-gpi``: each builds an MDP of its own per
problem (tens of seconds on the course problem), and their comparison with CEC is the GPI
refinement study's and their benchmarks', not the shootout's or the suite's. Like every
row recorded on one machine kind they are pinned by the single-kind golden records (their
open-loop cases, and their closed-loop episodes with replays whose state is moved by a
few last bits, whose spread stands in for the spread between kinds: ``python -m
tests.golden.closed_loop --single-kind NAME``). Each spec is complete (factory, family,
look, requirements, install hint, test settings), ``benchmark_only``, and registered only
on request, by its benchmark script, its tests, or a study run with ``--plugin
mpc_zoo.controllers.provisional_rows``. Moving a spec from :data:`PROVISIONAL` to the
catalog (:mod:`mpc_zoo.controllers.catalog`) and republishing the reference results is
the whole promotion.
"""

from __future__ import annotations

from collections.abc import Iterable

from mpc_zoo.controllers.family import Family, Look
from mpc_zoo.controllers.registry import ControllerSpec, register

CEC_GPI_SPEC = ControllerSpec(
    name="cec-gpi",
    factory="mpc_zoo.controllers.nlp.cec_gpi:CECGPIController",
    description="the CEC NLP over 5 steps (FATROP) closed by GPI's value function (the "
    "fine tuned-weight MDP with collision cost 30, cubic interpolant) as its terminal cost",
    family=Family.NLP,
    look=Look("#5a0f5a", "*", filled=False),
    requires=("casadi", "scipy", "tqdm"),
    # The value's collision cost 30, not GPI's 100: the NLP keeps its own margins as
    # constraints, and a value charging 100 per unsafe step pushes x_T away from the
    # obstacles on top of them (mpc_zoo.controllers.nlp.cec_gpi, "The value's collision
    # cost"; chosen on seeds 100-119 among 0, 3, 10, 30 and 100).
    settings={"horizon": 5, "gpi_settings": {"collision_cost": 30.0}},
    install_hint="pip install casadi scipy tqdm",
    benchmark_only=True,
    needs_periodic_reference=True,
    test_settings={"gpi_preset": "tiny", "cache": False, "progress": False, "jit": False},
)
GPI_CONTINUOUS_SPEC = ControllerSpec(
    name="gpi-continuous",
    factory="mpc_zoo.controllers.gpi_continuous:GPIContinuousController",
    description="value iteration on the interpolated value (100x41x41x24, Gauss-Hermite "
    "5x5x1, 11x21 backup controls, collisions charged by their probability at the next "
    "position, controls whose mean next position is unsafe admitted only where every "
    "one's is), tuned weights; lookahead over the continuous controls from the best of "
    "6x11 candidates by a local 13x13 lattice search",
    family=Family.GPI,
    look=Look("#ff4b1e", "P", filled=False),
    requires=("scipy",),
    install_hint="pip install scipy",
    settings={"preset": "tuned"},
    benchmark_only=True,
    needs_periodic_reference=True,
    test_settings={"preset": "tiny", "cache": False},
)

GPI_LOOKAHEAD_51_SPEC = ControllerSpec(
    name="gpi-lookahead-51",
    factory="mpc_zoo.controllers.gpi:GPIController",
    description="value iteration on the 100x51x51x30 grid (6x11 controls), tuned weights, "
    "solved heading stencil first on two threads; one-step lookahead on the interpolated "
    "value over 11x21 controls, those whose mean next position is unsafe admitted only "
    "where every one's is (then the least deep)",
    family=Family.GPI,
    look=Look("#b8104f", "4", filled=False),
    requires=("scipy", "tqdm"),
    install_hint="pip install scipy tqdm",
    settings={
        "preset": "tuned",
        "lookahead": True,
        "lookahead_admissible": True,
        "n_x": 51,
        "n_y": 51,
        "n_theta": 30,
        "algorithm": "value_iteration",
        "solve_method": "heading-first",
        "solve_workers": 2,
    },
    benchmark_only=True,
    needs_periodic_reference=True,
    # The tiny grid (its preset's sizes restored over the row's), solved the row's way.
    test_settings={
        "preset": "tiny",
        "n_x": 7,
        "n_y": 7,
        "n_theta": 6,
        "cache": False,
        "progress": False,
    },
)

PROVISIONAL: dict[str, ControllerSpec] = {
    spec.name: spec
    for spec in (
        CEC_GPI_SPEC,
        GPI_CONTINUOUS_SPEC,
        GPI_LOOKAHEAD_51_SPEC,
    )
}
"""Every provisional row, by name."""


def register_provisional(names: Iterable[str] | None = None) -> list[str]:
    """Register the provisional rows ``names`` (all when None), replacing an earlier
    registration of the same name; the names registered. An unknown name is a
    ValueError naming the known ones."""
    wanted = list(PROVISIONAL) if names is None else list(names)
    unknown = [n for n in wanted if n not in PROVISIONAL]
    if unknown:
        raise ValueError(
            f"unknown provisional rows {unknown}; known: {', '.join(sorted(PROVISIONAL))}"
        )
    for name in wanted:
        register(PROVISIONAL[name], overwrite=True)
    return wanted
