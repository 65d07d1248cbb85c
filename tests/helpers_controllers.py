"""Tiny controllers for the study-runner tests, importable by worker processes.

They are registered by the tests (``controllers.register``) and travel to workers inside
each task's ControllerSpec, so spawned processes and dask workers can build them too.
"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import numpy as np

from mpc_zoo.controllers.base import Controller, ControllerError, Status, StepResult
from mpc_zoo.controllers.baseline import ProportionalController
from mpc_zoo.model import FloatArray, Problem


class BrokenController(Controller):
    """Raises a ControllerError mid-episode (at step ``fail_at``), which ends the run."""

    name = "test-broken"

    def __init__(self, problem: Problem | None = None, fail_at: int = 3) -> None:
        super().__init__(problem)
        self.fail_at = int(fail_at)

    def compute(self, t: int, x: FloatArray) -> StepResult:
        if t >= self.fail_at:
            raise ControllerError(f"deliberate failure at step {t}")
        return StepResult(control=np.array([0.2, 0.0]), status=Status.OK, iterations=0)


class UnbuildableController(Controller):
    """Fails in its constructor (for example a solver that cannot be set up)."""

    name = "test-unbuildable"

    def __init__(self, problem: Problem | None = None) -> None:
        super().__init__(problem)
        raise RuntimeError("deliberate failure while building")

    def compute(self, t: int, x: FloatArray) -> StepResult:  # pragma: no cover
        raise AssertionError("never built")


class WorkerKillerController(ProportionalController):
    """The baseline, but it SIGKILLs its own process on seed ``kill_seed``.

    With ``marker_dir`` it kills only on the first attempt (it leaves a marker file), so
    a retry succeeds; without it, every attempt dies."""

    name = "test-killer"

    def __init__(
        self, problem: Problem | None = None, kill_seed: int = 1, marker_dir: str | None = None
    ) -> None:
        super().__init__(problem)
        self.kill_seed = int(kill_seed)
        self.marker_dir = marker_dir
        self._seed: int | None = None

    def reset(self, seed: int | None = None, problem: Problem | None = None) -> None:
        self._seed = seed
        super().reset(seed=seed, problem=problem)

    def compute(self, t: int, x: FloatArray) -> StepResult:
        if t == 2 and self._seed == self.kill_seed:
            marker = Path(self.marker_dir) / f"killed-{self._seed}" if self.marker_dir else None
            if marker is None or not marker.exists():
                if marker is not None:
                    marker.touch()
                os.kill(os.getpid(), signal.SIGKILL)
        return super().compute(t, x)


class SlowController(ProportionalController):
    """The baseline, sleeping ``delay`` seconds a step (for run timeouts)."""

    name = "test-slow"

    def __init__(self, problem: Problem | None = None, delay: float = 0.2) -> None:
        super().__init__(problem)
        self.delay = float(delay)

    def compute(self, t: int, x: FloatArray) -> StepResult:
        time.sleep(self.delay)
        return super().compute(t, x)
