"""The real-time iteration on HPIPM as one compiled call (``hpipm_step.c``), HPIPM's C API.

``rti-hpipm`` reaches HPIPM through CasADi's conic plugin, which allocates HPIPM's
workspace at every call, needs a fresh evaluation buffer per solve, and leaves numpy
gathers and scatters around it. Here one C function does the whole step from the
measured state and the nominal controls: the compiled fill (``fill.c``, whose gathers
write the stage form's arrays of the controller's
:class:`~mpc_zoo.controllers.qp.backends.hpipm.HPIPMBackend`), the gathers of those into
HPIPM's stage arrays (``A, B, b, Q, S, R, q, r``, the boxes, the general rows ``C, D,
lg, ug``), HPIPM's interior point from the last solution shifted by one stage, retried
once in :data:`~mpc_zoo.controllers.qp.backends.hpipm.RETRY_MODE` after the iteration cap
or the minimum step length, then the controls clipped into the box and their rollout.
HPIPM's dims, QP, solution, arguments and workspaces are created once, in one block,
when the step is built. Python copies the state in and the plan out.

The layout is the plugin's (:mod:`mpc_zoo.controllers.qp.stages`), less the stage form's
empty last stage, which CasADi's interface needs and HPIPM does not: every variable boxed
(+-:data:`~mpc_zoo.controllers.qp.backends.hpipm.INFINITY` where the QP has no bound),
the Hessian and linear term halved, each dynamics row divided by minus its coefficient
of ``x_{k+1}``, with the plugin's arithmetic (the index maps of
:mod:`mpc_zoo.controllers.qp.hpipm_layout`). So HPIPM (the library the plugin loads)
solves the plugin's QP: :func:`disagreement` checks that on a set of QPs, cold and
warm-started, before the step is used (:data:`SOLUTION_RTOL`), and :func:`hpipm_step`
returns None with the reason when they differ, as it does without a compiler or
without HPIPM's headers and libraries in the casadi folder (:func:`toolchain_problem`).
"""

from __future__ import annotations

import ctypes
from importlib import resources
from typing import TYPE_CHECKING, Any

import numpy as np

from mpc_zoo.controllers import ccompile
from mpc_zoo.controllers.qp import compiled_fill
from mpc_zoo.controllers.qp.backends.hpipm import INFINITY, RETRY_MODE
from mpc_zoo.controllers.qp.condensed_step import casadi_folder
from mpc_zoo.controllers.qp.hpipm_layout import (
    GATHERS,
    INDEX_MAPS,
    int32,
    stage_layout,
    stage_maps,
    stage_offsets,
)
from mpc_zoo.model import FloatArray

if TYPE_CHECKING:
    from mpc_zoo.cec import CECProblem
    from mpc_zoo.controllers.qp.backends.hpipm import HPIPMBackend
    from mpc_zoo.controllers.qp.compiled_fill import CompiledFill
    from mpc_zoo.controllers.qp.stages import StageForm
    from mpc_zoo.controllers.qp.structure import QPLayout

C_SOURCE: str = (
    resources.files("mpc_zoo.controllers.qp").joinpath("hpipm_step.c").read_text(encoding="utf-8")
)
"""The C code of the step (``hpipm_step.c``), compiled after ``fill.c``."""
HPIPM_HEADERS: tuple[str, ...] = (
    "hpipm_common.h",
    "hpipm_d_ocp_qp.h",
    "hpipm_d_ocp_qp_dim.h",
    "hpipm_d_ocp_qp_ipm.h",
    "hpipm_d_ocp_qp_sol.h",
    "blasfeo_common.h",
)
"""The headers the step includes (directly or through HPIPM's), in ``<casadi>/include``."""
LIBRARIES: tuple[str, ...] = ("libhpipm.so", "libblasfeo.so")
"""The libraries the step links, in the casadi folder."""
MODE_CODES: dict[str, int] = {"speed_abs": 0, "speed": 1, "balance": 2, "robust": 3}
"""HPIPM's ``enum hpipm_mode`` by the backend's mode names."""
SOLUTION_RTOL = 1e-9
"""Largest difference between the compiled step's solution and the plugin's, relative to
the largest entry of the plugin's plus one. The two solve the same data with the same
library, so anything above rounding is a layout error, not a tolerance."""
NO_SETUP = -1
"""The step's status when HPIPM's objects were not created (out of memory)."""

