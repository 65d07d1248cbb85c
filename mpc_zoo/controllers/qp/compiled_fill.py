"""The sparse QP's per-step numbers in compiled C: rollout, linearisation, fill, gathers.

:class:`mpc_zoo.controllers.qp.fill.QPFill` translates a
:class:`~mpc_zoo.cec.LinearisedQP` into the QP's value arrays with numpy, and the
backend then gathers those into its own CSC data arrays: about twenty small numpy calls
and as many temporaries per step, more time than OSQP's warm-started solve. Here one C
function (``fill.c``, beside this module) does the same work in place: from the measured
state and the nominal controls it rolls out the nominal states, linearises the dynamics,
the heading residual and the obstacle half-spaces (with fixed margins, or the default
preset's rows: the heading room's gradient, the base-margin rows, x_1's rows on its ray,
the slack caps and the bound on v_0), writes every value into the same value arrays
(triplet order, so that SQP's merit and model values read them unchanged), and then runs
the gathers the backend asked for (:class:`mpc_zoo.controllers.qp.backends.Gather`)
straight into the solver's own buffers.

The C code repeats numpy's floating-point operations one by one, in the same order, so
the numbers are the same to the last bit (a one-ulp change moves a 240-step closed loop
visibly): numpy's batched ``matmul`` of the 3x3 Jacobians is a fused multiply-add chain
(``fma``), so is its ``(m, 2) @ (2,)`` (one product, then a fused one: BLAS's kernel),
``einsum`` over two terms a plain product sum, ``cos``/``sin``/``hypot`` the C
library's. Whether numpy's kernels fuse depends on the machine, so
:func:`compiled_fill` checks the compiled numbers against the numpy fill bit for bit on
a set of nominals before it is used, and returns None (the numpy path stays) when they
differ. The library is compiled once per machine into the mpc_zoo cache
(:func:`mpc_zoo.controllers.ccompile.compile_shared`).
"""

from __future__ import annotations

import ctypes
from dataclasses import dataclass
from importlib import resources
from typing import TYPE_CHECKING, Any

import numpy as np

from mpc_zoo.controllers import ccompile
from mpc_zoo.model import FloatArray

if TYPE_CHECKING:
    from mpc_zoo.cec import CECProblem
    from mpc_zoo.controllers.qp.backends import Gather
    from mpc_zoo.controllers.qp.fill import QPFill

MAX_GATHERS = 6
"""The most gathers one fill runs (the size of the C struct's array, ``-DMAX_GATHERS``)."""
SOURCES: tuple[str, ...] = ("P", "A", "q", "lu")
"""What a gather reads: P's or A's values, q, or l and u side by side (l then u)."""

C_SOURCE: str = (
    resources.files("mpc_zoo.controllers.qp").joinpath("fill.c").read_text(encoding="utf-8")
)
"""The C code of the fill (``fill.c``)."""


_D = ctypes.POINTER(ctypes.c_double)
_I = ctypes.POINTER(ctypes.c_int)


class _Gather(ctypes.Structure):
    _fields_ = [
        ("src", ctypes.c_int),
        ("n", ctypes.c_int),
        ("idx", _I),
        ("sign", _D),
        ("lo", ctypes.c_double),
        ("hi", ctypes.c_double),
        ("dest", _D),
    ]


class _Fill(ctypes.Structure):
    _fields_ = [
        *((name, ctypes.c_int) for name in ("T", "n_obs", "na", "nb", "m", "n_gather")),
        ("dt", ctypes.c_double),
        ("sqrt_q", ctypes.c_double),
        ("a_rc", _I),
        ("b_rc", _I),
        ("x0", _D),
        ("states", _D),
        ("controls", _D),
        ("ref_heading", _D),
        ("position_linear", _D),
        ("map_lower", _D),
        ("map_upper", _D),
        ("centers", _D),
        ("inflated", _D),
        ("cw2", _D),
        ("P", _D),
        ("A", _D),
        ("q", _D),
        ("lu", _D),
        *((name, _I) for name in ("dyn_rows", "obs_rows", "map_rows", "pos_q", "theta_q")),
        *((name, ctypes.c_int) for name in ("A_dyn", "B_dyn", "A_obs", "P_theta")),
        *((name, ctypes.c_int) for name in ("mode", "A_obs_base", "first_speed_row")),
        *((name, ctypes.c_double) for name in ("rm2", "two_ts", "turn_steps", "v_upper")),
        ("stage_margins", _D),
        ("radii", _D),
        ("base_rows", _I),
        ("slack_rows", _I),
        ("entry_rows", ctypes.c_int),
        ("gathers", _Gather * MAX_GATHERS),
    ]


@dataclass(frozen=True)
class _Library:
    fill: Any
    rollout: Any


_LOADED: dict[str, _Library] = {}


