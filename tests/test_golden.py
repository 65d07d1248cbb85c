"""Behaviour is pinned by two golden records, and neither needs a file per CPU.

- **Open loop** (``tests/golden/open_loop.py``): every registered controller's first
  planned controls from ten fixed states, each solved by a new controller. One solve does
  not carry a last-bit difference along a loop, so the tolerance is tight: 100 times
  what a state move of 1e-11 (relative, about 1e5 last bits) changed at record time,
  never below 1e-7. A solve that such a move flips (an active set, a grid tie, a solver
  that fails on one side) is recorded as degenerate with its envelope. This is the check
  that catches a change of a controller's formulation or settings: the mutation tests
  below change one weight by 1 %, the obstacles by 1 mm and a QP iteration cap, and
  each is caught with the controller and the value named.
- **Closed loop** (``tests/golden/closed_loop.py``): the records of unchanged code on
  the three machine kinds measured (Intel Xeon AVX-512, AMD EPYC AVX2, AMD EPYC
  AVX-512). Per controller, a replay may differ from the Intel record by three times the
  largest difference between two machine kinds, per episode and on the mean, and never
  by less than 1e-6 (1e-7 on the mean); counts by three times their measured spread
  (collision counts agree exactly on all three kinds, so they must agree exactly here).
  For the controllers whose loops are bit-stable (GPI, the baseline, FATROP, the
  interior-point QPs) this stays at the floor; for ``ltv-osqp`` it is 10 % of an
  episode (its measured spread is 3.3 %, 0.1 % on the mean), which is why the open-loop
  record is the tight one. A row recorded on this one machine kind (a provisional row)
  takes, in place of the spread between kinds, the spread among its replays with the
  plant state moved by a few last bits every step, times ``PROXY_FACTOR``: on the catalog
  rows that estimate covers the spread measured between the kinds (the validation test
  below, on ``tests/golden/closed_loop-perturbation-validation.csv``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import pandas as pd
import pytest

import mpc_zoo.controllers as controllers
from mpc_zoo.controllers.base import StepResult
from mpc_zoo.controllers.provisional import PROVISIONAL
from mpc_zoo.model import Obstacle, Problem
from tests.golden.closed_loop import (
    COUNT_COLUMNS,
    FLOAT_COLUMNS,
    KEY,
    ONE_KIND_CATALOG_ROWS,
    PENDING_RECORD,
    PROXY_EXCEPTIONS,
    PROXY_FACTOR,
    RECORDS,
    REFERENCE_RECORD,
    SPREAD_FACTOR,
    VALIDATION_RECORD,
    cases_of,
    closed_loop_differences,
    golden_cases,
    load_records,
    load_replays,
    machine_spread,
    perturbation_spreads,
    proxy_validation,
    reference_record,
    replay_tables,
    run_cases,
    tolerances,
)
from tests.golden.open_loop import (
    OPEN_LOOP_FILE,
    STATES,
    differences,
    pinned_controllers,
    run_all,
    solve_cases,
)


@pytest.fixture(scope="module")
def records() -> dict[str, pd.DataFrame]:
    return load_records()


SINGLE_KIND = load_replays()
SINGLE_KIND_ROWS = sorted(set(SINGLE_KIND.index.get_level_values("controller")))


@pytest.fixture(scope="module")
def open_loop_record() -> pd.DataFrame:
    return pd.read_csv(OPEN_LOOP_FILE)


def _cross_kind_rows(records: dict[str, pd.DataFrame]) -> set[str]:
    """The controllers every machine kind's record holds."""
    return set.intersection(
        *(set(r.index.get_level_values("controller")) for r in records.values())
    )


# -- the closed-loop records -------------------------------------------------------------
def test_every_pinned_controller_has_a_closed_loop_record(
    records: dict[str, pd.DataFrame],
) -> None:
    recorded = _cross_kind_rows(records) | set(SINGLE_KIND_ROWS)
    missing = set(pinned_controllers()) - recorded
    assert not missing, (
        f"controllers without a closed-loop record on every machine kind or in the "
        f"single-kind record: {sorted(missing)}; record a provisional row with "
        f"`python -m tests.golden.closed_loop --single-kind NAME`"
    )


