"""The folders of the reference set, in the order they are made."""

from __future__ import annotations

from studies.publish import benchmarks, peers, runs
from studies.publish.reference import (
    REFINEMENT_TABLES,
    SAFETY_CONTROLLERS,
    SAFETY_EPISODES,
    SCALING_TABLES,
    ReferenceStudy,
    RowTable,
    benchmark_entries,
    quick_refinement_entries,
    quick_scaling_entries,
    refinement_entries,
    safety_entries,
    scaling_entries,
    shootout_entries,
    suite_entries,
    versus_entries,
)

REFERENCE_STUDIES: tuple[ReferenceStudy, ...] = (
    ReferenceStudy(
        "shootout-course",
        "the course shootout: every available controller, seeds 0-9, full episodes",
        shootout_entries,
        runs.SHOOTOUT,
    ),
    ReferenceStudy(
        "suite-standard",
        "the standard scenario suite: every available controller but the peers, seeds 0-4",
        suite_entries,
        runs.SUITE,
    ),
    ReferenceStudy(
        "safety-headline",
        f"the safety table: {', '.join(SAFETY_CONTROLLERS)}, {SAFETY_EPISODES} episodes "
        "per noise mode (crn and course)",
        safety_entries,
        runs.SAFETY,
    ),
    ReferenceStudy(
        "peers-versus",
        "each peer toolkit against its project counterpart, on the peers' preset",
        versus_entries,
        peers.make,
        tables=(RowTable(peers.TIMINGS_FILE),),
    ),
    ReferenceStudy(
        "benchmarks",
        "the benchmark scripts' logs and table (bench_qp, bench_nlp, bench_cvxpy, bench_gpi)",
        benchmark_entries,
        benchmarks.make,
        tables=(RowTable(benchmarks.CSV_FILE),),
    ),
    ReferenceStudy(
        "scaling-course",
        "the scaling study: step time against the horizon T (5-60) and the obstacles "
        "(0-12) with fitted exponents, its CEC solvers, seeds 0-2",
        scaling_entries,
        runs.SCALING,
        tables=SCALING_TABLES,
        quick_entries=quick_scaling_entries,
    ),
    ReferenceStudy(
        "gpi-refinement-course",
        "the GPI refinement study: three GPI methods on five grids beside nlp-ipopt, "
        "seeds 0-19: error, cost, build and memory against the grid",
        refinement_entries,
        runs.REFINEMENT,
        tables=REFINEMENT_TABLES,
        quick_entries=quick_refinement_entries,
    ),
)
NAMES: tuple[str, ...] = tuple(s.name for s in REFERENCE_STUDIES)


def by_name(name: str) -> ReferenceStudy:
    return next(s for s in REFERENCE_STUDIES if s.name == name)
