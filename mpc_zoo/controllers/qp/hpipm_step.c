/* One real-time iteration on HPIPM in one call: the plan shifted, the compiled fill, the
   stage form's data gathered into HPIPM's stage arrays, HPIPM's interior point from the
   last solution shifted by one stage (once more in its robust mode after a stall), the
   controls clipped into the box and their rollout.

   Compiled after fill.c (whose Fill struct, mpc_zoo_fill and mpc_zoo_rollout it calls),
   against the HPIPM and BLASFEO libraries and headers that the casadi wheel ships; loaded
   by mpc_zoo.controllers.qp.hpipm_step, which binds the Step struct below with ctypes and
   computes every index map from the stage form (mpc_zoo.controllers.qp.stages).

   HPIPM's stages are 0..T (its horizon N is the QP's T): stage 0 has the controls u_0 and
   no state, stage k in 1..T the state x_k, the controls u_k (none at T) and the slacks
   s_{k-1}; HPIPM takes controls at its last stage, so the stage form's empty stage T + 1
   (which CasADi's interface needs) is left out, which changes no number. Every variable
   is boxed, as CasADi's hpipm plugin boxes them (nbx = nx, nbu = nu; +-infinity where the
   QP has no bound), and the data are the plugin's to the last bit: the Hessian and the
   linear term halved (HPIPM's cost has no factor one half), each dynamics row divided by
   minus its coefficient of x_{k+1}, the same arithmetic in the same order. So HPIPM (the
   same library the plugin loads) solves the plugin's QP; the HPIPM objects are created
   once, at setup. */
#include <math.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include "hpipm_common.h"
#include "hpipm_d_ocp_qp.h"
#include "hpipm_d_ocp_qp_dim.h"
#include "hpipm_d_ocp_qp_ipm.h"
#include "hpipm_d_ocp_qp_sol.h"

/* The stage arrays, in the order of the offsets table (N_FIELDS rows of N + 1). */
enum { F_A, F_B, F_b, F_Q, F_S, F_R, F_q, F_r, F_C, F_D, F_lg, F_ug, F_lbx, F_ubx, F_lbu,
       F_ubu, N_FIELDS };

typedef struct {
    Fill *fill;                /* the compiled fill; its gathers write h, a, g and lu */
    int N, T, n_obs, n, na, nA, nb;
    const int *nx, *nu, *ng;   /* per stage (N + 1) */
    const int *nbx, *nbu;      /* boxed states and controls per stage */
    const int *idxbx, *idxbu;  /* their indices in the stage's x and u, stage after stage */
    const int *offsets;        /* (N_FIELDS, N + 1): each stage array's offset in data */
    double *data;              /* every stage array; structural zeros stay zero */
    const double *h;           /* H's values, CSC of the stage form (the backend's array) */
    const double *a;           /* A's values (CSC), then the boxes' coefficients (nb) */
    const double *g;           /* the linear term, stage-form order */
    const double *lu;          /* (lba, uba) of the stage form's rows, then the boxes' (l, u) */
    double infinity;
    /* gathers into data: H's and g's halved, C and D's as they are, A and B's divided */
    int n_h, n_g, n_cd, n_ab, n_gap, n_lin, n_box;
    const int *h_src, *h_dst, *g_src, *g_dst, *cd_src, *cd_dst;
    const int *ab_src, *ab_dst, *ab_row;   /* ab_row: the entry's dynamics row (0..n_gap) */
    const int *gap_coef;       /* per dynamics row: its coefficient of x_{k+1}, in a */
    const int *gap_row;        /* its stage-form row (lu's index) */
    const int *gap_dst;        /* b's entry in data */
    double *gap_factor;        /* work (n_gap): -1 / the coefficient */
    const int *lin_row, *lg_dst, *ug_dst;  /* the stage rows */
    const int *lb_dst, *ub_dst;    /* the boxes' lower and upper sides in data */
    const int *shift_src;      /* (n): the guess's entry j is the last solution's shift_src[j] */
    const int *u_pos, *s_pos;  /* stage-form positions of u (T, 2) and s (T, n_obs) */
    const double *u_lower, *u_upper;       /* the control box (2) */
    const double *ref_heading, *position_linear;   /* this step's reference terms */
    double *nominal;           /* the fill's nominal controls (T, 2) */
    double *w, *guess, *last;  /* stage-form order (n): the solution, the start, the last one */
    int mode, retry_mode, iter_max, warm_start;
    double tol, mu0;
    void *hp;                  /* the HPIPM objects, created by the setup */
    /* outputs */
    double *plan_controls;     /* (T, 2), clipped into the box */
    double *plan_states;       /* (T + 1, 3), the rollout of plan_controls */
    int status, first_status, retried, iterations, have_last;
    double build_time, solve_time, max_slack, first_slack;
} Step;

