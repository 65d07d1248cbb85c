"""``cec-gpi``: the CEC NLP over a short horizon with GPI's value function as its
terminal cost.

At step ``t`` from state ``x`` the controller solves the NLP of
:mod:`mpc_zoo.controllers.nlp` (the same dynamics, margins, exact-L1 obstacle slacks,
hard obstacle cores and map bounds as ``nlp-ipopt``) over ``T`` (3 to 8) steps, with the
objective of the stochastic MDP that GPI solves (:mod:`mpc_zoo.gpi`), truncated at ``T``
and closed by the MDP's value::

    sum_{i=0}^{T-1} gamma^i u_i' R u_i + sum_{k=1}^{T-1} gamma^k s(e_k)
        + gamma^T V_{t+T}(e_T)  (+ the obstacle slacks' penalty)

with ``s(e) = p~' Q p~ + q (1 - cos th~)^2``. That is the MDP's discounted cost from
``x`` (less the constant ``s(e_0)``) with the deterministic prediction up to ``T`` and the
stochastic optimum beyond. The CEC problem charges ``x_{i+1}``'s state cost with
``gamma^i`` (:mod:`mpc_zoo.cec`), the MDP charges the state at time ``k`` with
``gamma^k``; so the NLP's state weights are the MDP's times ``gamma`` (``Q = gamma Q_mdp``,
``q = gamma q_mdp``, the control weight and the discount unchanged), which gives stage
``k`` exactly ``gamma^k``, and the terminal term is ``gamma^T (V - s)(e_T)`` because the
last stage already charges ``gamma^T s(e_T)``
(:class:`~mpc_zoo.controllers.nlp.terminal_value.TerminalValue`). The CEC terminal
weight is 0: the value replaces it. Every weight comes from the MDP's settings (the
``tuned`` and ``fine`` GPI presets take ``Q``, ``R``, ``q`` and ``gamma`` from
:data:`mpc_zoo.presets.COST_WEIGHTS`, as the ``tuned`` CEC preset does), so the two
cannot disagree; the CEC preset contributes everything else (margins, hard obstacles,
slack penalty).

The value's collision cost
--------------------------
The MDP has no constraints: it charges ``collision_cost`` for every step in an unsafe
state (an obstacle inflated by GPI's ``collision_margin``), averaged over the noise. The
NLP keeps its own margins as constraints on ``x_1 .. x_T``, so with GPI's cost of 100
the value charges the noise's spill into the obstacles a second time: near an obstacle
it differs from the cost-to-go of the NLP's own long-horizon plan by tens (against a
tracking cost below one), and pushes ``x_T`` away from the obstacle the plan would hug.
Away from the obstacles the two agree to a few hundredths (the weights, the discount,
the time index ``t + T`` and the heading wrap are the NLP's). Without a collision cost
the value ignores that the reference runs through an obstacle and the plan turns too
late. The ``cec-gpi`` row therefore solves its MDP with ``collision_cost`` 30
(``gpi_settings``; chosen on seeds 100-119, ``studies.bench_cec_gpi --ablation`` shows
GPI's 100 and no cost beside it). A finer grid (41 x 41 x 31) buys nothing there, a
smaller position range (1.5 m) loses; a longer horizon is what closes the rest of the
gap to ``nlp-ipopt`` (``--ablation``'s T = 8 row).

The value is a smooth interpolant of the MDP's table that the NLP differentiates
(:mod:`~mpc_zoo.controllers.nlp.terminal_value`); its time index ``(t + T) mod n_t`` is
a parameter of the NLP, written each step. The MDP is time-periodic, so the reference
must repeat, as for GPI.

Its row, ``cec-gpi``, is a provisional one (:mod:`mpc_zoo.controllers.provisional`):
registered by its benchmark, the tests and studies that ask for it, not by the catalog.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from mpc_zoo import cec, gpi
from mpc_zoo.controllers.base import ControllerError
from mpc_zoo.controllers.nlp.controller import NLPController
from mpc_zoo.controllers.nlp.terminal_value import INTERPOLANTS, TerminalValue
from mpc_zoo.controllers.nlp.transcription import TerminalTerm
from mpc_zoo.gpi import GPISettings
from mpc_zoo.model import STATE_DIM, FloatArray, Problem
from mpc_zoo.validation import choice, flag, integer

VALUE_PRESET = "fine"
"""The GPI preset whose value ``cec-gpi`` uses by default (:class:`CECGPIOptions`)."""

HORIZONS: tuple[int, int] = (3, 8)
"""The horizons ``cec-gpi`` accepts, inclusive: a short one, the value does the rest."""

WEIGHT_FIELDS: tuple[str, ...] = ("Q", "R", "q", "gamma", "terminal_weight")
"""The CEC settings that come from the MDP (set them through ``gpi_settings``)."""


@dataclass(frozen=True)
class CECGPIOptions:
    """What ``cec-gpi`` adds to the NLP controller's settings (held as
    ``controller.value_options``; the CEC settings are ``controller.settings``, the NLP
    solver's ``controller.options``)."""

    horizon: int = 5
    """T, the NLP's horizon in steps, in 3 .. 8."""
    interpolant: str = "cubic"
    """How the value table is interpolated: ``"cubic"`` (twice continuously
    differentiable, periodic in the heading) or ``"linear"`` (multilinear, as GPI's
    lookahead; kinks at the nodes)."""
    gpi_preset: str | GPISettings = VALUE_PRESET
    """The MDP whose value closes the horizon: a :data:`mpc_zoo.gpi.PRESETS` name or a
    :class:`~mpc_zoo.gpi.GPISettings`. ``"fine"`` (the tuned weights on 31 x 31 x 21
    error states) by default: the ``"tuned"`` preset's grid (21 x 21 x 10) gives a value
    too coarse to close a short horizon (``studies.bench_cec_gpi --ablation``)."""
    gpi_settings: dict[str, Any] = field(default_factory=dict, hash=False)
    """:class:`~mpc_zoo.gpi.GPISettings` fields overriding the preset's (its weights
    ``Q``, ``R``, ``q`` and ``gamma`` are the NLP's too); the ``cec-gpi`` row sets
    ``collision_cost`` 30 here (module docstring, "The value's collision cost")."""
    cache: bool = True
    """Load the solved MDP from GPI's on-disk cache when it is there, and store it."""
    progress: bool | None = None
    """Show progress bars while building and solving the MDP; None leaves it to GPI."""

    def __post_init__(self) -> None:
        low, high = HORIZONS
        object.__setattr__(self, "horizon", integer(self.horizon, "horizon", low, high))
        choice(self.interpolant, "interpolant", INTERPOLANTS)
        overrides: Any = self.gpi_settings
        if not isinstance(overrides, dict):
            raise ValueError(f"gpi_settings must be a dict, got {type(overrides).__name__}")
        object.__setattr__(self, "gpi_settings", dict(overrides))
        self.resolved_gpi()  # an unknown preset or field is a ValueError naming it
        object.__setattr__(self, "cache", flag(self.cache, "cache"))
        if self.progress is not None:
            object.__setattr__(self, "progress", flag(self.progress, "progress"))

    def resolved_gpi(self) -> GPISettings:
        """The MDP's settings: the preset with the overrides."""
        return gpi.resolve_settings(self.gpi_preset, **self.gpi_settings)