def test_a_row_is_recorded_across_kinds_or_on_one_kind_not_both(
    records: dict[str, pd.DataFrame],
) -> None:
    assert not _cross_kind_rows(records) & set(SINGLE_KIND_ROWS)
    # a row in some machine kinds' records but not all has neither rule
    anywhere = set.union(*(set(r.index.get_level_values("controller")) for r in records.values()))
    assert anywhere == _cross_kind_rows(records)
    assert set(SINGLE_KIND_ROWS) == set(PROVISIONAL) - set(PENDING_RECORD) | set(
        ONE_KIND_CATALOG_ROWS
    )
    # the catalog's one-kind rows are catalog rows, default ones
    assert not set(ONE_KIND_CATALOG_ROWS) & set(PROVISIONAL)
    assert set(ONE_KIND_CATALOG_ROWS) <= set(controllers.registered(include_benchmark=False))


def test_the_rows_pending_their_record_are_provisional_rows() -> None:
    assert set(PENDING_RECORD) <= set(PROVISIONAL)
    pinned = set(pinned_controllers())
    assert not pinned & set(PENDING_RECORD)
    assert not {case[0] for case in golden_cases()} & set(PENDING_RECORD)


def test_single_kind_rows_hold_every_golden_episode_in_every_replay() -> None:
    for name, tables in replay_tables(SINGLE_KIND).items():
        assert len(tables) >= 3, f"{name}: too few replays for a spread"
        episodes = {(mode, seed) for _, mode, seed in cases_of(name)}
        for table in tables:
            assert set(table.index) == episodes, name
    assert SINGLE_KIND["machine"].nunique() <= 1


def test_the_perturbation_proxy_covers_the_machine_spread_of_every_catalog_row(
    records: dict[str, pd.DataFrame],
) -> None:
    validation = proxy_validation(records, load_replays(VALIDATION_RECORD))
    catalog = {n for n in records[REFERENCE_RECORD].index.get_level_values("controller")}
    assert set(validation.index) == catalog
    # every row but the documented exceptions, whose reasons the validation shows
    uncovered = validation[~validation["covered"]]
    assert set(uncovered.index) == set(PROXY_EXCEPTIONS), f"not covered:\n{uncovered}"
    assert validation.loc["rti-osqp", "covered_same_episodes"]


def test_a_single_kind_row_takes_its_tolerance_from_its_perturbed_replays(
    records: dict[str, pd.DataFrame],
) -> None:
    found = tolerances(records, SINGLE_KIND)
    assert {n: found[n] for n in machine_spread(records)} == machine_spread(records)
    spreads = perturbation_spreads(SINGLE_KIND)
    for name in SINGLE_KIND_ROWS:
        expected = max(1e-6, SPREAD_FACTOR * PROXY_FACTOR * spreads[name].episode)
        assert found[name].episode_count["collision_steps"] == 0
        assert found[name].episode_rtol == pytest.approx(expected, rel=1e-12)
        # every recorded replay is within the tolerance it gives
        reference = reference_record(records, SINGLE_KIND)
        for table in replay_tables(SINGLE_KIND)[name]:
            replay = pd.concat({name: table}, names=["controller"]).drop(columns="machine")
            assert closed_loop_differences(reference, replay, found) == []


@pytest.mark.parametrize("label", list(RECORDS))
def test_the_check_accepts_every_machine_kinds_replay_of_unchanged_code(
    records: dict[str, pd.DataFrame], label: str
) -> None:
    spread = machine_spread(records)
    assert closed_loop_differences(records[REFERENCE_RECORD], records[label], spread) == []


def test_the_tolerance_is_the_floor_where_loops_are_bit_stable_and_wide_where_not(
    records: dict[str, pd.DataFrame],
) -> None:
    spread = machine_spread(records)
    for name in ("gpi", "baseline-p", "nlp-fatrop", "rti-clarabel"):
        assert spread[name].episode_rtol == 1e-6
        assert spread[name].episode_count == dict.fromkeys(COUNT_COLUMNS, 0)
    assert 0.05 < spread["ltv-osqp"].episode_rtol < 0.2
    assert all(t.episode_count["collision_steps"] == 0 for t in spread.values())


