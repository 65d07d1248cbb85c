"""The condensed real-time iteration as one compiled call (``condensed_step.c``).

``rti-condensed-daqp`` spends most of its step outside DAQP: the condensing and the
change of variables in numpy (a dozen small BLAS and LAPACK calls) and the Python around
them. Here one C function does the whole step from the measured state and the nominal
controls: the compiled fill (``fill.c``, the same numbers as the numpy fill) writes the
condenser's blocks, then the condensing (over the blocks' structural entries only), the
Cholesky factor of the condensed Hessian and its inverse, DAQP's data in the variables
that make its Hessian diagonal, DAQP itself (the library and headers the casadi wheel
ships), warm-started from the last active set moved one stage on and repeated cold if
that fails, the controls clipped into the box and their rollout. Python copies four
small arrays in and the plan out.

The numbers are those of the numpy path up to rounding: the products run in another
order, and the casadi wheel's DAQP is another version than the ``daqp`` package's. So
:func:`condensed_step` compares the two on a set of QPs (:func:`agrees`) and returns
None when they differ, as it does without a compiler or
without DAQP's header and library in the casadi folder (:func:`toolchain_problem` says
which).
"""

from __future__ import annotations

import ctypes
import math
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from mpc_zoo.controllers import ccompile
from mpc_zoo.controllers.qp import compiled_fill
from mpc_zoo.model import FloatArray

if TYPE_CHECKING:
    from mpc_zoo.cec import CECProblem
    from mpc_zoo.controllers.qp.backends.condensed_daqp import CondensedDAQPBackend
    from mpc_zoo.controllers.qp.compiled_fill import CompiledFill
    from mpc_zoo.controllers.qp.condense import Condenser

C_SOURCE: str = (
    resources.files("mpc_zoo.controllers.qp")
    .joinpath("condensed_step.c")
    .read_text(encoding="utf-8")
)
"""The C code of the step (``condensed_step.c``), compiled after ``fill.c``."""
DAQP_HEADERS: tuple[str, ...] = ("api.h", "auxiliary.h", "utils.h", "types.h", "constants.h")
"""DAQP's headers the step includes, in ``<casadi>/include/daqp``."""
DATA_RTOL = 1e-9
"""Largest difference of the condensed QP's numbers between the compiled step and the
numpy path, relative to the largest finite one plus one: rounding, not a formula."""
OBJECTIVE_RTOL = 1e-6
"""Largest relative difference of the two solutions' objectives on the condensed QP,
beside :data:`PRIMAL_TOL`'s share."""
PRIMAL_TOL = 1e-6
"""DAQP's primal tolerance. Each solution may leave its rows off by this much, and a row
moved by it moves the objective by its multiplier: an obstacle row's is at most its
slack's weight (the exact penalty), so the two objectives may also differ by this times
the sum of the slack weights. That share matters where the slacks' quadratic weight is
the regularisation alone (1e-5) and their weights sum to thousands: on the big centre
obstacle two exact solutions of one QP differ by 9e-4 in an objective of 195."""
VIOLATION_TOL = 1e-5
"""Largest row violation of the compiled step's solution (DAQP's tolerance is 1e-6)."""
SETUP_FLAGS: dict[int, str] = {
    -105: "the condensed Hessian is not positive definite",
    -107: "a non-finite solution",
    -100: "the casadi wheel's DAQP workspace does not match its header (built with other options)",
    -101: "out of memory",
}
"""The step's own exit flags beside DAQP's."""

_D = ctypes.POINTER(ctypes.c_double)
_I = ctypes.POINTER(ctypes.c_int)
_OFFSETS = ("E", "Eu", "b", "Agx", "Gs", "coef", "upper", "lower", "Pxx", "Puu", "q")
_PATTERNS = ("e", "b", "a", "s", "p")
_WORK = ("R", "H", "f", "L", "Linv", "Lt", "PMX", "AMX", "Hd", "fd", "Ad", "bu", "bl", "x", "lam")


class _Scatter(ctypes.Structure):
    _fields_ = [
        ("n", ctypes.c_int),
        ("idx", _I),
        ("dest", _I),
        ("sign", _D),
        ("lo", ctypes.c_double),
        ("hi", ctypes.c_double),
    ]