def _library() -> _Library | None:
    """The compiled library, built on first use; None without a working compiler."""
    compiler = ccompile.find_compiler()
    if compiler is None:
        return None
    try:
        path, _ = ccompile.compile_shared(
            C_SOURCE, "mpc_zoo_qp_fill", compiler, args=(f"-DMAX_GATHERS={MAX_GATHERS}", "-lm")
        )
        key = str(path)
        if key not in _LOADED:
            lib = ctypes.CDLL(key)
            lib.mpc_zoo_fill.argtypes = [ctypes.c_void_p, ctypes.c_int]
            lib.mpc_zoo_fill.restype = None
            lib.mpc_zoo_rollout.argtypes = [
                ctypes.c_int,
                ctypes.c_double,
                ctypes.c_void_p,
                ctypes.c_void_p,
                ctypes.c_void_p,
            ]
            lib.mpc_zoo_rollout.restype = None
            _LOADED[key] = _Library(lib.mpc_zoo_fill, lib.mpc_zoo_rollout)
        return _LOADED[key]
    except (ccompile.CompileError, OSError):
        return None


class CompiledRollout:
    """:meth:`CECProblem.rollout` in C for one horizon and time step: the same numbers
    (the same operations on the C library's ``cos``/``sin``), without a Python loop. The
    buffers are bound once; :meth:`__call__` copies in, calls, and copies the states out."""

    def __init__(self, library: _Library, horizon: int, dt: float) -> None:
        self._lib = library
        self.horizon = horizon
        self._x = np.zeros(3)
        self._u = np.zeros((horizon, 2))
        self._out = np.zeros((horizon + 1, 3))
        self._args = (
            ctypes.c_int(horizon),
            ctypes.c_double(dt),
            *(ctypes.c_void_p(a.ctypes.data) for a in (self._x, self._u, self._out)),
        )

    def __call__(self, x: FloatArray, controls: FloatArray) -> FloatArray:
        self._x[:] = x
        self._u[:] = controls
        self._lib.rollout(*self._args)
        return self._out.copy()


def compiled_rollout(problem: CECProblem) -> CompiledRollout | None:
    """A :class:`CompiledRollout` for ``problem``'s horizon when a compiler is there and
    it reproduces :meth:`CECProblem.rollout` bit for bit on a set of random controls and
    states; else None."""
    library = _library()
    if library is None:
        return None
    rollout = CompiledRollout(library, problem.horizon, float(problem.problem.dt))
    rng = np.random.default_rng(20260102)
    for _ in range(32):
        x = rng.normal(0.0, [2.0, 2.0, 20.0])
        controls = rng.uniform([-0.2, -1.5], [1.2, 1.5], (problem.horizon, 2))
        if not np.array_equal(rollout(x, controls), problem.rollout(x, controls)):
            return None
    return rollout


def _int32(values: Any) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(values).ravel(), dtype=np.int32)


def _dptr(array: np.ndarray) -> Any:
    assert array.dtype == np.float64 and array.flags.c_contiguous
    return array.ctypes.data_as(_D)


def _iptr(array: np.ndarray) -> Any:
    assert array.dtype == np.int32 and array.flags.c_contiguous
    return array.ctypes.data_as(_I)


