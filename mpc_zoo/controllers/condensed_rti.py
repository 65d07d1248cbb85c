"""The real-time iteration on the condensed QP with the whole step in one compiled call.

:class:`CondensedRTIController` is ``rti-condensed-daqp`` (the real-time iteration, the
states eliminated, DAQP warm-started from the last active set moved one stage on) whose
step runs in C (:mod:`mpc_zoo.controllers.qp.condensed_step`): the Python left is taking
the kept plan shifted to the step, one call, and the result. It solves the same QP as
``rti-condensed-daqp`` (checked on a set of QPs when it is built), so the two closed
loops agree to DAQP's tolerance. Its build is ``rti-condensed-daqp``'s (the QP, the
compiled fill, the numpy backend, used for that check and by
:meth:`~mpc_zoo.controllers.sqp.SQPController.solve_linearised`) plus compiling the
step once per machine into the cache. A failed solve falls back as every planning
controller does (:meth:`~mpc_zoo.controllers.planning.PlanningController.fall_back`).
"""

from __future__ import annotations

import functools
from typing import Any

from mpc_zoo.controllers.compiled_rti import CompiledRTIController, CompiledStep
from mpc_zoo.controllers.qp.backends.condensed_daqp import EXIT_FLAGS, CondensedDAQPBackend
from mpc_zoo.controllers.qp.condensed_step import SETUP_FLAGS, condensed_step

BACKEND = "condensed-daqp"


@functools.cache
def _status(flag: int) -> str:
    """The step's solver status: the backend and what DAQP's (or the step's) flag says
    (kept per flag: the step's Python is most of what the compiled call leaves)."""
    text = EXIT_FLAGS.get(flag) or SETUP_FLAGS.get(flag, f"exit flag {flag}")
    return f"{BACKEND}: {text}"


class CondensedRTIController(CompiledRTIController):
    """RTI on the condensed QP (DAQP), each step one compiled call."""

    name = "rti-condensed-c"
    backend = BACKEND
    step_title = "the compiled condensed step"

    def make_step(self) -> tuple[CompiledStep | None, str | None]:
        backend = self._backend
        assert isinstance(backend, CondensedDAQPBackend)
        return condensed_step(self._compiled, backend, self.cec)

    def solved(self, flag: int) -> bool:
        return flag > 0

    def status_text(self, step: Any, flag: int) -> str:
        return _status(flag)