class _Step(ctypes.Structure):
    _fields_ = [
        ("fill", ctypes.c_void_p),
        *((name, ctypes.c_int) for name in ("nu", "ns", "nx", "ng", "T")),
        ("pd_floor", ctypes.c_double),
        ("primal_tol", ctypes.c_double),
        ("iter_limit", ctypes.c_int),
        ("buffer", _D),
        ("scatter", _Scatter * len(compiled_fill.SOURCES)),
        *((f"o_{name}", ctypes.c_int) for name in _OFFSETS),
        *((f"{name}_{part}", _I) for name in _PATTERNS for part in ("ptr", "col")),
        ("g_extent", _I),
        ("shift", _I),
        *((name, _D) for name in ("u_lower", "u_upper", "ref_heading", "position_linear")),
        ("nominal", _D),
        *((name, _D) for name in _WORK),
        ("sense", _I),
        ("active", _I),
        ("work", ctypes.c_void_p),
        ("qp", ctypes.c_void_p),
        *((name, _D) for name in ("u", "s", "plan_controls", "plan_states")),
        *((name, ctypes.c_int) for name in ("iterations", "warm_used", "have_active")),
        *((name, ctypes.c_double) for name in ("build_time", "solve_time")),
        *((name, ctypes.c_double) for name in ("max_slack", "first_slack")),
    ]


def casadi_folder() -> Path | None:
    """The installed casadi package's folder; None without casadi."""
    try:
        import casadi
    except ImportError:
        return None
    return Path(casadi.__file__).parent


def toolchain_problem() -> str | None:
    """Why the compiled step cannot be built here (no C compiler, no casadi, no DAQP
    header or library in the casadi folder); None when it can."""
    if ccompile.find_compiler() is None:
        return "no C compiler (set $CC, or install gcc or clang)"
    folder = casadi_folder()
    if folder is None:
        return "casadi is not installed (pip install casadi: its wheel ships DAQP)"
    headers = folder / "include" / "daqp"
    missing = [h for h in DAQP_HEADERS if not (headers / h).exists()]
    if missing:
        return f"the casadi wheel has no DAQP header {missing[0]} in {headers}"
    if not (folder / "libdaqp.so").exists():
        return f"the casadi wheel has no libdaqp.so in {folder}"
    return None


def _library() -> Any:
    """The compiled step library (fill.c then condensed_step.c), built on first use."""
    from importlib.metadata import version

    folder = casadi_folder()
    assert folder is not None
    path, _ = ccompile.compile_shared(
        compiled_fill.C_SOURCE + "\n" + C_SOURCE,
        "mpc_zoo_condensed_step",
        salt=f"casadi {version('casadi')}",
        args=(
            "-O3",
            f"-DMAX_GATHERS={compiled_fill.MAX_GATHERS}",
            f"-I{folder / 'include' / 'daqp'}",
            f"-L{folder}",
            "-ldaqp",
            f"-Wl,-rpath,{folder}",
            "-lm",
        ),
    )
    lib = ctypes.CDLL(str(path))
    for name in ("mpc_zoo_condensed_setup", "mpc_zoo_condensed_step"):
        getattr(lib, name).restype = ctypes.c_int
    lib.mpc_zoo_condensed_setup.argtypes = [ctypes.c_void_p]
    lib.mpc_zoo_condensed_step.argtypes = [ctypes.c_void_p, ctypes.c_int]
    lib.mpc_zoo_condensed_free.argtypes = [ctypes.c_void_p]
    lib.mpc_zoo_condensed_free.restype = None
    return lib