class CompiledFill:
    """The compiled twin of :meth:`QPFill.fill` bound to one ``QPFill``'s arrays and
    to the buffers of a backend's gathers. Per step: :meth:`fill` copies the nominal
    controls, the measured state and the reference's terms into its bound buffers
    and makes one C call."""

    def __init__(
        self, library: _Library, qp: QPFill, problem: CECProblem, gathers: list[Gather]
    ) -> None:
        if len(gathers) > MAX_GATHERS:
            raise ValueError(f"at most {MAX_GATHERS} gathers, got {len(gathers)}")
        self._lib = library
        self.problem = problem
        T, n_obs = problem.horizon, problem.n_obstacles
        self.horizon = T
        self.dt = float(problem.problem.dt)
        lay = qp.layout
        jac = problem.jacobians
        self._keep: list[Any] = []  # every array the C code points into stays alive here
        self.x0 = np.zeros(3)
        self.states = np.zeros((T + 1, 3))
        self.controls = np.zeros((T, 2))
        self.ref_heading = np.zeros(T)
        self.position_linear = np.zeros((T, 2))
        lower = np.asarray(problem.problem.map_min, dtype=float) + problem.settings.map_margin
        upper = np.asarray(problem.problem.map_max, dtype=float) - problem.settings.map_margin
        f = _Fill()
        f.T, f.n_obs, f.m = T, n_obs, lay.m
        f.dt, f.sqrt_q = self.dt, float(problem.sqrt_q)
        a_rc = _int32(np.stack(np.nonzero(jac.A_nonzero), axis=1))
        b_rc = _int32(np.stack(np.nonzero(jac.B_nonzero), axis=1))
        f.na, f.nb = a_rc.size // 2, b_rc.size // 2
        ints = {
            "a_rc": a_rc,
            "b_rc": b_rc,
            "dyn_rows": _int32(lay.D),
            "obs_rows": _int32(lay.O),
            "map_rows": _int32(lay.MB),
            "pos_q": _int32(lay.X[:, :2]),
            "theta_q": _int32(lay.X[:, 2]),
        }
        doubles = {
            "x0": self.x0,
            "states": self.states,
            "controls": self.controls,
            "ref_heading": self.ref_heading,
            "position_linear": self.position_linear,
            "map_lower": np.ascontiguousarray(lower),
            "map_upper": np.ascontiguousarray(upper),
            "centers": np.ascontiguousarray(problem.obstacle_centers, dtype=float).reshape(-1, 2),
            "inflated": np.ascontiguousarray(problem.inflated_radii, dtype=float),
            "cw2": np.ascontiguousarray(2.0 * problem.state_weights),
            "P": qp.P_vals,
            "A": qp.A_vals,
            "q": qp.q,
            "lu": qp.lu,
        }
        for name, iarray in ints.items():
            setattr(f, name, _iptr(iarray))
        for name, darray in doubles.items():
            setattr(f, name, _dptr(darray))
        self._keep += [*ints.values(), *doubles.values()]
        f.A_dyn = qp.slices["dyn_A"].start
        f.B_dyn = qp.slices["dyn_B"].start
        f.A_obs = qp.slices["obs_p"].start
        f.P_theta = qp.slices["heading"].start
        f.mode = 1 if default_rows(problem) else 0
        if f.mode == 1:
            margins = problem.margin_model
            f.rm2 = float(margins.room_margin**2)
            f.two_ts = float(2.0 * margins.turn_steps)
            f.turn_steps = float(margins.turn_steps)
            f.v_upper = float(problem.u_upper[0])
            f.A_obs_base = qp.slices["obs_base_p"].start
            f.first_speed_row = int(lay.UB[0, 0])
            f.entry_rows = int(problem.settings.first_stage_entry)
            more_ints = {"base_rows": _int32(lay.OB), "slack_rows": _int32(lay.SP)}
            more_doubles = {
                "stage_margins": np.ascontiguousarray(margins.stage_margins, dtype=float),
                "radii": np.ascontiguousarray(problem.obstacle_radii, dtype=float),
            }
            for name, iarray in more_ints.items():
                setattr(f, name, _iptr(iarray))
            for name, darray in more_doubles.items():
                setattr(f, name, _dptr(darray))
            self._keep += [*more_ints.values(), *more_doubles.values()]
        f.n_gather = len(gathers)
        for k, gather in enumerate(gathers):
            g = f.gathers[k]
            g.src = SOURCES.index(gather.source)
            idx = _int32(gather.index)
            if gather.dest.shape != (idx.size,):
                raise ValueError("a gather's destination must have one entry per index")
            g.n = idx.size
            g.idx = _iptr(idx)
            sign = None if gather.sign is None else np.ascontiguousarray(gather.sign, dtype=float)
            g.sign = _dptr(sign) if sign is not None else _D()
            g.lo, g.hi = float(gather.lower), float(gather.upper)
            g.dest = _dptr(gather.dest)
            self._keep += [idx, sign, gather.dest]
        self.gathers = list(gathers)
        self.gather_destinations = [gather.dest for gather in gathers]
        self._struct = f
        self._ref = ctypes.byref(f)
        self._rollout = CompiledRollout(library, T, self.dt)
        self._step_terms: dict[int, tuple[Any, ...]] = {}
        """:meth:`step_inputs`' bound terms by the problem's cached terms."""

    def step_inputs(
        self, t: int, x: FloatArray, shift: int, controls: FloatArray | None
    ) -> tuple[Any, Any]:
        """For a compiled step that runs this fill itself: ``x`` (and, with ``shift < 0``,
        the ``controls`` to start from) written in, and pointers to step ``t``'s
        reference headings and position terms. The problem caches its terms per phase,
        so each phase's are made contiguous and bound once, and kept alive here."""
        self.x0[:] = x
        if shift < 0:
            self.controls[:] = controls
        terms = self.problem.reference_terms(t)
        bound = self._step_terms.get(id(terms))
        if bound is None:
            heading = np.ascontiguousarray(terms.references[:, 2])
            linear = np.ascontiguousarray(terms.position_linear)
            bound = (terms, heading, linear, heading.ctypes.data_as(_D), linear.ctypes.data_as(_D))
            self._step_terms[id(terms)] = bound
        return bound[3], bound[4]

    def rollout(self, x: FloatArray, controls: FloatArray) -> FloatArray:
        """:meth:`CECProblem.rollout` in C (the same numbers) for ``controls`` (T, 2)."""
        return self._rollout(x, controls)

    def fill(self, t: int, x: FloatArray, states: FloatArray | None, controls: FloatArray) -> None:
        """Fill the QP linearised at step ``t`` from ``x`` about ``(states, controls)``;
        with ``states`` None the nominal states are the rollout of ``controls`` from
        ``x`` (into :attr:`states`)."""
        terms = self.problem.reference_terms(t)
        self.x0[:] = x
        self.controls[:] = controls
        self.ref_heading[:] = terms.references[:, 2]
        self.position_linear[:] = terms.position_linear
        if states is not None:
            self.states[:] = states
        self._lib.fill(self._ref, 0 if states is not None else 1)


