"""The built-in controllers, one entry per registered name, in the order studies list them.

A controller on a new solver is its module (for a CEC controller, a
:class:`~mpc_zoo.controllers.planning.PlanningController` that translates the shared
:class:`~mpc_zoo.cec.CECProblem`) and one entry here, or a
:func:`~mpc_zoo.controllers.registry.register` call of the user's own. An entry's
``settings`` name its preset when it needs another than its family's default ("tuned").
"""

from __future__ import annotations

from mpc_zoo.controllers.family import Family, Look
from mpc_zoo.controllers.registry import ControllerSpec, register

LOOKS: dict[str, Look] = {
    # tab10 first, so the headline controllers get its familiar colours; the rest are
    # xkcd colours (lightness 25-70, chroma >= 25) chosen to be far apart in CIE94 delta
    # E (every pair at least 12), neighbours in this list never sharing a hue. Keyed by
    # name: a new controller takes a look of its own and moves no other's.
    "baseline-p": Look("#000000", "o"),
    "nlp-ipopt": Look("#1f77b4", "s"),
    "nlp-fatrop": Look("#ff7f0e", "D"),
    "nlp-ipopt-rebuild": Look("#8f99fb", "^"),
    "rti-osqp": Look("#d62728", "v"),
    "rti-clarabel": Look("#17becf", "<"),
    "sqp-osqp": Look("#2ca02c", ">"),
    "sqp-clarabel": Look("#e377c2", "p"),
    "rti-daqp": Look("#bcbd22", "h"),
    "rti-piqp": Look("#010fcc", "P"),
    "rti-quadprog": Look("#840000", "X"),
    "rti-scs": Look("#137e6d", "*"),
    "ltv-osqp": Look("#9467bd", "d"),
    "ltv-clarabel": Look("#6f6c0a", "8"),
    "ltv-scs": Look("#a00498", "H"),
    "ltv-ecos": Look("#fe7b7c", "o", filled=False),
    "gpi": Look("#044a05", "s", filled=False),
    "gpi-lookahead": Look("#8c564b", "D", filled=False),
    "gpi-fine": Look("#004577", "^", filled=False),
    "peer-rockit-ipopt": Look("#820747", "v", filled=False),
    "peer-rockit-fatrop": Look("#01c08d", "<", filled=False),
    "peer-dompc": Look("#da467d", ">", filled=False),
    "peer-acados-rti": Look("#ae8b0c", "p", filled=False),
    "peer-acados-sqp": Look("#01889f", "h", filled=False),
    "nlp-fatrop-c": Look("#0db8f1", "X", filled=False),
    "rti-hpipm": Look("#005555", "8", filled=False),
    "rti-hpipm-c": Look("#17e82a", "1", filled=True),
    "sqp-hpipm": Look("#544e54", "H", filled=False),
    "rti-condensed-daqp": Look("#ed0dd9", "d", filled=False),
    "rti-condensed-daqp-c": Look("#91817d", "+", filled=True),
    "ltv-cvxpygen": Look("#789687", "x", filled=True),
}
"""Each built-in controller's colour and marker in every figure."""
GPI_TEST_SETTINGS: dict[str, object] = {"preset": "tiny", "cache": False, "progress": False}
"""GPI on the tiny grid, not written to the user's cache: a build in well under a second."""


