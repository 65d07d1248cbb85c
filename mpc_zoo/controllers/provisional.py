"""The provisional rows: controllers that work and are measured, but are not yet in the
catalog.

A catalog row joins the golden records on every machine kind the project checks
(``tests/golden/``, docs/reproducibility.md) and the published reference results. A row
built on a machine of one kind is recorded on that kind alone: its open-loop cases, and
its closed-loop episodes with replays whose state is moved by a few last bits, whose
spread stands in for the spread between kinds (``python -m tests.golden.closed_loop
--single-kind NAME``). So it waits here: each spec is complete (factory, family, look,
requirements, install hint, test settings), ``benchmark_only``, and registered only on
request, by its benchmark script, its tests, or a study run with
``--plugin mpc_zoo.controllers.provisional_rows``. Moving a spec from
:data:`PROVISIONAL` to the catalog, once recorded on every kind, is the whole promotion.
"""

from __future__ import annotations

from collections.abc import Iterable

from mpc_zoo.controllers.family import Family, Look
from mpc_zoo.controllers.registry import ControllerSpec, register

HPIPM_SPEC = ControllerSpec(
    name="rti-hpipm",
    factory="mpc_zoo.controllers.sqp:SQPController",
    description="real-time iteration: the QP in its stage form on HPIPM (Riccati-based "
    "interior point, through CasADi's conic plugin)",
    family=Family.SQP,
    look=Look("#005555", "8", filled=False),
    requires=("casadi",),
    settings={"mode": "rti", "backend": "hpipm"},
    install_hint="pip install 'casadi>=3.6' (its wheels ship the hpipm plugin)",
    benchmark_only=True,
)
CONDENSED_SPEC = ControllerSpec(
    name="rti-condensed-daqp",
    factory="mpc_zoo.controllers.sqp:SQPController",
    description="real-time iteration: the QP condensed (states eliminated) to a dense QP in "
    "the controls and slacks, DAQP warm-started from the last active set shifted by one stage",
    family=Family.SQP,
    look=Look("#ed0dd9", "d", filled=False),
    requires=("daqp",),
    settings={"mode": "rti", "backend": "condensed-daqp"},
    install_hint="pip install daqp",
    benchmark_only=True,
)
CONDENSED_C_SPEC = ControllerSpec(
    name="rti-condensed-daqp-c",
    factory="mpc_zoo.controllers.condensed_rti_gate:CondensedRTIController",
    description="real-time iteration on the condensed QP (DAQP warm-started from the last "
    "active set shifted by one stage), the whole step (fill, condensing, solve, rollout) "
    "one compiled call",
    family=Family.SQP,
    look=Look("#91817d", "+", filled=True),
    requires=("casadi", "daqp"),
    install_hint="pip install casadi daqp, with a C compiler (the casadi wheel ships DAQP's "
    "header and library)",
    benchmark_only=True,
)
HPIPM_C_SPEC = ControllerSpec(
    name="rti-hpipm-c",
    factory="mpc_zoo.controllers.hpipm_rti_gate:HPIPMRTIController",
    description="real-time iteration: rti-hpipm's stage-form QP and settings on HPIPM's own "
    "C API (its objects created once), the whole step (fill, stage data, solve, rollout) one "
    "compiled call",
    family=Family.SQP,
    look=Look("#17e82a", "1", filled=True),
    requires=("casadi",),
    install_hint="pip install 'casadi>=3.6', with a C compiler (the casadi wheel ships HPIPM's "
    "and BLASFEO's headers and libraries)",
    benchmark_only=True,
)
LTV_CVXPYGEN_SPEC = ControllerSpec(
    name="ltv-cvxpygen",
    factory="mpc_zoo.controllers.ltv.cvxpygen_gate:LTVCvxpygenController",
    description="CEC as ltv-osqp's cvxpy LTV-MPC QP, generated to C by cvxpygen (OSQP, "
    "ltv-osqp's settings), compiled once per problem into the cache",
    family=Family.LTV,
    look=Look("#789687", "x", filled=True),
    requires=("cvxpy", "osqp", "cvxpygen"),
    settings={"solver": "OSQP"},
    install_hint='pip install -e ".[codegen]", with a C and a C++ compiler and cmake',
    benchmark_only=True,
)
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
SQP_HPIPM_SPEC = ControllerSpec(
    name="sqp-hpipm",
    factory="mpc_zoo.controllers.sqp:SQPController",
    description="full SQP to convergence (L1-merit line search), the QPs in their stage "
    "form on HPIPM (CasADi's conic plugin), warm-started across iterations and steps",
    family=Family.SQP,
    look=Look("#544e54", "H", filled=False),
    requires=("casadi",),
    settings={"mode": "sqp", "backend": "hpipm"},
    install_hint="pip install 'casadi>=3.6' (its wheels ship the hpipm plugin)",
    benchmark_only=True,
)
FATROP_C_SPEC = ControllerSpec(
    name="nlp-fatrop-c",
    factory="mpc_zoo.controllers.nlp.fatrop_gate:GeneratedFatropController",
    description="CEC as nlp-fatrop's full NLP, FATROP's nlpsol generated to C by CasADi and "
    "compiled once per problem into the cache",
    family=Family.NLP,
    look=Look("#0db8f1", "X", filled=False),
    requires=("casadi",),
    install_hint="pip install casadi, with a C compiler (the casadi wheel ships FATROP's "
    "header and libraries)",
    benchmark_only=True,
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
        HPIPM_SPEC,
        SQP_HPIPM_SPEC,
        CONDENSED_SPEC,
        CONDENSED_C_SPEC,
        HPIPM_C_SPEC,
        LTV_CVXPYGEN_SPEC,
        CEC_GPI_SPEC,
        GPI_CONTINUOUS_SPEC,
        GPI_LOOKAHEAD_51_SPEC,
        FATROP_C_SPEC,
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
