"""The real-time iteration on HPIPM with the whole step in one compiled call.

:class:`HPIPMRTIController` is ``rti-hpipm`` (the real-time iteration, the QP in its
stage form on HPIPM, started from the last solution shifted by one stage) whose step
runs in C through HPIPM's own C API (:mod:`mpc_zoo.controllers.qp.hpipm_step`): HPIPM's
objects are created once at build, and the Python left per step is taking the kept plan
shifted to the step, one call, and the result. It solves the plugin row's QPs with the
plugin row's settings (mode, tolerance, iteration cap, warm start, the retry in robust
mode after a stall), checked on a set of QPs when it is built, so its closed loop
follows ``rti-hpipm``'s. Its build is ``rti-hpipm``'s (the QP, the compiled fill, the
plugin backend, used for that check and by
:meth:`~mpc_zoo.controllers.sqp.SQPController.solve_linearised`) plus compiling the
step once per machine into the cache. A failed solve falls back as every planning
controller does (:meth:`~mpc_zoo.controllers.planning.PlanningController.fall_back`).
"""

from __future__ import annotations

import functools
from typing import Any

from mpc_zoo.controllers.compiled_rti import CompiledRTIController, CompiledStep
from mpc_zoo.controllers.qp.backends.hpipm import RETRY_MODE, STATUSES, HPIPMBackend
from mpc_zoo.controllers.qp.hpipm_step import NO_SETUP, hpipm_step

BACKEND = "hpipm"


@functools.cache
def _status(first: int, status: int, retried: bool) -> str:
    """The step's solver status as ``rti-hpipm`` words it: the backend, the retry, what
    HPIPM's status says (kept per status: the step's Python is most of what the compiled
    call leaves)."""
    if status == NO_SETUP:
        return f"{BACKEND}: HPIPM's objects were not created"
    text = STATUSES.get(status, f"status {status}")
    if retried:
        text = f"{STATUSES.get(first, f'status {first}')}, retried in {RETRY_MODE} mode: {text}"
    return f"{BACKEND}: {text}"


class HPIPMRTIController(CompiledRTIController):
    """RTI on the stage-form QP (HPIPM's C API), each step one compiled call."""

    name = "rti-hpipm-c"
    backend = BACKEND
    step_title = "the compiled HPIPM step"

    def make_step(self) -> tuple[CompiledStep | None, str | None]:
        backend = self._backend
        assert isinstance(backend, HPIPMBackend)
        return hpipm_step(self._compiled, backend, self.cec, self._layout)

    def solved(self, flag: int) -> bool:
        return flag == 0

    def status_text(self, step: Any, flag: int) -> str:
        return _status(step.first_status, flag, step.retried)

    def failed_iterations(self, step: Any) -> int:
        return max(int(step.iterations), 0)  # never a negative count in a failed step's row