def register_builtin() -> None:
    entries: list[ControllerSpec] = [
        # -- course baseline -----------------------------------------------------------
        ControllerSpec(
            name="baseline-p",
            factory="mpc_zoo.controllers.baseline:ProportionalController",
            description="the course's proportional controller (docs/problem.md)",
            family=Family.BASELINE,
            look=LOOKS["baseline-p"],
        ),
        # -- CEC as a full NLP (mpc_zoo.controllers.nlp) ---------------------------------
        ControllerSpec(
            name="nlp-ipopt",
            factory="mpc_zoo.controllers.nlp:NLPController",
            description="CEC as the full NLP (multiple shooting), IPOPT, built once, warm-started",
            family=Family.NLP,
            look=LOOKS["nlp-ipopt"],
            requires=("casadi",),
            settings={"solver": "ipopt"},
            install_hint="pip install casadi",
        ),
        ControllerSpec(
            name="nlp-fatrop",
            factory="mpc_zoo.controllers.nlp:NLPController",
            description="CEC as the full NLP (multiple shooting), FATROP (structure-exploiting)",
            family=Family.NLP,
            look=LOOKS["nlp-fatrop"],
            requires=("casadi",),
            settings={"solver": "fatrop"},
            install_hint="pip install casadi",
        ),
        ControllerSpec(
            name="nlp-ipopt-rebuild",
            factory="mpc_zoo.controllers.nlp:NLPController",
            description="the NLP rebuilt every step from a zero guess, as the course solutions did",
            family=Family.NLP,
            look=LOOKS["nlp-ipopt-rebuild"],
            requires=("casadi",),
            settings={"solver": "ipopt", "rebuild_each_step": True},
            install_hint="pip install casadi",
            benchmark_only=True,
        ),
        ControllerSpec(
            name="nlp-fatrop-c",
            factory="mpc_zoo.controllers.nlp.fatrop_gate:GeneratedFatropController",
            description="CEC as nlp-fatrop's full NLP, FATROP's nlpsol generated to C by "
            "CasADi and compiled once per problem into the cache",
            family=Family.NLP,
            look=LOOKS["nlp-fatrop-c"],
            requires=("casadi",),
            install_hint="pip install casadi, with a C compiler (the casadi wheel ships FATROP's "
            "header and libraries)",
        ),
        # -- CEC by successive linearisation (mpc_zoo.controllers.sqp) ------------------
        ControllerSpec(
            name="rti-osqp",
            factory="mpc_zoo.controllers.sqp:SQPController",
            description="real-time iteration: one sparse QP per step (Gauss-Newton, "
            "linearised about the shifted plan), OSQP with warm start",
            family=Family.SQP,
            look=LOOKS["rti-osqp"],
            requires=("osqp",),
            settings={"mode": "rti", "backend": "osqp"},
            install_hint="pip install osqp",
        ),
        ControllerSpec(
            name="rti-clarabel",
            factory="mpc_zoo.controllers.sqp:SQPController",
            description="real-time iteration: one sparse QP per step, Clarabel (interior "
            "point) with in-place data updates",
            family=Family.SQP,
            look=LOOKS["rti-clarabel"],
            requires=("clarabel",),
            settings={"mode": "rti", "backend": "clarabel"},
            install_hint="pip install clarabel",
        ),
        ControllerSpec(
            name="sqp-osqp",
            factory="mpc_zoo.controllers.sqp:SQPController",
            description="full SQP to convergence (L1-merit line search), OSQP QPs",
            family=Family.SQP,
            look=LOOKS["sqp-osqp"],
            requires=("osqp",),
            settings={"mode": "sqp", "backend": "osqp"},
            install_hint="pip install osqp",
        ),
        ControllerSpec(
            name="sqp-clarabel",
            factory="mpc_zoo.controllers.sqp:SQPController",
            description="full SQP to convergence (L1-merit line search), Clarabel QPs",
            family=Family.SQP,
            look=LOOKS["sqp-clarabel"],
            requires=("clarabel",),
            settings={"mode": "sqp", "backend": "clarabel"},
            install_hint="pip install clarabel",
        ),
        *(
            ControllerSpec(
                name=f"rti-{solver}",
                factory="mpc_zoo.controllers.sqp:SQPController",
                description=f"real-time iteration, QPs solved by {solver} through qpsolvers",
                family=Family.SQP,
                look=LOOKS[f"rti-{solver}"],
                requires=("qpsolvers", module),
                settings={"mode": "rti", "backend": solver},
                install_hint="pip install mpc_zoo[qp]",
            )
            # Left out (still usable as SQPController(backend=...)): ecos agrees with the
            # others only to ~1e-4 through qpsolvers' SOCP reformulation; over the seed-10
            # episode proxqp reported 4 of 240 of these always-feasible QPs primal
            # infeasible and highs returned no solution for 7.
            for solver, module in (
                ("daqp", "daqp"),
                ("piqp", "piqp"),
                ("quadprog", "quadprog"),
                ("scs", "scs"),
            )
        ),
        # The stage-structured and condensed QP rows: HPIPM (Riccati) on the QP's stage
        # form and DAQP on the condensed QP, each also as one compiled step.
        ControllerSpec(
            name="rti-hpipm",
            factory="mpc_zoo.controllers.sqp:SQPController",
            description="real-time iteration: the QP in its stage form on HPIPM (Riccati-based "
            "interior point, through CasADi's conic plugin)",
            family=Family.SQP,
            look=LOOKS["rti-hpipm"],
            requires=("casadi",),
            settings={"mode": "rti", "backend": "hpipm"},
            install_hint="pip install 'casadi>=3.6' (its wheels ship the hpipm plugin)",
        ),
        ControllerSpec(
            name="rti-hpipm-c",
            factory="mpc_zoo.controllers.hpipm_rti_gate:HPIPMRTIController",
            description="real-time iteration: rti-hpipm's stage-form QP and settings on "
            "HPIPM's own C API (its objects created once), the whole step (fill, stage data, "
            "solve, rollout) one compiled call",
            family=Family.SQP,
            look=LOOKS["rti-hpipm-c"],
            requires=("casadi",),
            install_hint="pip install 'casadi>=3.6', with a C compiler (the casadi wheel "
            "ships HPIPM's and BLASFEO's headers and libraries)",
        ),
        ControllerSpec(
            name="sqp-hpipm",
            factory="mpc_zoo.controllers.sqp:SQPController",
            description="full SQP to convergence (L1-merit line search), the QPs in their stage "
            "form on HPIPM (CasADi's conic plugin), warm-started across iterations and steps",
            family=Family.SQP,
            look=LOOKS["sqp-hpipm"],
            requires=("casadi",),
            settings={"mode": "sqp", "backend": "hpipm"},
            install_hint="pip install 'casadi>=3.6' (its wheels ship the hpipm plugin)",
        ),
        ControllerSpec(
            name="rti-condensed-daqp",
            factory="mpc_zoo.controllers.sqp:SQPController",
            description="real-time iteration: the QP condensed (states eliminated) to a dense "
            "QP in the controls and slacks, DAQP warm-started from the last active set shifted "
            "by one stage",
            family=Family.SQP,
            look=LOOKS["rti-condensed-daqp"],
            requires=("daqp",),
            settings={"mode": "rti", "backend": "condensed-daqp"},
            install_hint="pip install daqp",
        ),
        ControllerSpec(
            name="rti-condensed-daqp-c",
            factory="mpc_zoo.controllers.condensed_rti_gate:CondensedRTIController",
            description="real-time iteration on the condensed QP (DAQP warm-started from the last "
            "active set shifted by one stage), the whole step (fill, condensing, solve, rollout) "
            "one compiled call",
            family=Family.SQP,
            look=LOOKS["rti-condensed-daqp-c"],
            requires=("casadi", "daqp"),
            install_hint="pip install casadi daqp, with a C compiler (the casadi wheel ships "
            "DAQP's header and library)",
        ),
        # -- CEC as cvxpy LTV-MPC (mpc_zoo.controllers.ltv) -----------------------------
        ControllerSpec(
            name="ltv-osqp",
            factory="mpc_zoo.controllers.ltv:LTVController",
            description="CEC as a DPP-compiled cvxpy LTV-MPC QP (shifted-plan linearisation), OSQP",
            family=Family.LTV,
            look=LOOKS["ltv-osqp"],
            requires=("cvxpy", "osqp"),
            settings={"solver": "OSQP"},
            install_hint="pip install cvxpy osqp",
        ),
        ControllerSpec(
            name="ltv-clarabel",
            factory="mpc_zoo.controllers.ltv:LTVController",
            description="CEC as a DPP-compiled cvxpy LTV-MPC QP (shifted-plan linearisation), "
            "Clarabel",
            family=Family.LTV,
            look=LOOKS["ltv-clarabel"],
            requires=("cvxpy", "clarabel"),
            settings={"solver": "CLARABEL"},
            install_hint="pip install cvxpy clarabel",
        ),
        ControllerSpec(
            name="ltv-scs",
            factory="mpc_zoo.controllers.ltv:LTVController",
            description="CEC as a DPP-compiled cvxpy LTV-MPC QP (shifted-plan linearisation), SCS",
            family=Family.LTV,
            look=LOOKS["ltv-scs"],
            requires=("cvxpy", "scs"),
            settings={"solver": "SCS"},
            install_hint="pip install cvxpy scs",
        ),
        ControllerSpec(
            name="ltv-ecos",
            factory="mpc_zoo.controllers.ltv:LTVController",
            description="CEC as a DPP-compiled cvxpy LTV-MPC QP (shifted-plan linearisation), "
            "ECOS (as an SOCP)",
            family=Family.LTV,
            look=LOOKS["ltv-ecos"],
            requires=("cvxpy", "ecos"),
            settings={"solver": "ECOS"},
            install_hint="pip install cvxpy ecos",
        ),
        ControllerSpec(
            name="ltv-cvxpygen",
            factory="mpc_zoo.controllers.ltv.cvxpygen_gate:LTVCvxpygenController",
            description="CEC as ltv-osqp's cvxpy LTV-MPC QP, generated to C by cvxpygen (OSQP, "
            "ltv-osqp's settings), compiled once per problem into the cache",
            family=Family.LTV,
            look=LOOKS["ltv-cvxpygen"],
            requires=("cvxpy", "osqp", "cvxpygen"),
            settings={"solver": "OSQP"},
            install_hint='pip install -e ".[codegen]", with a C and a C++ compiler and cmake',
        ),
        # -- GPI on the discretised MDP (mpc_zoo.controllers.gpi) -----------------------
        ControllerSpec(
            name="gpi",
            factory="mpc_zoo.controllers.gpi:GPIController",
            description="policy iteration on the seed grid (100x21x21x10, 6x11 controls), "
            "tuned weights; the policy's control at the nearest grid point",
            family=Family.GPI,
            look=LOOKS["gpi"],
            needs_periodic_reference=True,
            test_settings=GPI_TEST_SETTINGS,
            requires=("scipy", "tqdm"),
            settings={"preset": "tuned", "lookahead": False},
        ),
        ControllerSpec(
            name="gpi-lookahead",
            factory="mpc_zoo.controllers.gpi:GPIController",
            description="policy iteration on the seed grid, tuned weights; one-step "
            "lookahead on the interpolated value over 11x21 controls",
            family=Family.GPI,
            look=LOOKS["gpi-lookahead"],
            needs_periodic_reference=True,
            test_settings=GPI_TEST_SETTINGS,
            requires=("scipy", "tqdm"),
            settings={"preset": "tuned", "lookahead": True},
        ),
        ControllerSpec(
            name="gpi-fine",
            factory="mpc_zoo.controllers.gpi:GPIController",
            description="value iteration on the fine grid (100x31x31x21, 11x21 controls), "
            "tuned weights, one-step lookahead",
            family=Family.GPI,
            look=LOOKS["gpi-fine"],
            needs_periodic_reference=True,
            test_settings=GPI_TEST_SETTINGS,
            requires=("scipy", "tqdm"),
            settings={"preset": "fine", "lookahead": True},
            benchmark_only=True,
        ),
        # -- the toolkits users would pick instead (mpc_zoo.controllers.peers) ----------
        # The same CEC problem written in each toolkit; docs/peers.md says how each
        # formulation differs. acados runs in its own interpreter (its wheel ships a
        # casadi of its own), behind an import gate that checks that environment.
        *(
            ControllerSpec(
                name=f"peer-rockit-{solver}",
                factory="mpc_zoo.controllers.peers.rockit_peer:RockitController",
                description=f"rockit: the CEC Ocp (discrete dynamics, multiple shooting) "
                f"called each step through ocp.to_function, {solver.upper()}",
                family=Family.PEER,
                look=LOOKS[f"peer-rockit-{solver}"],
                requires=("rockit", "casadi"),
                settings={"solver": solver},
                install_hint='pip install -e ".[peers]"',
            )
            for solver in ("ipopt", "fatrop")
        ),
        ControllerSpec(
            name="peer-dompc",
            factory="mpc_zoo.controllers.peers.dompc_peer:DoMPCController",
            description="do-mpc: discrete Model + MPC, IPOPT, reference as time-varying "
            "parameters, obstacles as soft set_nl_cons; do-mpc's own (unshifted) warm start",
            family=Family.PEER,
            look=LOOKS["peer-dompc"],
            requires=("do_mpc", "casadi"),
            install_hint='pip install -e ".[peers]"',
        ),
        *(
            ControllerSpec(
                name=f"peer-acados-{mode}",
                factory="mpc_zoo.controllers.peers.acados_gate:AcadosController",
                description=f"acados {kind}, PARTIAL_CONDENSING_HPIPM, Gauss-Newton "
                "(NONLINEAR_LS) cost, in acados' own interpreter",
                family=Family.PEER,
                look=LOOKS[f"peer-acados-{mode}"],
                settings={"mode": mode},
                install_hint="python -m mpc_zoo.controllers.peers.acados_env",
            )
            for mode, kind in (("rti", "SQP_RTI"), ("sqp", "SQP"))
        ),
    ]
    for entry in entries:
        register(entry, overwrite=True)
