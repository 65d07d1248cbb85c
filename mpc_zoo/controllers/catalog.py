"""The built-in controllers, one entry per registered name, in the order studies list them.

A controller on a new solver is its module (for a CEC controller, a
:class:`~mpc_zoo.controllers.planning.PlanningController` that translates the shared
:class:`~mpc_zoo.cec_problem.CECProblem`) and one entry here, or a
:func:`~mpc_zoo.controllers.registry.register` call of the user's own. An entry's
``settings`` name its preset when it needs another than its family's default ("tuned").
"""

from __future__ import annotations

from mpc_zoo.controllers.registry import ControllerSpec, register


def register_builtin() -> None:
    entries: list[ControllerSpec] = [
        # -- course baseline -----------------------------------------------------------
        ControllerSpec(
            name="baseline-p",
            factory="mpc_zoo.controllers.baseline:ProportionalController",
            description="the course's proportional controller (docs/problem.md)",
            family="baseline",
        ),
        # -- CEC as a full NLP (mpc_zoo.controllers.nlp) ---------------------------------
        ControllerSpec(
            name="nlp-ipopt",
            factory="mpc_zoo.controllers.nlp:NLPController",
            description="CEC as the full NLP (multiple shooting), IPOPT, built once, warm-started",
            family="cec-nlp",
            requires=("casadi",),
            settings={"solver": "ipopt"},
            install_hint="pip install casadi",
        ),
        ControllerSpec(
            name="nlp-fatrop",
            factory="mpc_zoo.controllers.nlp:NLPController",
            description="CEC as the full NLP (multiple shooting), FATROP (structure-exploiting)",
            family="cec-nlp",
            requires=("casadi",),
            settings={"solver": "fatrop"},
            install_hint="pip install casadi",
        ),
        ControllerSpec(
            name="nlp-ipopt-rebuild",
            factory="mpc_zoo.controllers.nlp:NLPController",
            description="the NLP rebuilt every step from a zero guess, as the course solutions did",
            family="cec-nlp",
            requires=("casadi",),
            settings={"solver": "ipopt", "rebuild_each_step": True},
            install_hint="pip install casadi",
            benchmark_only=True,
        ),
        # -- CEC by successive linearisation (mpc_zoo.controllers.sqp) ------------------
        ControllerSpec(
            name="rti-osqp",
            factory="mpc_zoo.controllers.sqp:SQPController",
            description="real-time iteration: one sparse QP per step (Gauss-Newton, "
            "linearised about the shifted plan), OSQP with warm start",
            family="sqp",
            requires=("osqp",),
            settings={"mode": "rti", "backend": "osqp"},
            install_hint="pip install osqp",
        ),
        ControllerSpec(
            name="rti-clarabel",
            factory="mpc_zoo.controllers.sqp:SQPController",
            description="real-time iteration: one sparse QP per step, Clarabel (interior "
            "point) with in-place data updates",
            family="sqp",
            requires=("clarabel",),
            settings={"mode": "rti", "backend": "clarabel"},
            install_hint="pip install clarabel",
        ),
        ControllerSpec(
            name="sqp-osqp",
            factory="mpc_zoo.controllers.sqp:SQPController",
            description="full SQP to convergence (L1-merit line search), OSQP QPs",
            family="sqp",
            requires=("osqp",),
            settings={"mode": "sqp", "backend": "osqp"},
            install_hint="pip install osqp",
        ),
        ControllerSpec(
            name="sqp-clarabel",
            factory="mpc_zoo.controllers.sqp:SQPController",
            description="full SQP to convergence (L1-merit line search), Clarabel QPs",
            family="sqp",
            requires=("clarabel",),
            settings={"mode": "sqp", "backend": "clarabel"},
            install_hint="pip install clarabel",
        ),
        *(
            ControllerSpec(
                name=f"rti-{solver}",
                factory="mpc_zoo.controllers.sqp:SQPController",
                description=f"real-time iteration, QPs solved by {solver} through qpsolvers",
                family="sqp",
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
        # -- CEC as cvxpy LTV-MPC (mpc_zoo.controllers.ltv_cvxpy) -----------------------
        ControllerSpec(
            name="ltv-osqp",
            factory="mpc_zoo.controllers.ltv_cvxpy:LTVController",
            description="CEC as a DPP-compiled cvxpy LTV-MPC QP (shifted-plan linearisation), OSQP",
            family="cec-ltv",
            requires=("cvxpy", "osqp"),
            settings={"solver": "OSQP"},
            install_hint="pip install cvxpy osqp",
        ),
        ControllerSpec(
            name="ltv-clarabel",
            factory="mpc_zoo.controllers.ltv_cvxpy:LTVController",
            description="CEC as a DPP-compiled cvxpy LTV-MPC QP (shifted-plan linearisation), "
            "Clarabel",
            family="cec-ltv",
            requires=("cvxpy", "clarabel"),
            settings={"solver": "CLARABEL"},
            install_hint="pip install cvxpy clarabel",
        ),
        ControllerSpec(
            name="ltv-scs",
            factory="mpc_zoo.controllers.ltv_cvxpy:LTVController",
            description="CEC as a DPP-compiled cvxpy LTV-MPC QP (shifted-plan linearisation), SCS",
            family="cec-ltv",
            requires=("cvxpy", "scs"),
            settings={"solver": "SCS"},
            install_hint="pip install cvxpy scs",
        ),
        ControllerSpec(
            name="ltv-ecos",
            factory="mpc_zoo.controllers.ltv_cvxpy:LTVController",
            description="CEC as a DPP-compiled cvxpy LTV-MPC QP (shifted-plan linearisation), "
            "ECOS (as an SOCP)",
            family="cec-ltv",
            requires=("cvxpy", "ecos"),
            settings={"solver": "ECOS"},
            install_hint="pip install cvxpy ecos",
        ),
        # -- GPI on the discretised MDP (mpc_zoo.controllers.gpi) -----------------------
        ControllerSpec(
            name="gpi",
            factory="mpc_zoo.controllers.gpi:GPIController",
            description="policy iteration on the seed grid (100x21x21x10, 6x11 controls), "
            "tuned weights; the policy's control at the nearest grid point",
            family="gpi",
            requires=("scipy", "tqdm"),
            settings={"preset": "tuned", "lookahead": False},
        ),
        ControllerSpec(
            name="gpi-lookahead",
            factory="mpc_zoo.controllers.gpi:GPIController",
            description="policy iteration on the seed grid, tuned weights; one-step "
            "lookahead on the interpolated value over 11x21 controls",
            family="gpi",
            requires=("scipy", "tqdm"),
            settings={"preset": "tuned", "lookahead": True},
        ),
        ControllerSpec(
            name="gpi-fine",
            factory="mpc_zoo.controllers.gpi:GPIController",
            description="value iteration on the fine grid (100x31x31x21, 11x21 controls), "
            "tuned weights, one-step lookahead",
            family="gpi",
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
                family="peer",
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
            family="peer",
            requires=("do_mpc", "casadi"),
            install_hint='pip install -e ".[peers]"',
        ),
        *(
            ControllerSpec(
                name=f"peer-acados-{mode}",
                factory="mpc_zoo.controllers.peers.acados_available:AcadosController",
                description=f"acados {kind}, PARTIAL_CONDENSING_HPIPM, Gauss-Newton "
                "(NONLINEAR_LS) cost, in acados' own interpreter",
                family="peer",
                settings={"mode": mode},
                install_hint="python -m mpc_zoo.controllers.peers.acados_env",
            )
            for mode, kind in (("rti", "SQP_RTI"), ("sqp", "SQP"))
        ),
    ]
    for entry in entries:
        register(entry, overwrite=True)
