"""The peer toolkits (rockit, do-mpc, acados) solve the project's CEC problem.

Each test is skipped where its peer is not installed (``pip install -e ".[peers]"`` for
rockit and do-mpc, ``python -m mpc_zoo.controllers.peers.acados_env`` for acados); the
unavailable path itself is tested everywhere.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import mpc_zoo.controllers as controllers
from mpc_zoo import cec
from mpc_zoo.controllers.base import ControllerError
from mpc_zoo.controllers.peers import acados_env
from mpc_zoo.controllers.peers.acados_peer import AcadosController
from mpc_zoo.model import Problem, rollout_nominal
from mpc_zoo.simulate import simulate
from studies.peers.agreement import (
    ReferencePlans,
    agreement,
    reference_plans,
)

PEERS = [n for n in controllers.registered() if controllers.spec(n).family == "peer"]
AVAILABLE = set(controllers.available(include_benchmark=True))

# The share of the 240 states of a rollout at which a peer's plan must score (by the
# shared objective) within 1e-3 of the project NLP's optimum. Measured on seed 0: rockit
# IPOPT 95.8 %, rockit FATROP 94.2 %, acados SQP 97.5 % (2 of its steps reach SQP's
# iteration limit and fall back), do-mpc 85.4 % (its warm start reuses the previous
# solution unshifted and settles in other local minima near the obstacles). The rest are
# different local minima, on both sides: counted by the agreement report, not hidden.
REQUIRED_SHARE = {
    "peer-rockit-ipopt": 0.9,
    "peer-rockit-fatrop": 0.9,
    "peer-acados-sqp": 0.9,
    "peer-dompc": 0.8,
}


def needs(name: str) -> pytest.MarkDecorator:
    return pytest.mark.skipif(
        name not in AVAILABLE,
        reason=f"{name} not installed: {controllers.spec(name).install_hint}",
    )


def peer_params(names: list[str]) -> list[object]:
    return [pytest.param(n, marks=needs(n)) for n in names]


def test_every_peer_is_registered_with_an_install_hint() -> None:
    assert set(PEERS) == {
        "peer-rockit-ipopt",
        "peer-rockit-fatrop",
        "peer-dompc",
        "peer-acados-rti",
        "peer-acados-sqp",
    }
    for name in PEERS:
        assert controllers.spec(name).install_hint


def test_acados_without_its_environment_is_unavailable_with_the_set_up_command(
    tmp_path: Path,
) -> None:
    """In a fresh interpreter (the registry caches availability): the acados rows are
    left out of available(), and asking for one says why and how to set it up."""
    code = (
        "import mpc_zoo.controllers as c\n"
        "print(sorted(n for n in c.available() if n.startswith('peer-acados')))\n"
        "try:\n"
        "    c.make('peer-acados-rti')\n"
        "except c.ControllerNotAvailable as exc:\n"
        "    print(exc)\n"
    )
    env = {**os.environ, acados_env.INTERPRETER_VARIABLE: str(tmp_path / "no-python")}
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
    ).stdout.splitlines()
    assert out[0] == "[]"
    assert "unavailable: no acados environment" in out[1]
    assert acados_env.SETUP_COMMAND in out[1]


def test_unavailable_reason_names_a_missing_interpreter(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    missing = tmp_path / "bin" / "python"
    monkeypatch.setenv(acados_env.INTERPRETER_VARIABLE, str(missing))
    assert acados_env.interpreter() == missing
    assert acados_env.unavailable_reason() == f"no acados environment at {missing}"


@pytest.mark.parametrize("name", peer_params(PEERS))
def test_a_peer_plans_on_the_shared_model_and_reports_its_setup(name: str) -> None:
    ctrl = controllers.make(name)
    assert ctrl.setup.setup_time > 0.0
    x = Problem().x0_array
    result = ctrl.step(0, x)
    assert result.status == "ok", result.message
    assert result.plan_states is not None and result.plan_controls is not None
    np.testing.assert_allclose(
        result.plan_states, rollout_nominal(ctrl.problem, x, result.plan_controls), atol=1e-9
    )
    assert np.all(result.plan_controls >= ctrl.problem.u_lower - 1e-6)
    assert np.all(result.plan_controls <= ctrl.problem.u_upper + 1e-6)
    assert 0.0 < result.solve_time <= result.step_time


@pytest.mark.parametrize("name", peer_params([n for n in PEERS if n != "peer-acados-rti"]))
def test_a_converged_peer_predicts_with_the_project_model(name: str) -> None:
    """The toolkit's own predicted states are the project's rollout of its controls, to
    the solvers' constraint tolerance (IPOPT's default constr_viol_tol is 1e-4; another
    model would be off by centimetres). RTI is left out: one iteration leaves gaps."""
    ctrl = controllers.make(name)
    for t, result in enumerate(simulate(ctrl, seed=3, n_steps=20).results):
        assert result.status == "ok", f"step {t}: {result.message}"
        assert result.info["dynamics_gap"] <= 1e-4, f"step {t}"


@pytest.mark.parametrize("name", peer_params(["peer-acados-rti", "peer-acados-sqp"]))
def test_acados_reports_its_compile_time_and_its_own_solve_time(name: str) -> None:
    ctrl = controllers.make(name)
    assert ctrl.setup.compile_time >= 0.0
    result = ctrl.step(0, Problem().x0_array)
    # acados' own account, inside the round trip to its worker process.
    assert 0.0 < result.solver_reported_time <= result.solve_time


@needs("peer-acados-rti")
def test_an_acados_setup_the_worker_rejects_is_a_controller_error() -> None:
    class BrokenSetup(AcadosController):
        def setup_message(self) -> dict[str, object]:
            return {**super().setup_message(), "nlp_solver_type": "NO_SUCH_SOLVER"}

    with pytest.raises(ControllerError, match="acados setup failed"):
        BrokenSetup(mode="sqp")


@pytest.fixture(scope="module")
def reference() -> ReferencePlans:
    return reference_plans(seed=0)


@pytest.mark.slow
@pytest.mark.parametrize("name", peer_params(sorted(REQUIRED_SHARE)))
def test_a_peer_reaches_the_project_optimum_on_most_states(
    name: str, reference: ReferencePlans
) -> None:
    report = agreement(name, reference)
    print(report.summary())
    assert report.steps == 240
    assert report.share >= REQUIRED_SHARE[name], report.summary()


@pytest.mark.slow
@needs("peer-acados-rti")
def test_rti_iterated_at_one_state_converges_to_the_project_optimum(
    reference: ReferencePlans,
) -> None:
    """One RTI step is one Gauss-Newton iteration, so its plan is near the optimum, not at
    it; repeated at the same state and step (each from its own last plan) it converges to
    the same optimum as the NLP: the problem is the same, only the iterations differ."""
    ctrl = controllers.make("peer-acados-rti")
    assert isinstance(ctrl, AcadosController)
    problem, settings = ctrl.problem, ctrl.settings
    agree = compared = 0
    for t in range(0, 240, 8):
        optimum = reference.objectives[t]
        if not np.isfinite(optimum):
            continue
        for _ in range(15):
            result = ctrl.step(t, reference.states[t])
        assert result.plan_controls is not None
        value = cec.objective(problem, settings, t, reference.states[t], result.plan_controls)
        compared += 1
        agree += abs(value - optimum) <= 1e-3 * max(1.0, abs(optimum))
    assert compared == 30
    assert agree >= 0.8 * compared, f"{agree}/{compared}"


@needs("peer-rockit-fatrop")
@pytest.mark.skipif(
    "heading_room" not in cec.CECSettings.__dataclass_fields__,
    reason="this CEC problem has no heading-aware margin",
)
def test_a_peer_refuses_a_heading_aware_margin_it_cannot_write() -> None:
    with pytest.raises(ControllerError, match="heading-aware"):
        controllers.make("peer-rockit-fatrop", heading_room=True)


@pytest.mark.slow
@needs("peer-dompc")
def test_dompc_started_at_the_project_optimum_stays_there(reference: ReferencePlans) -> None:
    """do-mpc's lower share above comes from its warm start (its last solution, not
    shifted), not its formulation: started from the project NLP's plan, its IPOPT ends at
    the same objective (measured: 77 of 80 states; at the other 3 it moves to a nearby
    local minimum, two of them lower)."""
    from mpc_zoo.controllers.peers.dompc_peer import DoMPCController

    ctrl = controllers.make("peer-dompc")
    assert isinstance(ctrl, DoMPCController)
    agree = compared = 0
    for t in range(0, 240, 3):
        optimum = reference.objectives[t]
        if not np.isfinite(optimum):
            continue
        controls = reference.plan_controls[t]
        ctrl.start_from(rollout_nominal(ctrl.problem, reference.states[t], controls), controls)
        result = ctrl.step(t, reference.states[t])
        assert result.plan_controls is not None
        value = cec.objective(
            ctrl.problem, ctrl.settings, t, reference.states[t], result.plan_controls
        )
        compared += 1
        agree += abs(value - optimum) <= 1e-3 * max(1.0, abs(optimum))
    assert compared == 80
    assert agree >= 0.9 * compared, f"{agree}/{compared}"