_D = ctypes.POINTER(ctypes.c_double)
_I = ctypes.POINTER(ctypes.c_int)


class _Step(ctypes.Structure):
    _fields_ = [
        ("fill", ctypes.c_void_p),
        *((name, ctypes.c_int) for name in ("N", "T", "n_obs", "n", "na", "nA", "nb")),
        *((name, _I) for name in ("nx", "nu", "ng", "nbx", "nbu", "idxbx", "idxbu", "offsets")),
        ("data", _D),
        *((name, _D) for name in ("h", "a", "g", "lu")),
        ("infinity", ctypes.c_double),
        *((f"n_{name}", ctypes.c_int) for name in ("h", "g", "cd", "ab", "gap", "lin", "box")),
        *((name, _I) for name in GATHERS),
        ("gap_factor", _D),
        *((name, _I) for name in INDEX_MAPS),
        *((name, _D) for name in ("u_lower", "u_upper", "ref_heading", "position_linear")),
        *((name, _D) for name in ("nominal", "w", "guess", "last")),
        *((name, ctypes.c_int) for name in ("mode", "retry_mode", "iter_max", "warm_start")),
        ("tol", ctypes.c_double),
        ("mu0", ctypes.c_double),
        ("hp", ctypes.c_void_p),
        ("plan_controls", _D),
        ("plan_states", _D),
        *(
            (name, ctypes.c_int)
            for name in ("status", "first_status", "retried", "iterations", "have_last")
        ),
        *(
            (name, ctypes.c_double)
            for name in ("build_time", "solve_time", "max_slack", "first_slack")
        ),
    ]


def toolchain_problem() -> str | None:
    """Why the compiled step cannot be built here (no C compiler, no casadi, no HPIPM or
    BLASFEO header or library in the casadi folder); None when it can."""
    if ccompile.find_compiler() is None:
        return "no C compiler (set $CC, or install gcc or clang)"
    folder = casadi_folder()
    if folder is None:
        return "casadi is not installed (pip install casadi: its wheel ships HPIPM)"
    headers = folder / "include"
    missing = [h for h in HPIPM_HEADERS if not (headers / h).exists()]
    if missing:
        return f"the casadi wheel has no HPIPM header {missing[0]} in {headers}"
    for library in LIBRARIES:
        if not (folder / library).exists():
            return f"the casadi wheel has no {library} in {folder}"
    return None


def _library() -> Any:
    """The compiled step library (fill.c then hpipm_step.c), built on first use."""
    from importlib.metadata import version

    folder = casadi_folder()
    assert folder is not None
    path, _ = ccompile.compile_shared(
        compiled_fill.C_SOURCE + "\n" + C_SOURCE,
        "mpc_zoo_hpipm_step",
        salt=f"casadi {version('casadi')}",
        args=(
            "-O3",
            f"-DMAX_GATHERS={compiled_fill.MAX_GATHERS}",
            f"-I{folder / 'include'}",
            f"-L{folder}",
            "-lhpipm",
            "-lblasfeo",
            f"-Wl,-rpath,{folder}",
            "-lm",
        ),
    )
    lib = ctypes.CDLL(str(path))
    for name in ("mpc_zoo_hpipm_setup", "mpc_zoo_hpipm_step"):
        getattr(lib, name).restype = ctypes.c_int
    lib.mpc_zoo_hpipm_setup.argtypes = [ctypes.c_void_p]
    lib.mpc_zoo_hpipm_step.argtypes = [ctypes.c_void_p, ctypes.c_int]
    lib.mpc_zoo_hpipm_free.argtypes = [ctypes.c_void_p]
    lib.mpc_zoo_hpipm_free.restype = None
    return lib


def _sources(fill: CompiledFill) -> dict[str, np.ndarray]:
    """The backend's arrays the fill's gathers write, by source (P, A, q, lu)."""
    found = {gather.source: gather.dest for gather in fill.gathers}
    missing = [s for s in compiled_fill.SOURCES if s not in found]
    if missing:
        raise ValueError(f"the compiled fill has no gather of {missing[0]} into the backend")
    return found