def _csr(pattern: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Row pointers and columns of a boolean pattern's entries (int32)."""
    rows, cols = np.nonzero(pattern)
    ptr = np.zeros(pattern.shape[0] + 1, dtype=np.int32)
    np.cumsum(np.bincount(rows, minlength=pattern.shape[0]), out=ptr[1:])
    return ptr, cols.astype(np.int32)


def _control_extent(patterns: dict[str, np.ndarray], e_pattern: np.ndarray) -> np.ndarray:
    """Per row of ``G_u = A_gx M``: one past its last control that can be non-zero (the
    states' dependence on the controls, ``M = E^{-1} (-E_u)``, propagated through E's
    lower triangle row by row)."""
    depends = patterns["b"].copy()
    for r in range(depends.shape[0]):
        for c in np.flatnonzero(e_pattern[r, :r]):
            depends[r] |= depends[c]
    rows = (patterns["a"].astype(int) @ depends.astype(int)) > 0
    last = np.where(rows.any(axis=1), rows.shape[1] - np.argmax(rows[:, ::-1], axis=1), 0)
    return np.ascontiguousarray(last, dtype=np.int32)


def _scatters(
    c: Condenser,
) -> list[tuple[str, np.ndarray, np.ndarray, np.ndarray, float, float]]:
    """Per source of the fill's values (:data:`compiled_fill.SOURCES` order), the
    condenser's gathers restricted to their structural entries: (source, source index,
    offset in the condenser's buffer, sign, clip below, clip above)."""
    base = c.buffer.ctypes.data
    found: dict[str, tuple[str, np.ndarray, np.ndarray, np.ndarray, float, float]] = {}
    for block in c.blocks:
        start = (block.dest.ctypes.data - base) // c.buffer.itemsize
        keep = np.flatnonzero(np.asarray(block.sign) != 0)
        found[block.source] = (
            block.source,
            np.ascontiguousarray(block.index[keep], dtype=np.int32),
            np.ascontiguousarray(start + keep, dtype=np.int32),
            np.ascontiguousarray(np.asarray(block.sign, dtype=float)[keep]),
            float(block.lower),
            float(block.upper),
        )
    empty = (np.zeros(0, dtype=np.int32), np.zeros(0, dtype=np.int32), np.zeros(0))
    return [found.get(name, (name, *empty, -math.inf, math.inf)) for name in compiled_fill.SOURCES]


class CondensedStep:
    """The compiled step bound to one controller's compiled fill and condensed-daqp
    backend (its condenser's blocks are what the fill's gathers write)."""

    def __init__(
        self,
        library: Any,
        fill: CompiledFill,
        backend: CondensedDAQPBackend,
        problem: CECProblem,
    ) -> None:
        c = backend.condenser
        if "Gu" in c.views:
            raise ValueError("the compiled step needs a CEC QP without control rows in G")
        self._lib = library
        self.fill = fill
        nu, ns, nx, ng, T = c.n_u, c.n_s, c.n_x, c.n_g, problem.horizon
        n, m = ns + nu, c.n_constraints
        st = _Step()
        # fill.c's struct for the QP's values, the same arrays, without the backend's
        # gathers: the step writes only the blocks' structural entries itself
        self._values = compiled_fill._Fill()
        ctypes.pointer(self._values)[0] = fill._struct
        self._values.n_gather = 0
        st.fill = ctypes.addressof(self._values)
        st.nu, st.ns, st.nx, st.ng, st.T = nu, ns, nx, ng, T
        st.pd_floor = c.pd_floor
        # DAQP measures feasibility on its rows normalised in its own variables, where a
        # slack's column is scaled by 1/sqrt(h_s): the tolerance is tightened by
        # sqrt(h_s) so that it holds on the rows as the QP writes them (the casadi
        # wheel's DAQP stops at the looser one otherwise).
        st.primal_tol = backend.tol * min(1.0, math.sqrt(c.pd_floor))
        st.iter_limit = backend.max_iter
        buffer = c.buffer
        st.buffer = _pointer(buffer, _D, np.float64)
        self._keep: list[Any] = [fill, buffer]
        for name in _OFFSETS:
            setattr(st, f"o_{name}", int(c.offsets[name]))
        for k, (_, idx, dest, sign, lo, hi) in enumerate(_scatters(c)):
            sc = st.scatter[k]
            sc.n = idx.size
            sc.idx, sc.dest = _pointer(idx, _I, np.int32), _pointer(dest, _I, np.int32)
            sc.sign = _pointer(sign, _D, np.float64)
            sc.lo, sc.hi = lo, hi
            self._keep += [idx, dest, sign]
        patterns = {
            "e": np.tril(c.pattern("E"), -1),
            "b": c.pattern("Eu"),
            "a": c.pattern("Agx"),
            "s": c.pattern("Gs"),
            "p": c.pattern("Pxx"),
        }
        ints: dict[str, np.ndarray] = {}
        for name, pattern in patterns.items():
            ints[f"{name}_ptr"], ints[f"{name}_col"] = _csr(pattern)
        ints["g_extent"] = _control_extent(patterns, c.pattern("E"))
        ints["shift"] = np.ascontiguousarray(c.constraint_shift, dtype=np.int32)
        for name, iarray in ints.items():
            setattr(st, name, _pointer(iarray, _I, np.int32))
        self._u_lower = np.ascontiguousarray(problem.u_lower, dtype=float)
        self._u_upper = np.ascontiguousarray(problem.u_upper, dtype=float)
        st.u_lower = _pointer(self._u_lower, _D, np.float64)
        st.u_upper = _pointer(self._u_upper, _D, np.float64)
        st.nominal = _pointer(fill.controls, _D, np.float64)
        sizes = {
            "R": nx * (nu + 1),
            "H": nu * nu,
            "f": nu,
            "L": nu * nu,
            "Linv": nu * nu,
            "Lt": nu * nu,
            "PMX": nx * (nu + 1),
            "AMX": ng * (nu + 1),
            "Hd": n * n,
            "fd": n,
            "Ad": (nu + ng) * n,
            "bu": m,
            "bl": m,
            "x": n,
            "lam": m,
        }
        work = {name: np.zeros(size) for name, size in sizes.items()}
        for name, array in work.items():
            setattr(st, name, _pointer(array, _D, np.float64))
        self._sense = np.zeros(m, dtype=np.int32)
        self._active = np.zeros(m, dtype=np.int32)
        st.sense = _pointer(self._sense, _I, np.int32)
        st.active = _pointer(self._active, _I, np.int32)
        self.u = np.zeros(nu)
        self.s = np.zeros(ns)
        self.plan_controls = np.zeros((T, 2))
        self.plan_states = np.zeros((T + 1, 3))
        for name in ("u", "s", "plan_controls", "plan_states"):
            setattr(st, name, _pointer(getattr(self, name), _D, np.float64))
        self._keep += [*ints.values(), *work.values()]
        self._work = work
        self._sizes = (nu, ns)
        self._struct = st
        self._ref = ctypes.byref(st)

    def setup(self, t: int, x: FloatArray, controls: FloatArray) -> int:
        """Set DAQP up on the QP about ``controls`` from ``x`` at step ``t``; the flag
        (> 0 done; see :data:`SETUP_FLAGS` and DAQP's exit flags)."""
        self.fill.fill(t, x, None, controls)
        return int(self._lib.mpc_zoo_condensed_setup(self._ref))

    def step(self, t: int, x: FloatArray, shift: int, controls: FloatArray | None = None) -> int:
        """One step from ``x`` at step ``t`` about the last plan shifted by ``shift``
        steps (``shift >= 0``) or about ``controls`` (``shift < 0``), warm-started from
        the last solve's active set when there is one; DAQP's exit flag (> 0 solved) or
        one of :data:`SETUP_FLAGS`."""
        st = self._struct
        st.ref_heading, st.position_linear = self.fill.step_inputs(t, x, shift, controls)
        return int(self._lib.mpc_zoo_condensed_step(self._ref, shift))

    def reset(self) -> None:
        """The next step starts cold."""
        self._struct.have_active = 0

    @property
    def iterations(self) -> int:
        return int(self._struct.iterations)

    @property
    def warm_used(self) -> bool:
        """Whether the last step's solve kept its warm start."""
        return bool(self._struct.warm_used)

    @property
    def build_time(self) -> float:
        """Seconds of the last step outside DAQP's solve (fill, condensing, plan)."""
        return float(self._struct.build_time)

    @property
    def solve_time(self) -> float:
        """Seconds of the last step's DAQP solves."""
        return float(self._struct.solve_time)

    def condensed(self) -> dict[str, FloatArray]:
        """The last step's condensed QP as the C code wrote it: ``H`` (nu, nu), ``f``
        (nu), and DAQP's row sides ``upper``, ``lower`` (ns + nu + ng; the bounds' scaled
        by their coefficients, the general rows' shifted), copies."""
        nu, _ = self._sizes
        work = self._work
        return {
            "H": work["H"].reshape(nu, nu).copy(),
            "f": work["f"].copy(),
            "upper": work["bu"].copy(),
            "lower": work["bl"].copy(),
        }

    @property
    def max_slack(self) -> float:
        """The last solution's largest slack (0 when none is positive)."""
        return float(self._struct.max_slack)

    @property
    def first_stage_slack(self) -> float:
        """The last solution's largest slack of the first stage (0 when none is positive)."""
        return float(self._struct.first_slack)

    def __del__(self) -> None:
        lib = getattr(self, "_lib", None)
        if lib is not None:
            lib.mpc_zoo_condensed_free(self._ref)


def _pointer(array: np.ndarray, kind: Any, dtype: Any) -> Any:
    if array.dtype != dtype or not (array.flags.c_contiguous or array.flags.f_contiguous):
        raise ValueError("the compiled step binds contiguous arrays of its own dtype only")
    return array.ctypes.data_as(kind)


def agrees(
    step: CondensedStep, backend: CondensedDAQPBackend, problem: CECProblem, samples: int = 16
) -> bool:
    """Whether the compiled step solves the numpy path's QP (the compiled fill, then
    :class:`~mpc_zoo.controllers.qp.condense.Condenser` and
    :class:`~mpc_zoo.controllers.qp.backends.condensed_daqp.CondensedDAQPBackend`, both
    cold) on ``samples`` QPs about the proportional-law guess from perturbed states with
    perturbed controls: the same condensed QP to rounding (:data:`DATA_RTOL`), both
    solved or both not, and a solution as good as the numpy path's, to the solver's
    tolerance (:data:`OBJECTIVE_RTOL`, :data:`PRIMAL_TOL`, :data:`VIOLATION_TOL`). Two
    exact active-set solutions of an ill-conditioned condensed QP may differ by more
    than that tolerance in the controls: the objective and the rows are what both meet."""
    rng = np.random.default_rng(20261220)
    base = problem.problem.x0_array
    fill = step.fill
    condenser = backend.condenser
    for _ in range(samples):
        t = int(rng.integers(0, 1000))
        x = base + rng.normal(0.0, [1.0, 1.0, 3.0])
        controls = problem.feasible_guess(t, x).controls
        controls = np.clip(
            controls + rng.normal(0.0, 0.2, controls.shape), problem.u_lower, problem.u_upper
        )
        step.reset()
        flag = step.step(t, x, -1, controls)
        fill.fill(t, x, None, controls)
        dense = condenser.condense()
        qp = {name: np.array(getattr(dense, name)) for name in _DENSE_FIELDS}
        got = step.condensed()
        for name, want in (("H", qp["H_uu"]), ("f", qp["f_u"]), ("upper", qp["upper"])):
            if not _close(got[name], want):
                return False
        if not _close(got["lower"], qp["lower"]):
            return False
        fill.fill(t, x, None, controls)
        backend.reset()
        # the fill has written every block the backend reads, its linear terms included
        result = backend.solve_bound(np.empty(0))
        if (flag > 0) != result.ok:
            return False
        if not result.ok or result.x is None:
            continue
        mine = _quality(qp, step.u, step.s)
        theirs = _quality(qp, result.x[condenser.u_index], result.x[condenser.s_index])
        if not mine[1] <= VIOLATION_TOL:
            return False
        allowed = OBJECTIVE_RTOL * (1.0 + abs(theirs[0])) + PRIMAL_TOL * float(
            np.sum(np.abs(qp["f_s"]))
        )
        if not abs(mine[0] - theirs[0]) <= allowed:
            return False
    step.reset()
    backend.reset()
    return True


_DENSE_FIELDS = ("H_uu", "f_u", "h_s", "f_s", "G_u", "G_s", "upper", "lower")


def _close(got: FloatArray, want: FloatArray) -> bool:
    scale = 1.0 + float(np.max(np.abs(np.where(np.abs(want) < 1e29, want, 0.0)), initial=0.0))
    return bool(np.max(np.abs(got - want), initial=0.0) <= DATA_RTOL * scale)


def _quality(qp: dict[str, np.ndarray], u: FloatArray, s: FloatArray) -> tuple[float, float]:
    """The condensed QP's objective at ``(u, s)`` and its largest row violation."""
    value = 0.5 * u @ qp["H_uu"] @ u + qp["f_u"] @ u
    value += 0.5 * (qp["h_s"] * s) @ s + qp["f_s"] @ s
    rows = np.concatenate([s, u, qp["G_u"] @ u + qp["G_s"] @ s])
    violation = np.maximum(rows - qp["upper"], qp["lower"] - rows)
    return float(value), float(np.max(violation, initial=0.0))


def condensed_step(
    fill: CompiledFill | None, backend: CondensedDAQPBackend, problem: CECProblem
) -> tuple[CondensedStep | None, str]:
    """The compiled step for a controller's compiled fill and backend, set up on the
    representative QP (the proportional-law guess from the start), and "" ; or None and
    the reason it cannot be used here."""
    reason = toolchain_problem()
    if reason is not None:
        return None, reason
    if fill is None:
        return None, "the compiled fill is not available for this problem"
    try:
        library = _library()
    except (ccompile.CompileError, OSError) as exc:
        return None, f"the compiled step did not build: {exc}"
    step = CondensedStep(library, fill, backend, problem)
    x0 = problem.problem.x0_array
    flag = step.setup(0, x0, problem.feasible_guess(0, x0).controls)
    if flag <= 0:
        return None, f"DAQP's set-up failed: {SETUP_FLAGS.get(flag, f'exit flag {flag}')}"
    if not agrees(step, backend, problem):
        return None, "the compiled step's QPs or solutions differ from the numpy path's"
    return step, ""
