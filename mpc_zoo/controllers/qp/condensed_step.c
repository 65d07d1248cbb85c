/* One real-time iteration on the condensed QP in one call: the fill, the condensing, the
   change of variables that makes the Hessian diagonal, DAQP warm-started from the last
   active set moved one stage on, the controls and their rollout.

   Compiled after fill.c (whose Fill struct, mpc_zoo_fill and mpc_zoo_rollout it calls),
   against the DAQP library and headers that the casadi wheel ships; loaded by
   mpc_zoo.controllers.qp.condensed_step, which binds the Step struct below with ctypes.
   The numbers are those of the numpy path (mpc_zoo.controllers.qp.condense and the
   condensed-daqp backend) up to rounding: the products run in another order, so the
   binding compares the two on a set of QPs before it is used.

   Sizes: nu controls, ns slacks, nx states, ng general rows; the dense QP's variables are
   (s, v) with v = L' u and H_uu = L L', its constraints the slacks' bounds (DAQP's simple
   bounds), the controls' bounds as the rows L^{-T} v, then the rows [G_s | G_u L^{-T}].
   The step reads only the structural entries of the condenser's blocks: its own gathers
   write those (the others stay zero, as every fill writes them), and the condensing
   loops over them. */
#include <math.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include "api.h"
#include "auxiliary.h"
#include "utils.h"

typedef struct {
    int n;                     /* entries */
    const int *idx, *dest;     /* source index, offset in the condenser's buffer */
    const double *sign;
    double lo, hi;             /* the clip (the row sides' infinities) */
} Scatter;

typedef struct {
    Fill *fill;                /* fill.c's struct for the QP's values, without gathers */
    int nu, ns, nx, ng, T;
    double pd_floor;           /* the slacks' curvature and the floor of P's diagonal */
    double primal_tol;
    int iter_limit;
    double *buffer;            /* the condenser's buffer */
    Scatter scatter[4];        /* from P, A, q and lu: the blocks' structural entries */
    /* offsets of the condenser's blocks in its buffer */
    int o_E, o_Eu, o_b, o_Agx, o_Gs, o_coef, o_upper, o_lower, o_Pxx, o_Puu, o_q;
    /* structural entries (CSR by row): E's strictly lower part, -E_u, Agx, Gs, Pxx */
    const int *e_ptr, *e_col, *b_ptr, *b_col, *a_ptr, *a_col, *s_ptr, *s_col, *p_ptr, *p_col;
    const int *g_extent;       /* per row of G_u: 1 + its last control that can be non-zero */
    const int *shift;          /* each constraint's index one stage later */
    const double *u_lower, *u_upper;   /* the control box (2) */
    const double *ref_heading, *position_linear;   /* this step's reference terms (T), (T, 2) */
    double *nominal;           /* the fill's nominal controls (T, 2) */
    /* work arrays */
    double *R, *H, *f, *L, *Linv, *Lt, *PMX, *AMX, *Hd, *fd, *Ad, *bu, *bl, *x, *lam;
    int *sense, *active;
    void *work;                /* DAQPWorkspace, allocated by the setup */
    DAQPProblem *qp;
    /* outputs */
    double *u, *s;             /* the QP's controls (nu) and slacks (ns) */
    double *plan_controls;     /* (T, 2), clipped into the box */
    double *plan_states;       /* (T + 1, 3), the rollout of plan_controls */
    int iterations, warm_used, have_active;
    double build_time, solve_time, max_slack, first_slack;
} Step;

