"""The continuous-value GPI controller (:mod:`mpc_zoo.gpi.continuous`) in closed loop.

Set-up solves (or loads from the cache) the interpolated, time-periodic value; each
step minimises the one-step lookahead ``u' R u + gamma E[V_{t+1}(e')]`` over the
continuous control box, from the best of a grid of candidates by a local lattice search
(:class:`mpc_zoo.gpi.continuous.ContinuousLookahead`), over the admissible controls only:
those whose mean next position stays out of the inflated obstacles and inside the map,
or where none does, those whose mean lies least far inside
(:mod:`mpc_zoo.gpi.continuous.admissible`). Its presets are
:data:`mpc_zoo.gpi.continuous.CONTINUOUS_PRESETS`, "tuned" by default.

Its row, ``gpi-continuous``, is a provisional one (:mod:`mpc_zoo.controllers.provisional`):
registered by its benchmark, the tests and the studies that ask for it, not by the catalog.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from mpc_zoo.controllers.base import Controller, ControllerError, Status, StepResult
from mpc_zoo.controllers.setup import GPISetup
from mpc_zoo.gpi.continuous import (
    CONTINUOUS_PRESETS,
    ContinuousGPISettings,
    ContinuousLookahead,
    load_or_solve_continuous,
    resolve_continuous,
)
from mpc_zoo.model import FloatArray, Problem, error_state
from mpc_zoo.presets import DEFAULT_PRESET
from mpc_zoo.validation import integer

MAX_SEARCH_ROUNDS = 25
"""Most rounds of the local search: each divides its step by at least 2."""
MAX_SEARCH_LATTICE = 101
"""Most points per axis of a search lattice: each round evaluates its square."""


@dataclass(frozen=True)
class GPIContinuousOptions:
    """How :class:`GPIContinuousController` picks its control and where it gets its value
    (the value's own settings are :class:`~mpc_zoo.gpi.continuous.ContinuousGPISettings`),
    checked and held as ``controller.options``."""

    candidates: tuple[int, int] = (6, 11)
    """Speeds and turn rates, evenly spaced over U, of the grid the local search starts
    from (each >= 2)."""
    search_rounds: int = 1
    """Rounds of the local lattice search (0: the best candidate), each resolving the
    control ``(search_lattice - 1) / 2`` times finer than the last, from the candidates'
    spacing."""
    search_lattice: int = 13
    """Points per control axis of each round's lattice (odd, >= 3), spanning one step
    either side of the incumbent."""
    cache: bool = True
    """Load the solved value from the cache when it is there, and store it when solved."""

    def __post_init__(self) -> None:
        try:
            n_v, n_w = (int(n) for n in self.candidates)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"candidates must be two integers, got {self.candidates!r}") from exc
        if n_v < 2 or n_w < 2 or len(tuple(self.candidates)) != 2:
            raise ValueError(f"candidates must be two integers >= 2, got {self.candidates!r}")
        object.__setattr__(self, "candidates", (n_v, n_w))
        rounds = integer(self.search_rounds, "search_rounds", 0, MAX_SEARCH_ROUNDS)
        object.__setattr__(self, "search_rounds", rounds)
        lattice = integer(self.search_lattice, "search_lattice", 3, MAX_SEARCH_LATTICE)
        if lattice % 2 == 0:
            raise ValueError(f"search_lattice must be odd, got {lattice}")
        object.__setattr__(self, "search_lattice", lattice)
        object.__setattr__(self, "cache", bool(self.cache))


class GPIContinuousController(Controller):
    """Control from the solved interpolated value, by a lookahead off the grid."""

    name = "gpi-continuous"
    preset_names: ClassVar[tuple[str, ...]] = tuple(CONTINUOUS_PRESETS)
    """The presets this controller accepts."""
    setup: GPISetup

    def __init__(
        self,
        problem: Problem | None = None,
        preset: str | ContinuousGPISettings = DEFAULT_PRESET,
        candidates: tuple[int, int] = (6, 11),
        search_rounds: int = 1,
        search_lattice: int = 13,
        cache: bool = True,
        **settings: Any,
    ) -> None:
        super().__init__(problem)
        self.settings = resolve_continuous(preset, **settings)
        self.options = GPIContinuousOptions(
            candidates=candidates,
            search_rounds=search_rounds,
            search_lattice=search_lattice,
            cache=cache,
        )
        self._setup()

    def _setup(self) -> None:
        start = time.perf_counter()
        if self.problem.reference_period is None:
            raise ControllerError(
                "continuous GPI needs a periodic reference: its value is time-periodic, "
                "and this reference never repeats"
            )
        loaded = load_or_solve_continuous(self.problem, self.settings, cache=self.options.cache)
        solution = loaded.solution
        self.loaded = loaded
        self.policy = ContinuousLookahead(
            loaded.problem,
            loaded.settings,
            solution,
            self.options.candidates,
            self.options.search_rounds,
            self.options.search_lattice,
        )
        built = 0.0 if loaded.cached else solution.build_time
        solved = 0.0 if loaded.cached else solution.solve_time
        self.setup = GPISetup(
            setup_time=time.perf_counter() - start,
            peak_memory=0.0 if loaded.cached else solution.peak_memory,
            build_time=built,
            solve_time=solved,
            load_time=loaded.load_time,
            cold_build_time=solution.build_time,
            cold_solve_time=solution.solve_time,
            cold_setup_time=solution.build_time + solution.solve_time,
            cold_peak_memory=solution.peak_memory,
            loaded_from_cache=loaded.cached,
            iterations=solution.sweeps,
            eval_sweeps=0,
            value_sweeps=solution.sweeps,
            bellman_residual=float(solution.residuals[-1]),
            tables_cached=loaded.cached,
            solution_cached=loaded.cached,
            table_bytes=solution.table_bytes,
            n_states=int(np.prod(solution.value.shape)),
        )

    def rebind(self, problem: Problem) -> None:
        """A new problem means a new value: solve (or load) it."""
        self.problem = problem
        self._setup()

    def compute(self, t: int, x: FloatArray) -> StepResult:
        start = time.perf_counter()
        e = error_state(self.problem, t, x)
        result = self.policy.solve(t, e)
        return StepResult(
            control=result.control,
            status=Status.OK,
            solve_time=time.perf_counter() - start,
            iterations=self.options.search_rounds,
            solver_status="lookahead",
            info={
                "value": result.value,
                "grid_value": result.grid_value,
                "violation": result.violation,
            },
        )
