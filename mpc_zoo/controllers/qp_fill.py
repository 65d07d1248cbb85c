"""The sparse QP's per-step numbers in compiled C: rollout, linearisation, fill, gathers.

:class:`mpc_zoo.controllers.sqp._QPFill` translates a
:class:`~mpc_zoo.cec_problem.LinearisedQP` into the QP's value arrays with numpy, and the
backend then gathers those into its own CSC data arrays: about twenty small numpy calls
and as many temporaries per step, more time than OSQP's warm-started solve. Here one C
function does the same work in place: from the measured state and the nominal controls
it rolls out the nominal states, linearises the dynamics, the heading residual and the
obstacle half-spaces (with fixed margins, or the default preset's rows: the heading
room's gradient, the base-margin rows, x_1's rows on its ray, the slack caps and the
bound on v_0), writes every value into the same value arrays (triplet order, so
that SQP's merit and model values read them unchanged), and then runs the gathers the
backend asked for (:class:`mpc_zoo.controllers.qp_backends.Gather`) straight into the
solver's own buffers.

The C code repeats numpy's floating-point operations one by one, in the same order, so
the numbers are the same to the last bit (a one-ulp change moves a 240-step closed loop
visibly): numpy's batched ``matmul`` of the 3x3 Jacobians is a fused multiply-add chain
(``fma``), so is its ``(m, 2) @ (2,)`` (one product, then a fused one: BLAS's kernel),
``einsum`` over two terms a plain product sum, ``cos``/``sin``/``hypot`` the C
library's. Whether numpy's kernels fuse depends on the machine, so
:func:`compiled_fill` checks the compiled numbers against the numpy fill bit for bit on
a set of nominals before it is used, and returns None (the numpy path stays) when they
differ. The library is compiled once per machine into the mpc_zoo cache
(:func:`mpc_zoo.controllers.nlp_codegen.compile_source`).
"""

from __future__ import annotations

import ctypes
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from mpc_zoo.controllers import nlp_codegen
from mpc_zoo.model import FloatArray

if TYPE_CHECKING:
    from mpc_zoo.cec_problem import CECProblem
    from mpc_zoo.controllers.qp_backends import Gather
    from mpc_zoo.controllers.sqp import _QPFill

MAX_GATHERS = 6
SOURCES: tuple[str, ...] = ("P", "A", "q", "lu")
"""What a gather reads: P's or A's values, q, or l and u side by side (l then u)."""