typedef struct {
    struct d_ocp_qp_dim dim;
    struct d_ocp_qp qp;
    struct d_ocp_qp_sol sol;
    struct d_ocp_qp_ipm_arg arg[2];     /* the mode's, the retry's */
    struct d_ocp_qp_ipm_ws ws[2];
    int *ns;
    double **ptr[N_FIELDS];
    double **nulls;
    int **idxbx, **idxbu, **int_nulls;
    void *block, *ints, *ptrs;
} Hpipm;

static double now(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

static size_t aligned(size_t size) { return (size + 63) / 64 * 64; }

/* The arguments of one mode: HPIPM's defaults, then the plugin row's settings (the
   plugin sets mu0 after the mode's defaults too). */
static void set_arg(const Step *st, int mode, struct d_ocp_qp_ipm_arg *arg)
{
    d_ocp_qp_ipm_arg_set_default((enum hpipm_mode)mode, arg);
    arg->res_g_max = st->tol;
    arg->res_b_max = st->tol;
    arg->res_d_max = st->tol;
    arg->res_m_max = st->tol;
    arg->iter_max = st->iter_max;
    arg->warm_start = st->warm_start;
    arg->mu0 = st->mu0;
}

static void set_dims(const Step *st, const Hpipm *hp, struct d_ocp_qp_dim *dim)
{
    d_ocp_qp_dim_set_all((int *)st->nx, (int *)st->nu, (int *)st->nbx, (int *)st->nbu,
                         (int *)st->ng, hp->ns, dim);
}

void mpc_zoo_hpipm_free(Step *st)
{
    Hpipm *hp = (Hpipm *)st->hp;
    if (hp != NULL) {
        free(hp->block);
        free(hp->ints);
        free(hp->ptrs);
        free(hp);
        st->hp = NULL;
    }
}

/* Create HPIPM's dims, QP, solution, arguments and workspaces once, in one block; 0 when
   done, -1 out of memory. */
int mpc_zoo_hpipm_setup(Step *st)
{
    mpc_zoo_hpipm_free(st);
    const int N = st->N, S = N + 1;
    Hpipm *hp = calloc(1, sizeof(Hpipm));
    if (hp == NULL) return -1;
    int *ints = calloc((size_t)S, sizeof(int));
    void **ptrs = calloc((size_t)(N_FIELDS + 4) * S, sizeof(void *));
    if (ints == NULL || ptrs == NULL) {
        free(ints);
        free(ptrs);
        free(hp);
        return -1;
    }
    hp->ns = ints;
    hp->ints = ints;
    hp->ptrs = ptrs;
    for (int f = 0; f < N_FIELDS; ++f) {
        hp->ptr[f] = (double **)ptrs + (size_t)f * S;
        for (int k = 0; k < S; ++k) hp->ptr[f][k] = st->data + st->offsets[f * S + k];
    }
    hp->nulls = (double **)ptrs + (size_t)N_FIELDS * S;
    hp->idxbx = (int **)(ptrs + (size_t)(N_FIELDS + 1) * S);
    hp->idxbu = (int **)(ptrs + (size_t)(N_FIELDS + 2) * S);
    hp->int_nulls = (int **)(ptrs + (size_t)(N_FIELDS + 3) * S);
    for (int k = 0, ox = 0, ou = 0; k < S; ox += st->nbx[k], ou += st->nbu[k], ++k) {
        hp->idxbx[k] = (int *)st->idxbx + ox;
        hp->idxbu[k] = (int *)st->idxbu + ou;
    }

    /* the sizes: a throwaway dim and argument first (the workspace's size depends on both) */
    const size_t dim_size = aligned(d_ocp_qp_dim_memsize(N));
    void *scratch = malloc(dim_size + 64);
    if (scratch == NULL) goto fail;
    struct d_ocp_qp_dim dim;
    d_ocp_qp_dim_create(N, &dim, scratch);
    set_dims(st, hp, &dim);
    const size_t qp_size = aligned(d_ocp_qp_memsize(&dim));
    const size_t sol_size = aligned(d_ocp_qp_sol_memsize(&dim));
    const size_t arg_size = aligned(d_ocp_qp_ipm_arg_memsize(&dim));
    size_t ws_size[2];
    void *arg_mem = malloc(arg_size + 64);
    if (arg_mem == NULL) {
        free(scratch);
        goto fail;
    }
    const int modes[2] = {st->mode, st->retry_mode};
    for (int m = 0; m < 2; ++m) {
        struct d_ocp_qp_ipm_arg arg;
        d_ocp_qp_ipm_arg_create(&dim, &arg, arg_mem);
        set_arg(st, modes[m], &arg);
        ws_size[m] = aligned(d_ocp_qp_ipm_ws_memsize(&dim, &arg));
    }
    free(arg_mem);
    free(scratch);

    const size_t total = dim_size + qp_size + sol_size + 2 * arg_size + ws_size[0] + ws_size[1];
    if (posix_memalign(&hp->block, 64, total) != 0) {
        hp->block = NULL;
        goto fail;
    }
    memset(hp->block, 0, total);
    char *c = (char *)hp->block;
    d_ocp_qp_dim_create(N, &hp->dim, c);
    c += dim_size;
    set_dims(st, hp, &hp->dim);
    d_ocp_qp_create(&hp->dim, &hp->qp, c);
    c += qp_size;
    d_ocp_qp_sol_create(&hp->dim, &hp->sol, c);
    c += sol_size;
    for (int m = 0; m < 2; ++m) {
        d_ocp_qp_ipm_arg_create(&hp->dim, &hp->arg[m], c);
        c += arg_size;
        set_arg(st, modes[m], &hp->arg[m]);
    }
    for (int m = 0; m < 2; ++m) {
        d_ocp_qp_ipm_ws_create(&hp->dim, &hp->arg[m], &hp->ws[m], c);
        c += ws_size[m];
    }
    st->hp = hp;
    st->have_last = 0;
    /* the boxes of the variables the QP does not bound, once */
    const double inf = st->infinity;
    for (int k = 0; k < S; ++k) {
        for (int i = 0; i < st->nbx[k]; ++i) {
            hp->ptr[F_lbx][k][i] = -inf;
            hp->ptr[F_ubx][k][i] = inf;
        }
        for (int i = 0; i < st->nbu[k]; ++i) {
            hp->ptr[F_lbu][k][i] = -inf;
            hp->ptr[F_ubu][k][i] = inf;
        }
    }
    return 0;
fail:
    free(ptrs);
    free(ints);
    free(hp);
    return -1;
}

/* The stage arrays from the backend's arrays (what CasADi's plugin does with them). */
static void gather(Step *st)
{
    double *d = st->data;
    const double *h = st->h, *a = st->a, *g = st->g, *lu = st->lu;
    const double inf = st->infinity;
    for (int k = 0; k < st->n_h; ++k) d[st->h_dst[k]] = h[st->h_src[k]] * 0.5;
    for (int k = 0; k < st->n_g; ++k) d[st->g_dst[k]] = g[st->g_src[k]] * 0.5;
    for (int k = 0; k < st->n_cd; ++k) d[st->cd_dst[k]] = a[st->cd_src[k]];
    for (int r = 0; r < st->n_gap; ++r) {
        const double f = -1 / a[st->gap_coef[r]];
        st->gap_factor[r] = f;
        d[st->gap_dst[r]] = (-1.0 * lu[st->gap_row[r]]) * f;
    }
    for (int k = 0; k < st->n_ab; ++k)
        d[st->ab_dst[k]] = a[st->ab_src[k]] * st->gap_factor[st->ab_row[k]];
    for (int r = 0; r < st->n_lin; ++r) {
        d[st->lg_dst[r]] = lu[st->lin_row[r]];
        d[st->ug_dst[r]] = lu[st->na + st->lin_row[r]];
    }
    const double *coef = a + st->nA;
    const double *box_l = lu + 2 * st->na, *box_u = box_l + st->nb;
    for (int k = 0; k < st->n_box; ++k) {
        double lo = box_l[k] / coef[k], hi = box_u[k] / coef[k];
        if (lo < -inf) lo = -inf;
        if (hi > inf) hi = inf;
        d[st->lb_dst[k]] = 0.0 + lo;  /* the plugin's copy in adds each bound to a zero */
        d[st->ub_dst[k]] = 0.0 + hi;
    }
}

static void load(Hpipm *hp)
{
    double ***p = hp->ptr;
    d_ocp_qp_set_all(p[F_A], p[F_B], p[F_b], p[F_Q], p[F_S], p[F_R], p[F_q], p[F_r], hp->idxbx,
                     p[F_lbx], p[F_ubx], hp->idxbu, p[F_lbu], p[F_ubu], p[F_C], p[F_D], p[F_lg],
                     p[F_ug], hp->nulls, hp->nulls, hp->nulls, hp->nulls, hp->int_nulls, NULL,
                     hp->nulls, hp->nulls, &hp->qp);
}

/* The start (stage-form order) into HPIPM's solution: per stage x_k, then u_k. */
static void set_guess(Step *st, Hpipm *hp)
{
    int offset = 0;
    for (int k = 0; k <= st->N; ++k) {
        d_ocp_qp_sol_set_u(k, st->guess + offset + st->nx[k], &hp->sol);
        d_ocp_qp_sol_set_x(k, st->guess + offset, &hp->sol);
        offset += st->nx[k] + st->nu[k];
    }
}

static void get_solution(Step *st, Hpipm *hp)
{
    int offset = 0;
    for (int k = 0; k <= st->N; ++k) {
        d_ocp_qp_sol_get_u(k, &hp->sol, st->w + offset + st->nx[k]);
        d_ocp_qp_sol_get_x(k, &hp->sol, st->w + offset);
        offset += st->nx[k] + st->nu[k];
    }
    /* the plugin's copy out adds each entry to a zero: a -0.0 leaves as +0.0 */
    for (int j = 0; j < st->n; ++j) st->w[j] = 0.0 + st->w[j];
}

static int run(Step *st, Hpipm *hp, int m)
{
    set_guess(st, hp);
    d_ocp_qp_ipm_solve(&hp->qp, &hp->sol, &hp->arg[m], &hp->ws[m]);
    int status = 0, iter = 0;
    d_ocp_qp_ipm_get_status(&hp->ws[m], &status);
    d_ocp_qp_ipm_get_iter(&hp->ws[m], &iter);
    st->iterations += iter;
    return status;
}

/* One step: the nominal controls (the last plan shifted by ``shift`` steps, its last
   control repeated; with shift < 0 those the caller wrote), the fill (rolling them out
   from the state), the stage data, HPIPM from the last solution shifted by one stage (zero
   without one), once more in the retry mode after the iteration cap or the minimum step
   length, and the plan. Returns the status: 0 solved, else HPIPM's (1 iteration cap,
   2 minimum step length, 3 NaN, 4 inconsistent equalities; 3 also for a non-finite
   solution), or -1 without the setup. */
int mpc_zoo_hpipm_step(Step *st, int shift)
{
    const double start = now();
    Hpipm *hp = (Hpipm *)st->hp;
    const int T = st->T, n = st->n;
    st->iterations = 0;
    st->retried = 0;
    st->solve_time = 0.0;
    st->first_status = st->status = -1;
    if (hp == NULL) {
        st->build_time = now() - start;
        return -1;
    }
    if (shift >= 0)
        for (int i = 0; i < T; ++i) {
            const int from = i + shift < T ? i + shift : T - 1;
            st->nominal[2 * i] = st->plan_controls[2 * from];
            st->nominal[2 * i + 1] = st->plan_controls[2 * from + 1];
        }
    memcpy((double *)st->fill->ref_heading, st->ref_heading, (size_t)T * sizeof(double));
    memcpy((double *)st->fill->position_linear, st->position_linear,
           (size_t)T * 2 * sizeof(double));
    mpc_zoo_fill(st->fill, 1);
    gather(st);
    load(hp);
    if (st->have_last)
        for (int j = 0; j < n; ++j) st->guess[j] = st->last[st->shift_src[j]];
    else
        memset(st->guess, 0, (size_t)n * sizeof(double));
    const double solving = now();
    st->build_time = solving - start;
    int status = run(st, hp, 0);
    st->first_status = status;
    if ((status == 1 || status == 2) && st->retry_mode != st->mode) {
        st->retried = 1;
        status = run(st, hp, 1);
    }
    const double solved = now();
    st->solve_time = solved - solving;
    get_solution(st, hp);
    int finite = 1;
    for (int j = 0; j < n; ++j) finite &= isfinite(st->w[j]);
    if (status == 0 && !finite) status = 3;
    st->status = status;
    if (status != 0) {
        st->build_time += now() - solved;
        return status;
    }
    memcpy(st->last, st->w, (size_t)n * sizeof(double));
    st->have_last = 1;
    st->max_slack = st->first_slack = 0.0;
    for (int i = 0; i < T * st->n_obs; ++i) {
        const double slack = st->w[st->s_pos[i]];
        if (slack > st->max_slack) st->max_slack = slack;
        if (i < st->n_obs && slack > st->first_slack) st->first_slack = slack;
    }
    for (int i = 0; i < T; ++i)
        for (int c = 0; c < 2; ++c) {
            double value = st->w[st->u_pos[2 * i + c]];
            value = value >= st->u_lower[c] ? value : st->u_lower[c];
            value = value <= st->u_upper[c] ? value : st->u_upper[c];
            st->plan_controls[2 * i + c] = value;
        }
    mpc_zoo_rollout(T, st->fill->dt, st->fill->x0, st->plan_controls, st->plan_states);
    st->build_time += now() - solved;
    return 0;
}