/* The sparse QP's per-step numbers: rollout, linearisation, fill and gathers, in place.

   The compiled twin of mpc_zoo.controllers.qp.fill.QPFill (loaded by
   mpc_zoo.controllers.qp.compiled_fill, which binds the Fill struct below with ctypes):
   every floating-point operation repeats numpy's, one by one and in the same order, so
   that the numbers are the same to the last bit. MAX_GATHERS comes from the compile
   command line (compiled_fill.MAX_GATHERS), so that the struct has one size on both
   sides. */

#ifndef MAX_GATHERS
#error "compile with -DMAX_GATHERS=<n>, compiled_fill.MAX_GATHERS"
#endif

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