C_SOURCE = r"""
#include <math.h>

typedef struct {
    int src, n;
    const int *idx;
    const double *sign;
    double lo, hi;
    double *dest;
} Gather;

typedef struct {
    int T, n_obs, na, nb, m, n_gather;
    double dt, sqrt_q;
    const int *a_rc, *b_rc;            /* (row, col) of A's and B's structural entries */
    const double *x0;                  /* the measured state (3) */
    double *states;                    /* nominal x_0..x_T (T+1, 3) */
    const double *controls;            /* nominal u_0..u_{T-1} (T, 2) */
    const double *ref_heading;         /* alpha_{t+1}..alpha_{t+T} (T) */
    const double *position_linear;     /* (T, 2) */
    const double *map_lower, *map_upper;   /* the map shrunk by its margin (2) */
    const double *centers;             /* (n_obs, 2) */
    const double *inflated;            /* radius + margin (T, n_obs) */
    const double *cw2;                 /* 2 w_i (T) */
    double *P, *A, *q, *lu;            /* the QP's value arrays; lu = (l, u) */
    const int *dyn_rows, *obs_rows, *map_rows, *pos_q, *theta_q;
    int A_dyn, B_dyn, A_obs, P_theta;  /* slice starts in A's and P's values */
    /* mode 1 (the default preset): heading-aware margins linearised in each obstacle row,
       base-margin rows, x_1's rows on its ray, capped slacks and the bound on v_0 */
    int mode, A_obs_base, first_speed_row;
    double rm2, two_ts, turn_steps, v_upper;
    const double *stage_margins;       /* (T) */
    const double *radii;               /* (n_obs) */
    const int *base_rows, *slack_rows; /* (T, n_obs) */
    int entry_rows;                    /* settings.first_stage_entry */
    Gather gathers[MAX_GATHERS];
} Fill;

/* numpy's (m, 2) @ (2,) on this machine's BLAS kernel: one product, then a fused one */
static double dot2(double a0, double a1, double x0, double x1) { return fma(a0, x0, a1 * x1); }

/* cec.ray_halfspaces for one circle: 1 and the row where defined, else 0 */
static int ray_row(const double *x, double c0, double c1, double radius, double *n0,
                   double *n1, double *b)
{
    const double h0 = cos(x[2]), h1 = sin(x[2]);
    const double d0 = x[0] - c0, d1 = x[1] - c1;
    const double along = dot2(d0, d1, h0, h1);
    const double gap = (d0 * d0 + d1 * d1) - radius * radius;
    const double disc = along * along - gap;
    const int enters = along < 0.0 && disc > 0.0;
    const double entry = -along - sqrt(disc > 0.0 ? disc : 0.0);
    const double away = -along > 0.0 ? -along : 0.0;
    const double reach = enters ? entry : away;
    const double t0 = d0 + reach * h0, t1 = d1 + reach * h1;
    const double length = hypot(t0, t1);
    if (!(gap > 0.0 && length > 1e-12)) return 0;
    *n0 = t0 / length;
    *n1 = t1 / length;
    double off = *n0 * c0;
    off = off + *n1 * c1;
    *b = off + radius;
    return 1;
}

/* cec.ray_entries for one circle: 1 and the distance along the ray, else 0 */
static int ray_entry(const double *x, double c0, double c1, double r, double *entry)
{
    const double h0 = cos(x[2]), h1 = sin(x[2]);
    const double d0 = x[0] - c0, d1 = x[1] - c1;
    const double along = dot2(d0, d1, h0, h1);
    const double gap = (d0 * d0 + d1 * d1) - r * r;
    const double disc = along * along - gap;
    if (!(along < 0.0 && disc > 0.0 && gap > 0.0)) return 0;
    *entry = -along - sqrt(disc);
    return 1;
}

/* CECProblem.first_speed_limit */
static double speed_limit(const Fill *f)
{
    double best = INFINITY, entry;
    for (int j = 0; j < f->n_obs; ++j)
        if (ray_entry(f->x0, f->centers[2 * j], f->centers[2 * j + 1], f->radii[j], &entry)
            && entry < best)
            best = entry;
    return best / f->dt;
}

static double maximum(double a, double b) { return (a >= b || isnan(a)) ? a : b; }

/* MarginModel.state_margins and state_margin_gradients at stage i for a state with
   heading (c, s) whose direction to the centre is (w0, w1), at distance dist */
typedef struct { double margin, d_heading, dp0, dp1; } Room;

static Room heading_room(const Fill *f, int i, double w0, double w1, double dist, double c,
                         double s)
{
    Room out;
    const double distance = maximum(dist, 1e-9);
    const double facing = (c * w0 + s * w1) / distance;
    const double toward = 0.5 * (facing + fabs(facing));
    const double room = f->turn_steps * toward * toward;
    const double m0 = f->stage_margins[i];
    out.margin = sqrt(m0 * m0 + f->rm2 * room);
    const double e0 = w0 / distance, e1 = w1 / distance;
    const double facing2 = c * e0 + s * e1;
    const double d_room = f->two_ts * maximum(facing2, 0.0);
    const double scale = f->rm2 * d_room / (2.0 * out.margin);
    out.d_heading = scale * (-s * e0 + c * e1);
    out.dp0 = -scale * (c - facing2 * e0) / distance;
    out.dp1 = -scale * (s - facing2 * e1) / distance;
    return out;
}

/* the obstacle rows of stage i, mode 1 (CECProblem.linearise under the default) */
static void heading_rows(const Fill *f, int i, double *l, double *u)
{
    const int no = f->n_obs;
    const double *xn = f->states + 3 * (i + 1);
    const double c = cos(xn[2]), s = sin(xn[2]);
    for (int j = 0; j < no; ++j) {
        const double cx = f->centers[2 * j], cy = f->centers[2 * j + 1], r = f->radii[j];
        const double base_inflated = f->inflated[no * i + j];
        /* cec.obstacle_halfspaces' offset from the centre; its negation (exact) is
           MarginModel's direction to the centre, of the same length */
        const double d0 = xn[0] - cx, d1 = xn[1] - cy;
        const double dist = hypot(d0, d1);
        const Room room = heading_room(f, i, -d0, -d1, dist, c, s);
        const double margin = room.margin;
        /* cec.obstacle_halfspaces at the heading-aware and at the base margin */
        double n0 = 1.0, n1 = 0.0;
        if (dist > 1e-9) { n0 = d0 / dist; n1 = d1 / dist; }
        double b = n0 * cx;
        b = b + n1 * cy;
        double bb = b + base_inflated;
        b = b + (r + margin);
        double nb0 = n0, nb1 = n1;
        /* the margin's gradient: n' p - dM/dp' p - dM/dth th >= ... */
        n0 = n0 - room.dp0;
        n1 = n1 - room.dp1;
        double hc = -room.d_heading;
        b = b - ((room.dp0 * xn[0] + room.dp1 * xn[1]) + room.d_heading * xn[2]);
        if (i == 0) {
            double rn0, rn1, rb, entry;
            if (ray_row(f->x0, cx, cy, r + margin, &rn0, &rn1, &rb)) {
                n0 = rn0;
                n1 = rn1;
                b = rb + hc * xn[2];
            }
            if (ray_row(f->x0, cx, cy, base_inflated, &rn0, &rn1, &rb)) {
                nb0 = rn0;
                nb1 = rn1;
                bb = rb;
            }
            /* CECProblem._entry_rows */
            if (f->entry_rows && ray_entry(f->x0, cx, cy, r, &entry)) {
                const double px = f->x0[0] + entry * cos(f->x0[2]);
                const double py = f->x0[1] + entry * sin(f->x0[2]);
                const double e0 = px - cx, e1 = py - cy;
                const double length = hypot(e0, e1);
                const double en0 = e0 / length, en1 = e1 / length;
                double offset = en0 * cx;
                offset = offset + en1 * cy;
                const double g0 = f->x0[0] - cx, g1 = f->x0[1] - cy;
                const double gap = g0 * g0 + g1 * g1;
                if (gap - base_inflated * base_inflated <= 0.0) {
                    nb0 = en0;
                    nb1 = en1;
                    bb = offset + base_inflated;
                }
                if (gap - (r + margin) * (r + margin) <= 0.0) {
                    const Room at = heading_room(f, 0, cx - px, cy - py, length, c, s);
                    n0 = en0;
                    n1 = en1;
                    hc = -at.d_heading;
                    b = (offset + (r + at.margin)) - at.d_heading * xn[2];
                }
            }
        }
        /* CECProblem.slack_caps of both rows, at the base margin */
        const double margin_b = base_inflated - r;
        const double cap_b = maximum(margin_b, bb - dot2(nb0, nb1, f->x0[0], f->x0[1]));
        const double here = dot2(n0, n1, f->x0[0], f->x0[1]) + hc * xn[2];
        const double cap_g = maximum(margin_b, b - here);
        const int k = no * i + j;
        f->A[f->A_obs + 3 * k] = n0;
        f->A[f->A_obs + 3 * k + 1] = n1;
        f->A[f->A_obs + 3 * k + 2] = hc;
        f->A[f->A_obs_base + 2 * k] = nb0;
        f->A[f->A_obs_base + 2 * k + 1] = nb1;
        l[f->obs_rows[k]] = b;
        l[f->base_rows[k]] = bb;
        u[f->slack_rows[k]] = maximum(cap_b, cap_g);
    }
}

void mpc_zoo_rollout(int T, double dt, const double *x, const double *u, double *out)
{
    double px = x[0], py = x[1], th = x[2];
    out[0] = px; out[1] = py; out[2] = th;
    for (int i = 0; i < T; ++i) {
        double v = u[2 * i], omega = u[2 * i + 1];
        double npx = px + dt * (v * cos(th));
        double npy = py + dt * (v * sin(th));
        double nth = th + dt * omega;
        px = npx; py = npy; th = nth;
        out[3 * i + 3] = px; out[3 * i + 4] = py; out[3 * i + 5] = th;
    }
}

void mpc_zoo_fill(const Fill *f, int rollout)
{
    const int T = f->T, no = f->n_obs, m = f->m;
    const double dt = f->dt;
    double *l = f->lu, *u = f->lu + m;
    if (rollout) mpc_zoo_rollout(T, dt, f->x0, f->controls, f->states);
    for (int i = 0; i < T; ++i) {
        const double *xb = f->states + 3 * i;
        const double v = f->controls[2 * i], omega = f->controls[2 * i + 1];
        const double c = cos(xb[2]), s = sin(xb[2]);
        /* mpc_zoo.model.jacobians */
        double Aj[9] = {1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0};
        Aj[2] = -dt * v * s;
        Aj[5] = dt * v * c;
        double Bj[6] = {0.0, 0.0, 0.0, 0.0, 0.0, 0.0};
        Bj[0] = dt * c;
        Bj[2] = dt * s;
        Bj[5] = dt;
        /* mpc_zoo.model.step, then offsets = next - A xb - B u (numpy's matmul: fma) */
        const double next[3] = {xb[0] + dt * (v * cos(xb[2])), xb[1] + dt * (v * sin(xb[2])),
                                xb[2] + dt * omega};
        for (int r = 0; r < 3; ++r) {
            double ax = Aj[3 * r] * xb[0];
            ax = fma(Aj[3 * r + 1], xb[1], ax);
            ax = fma(Aj[3 * r + 2], xb[2], ax);
            double bu = Bj[2 * r] * v;
            bu = fma(Bj[2 * r + 1], omega, bu);
            double offset = (next[r] - ax) - bu;
            const int row = f->dyn_rows[3 * i + r];
            if (i == 0) {
                const double *x0 = f->x0;
                double a0 = Aj[3 * r] * x0[0];
                a0 = fma(Aj[3 * r + 1], x0[1], a0);
                a0 = fma(Aj[3 * r + 2], x0[2], a0);
                offset += a0;
            }
            l[row] = offset;
            u[row] = offset;
        }
        if (i > 0)
            for (int k = 0; k < f->na; ++k)
                f->A[f->A_dyn + (i - 1) * f->na + k] = -Aj[3 * f->a_rc[2 * k] + f->a_rc[2 * k + 1]];
        for (int k = 0; k < f->nb; ++k)
            f->A[f->B_dyn + i * f->nb + k] = -Bj[2 * f->b_rc[2 * k] + f->b_rc[2 * k + 1]];
        /* the predicted state x_{i+1}: map rows, obstacle half-spaces, heading, positions */
        const double *xn = f->states + 3 * (i + 1);
        for (int k = 0; k < 2; ++k) {
            const int row = f->map_rows[2 * i + k];
            const double p = f->x0[k];
            l[row] = f->map_lower[k] <= p ? f->map_lower[k] : p;
            u[row] = f->map_upper[k] >= p ? f->map_upper[k] : p;
            f->q[f->pos_q[2 * i + k]] = f->position_linear[2 * i + k];
        }
        if (f->mode == 1) heading_rows(f, i, l, u);
        else for (int j = 0; j < no; ++j) {
            const double d0 = xn[0] - f->centers[2 * j], d1 = xn[1] - f->centers[2 * j + 1];
            const double dist = hypot(d0, d1);
            double n0 = 1.0, n1 = 0.0;
            if (dist > 1e-9) { n0 = d0 / dist; n1 = d1 / dist; }
            double b = n0 * f->centers[2 * j];
            b = b + n1 * f->centers[2 * j + 1];
            b = b + f->inflated[no * i + j];
            f->A[f->A_obs + 2 * (no * i + j)] = n0;
            f->A[f->A_obs + 2 * (no * i + j) + 1] = n1;
            l[f->obs_rows[no * i + j]] = b;
        }
        const double err = xn[2] - f->ref_heading[i];
        const double rho = f->sqrt_q * (1.0 - cos(err));
        const double jac = f->sqrt_q * sin(err);
        const double cw2 = f->cw2[i];
        f->P[f->P_theta + i] = cw2 * jac * jac;
        f->q[f->theta_q[i]] = cw2 * jac * (rho - jac * xn[2]);
    }
    if (f->mode == 1) {
        const double limit = speed_limit(f);
        u[f->first_speed_row] = limit < f->v_upper ? limit : f->v_upper;
    }
    for (int g = 0; g < f->n_gather; ++g) {
        const Gather *G = &f->gathers[g];
        const double *src = G->src == 0 ? f->P : G->src == 1 ? f->A : G->src == 2 ? f->q : f->lu;
        for (int k = 0; k < G->n; ++k) {
            double value = src[G->idx[k]];
            if (G->sign) value = G->sign[k] * value;
            if (value < G->lo) value = G->lo;
            if (value > G->hi) value = G->hi;
            G->dest[k] = value;
        }
    }
}
""".replace("MAX_GATHERS", str(MAX_GATHERS))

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
    compiler = nlp_codegen.find_compiler()
    if compiler is None:
        return None
    try:
        path, _ = nlp_codegen.compile_source(C_SOURCE, "mpc_zoo_qp_fill", compiler, "", ("-lm",))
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
    except (nlp_codegen.CompileError, OSError):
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
    """The compiled twin of :meth:`_QPFill.fill` bound to one ``_QPFill``'s arrays and
    to the buffers of a backend's gathers. Per step: :meth:`fill` copies the nominal
    controls, the measured state and the reference's terms into its bound buffers
    and makes one C call."""

    def __init__(
        self, library: _Library, qp: _QPFill, problem: CECProblem, gathers: list[Gather]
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
    """Whether the obstacle rows are fixed-margin tangents (``tuned-sigma`` and the like):
    no heading room, no hard obstacles, no ray rows."""
    settings = problem.settings
    return not (
        problem.margin_model.heading_aware or settings.hard_obstacles or settings.exact_first_stage
    )


def default_rows(problem: CECProblem) -> bool:
    """Whether the obstacle rows are the default preset's: the heading room linearised
    (with base-margin rows), x_1's rows on its ray, capped slacks and the bound on v_0."""
    settings = problem.settings
    return bool(
        problem.n_obstacles
        and problem.linearised_heading_room
        and settings.hard_obstacles
        and settings.exact_first_stage
    )


def compiled_fill(qp: _QPFill, problem: CECProblem, gathers: list[Gather]) -> CompiledFill | None:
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


def agrees(fill: CompiledFill, qp: _QPFill, problem: CECProblem, samples: int = 36) -> bool:
    """Whether the compiled fill writes exactly (bit for bit) the numpy fill's values,
    its gathers included, on ``samples`` nominals: the proportional-law guess from
    perturbed states at spread-out steps with perturbed controls, some with a nominal
    point at an obstacle's centre, a third from states around an obstacle (inside its
    margin, and inside it, some heading into it), half given and half rolled out. The
    compiled fill runs first, so a value it failed to write would still hold the last
    sample's."""
    from mpc_zoo.cec_problem import Nominal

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