static double now(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

/* np.maximum(a, floor): NaN stays NaN */
static double floor_to(double a, double floor) { return (a >= floor || isnan(a)) ? a : floor; }

/* sum_j a[j] b[j] over j < n, four partial sums (a fixed order: the same on every machine) */
static double dot(const double *a, const double *b, int n)
{
    double s0 = 0.0, s1 = 0.0, s2 = 0.0, s3 = 0.0;
    int j = 0;
    for (; j + 4 <= n; j += 4) {
        s0 += a[j] * b[j];
        s1 += a[j + 1] * b[j + 1];
        s2 += a[j + 2] * b[j + 2];
        s3 += a[j + 3] * b[j + 3];
    }
    for (; j < n; ++j) s0 += a[j] * b[j];
    return (s0 + s1) + (s2 + s3);
}

/* out[c] += a * row[c] over c < n */
static void axpy(double a, const double *row, double *out, int n)
{
    for (int c = 0; c < n; ++c) out[c] += a * row[c];
}

/* The blocks' structural entries from the QP's values (the compiled fill's gathers,
   restricted to the entries that are not structural zeros). */
static void scatter(Step *st)
{
    const Fill *f = st->fill;
    const double *sources[4] = {f->P, f->A, f->q, f->lu};
    for (int g = 0; g < 4; ++g) {
        const Scatter *S = &st->scatter[g];
        const double *src = sources[g];
        for (int k = 0; k < S->n; ++k) {
            double value = S->sign[k] * src[S->idx[k]];
            if (value < S->lo) value = S->lo;
            if (value > S->hi) value = S->hi;
            st->buffer[S->dest[k]] = value;
        }
    }
}

/* The dense QP in (u, s) (Condenser.condense), row by row: R = [M | x_b], (nx, nu + 1)
   row-major, from E R = [-E_u | b]; H, f; AMX = A_gx R; DAQP's sides bu, bl. */
static void condense(Step *st)
{
    const int nu = st->nu, ns = st->ns, nx = st->nx, ng = st->ng, w = nu + 1;
    const double *buf = st->buffer;
    const double *E = buf + st->o_E, *Eu = buf + st->o_Eu, *b = buf + st->o_b;
    const double *Pxx = buf + st->o_Pxx, *Puu = buf + st->o_Puu, *q = buf + st->o_q;
    const double *Agx = buf + st->o_Agx;
    for (int r = 0; r < nx; ++r) {
        double *row = st->R + (size_t)r * w;
        memset(row, 0, (size_t)w * sizeof(double));
        for (int k = st->b_ptr[r]; k < st->b_ptr[r + 1]; ++k)
            row[st->b_col[k]] = Eu[(size_t)st->b_col[k] * nx + r];
        row[nu] = b[r];
        for (int k = st->e_ptr[r]; k < st->e_ptr[r + 1]; ++k) {
            const int c = st->e_col[k];
            axpy(-E[(size_t)c * nx + r], st->R + (size_t)c * w, row, w);
        }
        const double pivot = E[(size_t)r * nx + r];
        for (int c = 0; c < w; ++c) row[c] /= pivot;
    }
    /* PMX = P_xx R + [0 | q_x] (P's diagonal raised to the floor) */
    for (int r = 0; r < nx; ++r) {
        double *out = st->PMX + (size_t)r * w;
        memset(out, 0, (size_t)w * sizeof(double));
        for (int k = st->p_ptr[r]; k < st->p_ptr[r + 1]; ++k) {
            const int j = st->p_col[k];
            double p = Pxx[(size_t)r * nx + j];
            if (j == r) p = floor_to(p, st->pd_floor);
            axpy(p, st->R + (size_t)j * w, out, w);
        }
        out[nu] += q[r];
    }
    /* H = P_uu + M' P_xx M (upper triangle, mirrored), f = q_u + M' (P_xx x_b + q_x) */
    for (int j = 0; j < nu; ++j) {
        double *Hj = st->H + (size_t)j * nu;
        for (int k = j; k < nu; ++k) Hj[k] = Puu[(size_t)j * nu + k];
        Hj[j] = floor_to(Hj[j], st->pd_floor);
        st->f[j] = q[nx + j];
    }
    for (int r = 0; r < nx; ++r) {
        const double *Mr = st->R + (size_t)r * w, *Pr = st->PMX + (size_t)r * w;
        for (int j = 0; j < nu; ++j) {
            const double m = Mr[j];
            if (m == 0.0) continue;
            axpy(m, Pr + j, st->H + (size_t)j * nu + j, nu - j);
            st->f[j] += m * Pr[nu];
        }
    }
    for (int j = 0; j < nu; ++j)
        for (int k = j + 1; k < nu; ++k) st->H[(size_t)k * nu + j] = st->H[(size_t)j * nu + k];
    /* AMX = A_gx R; the general rows' sides shifted by A_gx x_b, the bounds' scaled */
    const int nw = ns + nu;
    const double *upper = buf + st->o_upper, *lower = buf + st->o_lower, *coef = buf + st->o_coef;
    for (int g = 0; g < ng; ++g) {
        double *out = st->AMX + (size_t)g * w;
        memset(out, 0, (size_t)w * sizeof(double));
        for (int k = st->a_ptr[g]; k < st->a_ptr[g + 1]; ++k) {
            const int j = st->a_col[k];
            axpy(Agx[(size_t)g * nx + j], st->R + (size_t)j * w, out, w);
        }
        st->bu[nw + g] = upper[nw + g] - out[nu];
        st->bl[nw + g] = lower[nw + g] - out[nu];
    }
    for (int i = 0; i < nw; ++i) {
        st->bu[i] = upper[i] / coef[i];
        st->bl[i] = lower[i] / coef[i];
    }
}

/* H_uu = L L' and L^{-1} (row-major, lower); 0 where H_uu is not positive definite */
static int factorise(Step *st)
{
    const int n = st->nu;
    double *L = st->L, *Li = st->Linv;
    for (int i = 0; i < n; ++i) {
        double *Lr = L + (size_t)i * n;
        for (int j = 0; j < i; ++j) {
            const double *Lj = L + (size_t)j * n;
            Lr[j] = (st->H[(size_t)i * n + j] - dot(Lr, Lj, j)) / Lj[j];
        }
        const double d = st->H[(size_t)i * n + i] - dot(Lr, Lr, i);
        if (!(d > 0.0)) return 0;
        Lr[i] = sqrt(d);
        for (int j = i + 1; j < n; ++j) Lr[j] = 0.0;
    }
    /* row i of L^{-1}: L_ii Li[i][j] = -sum_{j <= k < i} L[i][k] Li[k][j] (j < i) */
    for (int i = 0; i < n; ++i) {
        double *row = Li + (size_t)i * n;
        const double *Lr = L + (size_t)i * n;
        memset(row, 0, (size_t)n * sizeof(double));
        for (int k = 0; k < i; ++k) axpy(-Lr[k], Li + (size_t)k * n, row, k + 1);
        const double inv = 1.0 / Lr[i];
        for (int j = 0; j < i; ++j) row[j] *= inv;
        row[i] = inv;
    }
    return 1;
}

/* DAQP's data in the variables (s, v): f, and the general rows [0 | L^{-T}] and
   [G_s | G_u L^{-T}] (row-major, nu + ng rows of ns + nu), as sums of rows of L^{-T}
   (Lt, upper triangular) */
static void ldp(Step *st)
{
    const int nu = st->nu, ns = st->ns, ng = st->ng, n = ns + nu, w = nu + 1;
    const double *Li = st->Linv, *Gs = st->buffer + st->o_Gs, *q = st->buffer + st->o_q;
    double *Lt = st->Lt;
    for (int j = 0; j < nu; ++j)
        for (int k = j; k < nu; ++k) Lt[(size_t)j * nu + k] = Li[(size_t)k * nu + j];
    for (int i = 0; i < ns; ++i) st->fd[i] = q[st->nx + nu + i];
    double *fv = st->fd + ns;
    memset(fv, 0, (size_t)nu * sizeof(double));
    for (int j = 0; j < nu; ++j) axpy(st->f[j], Lt + (size_t)j * nu + j, fv + j, nu - j);
    for (int i = 0; i < nu; ++i) {
        double *row = st->Ad + (size_t)i * n + ns;
        memset(row, 0, (size_t)i * sizeof(double));
        memcpy(row + i, Lt + (size_t)i * nu + i, (size_t)(nu - i) * sizeof(double));
    }
    for (int g = 0; g < ng; ++g) {
        double *row = st->Ad + (size_t)(nu + g) * n;
        for (int k = st->s_ptr[g]; k < st->s_ptr[g + 1]; ++k)
            row[st->s_col[k]] = Gs[(size_t)g * ns + st->s_col[k]];
        const double *gu = st->AMX + (size_t)g * w;
        double *out = row + ns;
        memset(out, 0, (size_t)nu * sizeof(double));
        for (int j = 0; j < st->g_extent[g]; ++j)
            axpy(gu[j], Lt + (size_t)j * nu + j, out + j, nu - j);
    }
}

static int n_constraints(const Step *st) { return st->ns + st->nu + st->ng; }

/* The DAQP problem over the step's arrays, set up on the QP the fill writes from the
   bound state and controls; <0 on failure (DAQP's flag), -100 when the library's
   workspace does not read back as its header says (a DAQP built with other options),
   -101 out of memory. The workspace has spare room past the header's size, so that a
   library built with a larger struct does not write past it before the check. */
int mpc_zoo_condensed_setup(Step *st)
{
    const int nu = st->nu, ns = st->ns, n = ns + nu, m = n_constraints(st);
    if (st->work == NULL) st->work = calloc(1, sizeof(DAQPWorkspace) + 512);
    if (st->qp == NULL) st->qp = calloc(1, sizeof(DAQPProblem));
    if (st->work == NULL || st->qp == NULL) return -101;
    DAQPProblem *qp = st->qp;
    memset(st->Hd, 0, (size_t)n * n * sizeof(double));
    memset(st->Ad, 0, (size_t)(nu + st->ng) * n * sizeof(double));
    for (int i = 0; i < n; ++i) st->Hd[i * n + i] = i < ns ? st->pd_floor : 1.0;
    for (int i = 0; i < m; ++i) st->sense[i] = 0;
    qp->n = n;
    qp->m = m;
    qp->ms = ns;
    qp->H = st->Hd;
    qp->f = st->fd;
    qp->A = st->Ad;
    qp->bupper = st->bu;
    qp->blower = st->bl;
    qp->sense = st->sense;
    mpc_zoo_fill(st->fill, 1);
    scatter(st);
    condense(st);
    if (!factorise(st)) return -105;
    ldp(st);
    DAQPWorkspace *work = (DAQPWorkspace *)st->work;
    c_float setup_time = 0.0;
    const int flag = setup_daqp(qp, work, &setup_time);
    if (flag < 0) return flag;
    if (work->n != n || work->m != m || work->ms != ns || work->settings == NULL
        || work->settings->iter_limit != DEFAULT_ITER_LIMIT)
        return -100;
    work->settings->primal_tol = st->primal_tol;
    work->settings->iter_limit = st->iter_limit;
    st->have_active = 0;
    return 1;
}

/* Load the data into DAQP with the working set in st->sense and solve. */
static int daqp_run(Step *st, DAQPResult *res)
{
    DAQPWorkspace *work = (DAQPWorkspace *)st->work;
    int flag = update_ldp(UPDATE_M + UPDATE_v + UPDATE_d + UPDATE_sense, work);
    if (flag < 0) return flag;
    flag = activate_constraints(work);
    if (flag < 0) return flag;
    daqp_solve(res, work);
    st->iterations += res->iter;
    return res->exitflag;
}

/* One step: the nominal controls (the last plan shifted by ``shift`` steps, its last
   control repeated; with shift < 0 those the caller wrote), the fill (rolling them out
   from the state), condense, solve from the last active set moved one stage on when
   there is one, and the plan. Returns DAQP's exit flag (> 0 solved), -105 for a
   condensed Hessian that is not positive definite, -107 for a non-finite solution. */
int mpc_zoo_condensed_step(Step *st, int shift)
{
    const double start = now();
    const int nu = st->nu, ns = st->ns, m = n_constraints(st), T = st->T;
    st->iterations = 0;
    st->warm_used = 0;
    st->solve_time = 0.0;
    if (shift >= 0)
        for (int i = 0; i < T; ++i) {
            const int from = i + shift < T ? i + shift : T - 1;
            st->nominal[2 * i] = st->plan_controls[2 * from];
            st->nominal[2 * i + 1] = st->plan_controls[2 * from + 1];
        }
    memcpy((double *)st->fill->ref_heading, st->ref_heading, (size_t)T * sizeof(double));
    memcpy((double *)st->fill->position_linear, st->position_linear, (size_t)T * 2 * sizeof(double));
    mpc_zoo_fill(st->fill, 1);
    scatter(st);
    condense(st);
    if (!factorise(st)) {
        st->have_active = 0;
        st->build_time = now() - start;
        return -105;
    }
    ldp(st);
    const int use_warm = st->have_active;
    for (int i = 0; i < m; ++i) st->sense[i] = use_warm ? st->active[st->shift[i]] : 0;
    DAQPResult res;
    res.x = st->x;
    res.lam = st->lam;
    const double solving = now();
    st->build_time = solving - start;
    int flag = daqp_run(st, &res);
    st->warm_used = use_warm && flag > 0;
    if (flag == EXIT_OVERDETERMINED_INITIAL && use_warm) {
        /* the shifted working set is dependent: the last one as it was, then cold */
        for (int i = 0; i < m; ++i) st->sense[i] = st->active[i];
        flag = daqp_run(st, &res);
        st->warm_used = flag > 0;
    }
    if (flag <= 0 && use_warm) {
        for (int i = 0; i < m; ++i) st->sense[i] = 0;
        flag = daqp_run(st, &res);
    }
    const double solved = now();
    st->solve_time = solved - solving;
    if (flag <= 0) {
        st->have_active = 0;
        st->build_time += now() - solved;
        return flag;
    }
    /* u = L^{-T} v, the slacks; the working set from the multipliers' signs */
    const double *v = st->x + ns;
    int finite = 1;
    for (int j = 0; j < nu; ++j) {
        const double value = dot(st->Lt + (size_t)j * nu + j, v + j, nu - j);
        st->u[j] = value;
        finite &= isfinite(value);
    }
    const int n_obs = T > 0 ? ns / T : 0;
    st->max_slack = st->first_slack = 0.0;
    for (int i = 0; i < ns; ++i) {
        const double slack = st->x[i];
        st->s[i] = slack;
        finite &= isfinite(slack);
        if (slack > st->max_slack) st->max_slack = slack;
        if (i < n_obs && slack > st->first_slack) st->first_slack = slack;
    }
    if (!finite) {
        st->have_active = 0;
        st->build_time += now() - solved;
        return -107;
    }
    for (int i = 0; i < m; ++i) {
        const double l = st->lam[i];
        st->active[i] = l < 0.0 ? (ACTIVE | LOWER) : l > 0.0 ? ACTIVE : 0;
    }
    st->have_active = 1;
    for (int i = 0; i < T; ++i)
        for (int c = 0; c < 2; ++c) {
            double value = st->u[2 * i + c];
            value = value >= st->u_lower[c] ? value : st->u_lower[c];
            value = value <= st->u_upper[c] ? value : st->u_upper[c];
            st->plan_controls[2 * i + c] = value;
        }
    mpc_zoo_rollout(T, st->fill->dt, st->fill->x0, st->plan_controls, st->plan_states);
    st->build_time += now() - solved;
    return flag;
}

void mpc_zoo_condensed_free(Step *st)
{
    DAQPWorkspace *work = (DAQPWorkspace *)st->work;
    if (work != NULL) {
        if (work->sense != NULL) free_daqp_ldp(work);
        free_daqp_workspace(work);
        free(work);
        st->work = NULL;
    }
    free(st->qp);
    st->qp = NULL;
}