class HPIPMStep:
    """The compiled step bound to one controller's compiled fill, HPIPM backend (whose
    arrays the fill's gathers write) and QP layout."""

    def __init__(
        self,
        library: Any,
        fill: CompiledFill,
        backend: HPIPMBackend,
        problem: CECProblem,
        layout: QPLayout,
    ) -> None:
        self._lib = library
        self.fill = fill
        form = backend.form
        lay = stage_layout(form)
        self.stages = lay
        T, n_obs = problem.horizon, problem.n_obstacles
        st = _Step()
        st.fill = ctypes.addressof(fill._struct)
        st.N, st.T, st.n_obs, st.n, st.na = lay.N, T, n_obs, form.n, form.na
        st.nA, st.nb = form.A_src.size, form.box_k.size
        self._keep: list[Any] = [fill]
        dims = {name: int32(getattr(lay, name)) for name in ("nx", "nu", "ng", "nbx", "nbu")}
        for name in ("idxbx", "idxbu"):
            dims[name] = int32([i for stage in getattr(lay, name) for i in stage] or [0])
        offsets, size = stage_offsets(lay)
        dims["offsets"] = int32(offsets)
        for name, iarray in dims.items():
            setattr(st, name, _pointer(iarray, _I, np.int32))
        self.data = np.zeros(size)
        st.data = _pointer(self.data, _D, np.float64)
        sources = _sources(fill)
        for name, source in (("h", "P"), ("a", "A"), ("g", "q"), ("lu", "lu")):
            setattr(st, name, _pointer(sources[source], _D, np.float64))
        st.infinity = INFINITY
        maps = stage_maps(form, layout, lay)
        for name, iarray in maps.items():
            setattr(st, name, _pointer(iarray, _I, np.int32))
        for name, key in (
            ("h", "h_src"),
            ("g", "g_src"),
            ("cd", "cd_src"),
            ("ab", "ab_src"),
            ("gap", "gap_row"),
            ("lin", "lin_row"),
            ("box", "lb_dst"),
        ):
            setattr(st, f"n_{name}", int(maps[key].size))
        self._gap_factor = np.zeros(maps["gap_row"].size)
        st.gap_factor = _pointer(self._gap_factor, _D, np.float64)
        self._u_lower = np.ascontiguousarray(problem.u_lower, dtype=float)
        self._u_upper = np.ascontiguousarray(problem.u_upper, dtype=float)
        st.u_lower = _pointer(self._u_lower, _D, np.float64)
        st.u_upper = _pointer(self._u_upper, _D, np.float64)
        st.nominal = _pointer(fill.controls, _D, np.float64)
        self.w = np.zeros(form.n)
        """The last solve's solution, stage-form order (HPIPM's, also after a failure)."""
        self._guess = np.zeros(form.n)
        self._last = np.zeros(form.n)
        for name, array in (("w", self.w), ("guess", self._guess), ("last", self._last)):
            setattr(st, name, _pointer(array, _D, np.float64))
        st.mode = MODE_CODES[backend.mode]
        st.retry_mode = MODE_CODES[RETRY_MODE]
        st.iter_max = backend.max_iter
        st.warm_start = int(backend.warm_start_primal)
        st.tol = backend.tol
        st.mu0 = backend.mu0
        self.plan_controls = np.zeros((T, 2))
        self.plan_states = np.zeros((T + 1, 3))
        st.plan_controls = _pointer(self.plan_controls, _D, np.float64)
        st.plan_states = _pointer(self.plan_states, _D, np.float64)
        self._keep += [*dims.values(), *maps.values(), *sources.values()]
        self._struct = st
        self._ref = ctypes.byref(st)
        if library.mpc_zoo_hpipm_setup(self._ref) != 0:
            raise MemoryError("HPIPM's objects could not be allocated")

    def step(self, t: int, x: FloatArray, shift: int, controls: FloatArray | None = None) -> int:
        """One step from ``x`` at step ``t`` about the last plan shifted by ``shift``
        steps (``shift >= 0``) or about ``controls`` (``shift < 0``), HPIPM started from
        the last solution shifted by one stage (zero after :meth:`reset`); the status
        (0 solved, else HPIPM's, :data:`~mpc_zoo.controllers.qp.backends.hpipm.STATUSES`)."""
        st = self._struct
        st.ref_heading, st.position_linear = self.fill.step_inputs(t, x, shift, controls)
        return int(self._lib.mpc_zoo_hpipm_step(self._ref, shift))

    def reset(self) -> None:
        """The next step starts from zero (the plugin's start after a reset)."""
        self._struct.have_last = 0

    @property
    def iterations(self) -> int:
        """The last step's HPIPM iterations, the retry's included."""
        return int(self._struct.iterations)

    @property
    def first_status(self) -> int:
        """The last step's status before the retry (its status when there was none)."""
        return int(self._struct.first_status)

    @property
    def retried(self) -> bool:
        """Whether the last step's solve was retried in the retry mode."""
        return bool(self._struct.retried)

    @property
    def build_time(self) -> float:
        """Seconds of the last step outside HPIPM's solves (fill, gathers, plan)."""
        return float(self._struct.build_time)

    @property
    def solve_time(self) -> float:
        """Seconds of the last step's HPIPM solves."""
        return float(self._struct.solve_time)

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
            lib.mpc_zoo_hpipm_free(self._ref)