def plain_rows(problem: CECProblem) -> bool:
    """Whether the obstacle rows are fixed-margin tangents (``sigma-margin`` and the like):
    no heading room, no hard obstacles, no ray rows."""
    settings = problem.settings
    return not (
        problem.margin_model.heading_aware or settings.hard_obstacles or settings.exact_first_stage
    )


def default_rows(problem: CECProblem) -> bool:
    """Whether the obstacle rows are the default preset's: the heading room linearised
    (with base-margin rows), x_1's rows on its ray, capped slacks and the bound on v_0;
    or, without obstacles, the rows its settings leave (the bound on v_0)."""
    settings = problem.settings
    return bool(
        (problem.linearised_heading_room or not problem.n_obstacles)
        and settings.hard_obstacles
        and settings.exact_first_stage
    )


def compiled_fill(qp: QPFill, problem: CECProblem, gathers: list[Gather]) -> CompiledFill | None:
    """A :class:`CompiledFill` for ``qp`` when the problem's linearisation is one the C
    code implements (:func:`plain_rows` or :func:`default_rows`), a compiler is there,
    and its numbers equal the numpy fill's bit for bit (:func:`agrees`); else None."""
    if not (plain_rows(problem) or default_rows(problem)):
        return None
    library = _library()
    if library is None:
        return None
    fill = CompiledFill(library, qp, problem, gathers)
    return fill if agrees(fill, qp, problem) else None


def agrees(fill: CompiledFill, qp: QPFill, problem: CECProblem, samples: int = 36) -> bool:
    """Whether the compiled fill writes exactly (bit for bit) the numpy fill's values,
    its gathers included, on ``samples`` nominals: the proportional-law guess from
    perturbed states at spread-out steps with perturbed controls, some with a nominal
    point at an obstacle's centre, a third from states around an obstacle (inside its
    margin, and inside it, some heading into it), half given and half rolled out. The
    compiled fill runs first, so a value it failed to write would still hold the last
    sample's."""
    from mpc_zoo.cec import Nominal

    rng = np.random.default_rng(20260101)
    base = problem.problem.x0_array
    for k in range(samples):
        t = int(rng.integers(0, 1000))
        x = base + rng.normal(0.0, [1.0, 1.0, 3.0])
        if problem.n_obstacles and k % 3 == 2:
            j = k % problem.n_obstacles
            centre = problem.obstacle_centers[j]
            angle, distance = rng.uniform(-np.pi, np.pi), rng.uniform(0.2, 1.2)
            if k % 6 == 5:  # inside the margin, heading into the obstacle: the entry rows
                distance = problem.obstacle_radii[j] + rng.uniform(0.01, 0.15)
                x[2] = angle + np.pi + rng.uniform(-0.5, 0.5)
            x[:2] = centre + distance * np.array([np.cos(angle), np.sin(angle)])
        guess = problem.feasible_guess(t, x)
        controls = guess.controls + rng.normal(0.0, 0.3, guess.controls.shape)
        states = problem.rollout(x, controls)
        if not np.array_equal(fill.rollout(x, controls), states):
            return False
        given = k % 2 == 1
        if given:
            states = states + rng.normal(0.0, 0.1, states.shape)
            if problem.n_obstacles and k % 4 == 1:  # a point at an obstacle's centre
                states[1 + k % problem.horizon, :2] = problem.obstacle_centers[0]
        fill.fill(t, x, states if given else None, controls)
        if not given and not np.array_equal(fill.states, states):
            return False
        actual = [a.copy() for a in (qp.P_vals, qp.A_vals, qp.q, qp.l, qp.u)]
        actual += [g.copy() for g in fill.gather_destinations]
        data = qp.fill(problem.linearise(t, x, Nominal(states, controls, "given")))
        expected = [data.P_vals, data.A_vals, data.q, data.l, data.u]
        expected += [g.expected(data) for g in fill.gathers]
        for want, got in zip(expected, actual, strict=True):
            if want.shape != got.shape or not np.array_equal(want, got):
                return False
    return True