def test_a_closed_loop_value_moved_beyond_its_tolerance_is_named(
    records: dict[str, pd.DataFrame],
) -> None:
    spread = machine_spread(records)
    reference = records[REFERENCE_RECORD]
    moved = reference.copy()
    key = ("nlp-fatrop", "crn", 3)
    moved.loc[key, FLOAT_COLUMNS[0]] *= 1 + 2 * spread["nlp-fatrop"].episode_rtol
    moved.loc[("gpi", "course", 5), "collision_steps"] += 1
    lines = closed_loop_differences(reference, moved, spread)
    assert any(line.startswith("nlp-fatrop ('crn', 3) aligned_error_trans") for line in lines)
    assert any(line.startswith("gpi ('course', 5) collision_steps") for line in lines)
    assert any(line.startswith("gpi total collision_steps") for line in lines)
    # within tolerance: accepted
    near = reference.copy()
    near.loc[key, FLOAT_COLUMNS[0]] *= 1 + 0.5 * spread["nlp-fatrop"].episode_rtol
    assert closed_loop_differences(reference, near, spread) == []


@pytest.mark.slow
def test_closed_loop_replay_is_within_the_spread_of_the_machine_kinds(
    records: dict[str, pd.DataFrame],
) -> None:
    cases = [case for case in golden_cases() if case[0] in _cross_kind_rows(records)]
    replayed = run_cases(cases).set_index(list(KEY)).sort_index()
    assert len(replayed) == len(cases) > 0
    lines = closed_loop_differences(records[REFERENCE_RECORD], replayed, machine_spread(records))
    assert not lines, "\n".join([f"{len(lines)} closed-loop values moved:", *lines[:30]])


@pytest.mark.slow
@pytest.mark.parametrize("name", [n for n in SINGLE_KIND_ROWS if n not in PENDING_RECORD])
def test_single_kind_replay_is_within_the_estimated_spread(
    records: dict[str, pd.DataFrame], name: str
) -> None:
    if name not in controllers.available(include_benchmark=True):
        spec = controllers.spec(name)
        pytest.skip(f"{name} is not available here: requires {spec.requires}; {spec.install_hint}")
    replayed = run_cases(cases_of(name)).set_index(list(KEY)).sort_index()
    reference = reference_record(records, SINGLE_KIND)
    lines = closed_loop_differences(reference, replayed, tolerances(records, SINGLE_KIND))
    assert not lines, "\n".join([f"{len(lines)} closed-loop values moved:", *lines[:30]])


# -- the open-loop record ----------------------------------------------------------------
def test_open_loop_record_covers_every_controller_and_state(open_loop_record: pd.DataFrame) -> None:
    expected = {(n, label) for n in pinned_controllers() for label, _, _ in STATES}
    recorded = set(zip(open_loop_record["controller"], open_loop_record["case"], strict=True))
    assert expected <= recorded, f"missing open-loop cases: {sorted(expected - recorded)[:10]}"


def test_degenerate_cases_are_recorded_with_their_envelope(open_loop_record: pd.DataFrame) -> None:
    degenerate = open_loop_record[open_loop_record["degenerate"]]
    regular = open_loop_record[~open_loop_record["degenerate"]]
    # a flipping solve is marked and bounded by what its probes found, never by a
    # tolerance wide enough to hide a change
    assert (degenerate["probe_spread"] > 1e-4).all()
    assert (regular["probe_spread"] <= 1e-4).all()
    assert (degenerate["u0_v_hi"] - degenerate["u0_v_lo"] >= 0).all()
    # most cases are regular: the states are chosen where the solves are well posed
    assert len(degenerate) <= 0.1 * len(open_loop_record)


@pytest.mark.slow
def test_open_loop_replay_equals_the_record(open_loop_record: pd.DataFrame) -> None:
    replayed = run_all(probes_per_case=0)
    lines = differences(open_loop_record, replayed)
    assert not lines, "\n".join([f"{len(lines)} open-loop values moved:", *lines[:30]])