def _pointer(array: np.ndarray, kind: Any, dtype: Any) -> Any:
    if array.dtype != dtype or not array.flags.c_contiguous:
        raise ValueError("the compiled step binds C-contiguous arrays of its own dtype only")
    return array.ctypes.data_as(kind)


def disagreement(
    step: HPIPMStep, backend: HPIPMBackend, problem: CECProblem, layout: QPLayout, samples: int = 12
) -> str | None:
    """Why the compiled step does not solve the plugin's QPs (None when it does), on
    ``samples`` pairs of QPs: about the proportional-law guess from a perturbed state
    with perturbed controls (both cold), then one step later about that plan shifted
    (both warm-started from the first solution shifted by one stage): the same status,
    and solutions within :data:`SOLUTION_RTOL` of each other."""
    from mpc_zoo.controllers.base import shifted_plan

    rng = np.random.default_rng(20261221)
    base = problem.problem.x0_array
    fill = step.fill
    form = backend.form
    try:
        for k in range(samples):
            t = int(rng.integers(0, 1000))
            x = base + rng.normal(0.0, [1.0, 1.0, 3.0])
            controls = problem.feasible_guess(t, x).controls
            controls = np.clip(
                controls + rng.normal(0.0, 0.2, controls.shape), problem.u_lower, problem.u_upper
            )
            step.reset()
            backend.reset()
            status = step.step(t, x, -1, controls)
            fill.fill(t, x, None, controls)
            result = backend.solve_bound(np.empty(0))
            cause = _compare(step, status, result, form, f"sample {k}, cold")
            if cause is not None:
                return cause
            if result.x is None:  # both failed: no warm start to compare
                continue
            x1 = step.plan_states[1] + rng.normal(0.0, 0.02, 3)
            nominal = shifted_plan(step.plan_controls.copy(), 1)
            assert nominal is not None
            status = step.step(t + 1, x1, 1)
            backend.set_warm_start(result.x[layout.var_shift], None)
            fill.fill(t + 1, x1, None, nominal)
            warm = backend.solve_bound(np.empty(0))
            cause = _compare(step, status, warm, form, f"sample {k}, warm-started")
            if cause is not None:
                return cause
    finally:
        step.reset()
        backend.reset()
    return None


def _compare(step: HPIPMStep, status: int, result: Any, form: StageForm, label: str) -> str | None:
    if (status == 0) != result.ok:
        return f"{label}: the compiled step's status {status}, the plugin's {result.status!r}"
    if not result.ok or result.x is None:
        return None
    theirs = result.x[form.order]
    scale = 1.0 + float(np.max(np.abs(theirs)))
    diff = float(np.max(np.abs(step.w - theirs)))
    if not diff <= SOLUTION_RTOL * scale:
        tolerance = f"tolerance {SOLUTION_RTOL:g} x {scale:.3g}"
        return f"{label}: the solutions differ by {diff:.3g} ({tolerance})"
    return None


def hpipm_step(
    fill: CompiledFill | None, backend: HPIPMBackend, problem: CECProblem, layout: QPLayout
) -> tuple[HPIPMStep | None, str]:
    """The compiled step for a controller's compiled fill, HPIPM backend and layout,
    checked against the plugin (:func:`disagreement`), and "" ; or None and the reason
    it cannot be used here."""
    reason = toolchain_problem()
    if reason is not None:
        return None, reason
    if fill is None:
        return None, "the compiled fill is not available for this problem"
    try:
        library = _library()
    except (ccompile.CompileError, OSError) as exc:
        return None, f"the compiled step did not build: {exc}"
    try:
        step = HPIPMStep(library, fill, backend, problem, layout)
    except (ValueError, MemoryError) as exc:
        return None, str(exc)
    cause = disagreement(step, backend, problem, layout)
    if cause is not None:
        return None, f"the compiled step's solutions differ from the hpipm plugin's ({cause})"
    return step, ""