def planning_weights(problem: Problem, settings: GPISettings, horizon: int) -> dict[str, Any]:
    """The CEC settings fields that make the NLP's stages the MDP's (module docstring):
    ``Q`` and ``q`` times ``gamma``, ``R`` and ``gamma`` as the MDP's, no terminal
    weight, and the horizon."""
    if problem.reference_period is None:
        raise ControllerError(
            "cec-gpi needs a periodic reference: its terminal value is GPI's, whose MDP "
            "is time-periodic, and this reference never repeats"
        )
    costs, _ = gpi.bind(problem, settings)
    gamma = float(costs.gamma)
    return {
        "horizon": horizon,
        "Q": tuple(tuple(gamma * float(v) for v in row) for row in costs.Q),
        "R": costs.R,
        "q": gamma * float(costs.q),
        "gamma": gamma,
        "terminal_weight": 0.0,
    }


class CECGPIController(NLPController):
    """The CEC NLP over ``horizon`` steps closed by GPI's value (module docstring).

    Parameters
    ----------
    problem:
        The tracking problem (default: the course); its reference must repeat.
    preset:
        The CEC preset (:data:`mpc_zoo.cec.PRESETS`) for everything but the weights.
    horizon, interpolant, gpi_preset, gpi_settings, cache, progress:
        The :class:`CECGPIOptions` fields, held as :attr:`value_options`.
    solver, solver_options, max_iter, jit:
        The :class:`~mpc_zoo.controllers.nlp.options.NLPOptions` fields. FATROP by
        default: IPOPT's fixed cost per call is most of its step on a problem this small,
        so a short horizon saves little on it. ``jit=False`` by default: the compiled
        NLP would carry the spline's coefficient tables and their derivatives' as C
        literals, minutes of compiling for a few per cent of the step.
    **cec_overrides:
        Other :class:`~mpc_zoo.cec.CECSettings` fields (margins, ...); the weights come
        from the MDP.
    """

    name: ClassVar[str] = "cec-gpi"

    def __init__(
        self,
        problem: Problem | None = None,
        preset: str | cec.CECSettings = cec.DEFAULT_PRESET,
        horizon: int = 5,
        interpolant: str = "cubic",
        gpi_preset: str | GPISettings = VALUE_PRESET,
        gpi_settings: dict[str, Any] | None = None,
        cache: bool = True,
        progress: bool | None = None,
        solver: str = "fatrop",
        solver_options: dict[str, Any] | None = None,
        max_iter: int = 100,
        jit: bool | str = False,
        **cec_overrides: Any,
    ) -> None:
        taken = sorted(set(cec_overrides) & set(WEIGHT_FIELDS))
        if taken:
            raise ValueError(
                f"cec-gpi takes {', '.join(taken)} from the MDP (its weights are GPI's); "
                "set Q, R, q and gamma through gpi_settings"
            )
        self.value_options = CECGPIOptions(
            horizon=horizon,
            interpolant=interpolant,
            gpi_preset=gpi_preset,
            gpi_settings={} if gpi_settings is None else gpi_settings,
            cache=cache,
            progress=progress,
        )
        resolved = problem if problem is not None else Problem()
        options = self.value_options
        weights = planning_weights(resolved, options.resolved_gpi(), options.horizon)
        self._value: TerminalValue | None = None
        self._value_problem: Problem | None = None
        self.mdp: gpi.SolvedMDP | None = None
        super().__init__(
            resolved,
            preset,
            solver=solver,
            solver_options=solver_options,
            max_iter=max_iter,
            jit=jit,
            **cec_overrides,
            **weights,
        )
        self.name = "cec-gpi"  # type: ignore[misc]
        self.registry_name = self.name

    # -- the terminal value ------------------------------------------------------------
    def extra_terminal_term(self) -> TerminalTerm | None:
        """The MDP's value on x_T (loaded or solved once per problem)."""
        if self._value is None or self._value_problem != self.problem:
            options = self.value_options
            self.mdp = gpi.load_or_solve(
                self.problem, options.resolved_gpi(), cache=options.cache, progress=options.progress
            )
            self._value = TerminalValue.from_mdp(self.mdp, options.interpolant, options.horizon)
            self._value_problem = self.problem
        return self._value

    def nlp_reuse_key(self, plugin_options: dict[str, Any]) -> str | None:
        """The hash of the NLP's problem, settings, solver and value table: its ``nlpsol``
        (about 15 s: CasADi derives the value spline's Hessian) is built once per process
        for each, so the episodes of a study share it."""
        assert self.mdp is not None
        options = self.value_options
        digest = hashlib.sha256()
        grids = self.mdp.tables.grids
        for array in (self.mdp.solution.value, grids.x, grids.y, grids.theta):
            digest.update(np.ascontiguousarray(array, dtype=float).tobytes())
        parts = (
            self.problem.key(),
            repr(self.cec.settings),
            self.options.solver,
            repr(sorted(plugin_options.items())),
            repr(self._compiler),
            options.interpolant,
            options.horizon,
            digest.hexdigest(),
        )
        return hashlib.sha256(repr(parts).encode()).hexdigest()

    def rebind(self, problem: Problem) -> None:
        """A new problem: its weights (its discount may differ), its MDP, its NLP."""
        settings = self.value_options.resolved_gpi()
        weights = planning_weights(problem, settings, self.settings.horizon)
        self.settings = self.settings.replace(**weights)
        super().rebind(problem)

    def _fill_inputs(self, t: int, x: FloatArray, guess: FloatArray) -> None:
        super()._fill_inputs(t, x, guess)
        assert self._built is not None and self._value is not None
        offset = STATE_DIM * (self._built.layout.horizon + 1)
        self._built.call.p[offset:] = self._value.parameters(t)