# -- mutations: the open-loop check bites ------------------------------------------------
def _scaled_weight(name: str) -> dict[str, object]:
    """The controller's position weight Q with its first entry 1 % larger."""
    Q = controllers.make(name).settings.Q  # type: ignore[attr-defined]
    return {"Q": ((Q[0][0] * 1.01, Q[0][1]), (Q[1][0], Q[1][1]))}


def _grown_obstacles() -> Problem:
    course = Problem()
    grown = tuple(Obstacle(o.center, o.radius + 1e-3) for o in course.obstacles)
    return dataclasses.replace(course, obstacles=grown)


def _caught(record: pd.DataFrame, name: str, mutated: list[dict[str, object]]) -> list[str]:
    lines = differences(record[record["controller"] == name], pd.DataFrame(mutated))
    assert lines, f"the open-loop check missed a mutation of {name}"
    assert all(line.startswith(name) for line in lines)
    return lines


MUTATED = ("nlp-ipopt", "nlp-fatrop", "rti-osqp", "sqp-clarabel", "ltv-osqp", "ltv-scs")


@pytest.mark.parametrize("name", MUTATED)
def test_a_one_percent_weight_change_is_caught(open_loop_record: pd.DataFrame, name: str) -> None:
    overrides = _scaled_weight(name)
    mutated = solve_cases(name, lambda n: controllers.make(n, **overrides), probes_per_case=0)
    lines = _caught(open_loop_record, name, mutated)
    assert any("u0_" in line or "u1_" in line for line in lines), lines


@pytest.mark.parametrize("name", MUTATED)
def test_a_one_millimetre_obstacle_margin_change_is_caught(
    open_loop_record: pd.DataFrame, name: str
) -> None:
    problem = _grown_obstacles()
    mutated = solve_cases(name, lambda n: controllers.make(n, problem=problem), probes_per_case=0)
    lines = _caught(open_loop_record, name, mutated)
    assert any("obstacle" in line for line in lines), lines


def _capped_cases(name: str, setting: str, needed: Callable[[StepResult], int]) -> list[dict]:
    """Each state solved with the iteration cap ``setting`` one below what that solve
    needs on this machine (measured here, not taken from the record, whose counts may
    be another CPU's); states whose solve already stops at its cap are left out."""
    mutated: list[dict] = []
    for case in STATES:
        _, t, state = case
        free = controllers.make(name)
        cap = needed(free.step(t, state)) - 1
        limit = getattr(free.options, setting)
        if cap < 1 or (limit is not None and cap + 1 >= limit):
            continue

        def capped(n: str, cap: int = cap) -> controllers.Controller:
            return controllers.make(n, **{setting: cap})

        mutated += solve_cases(name, capped, probes_per_case=0, states=(case,))
    return mutated


@pytest.mark.parametrize("name", ["rti-osqp", "rti-clarabel", "rti-scs"])
def test_a_qp_iteration_cap_one_below_what_a_solve_needs_is_caught(
    open_loop_record: pd.DataFrame, name: str
) -> None:
    # an RTI step is one QP: its iterations are that QP's
    mutated = _capped_cases(name, "qp_max_iter", lambda result: result.iterations)
    assert len(mutated) >= 5
    lines = _caught(open_loop_record, name, mutated)
    assert len({line.split()[1] for line in lines}) >= len(mutated) // 2, lines


@pytest.mark.parametrize("name", ["sqp-osqp", "sqp-clarabel"])
def test_an_sqp_iteration_cap_one_below_what_a_solve_needs_is_caught(
    open_loop_record: pd.DataFrame, name: str
) -> None:
    # an SQP step's QP iterations are summed over its QPs: cap the SQP iterations
    mutated = _capped_cases(name, "max_sqp_iter", lambda r: int(r.info["sqp_iterations"]))
    assert len(mutated) >= 5
    lines = _caught(open_loop_record, name, mutated)
    assert len({line.split()[1] for line in lines}) >= len(mutated) // 2, lines
