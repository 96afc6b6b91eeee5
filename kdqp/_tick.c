/*
 * The planner's step compiled in C (kdqp.tick.CompiledStep): one call does what
 * kdqp.planner.Planner.step_to does for a system without free joints,
 *
 *   1. kinematics at q (tool poses, current screws; kd_forward of _kdcore.h);
 *   2. the speed bounds of the limit terms (kdqp.constraints.limits: speed, position with
 *      the braking bound, acceleration, jerk) and the cost (kdqp.objectives: speed norm
 *      diag(w), joint centering k grad H);
 *   3. the Kirchhoff-Davies equality A x = b of every circuit (kdqp.equality, with the
 *      predicted second-order BCH term), solved as the QP
 *         min 1/2 x'Hx + f'x  s.t.  A x = b,  lb <= x <= ub
 *      by daqp's C entry point daqp_quadprog (bound once by bind_daqp from the installed
 *      daqp package, the solver kdqp.qp.solve calls through Python), checked as
 *      kdqp.qp.solve.check does (finite, equality residual, bounds);
 *   4. q_next = q + h x, kinematics at q_next and the sample's pose gap, with the Newton
 *      corrections of Planner._finish (speeds nearest the step's previous ones, A x' =
 *      A x + eps / h) while the gap exceeds the sample tolerance.
 *
 * The velocity damper's rows G x <= h (kdqp.collision.damper) join the QP above the
 * equality. Once set_collision has given it the collision model's tables (capsules,
 * spheres, boxes, convex meshes: pairs the C kernels handle whole; not cylinders), the
 * controller's tick and a planner step given its index k compute them themselves between
 * 1. and 2.: the shapes placed from the bodies at q, the broad phase and exact phase (the
 * polytope cores for the generic pairs), the distance-rate rows and the damper's bounds
 * (collision/_kernels.h, the kernels of kdqp.collision._native), with the damper's memory
 * of the previous solved tick (step) kept here; a planner step links it only when it is
 * of step k - 1 (VelocityDamper._rows) and answers its clearance record (clearance,
 * closest pair, rows, previous rows held tight). collision_state / set_collision_state /
 * collision_step carry the memory to and from the Python damper when a tick or step is
 * redone in Python. Without set_collision (cylinders) the caller gives the rows.
 *
 * Every arithmetic expression follows the numpy reference term by term, so both paths
 * agree to rounding (tests/test_tick.py). Any outcome but a solved step (infeasible QP,
 * a failed check, a rotation error near pi, a step the corrections cannot bring to the
 * task) returns STEP_FALLBACK and writes nothing: the Python step then redoes it and
 * explains it. Nothing is allocated per call but daqp's own workspace (the rows' and
 * the relaxed QP's room is sized once for the most rows a model can give).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <dlfcn.h>
#include <limits.h>
#include <math.h>
#include <stdint.h>
#include <string.h>
#include <time.h>

#include "_kdcore.h"
#include "collision/_kernels.h"

/* ---- daqp's C API (daqp 0.11: types.h and api.h), the three records the step uses ---- */
typedef struct {
    int n, m, ms;
    double *H, *f, *A, *bupper, *blower;
    int *sense;
    int *break_points;
    int nh;
    int problem_type;
} DAQPProblem;

typedef struct {
    double primal_tol, dual_tol, zero_tol, pivot_tol, progress_tol;
    int cycle_tol, iter_limit;
    double fval_bound, eps_prox, eta_prox, rho_soft, rel_subopt, abs_subopt, sing_tol,
        refactor_tol, time_limit, w_soft;
    int eq_reduction, presolve;
} DAQPSettings;

typedef struct {
    double *x, *lam;
    double fval, soft_slack;
    int exitflag, iter, nodes;
    double solve_time, setup_time;
} DAQPResult;

typedef void (*quadprog_fn)(DAQPResult *, DAQPProblem *, DAQPSettings *);
typedef void (*default_settings_fn)(DAQPSettings *);

static quadprog_fn daqp_quadprog_entry = NULL;
static DAQPSettings daqp_settings;

/* daqp's sense flag of an equality row (ACTIVE | IMMUTABLE) */
#define DAQP_EQUALITY 5
/* daqp's exit flag "primal infeasible" (kdqp.qp.solve.DAQP_INFEASIBLE) */
#define DAQP_PRIMAL_INFEASIBLE (-1)
/* kdqp.qp.solve.BOUND_TOLERANCE */
#define BOUND_TOLERANCE 1e-9
/* kdqp.planner.MAX_CORRECTIONS (passed in, checked here) */
#define MAX_CORRECTIONS_CAP 64

enum { STEP_OK = 0, STEP_FALLBACK = 1 };

/* ---- the velocity damper's rows computed inside the tick (set_collision) --------------
 * The collision model's constant tables (kdqp.collision.model.CollisionModel: shapes,
 * pairs, placement, the bodies moving each element) and the damper's settings
 * (kdqp.collision.damper.VelocityDamper), given once; per tick the shapes are placed from
 * the kinematics at q, the exact phase and the rows run (collision/_kernels.h), and the
 * damper's bounds use the rows of the previous tick it remembers (cur/prev are swapped
 * when a tick is solved; a tick handed back to Python leaves the memory as it was). */
typedef struct {
    ptrdiff_t n_el, n_pairs, cap, n_extra;
    exact_in in;                 /* the exact phase's constants; in.P = poses */
    const double *box_center, *box_half;
    int offset;                  /* whether any local box is off the shape origin */
    int64_t *kind, *place_robot, *place_body, *mover, *body, *starts, *slot;
    double *frames, *obj_in_tool, obj[16];
    int carrier;
    damper_params par;
    double gain, d_i, d_s;
    screw_view *sv;              /* n_r views of the tick's screws at q */
    /* scratch of one tick */
    double *poses, *work, *pa, *pb, *nrm, *G, *dq;
    int64_t *cand, *pairs, *sub;
    extra_row *xs;
    ptrdiff_t m;                 /* rows of the tick */
    double clearance;
    ptrdiff_t closest, held;     /* the pair of the smallest distance (-1: no row); rows of
                                  * the previous step its solution held tight */
    /* rows of the tick (cur) and of the last solved one (prev): keys, distances, J,
     * witnesses a in the shape frame, bounds; q and dt of the previous tick */
    int64_t *keys, *keys_prev;
    double *d, *d_prev, *J, *J_prev, *local, *local_prev, *h, *h_prev, *q_prev, dt_prev;
    ptrdiff_t mp;
    int linked;                  /* whether prev is the previous tick's (not after reset) */
    int64_t step_prev;           /* a planner step's: the index of the step prev is of */
    /* the polytope cores of the generic pairs (distance.shape_distance's core path):
     * per element its core kind (CORE_POLYTOPE, CORE_SEGMENT; -1: none), packed counts
     * and where its packed floats and ints start; scratch for one pair */
    int64_t *core_kind, *core_float_at, *core_int_at;
    ptrdiff_t *core_cnt;
    double *core_floats, *core_work;
    int64_t *core_ints;
    void *core_block;
    void *block;
} Collision;

static void collision_free(Collision *c);

/* ---- the step object ---------------------------------------------------------------- */
typedef struct {
    PyObject_HEAD
    int n_r, n, nj, lam, n_c, n_eq;
    int rows[6];
    int64_t *flat;       /* nj: index of each joint in the padded n x n_r grid */
    int *col, *dof;      /* n_r: first column and joint count of each robot */
    int *c_robot;        /* n_c */
    double *c_sign;      /* n_c */
    double *basis, *s0, *tool0;
    double *lower, *upper, *vmax, *amax, *jmax, *weights;
    /* a path reference cost (kdqp.objectives.PathReference): its Hessian diagonal, added to
     * the speed norm's in the step's first solve (H1; the corrections keep H0), and the
     * linear part given with each step (NULL: none) */
    double *ref_diag, *H1;
    int first_hessian;   /* whether the QP being solved is the first solve's (H1) */
    const double *linear;
    double gain, centering, eq_tol, sample_tol;
    int braking, accel, jerk, second_order, corrects, corrector_iterations, max_corrections;
    int pinv;            /* the paper's pseudo-inverse (eq. 26) instead of the QP */
    int relax;           /* solver.relax: an infeasible step is re-solved with task slacks */
    int n_slack;         /* slack variables of a relaxed step (a twist per task chain) */
    double slack_weight, slack;  /* rho of the slack penalty; |slack| dt of the last step */
    int relaxed;         /* whether the step's solution is the relaxed one */
    double *slack_cols;  /* n_eq x n_slack */
    double *rx;          /* growable workspace of the relaxed QP */
    int *rx_sense;
    int rx_rows;         /* the caller rows it has room for (-1: none yet) */
    int flag;            /* daqp's exit flag of the last solve */
    double damping, condition;
    double *gram, *eig, *chol;  /* n_eq x n_eq workspaces of the pseudo-inverse */
    /* workspace */
    double *qq, *prefix, *screws, *tools;       /* kinematics at the step's start */
    double *prefix_n, *screws_n, *tools_n;      /* at q_next */
    double *A, *b, *raw, *eps, *delta, *H0, *H, *f, *lb, *ub, *bu, *bl, *lam_out, *x, *xs, *qn;
    int *sense;
    double residual;
    /* the online controller's tick (kdqp.controller.Controller) */
    double alpha;                  /* feedback gain (1: the whole error fed back) */
    int n_grasps;                  /* carry: tool in object per robot; track: 0 */
    double *grasps, *desired, *nxt, *targets, *tmp44, *pose_in, *twist_in;
    double *speed0, *speed1, *pred, *prevx; /* the two previous speeds, prediction, x */
    int has_speed0, has_speed1, has_pred, has_prevx;
    double previous_dt;
    /* rows G x <= h given by the caller for one step (collision terms), stacked above the
     * equality for daqp; the stack grows when a step has more rows than any before */
    const double *G, *h_in;
    int m_in, cap_in;
    double *stack, *stack_bu, *stack_bl, *stack_lam;
    int *stack_sense;
    Collision *coll;     /* the damper's rows computed in the tick (NULL: given) */
    void *block;         /* one allocation holding every buffer above */
} Step;

static int collide(Step *s, const double *q, double dt, int link);
static void collision_commit(Step *s, const double *q, double dt, int64_t k);

static double now_seconds(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

static void kinematics(const Step *s, const double *q, double *prefix, double *screws,
                       double *tools, double *qq) {
    memset(qq, 0, (size_t)s->n * s->n_r * sizeof(double));
    for (int c = 0; c < s->nj; c++) {
        qq[s->flat[c]] = q[c];
    }
    kd_forward(s->n_r, s->n, s->basis, s->s0, s->tool0, qq, prefix, screws, tools);
}

/* The equality A x = b (kdqp.equality.StepEquality); 0 when a rotation error is near pi. */
static int equality(Step *s, const double *screws, const double *tools, const double *targets,
                    double h, const double *predicted) {
    for (int r = 0; r < s->n_r; r++) {
        if (!log_relative(targets + 16 * r, tools + 16 * r, s->raw + 6 * r)) {
            return 0;
        }
        memcpy(s->eps + 6 * r, s->raw + 6 * r, 6 * sizeof(double));
        if (predicted != NULL) {
            for (int j = 0; j < s->dof[r]; j++) {
                s->delta[j] = predicted[s->col[r] + j] * h;
            }
            kd_second_order(screws + 6 * r, 1, 6 * (ptrdiff_t)s->n_r, s->dof[r], s->delta,
                            s->eps + 6 * r);
        }
    }
    memset(s->A, 0, (size_t)s->n_eq * s->nj * sizeof(double));
    for (int c = 0; c < s->n_c; c++) {
        const int r = s->c_robot[c];
        for (int i = 0; i < s->lam; i++) {
            double *arow = s->A + (ptrdiff_t)(c * s->lam + i) * s->nj + s->col[r];
            for (int j = 0; j < s->dof[r]; j++) {
                arow[j] = s->c_sign[c] * screws[6 * ((ptrdiff_t)j * s->n_r + r) + s->rows[i]];
            }
            s->b[c * s->lam + i] = s->c_sign[c] / h * s->eps[6 * r + s->rows[i]];
        }
    }
    return 1;
}

/* Largest speed held over dt after which a joint at distance d can still stop at a. */
static double braking_speed(double d, double a, double dt) {
    if (!isfinite(a)) {
        return INFINITY;
    }
    d = d > 0.0 ? d : 0.0;
    return -a * dt + sqrt((a * dt) * (a * dt) + 2.0 * a * d);
}

/* The limit terms' bounds, in the planner's order (speed, position, acceleration, jerk). */
static void bounds(Step *s, const double *q, double dt, double previous_dt, int stops,
                   const double *previous, const double *earlier) {
    const double scale = s->gain / dt;
    for (int i = 0; i < s->nj; i++) {
        double lb = -s->vmax[i], ub = s->vmax[i];
        double plb = fmin((s->lower[i] - q[i]) * scale, 0.0);
        double pub = fmax((s->upper[i] - q[i]) * scale, 0.0);
        if (s->braking) {
            pub = fmin(pub, braking_speed(s->upper[i] - q[i], s->amax[i], dt));
            plb = fmax(plb, -braking_speed(q[i] - s->lower[i], s->amax[i], dt));
        }
        lb = fmax(lb, plb);
        ub = fmin(ub, pub);
        if (s->accel) {
            const double half = 0.5 * s->amax[i] * dt;
            if (previous != NULL) {
                const double step = 0.5 * s->amax[i] * (previous_dt + dt);
                double alb = previous[i] - step, aub = previous[i] + step;
                if (stops) {
                    alb = fmax(alb, -half);
                    aub = fmin(aub, half);
                }
                lb = fmax(lb, alb);
                ub = fmin(ub, aub);
            } else if (stops) {
                lb = fmax(lb, -half);
                ub = fmin(ub, half);
            }
        }
        if (s->jerk && previous != NULL && earlier != NULL) {
            const double centre = 2.0 * previous[i] - earlier[i];
            const double step = s->jmax[i] * (dt * dt);
            lb = fmax(lb, centre - step);
            ub = fmin(ub, centre + step);
        }
        s->lb[i] = lb;
        s->ub[i] = ub;
    }
}

/* Room for m_in caller rows above the equality (grown, never shrunk). */
static int ensure_rows(Step *s, int m_in) {
    if (m_in <= s->cap_in) {
        return 1;
    }
    const size_t rows = (size_t)m_in + (size_t)s->n_eq, m = rows + (size_t)s->nj;
    double *stack = PyMem_Realloc(s->stack, (rows * (size_t)s->nj + 3 * m) * sizeof(double));
    int *sense = stack == NULL ? NULL : PyMem_Realloc(s->stack_sense, m * sizeof(int));
    if (stack != NULL) {
        s->stack = stack;
    }
    if (sense == NULL) {
        PyErr_NoMemory();
        return 0;
    }
    s->stack_sense = sense;
    s->stack_bu = s->stack + rows * (size_t)s->nj;
    s->stack_bl = s->stack_bu + m;
    s->stack_lam = s->stack_bl + m;
    s->cap_in = m_in;
    return 1;
}

/* The daqp problem of the step: bounds, then the caller's rows (lower -1e30), then the
 * equality (kdqp.qp.solve.call_daqp's layout). */
static DAQPProblem daqp_problem(Step *s, double **lam) {
    const int n = s->nj, m_in = s->m_in, m = n + m_in + s->n_eq;
    double *bu = m_in ? s->stack_bu : s->bu, *bl = m_in ? s->stack_bl : s->bl;
    int *sense = m_in ? s->stack_sense : s->sense;
    for (int i = 0; i < n; i++) {
        bu[i] = s->ub[i];
        bl[i] = s->lb[i];
        sense[i] = 0;
    }
    for (int i = 0; i < m_in; i++) {
        bu[n + i] = s->h_in[i];
        bl[n + i] = -1e30;
        sense[n + i] = 0;
    }
    for (int i = 0; i < s->n_eq; i++) {
        bu[n + m_in + i] = bl[n + m_in + i] = s->b[i];
        sense[n + m_in + i] = DAQP_EQUALITY;
    }
    double *rows = s->A;
    if (m_in) {
        rows = s->stack;
        memcpy(rows, s->G, (size_t)m_in * n * sizeof(double));
        memcpy(rows + (ptrdiff_t)m_in * n, s->A, (size_t)s->n_eq * n * sizeof(double));
    }
    *lam = m_in ? s->stack_lam : s->lam_out;
    memcpy(s->H, s->first_hessian ? s->H1 : s->H0, (size_t)n * n * sizeof(double));
    DAQPProblem qp = {n, m, n, s->H, s->f, rows, bu, bl, sense, NULL, 0, 0};
    return qp;
}

/* kdqp.qp.solve.check: finite, equality residual, bounds, the caller's rows. */
static int checked(Step *s, const double *x) {
    const int n = s->nj;
    double residual = 0.0, total = 0.0;
    for (int i = 0; i < s->n_eq; i++) {
        double ax = 0.0;
        for (int j = 0; j < n; j++) {
            ax += s->A[(ptrdiff_t)i * n + j] * x[j];
        }
        const double e = fabs(ax - s->b[i]);
        residual = (e > residual || e != e) ? e : residual;
    }
    for (int j = 0; j < n; j++) {
        total += x[j];
        if (s->lb[j] - x[j] > BOUND_TOLERANCE || x[j] - s->ub[j] > BOUND_TOLERANCE) {
            return 0;
        }
    }
    if (!isfinite(residual) || !isfinite(total) || residual > s->eq_tol) {
        return 0;
    }
    for (int i = 0; i < s->m_in; i++) {
        double gx = 0.0;
        for (int j = 0; j < n; j++) {
            gx += s->G[(ptrdiff_t)i * n + j] * x[j];
        }
        if (gx > s->h_in[i] + BOUND_TOLERANCE) {
            return 0;
        }
    }
    s->residual = residual;
    return 1;
}

/* Eigenvalues of the symmetric m x m matrix a (overwritten) by cyclic Jacobi rotations,
 * into values (unsorted). */
static void jacobi_eigenvalues(double *a, int m, double *values) {
    for (int sweep = 0; sweep < 60; sweep++) {
        double off = 0.0, total = 0.0;
        for (int i = 0; i < m; i++) {
            for (int j = 0; j < m; j++) {
                total += a[i * m + j] * a[i * m + j];
                off += i != j ? a[i * m + j] * a[i * m + j] : 0.0;
            }
        }
        if (!(off > 1e-32 * total)) {
            break;
        }
        for (int p = 0; p < m - 1; p++) {
            for (int q = p + 1; q < m; q++) {
                const double apq = a[p * m + q];
                if (apq == 0.0) {
                    continue;
                }
                const double theta = (a[q * m + q] - a[p * m + p]) / (2.0 * apq);
                const double t = (theta >= 0.0 ? 1.0 : -1.0) /
                                 (fabs(theta) + sqrt(theta * theta + 1.0));
                const double c = 1.0 / sqrt(t * t + 1.0), sn = t * c;
                for (int k = 0; k < m; k++) {  /* columns p, q */
                    const double akp = a[k * m + p], akq = a[k * m + q];
                    a[k * m + p] = c * akp - sn * akq;
                    a[k * m + q] = sn * akp + c * akq;
                }
                for (int k = 0; k < m; k++) {  /* rows p, q */
                    const double apk = a[p * m + k], aqk = a[q * m + k];
                    a[p * m + k] = c * apk - sn * aqk;
                    a[q * m + k] = sn * apk + c * aqk;
                }
            }
        }
    }
    for (int i = 0; i < m; i++) {
        values[i] = a[i * m + i];
    }
}

/* The paper's eq. 26 (kdqp.network.pinv_speeds): x = A'(A A' + d^2 I)^-1 b by Cholesky,
 * and the condition number of A A'. 0 when A A' is singular (undamped) or x not finite:
 * the Python step raises the solver error. */
static int solve_pinv(Step *s, double *x) {
    const int m = s->n_eq, n = s->nj;
    for (int i = 0; i < m; i++) {
        for (int j = 0; j <= i; j++) {
            double g = 0.0;
            for (int k = 0; k < n; k++) {
                g += s->A[(ptrdiff_t)i * n + k] * s->A[(ptrdiff_t)j * n + k];
            }
            s->gram[i * m + j] = s->gram[j * m + i] = g;
        }
    }
    memcpy(s->chol, s->gram, (size_t)m * m * sizeof(double));
    jacobi_eigenvalues(s->chol, m, s->eig);
    double lo = INFINITY, hi = -INFINITY;
    for (int i = 0; i < m; i++) {
        lo = fmin(lo, s->eig[i]);
        hi = fmax(hi, s->eig[i]);
    }
    if (s->damping == 0.0 && !(lo > 1e-14 * fmax(hi, 1e-300))) {
        return 0;
    }
    double *l = s->chol, *y = s->eig;  /* L L' = gram + d^2 I, then y = (L L')^-1 b */
    for (int i = 0; i < m; i++) {
        for (int j = 0; j <= i; j++) {
            double v = s->gram[i * m + j] + (i == j ? s->damping * s->damping : 0.0);
            for (int k = 0; k < j; k++) {
                v -= l[i * m + k] * l[j * m + k];
            }
            if (i == j) {
                if (!(v > 0.0)) {
                    return 0;
                }
                l[i * m + i] = sqrt(v);
            } else {
                l[i * m + j] = v / l[j * m + j];
            }
        }
    }
    s->condition = hi / fmax(lo, 1e-300);
    for (int i = 0; i < m; i++) {
        double v = s->b[i];
        for (int k = 0; k < i; k++) {
            v -= l[i * m + k] * y[k];
        }
        y[i] = v / l[i * m + i];
    }
    for (int i = m - 1; i >= 0; i--) {
        double v = y[i];
        for (int k = i + 1; k < m; k++) {
            v -= l[k * m + i] * y[k];
        }
        y[i] = v / l[i * m + i];
    }
    double residual = 0.0, total = 0.0;
    for (int j = 0; j < n; j++) {
        double v = 0.0;
        for (int i = 0; i < m; i++) {
            v += s->A[(ptrdiff_t)i * n + j] * y[i];
        }
        x[j] = v;
        total += v;
    }
    for (int i = 0; i < m; i++) {
        double ax = 0.0;
        for (int j = 0; j < n; j++) {
            ax += s->A[(ptrdiff_t)i * n + j] * x[j];
        }
        const double e = fabs(ax - s->b[i]);
        residual = (e > residual || e != e) ? e : residual;
    }
    if (!isfinite(residual) || !isfinite(total)) {
        return 0;
    }
    s->residual = residual;
    return 1;
}

/* daqp on the step's QP into x; 1 when solved and the solution passes kdqp's checks
 * (the pseudo-inverse instead when the step is the paper's). */
static int solve_qp(Step *s, double *x) {
    if (s->pinv) {
        s->flag = 1;
        return solve_pinv(s, x);
    }
    double *lam;
    DAQPProblem qp = daqp_problem(s, &lam);
    DAQPResult res = {x, lam, 0.0, 0.0, 0, 0, 0, 0.0, 0.0};
    DAQPSettings settings = daqp_settings;
    daqp_quadprog_entry(&res, &qp, &settings);
    s->flag = res.exitflag;
    return res.exitflag > 0 && checked(s, x);
}

/* Room for the relaxed QP with the step's caller rows (grown, never shrunk). */
static int ensure_relaxed(Step *s) {
    if (s->m_in <= s->rx_rows) {
        return 1;
    }
    const size_t nn = (size_t)s->nj + (size_t)s->n_slack;
    const size_t rows = (size_t)s->m_in + (size_t)s->n_eq, m = nn + rows;
    double *rx = PyMem_Realloc(s->rx, (nn * nn + nn + rows * nn + 3 * m + nn) *
                                          sizeof(double));
    int *sense = rx == NULL ? NULL : PyMem_Realloc(s->rx_sense, m * sizeof(int));
    if (rx != NULL) {
        s->rx = rx;
    }
    if (sense == NULL) {
        return 0;
    }
    s->rx_sense = sense;
    s->rx_rows = s->m_in;
    return 1;
}

/* Planner._relaxed: the QP over [x; slack] with the slack columns beside the equality and
 * the penalty rho |slack|^2 / 2; x and s->slack = |slack| h, s->relaxed = 1 when solved
 * and checked. */
static int solve_relaxed(Step *s, double *x, double h) {
    const int n = s->nj, ms = s->n_slack, nn = n + ms, m_in = s->m_in, ne = s->n_eq;
    const int rows = m_in + ne, m = nn + rows;
    if (!ensure_relaxed(s)) {
        return 0;
    }
    double *H = s->rx, *f = H + (ptrdiff_t)nn * nn, *M = f + nn;
    double *bu = M + (ptrdiff_t)rows * nn, *bl = bu + m, *lam = bl + m, *z = lam + m;
    memset(H, 0, (size_t)nn * nn * sizeof(double));
    memset(M, 0, (size_t)rows * nn * sizeof(double));
    for (int j = 0; j < n; j++) {
        H[(ptrdiff_t)j * nn + j] = s->H1[(ptrdiff_t)j * n + j];
        f[j] = s->f[j];
        bu[j] = s->ub[j];
        bl[j] = s->lb[j];
    }
    for (int j = n; j < nn; j++) {
        H[(ptrdiff_t)j * nn + j] = s->slack_weight;
        f[j] = 0.0;
        bu[j] = INFINITY;
        bl[j] = -INFINITY;
    }
    for (int i = 0; i < m_in; i++) {
        memcpy(M + (ptrdiff_t)i * nn, s->G + (ptrdiff_t)i * n, (size_t)n * sizeof(double));
        bu[nn + i] = s->h_in[i];
        bl[nn + i] = -1e30;
    }
    for (int i = 0; i < ne; i++) {
        double *row = M + (ptrdiff_t)(m_in + i) * nn;
        memcpy(row, s->A + (ptrdiff_t)i * n, (size_t)n * sizeof(double));
        memcpy(row + n, s->slack_cols + (ptrdiff_t)i * ms, (size_t)ms * sizeof(double));
        bu[nn + m_in + i] = bl[nn + m_in + i] = s->b[i];
    }
    for (int i = 0; i < m; i++) {
        s->rx_sense[i] = i < nn + m_in ? 0 : DAQP_EQUALITY;
    }
    DAQPProblem qp = {nn, m, nn, H, f, M, bu, bl, s->rx_sense, NULL, 0, 0};
    DAQPResult res = {z, lam, 0.0, 0.0, 0, 0, 0, 0.0, 0.0};
    DAQPSettings settings = daqp_settings;
    daqp_quadprog_entry(&res, &qp, &settings);
    if (res.exitflag <= 0) {
        return 0;
    }
    double residual = 0.0, total = 0.0, norm = 0.0;
    for (int i = 0; i < rows; i++) {
        double v = 0.0;
        for (int j = 0; j < nn; j++) {
            v += M[(ptrdiff_t)i * nn + j] * z[j];
        }
        if (i < m_in && v > bu[nn + i] + BOUND_TOLERANCE) {
            return 0;
        }
        const double e = i < m_in ? 0.0 : fabs(v - bu[nn + i]);
        residual = (e > residual || e != e) ? e : residual;
    }
    for (int j = 0; j < nn; j++) {
        total += z[j];
        if (bl[j] - z[j] > BOUND_TOLERANCE || z[j] - bu[j] > BOUND_TOLERANCE) {
            return 0;
        }
        norm += j >= n ? z[j] * z[j] : 0.0;
    }
    if (!isfinite(residual) || !isfinite(total) || residual > s->eq_tol) {
        return 0;
    }
    memcpy(x, z, (size_t)n * sizeof(double));
    s->residual = residual;
    s->slack = sqrt(norm) * h;
    s->relaxed = 1;
    return 1;
}

/* A solve of the step (Planner.resolve): the QP, relaxed when infeasible and allowed. */
static int solve_step(Step *s, double *x, double h) {
    if (solve_qp(s, x)) {
        s->relaxed = 0;
        return 1;
    }
    return s->relax && !s->pinv && s->n_slack > 0 && s->flag == DAQP_PRIMAL_INFEASIBLE &&
           solve_relaxed(s, x, h);
}

/* One Newton correction (Planner._correct): the speeds nearest x meeting the equality
 * linearised at q + h x; x unchanged when that QP fails. Leaves q_next in s->qn.
 * Returns 0 (redo the step in Python) when a rotation error is near pi, or when the QP is
 * infeasible and the step relaxes (the Python step relaxes it). */
static int correct(Step *s, const double *q, double *x, const double *nxt, double h) {
    for (int i = 0; i < s->nj; i++) {
        s->qn[i] = q[i] + h * x[i];
    }
    kinematics(s, s->qn, s->prefix_n, s->screws_n, s->tools_n, s->qq);
    if (!equality(s, s->screws_n, s->tools_n, nxt, h, NULL)) {
        return 0;
    }
    for (int i = 0; i < s->n_eq; i++) {
        double ax = 0.0;
        for (int j = 0; j < s->nj; j++) {
            ax += s->A[(ptrdiff_t)i * s->nj + j] * x[j];
        }
        s->b[i] = ax + s->b[i];
    }
    for (int j = 0; j < s->nj; j++) {
        s->f[j] = -(s->weights[j] * x[j]);
    }
    const double kept = s->residual, kept_condition = s->condition;
    const int solved = solve_qp(s, s->xs);
    if (!solved && s->relax && s->flag == DAQP_PRIMAL_INFEASIBLE) {
        return 0;  /* the Python step relaxes an infeasible correction */
    }
    if (solved) {
        memcpy(x, s->xs, (size_t)s->nj * sizeof(double));
        for (int i = 0; i < s->nj; i++) {
            s->qn[i] = q[i] + h * x[i];
        }
    }
    s->residual = kept;
    s->condition = kept_condition;
    return 1;
}

/* The cost's linear part at q: joint centering k (q - m) / r^2 (0 where unlimited). */
static void centering_cost(Step *s, const double *q) {
    for (int i = 0; i < s->nj; i++) {
        const double lo = s->lower[i], hi = s->upper[i];
        double grad = 0.0;
        if (s->centering != 0.0 && isfinite(lo) && isfinite(hi) && hi > lo) {
            const double mid = 0.5 * (lo + hi), half = 0.5 * (hi - lo);
            grad = (q[i] - mid) / (half * half);
        }
        s->f[i] = 0.0 + s->centering * grad;
        if (s->linear != NULL) {
            s->f[i] += s->linear[i];
        }
    }
}

/* The first solve (Planner._solve_first): with the predicted BCH term, or solved twice. */
static int first_solve(Step *s, const double *targets, double h, const double *predicted,
                       double *x) {
    const double *pred = s->second_order ? predicted : NULL;
    s->first_hessian = 1;
    int ok = equality(s, s->screws, s->tools, targets, h, pred) && solve_step(s, x, h);
    if (ok && s->second_order && predicted == NULL) {
        ok = equality(s, s->screws, s->tools, targets, h, x) && solve_step(s, x, h);
    }
    s->first_hessian = 0;
    return ok;
}

typedef struct {
    const double *q, *targets, *nxt, *previous, *earlier, *predicted;
    double h, previous_dt;
    int stops, correct, want_kinematics;
    int collide;         /* a planner step computing the damper's rows itself (step k) */
    int64_t k;
} StepInput;

/* The whole step; STEP_OK with x, q_next (s->qn) and the kinematics at q_next. With
 * in->collide, the damper's rows at q first (collide, the memory linked when it is of step
 * k - 1). */
static int run_step(Step *s, const StepInput *in, int *corrections, double *error,
                    double *solve_time) {
    kinematics(s, in->q, s->prefix, s->screws, s->tools, s->qq);
    if (in->collide && !collide(s, in->q, in->h, s->coll->step_prev == in->k - 1)) {
        return STEP_FALLBACK;
    }
    bounds(s, in->q, in->h, in->previous_dt, in->stops, in->previous, in->earlier);
    const double tic = now_seconds();
    centering_cost(s, in->q);
    if (!first_solve(s, in->targets, in->h, in->predicted, s->x)) {
        return STEP_FALLBACK;
    }
    for (int i = 0; i < s->nj; i++) {
        s->qn[i] = in->q[i] + in->h * s->x[i];
    }
    for (int it = 0; it < s->corrector_iterations; it++) {
        if (!correct(s, in->q, s->x, in->nxt, in->h)) {
            return STEP_FALLBACK;
        }
    }
    *solve_time = now_seconds() - tic;
    if (!in->correct && !in->want_kinematics) {  /* a controller's tick: nothing to check */
        *corrections = 0;
        *error = NAN;
        return STEP_OK;
    }
    kinematics(s, s->qn, s->prefix_n, s->screws_n, s->tools_n, s->qq);
    double gap = kd_pose_gap(s->n_r, s->tools_n, in->nxt);
    int count = 0;
    while (in->correct && gap > s->sample_tol && s->corrects && !s->relaxed &&
           count < s->max_corrections) {
        if (!correct(s, in->q, s->x, in->nxt, in->h)) {
            return STEP_FALLBACK;
        }
        kinematics(s, s->qn, s->prefix_n, s->screws_n, s->tools_n, s->qq);
        count++;
        gap = kd_pose_gap(s->n_r, s->tools_n, in->nxt);
    }
    *corrections = count;
    *error = gap;
    if (in->correct && count && !(gap <= 10.0 * s->sample_tol)) {
        return STEP_FALLBACK;
    }
    return STEP_OK;
}

/* ---- Python interface ---------------------------------------------------------------- */
static int need(const Py_buffer *b, Py_ssize_t count, Py_ssize_t item, const char *name) {
    if (b->len != count * item) {
        PyErr_Format(PyExc_ValueError, "%s has %zd bytes, expected %zd", name, b->len,
                     count * item);
        return 0;
    }
    return 1;
}

/* Carve every buffer of the step out of one allocation. */
static int allocate(Step *s) {
    const size_t n = (size_t)s->n, nr = (size_t)s->n_r, nj = (size_t)s->nj;
    const size_t ne = (size_t)s->n_eq, m = nj + ne;
    const size_t doubles = (size_t)s->n_c + n * nr * (48 + 6 + 1) + nr * 16 +
                           6 * nj + 2 * ((n + 1) * nr * 16 + n * nr * 6 + nr * 16) +
                           ne * nj + ne + 2 * nr * 6 + n + 2 * nj * nj + 3 * nj + 3 * m +
                           3 * nj + 4 * nr * 16 + 16 + 4 * nj + 2 * ne * ne + ne +
                           nr * 22 + nj + nj * nj;
    const size_t ints = nj * 2 + 3 * nr + (size_t)s->n_c + m;
    s->block = PyMem_Calloc(doubles * sizeof(double) + ints * sizeof(int64_t), 1);
    if (s->block == NULL) {
        PyErr_NoMemory();
        return 0;
    }
    double *d = (double *)s->block;
#define TAKE(field, count) do { s->field = d; d += (count); } while (0)
    TAKE(c_sign, (size_t)s->n_c);
    TAKE(basis, n * nr * 48);
    TAKE(s0, n * nr * 6);
    TAKE(qq, n * nr);
    TAKE(tool0, nr * 16);
    TAKE(lower, nj); TAKE(upper, nj); TAKE(vmax, nj); TAKE(amax, nj); TAKE(jmax, nj);
    TAKE(weights, nj);
    TAKE(prefix, (n + 1) * nr * 16); TAKE(screws, n * nr * 6); TAKE(tools, nr * 16);
    TAKE(prefix_n, (n + 1) * nr * 16); TAKE(screws_n, n * nr * 6); TAKE(tools_n, nr * 16);
    TAKE(A, ne * nj); TAKE(b, ne); TAKE(raw, nr * 6); TAKE(eps, nr * 6); TAKE(delta, n);
    TAKE(H0, nj * nj); TAKE(H, nj * nj); TAKE(f, nj); TAKE(lb, nj); TAKE(ub, nj);
    TAKE(bu, m); TAKE(bl, m); TAKE(lam_out, m); TAKE(x, nj); TAKE(xs, nj); TAKE(qn, nj);
    TAKE(grasps, nr * 16); TAKE(desired, nr * 16); TAKE(nxt, nr * 16); TAKE(targets, nr * 16);
    TAKE(tmp44, 16); TAKE(pose_in, nr * 16); TAKE(twist_in, nr * 6);
    TAKE(speed0, nj); TAKE(speed1, nj); TAKE(pred, nj); TAKE(prevx, nj);
    TAKE(gram, ne * ne); TAKE(chol, ne * ne); TAKE(eig, ne);
    TAKE(ref_diag, nj); TAKE(H1, nj * nj);
#undef TAKE
    int64_t *flat = (int64_t *)d;
    s->flat = flat;
    int *ip = (int *)(flat + nj);
    s->col = ip; ip += nr;
    s->dof = ip; ip += nr;
    s->c_robot = ip; ip += s->n_c;
    s->sense = ip;
    return 1;
}

/* Copy and check the index layout (flat, col, dof, c_robot, rows). */
static int set_layout(Step *s, const Py_buffer *rows, const Py_buffer *flat,
                      const Py_buffer *col, const Py_buffer *dof, const Py_buffer *c_robot) {
    const int64_t *rw = rows->buf, *fl = flat->buf, *cl = col->buf, *df = dof->buf,
                  *cr = c_robot->buf;
    for (int i = 0; i < s->lam; i++) {
        if (rw[i] < 0 || rw[i] > 5) {
            PyErr_SetString(PyExc_ValueError, "row index out of range");
            return 0;
        }
        s->rows[i] = (int)rw[i];
    }
    for (int c = 0; c < s->nj; c++) {
        if (fl[c] < 0 || fl[c] >= (int64_t)s->n * s->n_r) {
            PyErr_SetString(PyExc_ValueError, "flat index out of range");
            return 0;
        }
        s->flat[c] = fl[c];
    }
    for (int r = 0; r < s->n_r; r++) {
        if (df[r] < 0 || df[r] > s->n || cl[r] < 0 || cl[r] + df[r] > s->nj) {
            PyErr_SetString(PyExc_ValueError, "robot columns out of range");
            return 0;
        }
        s->col[r] = (int)cl[r];
        s->dof[r] = (int)df[r];
    }
    for (int c = 0; c < s->n_c; c++) {
        if (cr[c] < 0 || cr[c] >= s->n_r) {
            PyErr_SetString(PyExc_ValueError, "circuit robot out of range");
            return 0;
        }
        s->c_robot[c] = (int)cr[c];
    }
    return 1;
}

static void copy_doubles(double *to, const Py_buffer *from) {
    memcpy(to, from->buf, (size_t)from->len);
}

static int step_init(Step *s, PyObject *args, PyObject *kwds) {
    static char *kw[] = {"n_r", "n", "lam", "rows", "flat", "col", "dof", "c_robot",
                         "c_sign", "basis", "s0", "tool0", "lower", "upper", "vmax",
                         "amax", "jmax", "weights", "gain", "centering", "eq_tol",
                         "sample_tol", "braking", "accel", "jerk", "second_order",
                         "corrects", "corrector_iterations", "max_corrections", "grasps",
                         "alpha", "pinv", "damping", "relax", "slack_cols", "slack_weight",
                         NULL};
    Py_buffer bf[17];
    memset(bf, 0, sizeof(bf));
    int ok = 0;
    if (!PyArg_ParseTupleAndKeywords(
            args, kwds, "iiiy*y*y*y*y*y*y*y*y*y*y*y*y*y*y*ddddpppppiiy*dpdpy*d", kw, &s->n_r, &s->n,
            &s->lam, &bf[0], &bf[1], &bf[2], &bf[3], &bf[4], &bf[5], &bf[6], &bf[7], &bf[8],
            &bf[9], &bf[10], &bf[11], &bf[12], &bf[13], &bf[14], &s->gain, &s->centering,
            &s->eq_tol, &s->sample_tol, &s->braking, &s->accel, &s->jerk, &s->second_order,
            &s->corrects, &s->corrector_iterations, &s->max_corrections, &bf[15],
            &s->alpha, &s->pinv, &s->damping, &s->relax, &bf[16], &s->slack_weight)) {
        return -1;
    }
    s->nj = (int)(bf[1].len / 8);
    s->n_c = (int)(bf[4].len / 8);
    s->n_eq = s->n_c * s->lam;
    const Py_ssize_t nn = (Py_ssize_t)s->n * s->n_r, nj = s->nj;
    if (s->block != NULL || s->n_r < 1 || s->n < 1 || s->lam < 1 || s->lam > 6 ||
        s->max_corrections < 0 || s->max_corrections > MAX_CORRECTIONS_CAP ||
        s->corrector_iterations < 0 || s->corrector_iterations > MAX_CORRECTIONS_CAP) {
        PyErr_SetString(PyExc_ValueError, "bad sizes or counts");
        goto done;
    }
    if (!need(&bf[0], s->lam, 8, "rows") || !need(&bf[2], s->n_r, 8, "col") ||
        !need(&bf[3], s->n_r, 8, "dof") || !need(&bf[5], s->n_c, 8, "c_sign") ||
        !need(&bf[6], nn * 48, 8, "basis") || !need(&bf[7], nn * 6, 8, "s0") ||
        !need(&bf[8], (Py_ssize_t)s->n_r * 16, 8, "tool0")) {
        goto done;
    }
    for (int i = 9; i < 15; i++) {
        if (!need(&bf[i], nj, 8, kw[i + 3])) {
            goto done;
        }
    }
    if (bf[15].len != 0 && !need(&bf[15], (Py_ssize_t)s->n_r * 16, 8, "grasps")) {
        goto done;
    }
    s->n_grasps = bf[15].len ? s->n_r : 0;
    s->n_slack = s->n_eq ? (int)(bf[16].len / 8 / s->n_eq) : 0;
    if (bf[16].len != (Py_ssize_t)s->n_slack * s->n_eq * 8) {
        PyErr_SetString(PyExc_ValueError, "slack_cols must be n_eq x n_slack");
        goto done;
    }
    s->rx_rows = -1;
    if (!allocate(s) || !set_layout(s, &bf[0], &bf[1], &bf[2], &bf[3], &bf[4])) {
        goto done;
    }
    copy_doubles(s->c_sign, &bf[5]);
    copy_doubles(s->basis, &bf[6]);
    copy_doubles(s->s0, &bf[7]);
    copy_doubles(s->tool0, &bf[8]);
    double *limits[6] = {s->lower, s->upper, s->vmax, s->amax, s->jmax, s->weights};
    for (int i = 0; i < 6; i++) {
        copy_doubles(limits[i], &bf[9 + i]);
    }
    for (int j = 0; j < s->nj; j++) {
        s->H0[(ptrdiff_t)j * s->nj + j] = s->weights[j];
        s->H1[(ptrdiff_t)j * s->nj + j] = s->weights[j];
    }
    if (s->n_grasps) {
        copy_doubles(s->grasps, &bf[15]);
    }
    if (s->n_slack) {
        s->slack_cols = PyMem_Malloc((size_t)bf[16].len);
        if (s->slack_cols == NULL) {
            PyErr_NoMemory();
            goto done;
        }
        copy_doubles(s->slack_cols, &bf[16]);
    }
    ok = 1;
done:
    for (int i = 0; i < 17; i++) {
        if (bf[i].obj != NULL) {
            PyBuffer_Release(&bf[i]);
        }
    }
    return ok ? 0 : -1;
}

static void step_dealloc(Step *s) {
    PyMem_Free(s->slack_cols);
    PyMem_Free(s->rx);
    PyMem_Free(s->rx_sense);
    PyMem_Free(s->stack);
    PyMem_Free(s->stack_sense);
    if (s->coll != NULL) {
        collision_free(s->coll);
    }
    PyMem_Free(s->block);
    Py_TYPE(s)->tp_free((PyObject *)s);
}

/* An optional input: empty (None) or nj doubles. */
static int optional(const Py_buffer *b, int nj, const double **out, const char *name) {
    if (b->len == 0) {
        *out = NULL;
        return 1;
    }
    *out = b->buf;
    return need(b, nj, 8, name);
}

/* Copy the step's results to the caller's buffers (empty kinematics buffers: skipped). */
static int write_out(const Step *s, Py_buffer *out) {
    const Py_ssize_t nn = (Py_ssize_t)s->n * s->n_r;
    if (!need(&out[0], s->nj, 8, "x_out") || !need(&out[1], s->nj, 8, "q_out")) {
        return 0;
    }
    memcpy(out[0].buf, s->x, (size_t)s->nj * sizeof(double));
    memcpy(out[1].buf, s->qn, (size_t)s->nj * sizeof(double));
    if (out[2].len == 0) {
        return 1;
    }
    if (!need(&out[2], (Py_ssize_t)s->n_r * 16, 8, "tools_out") ||
        !need(&out[3], nn * 6, 8, "screws_out") ||
        !need(&out[4], nn * 16 + (Py_ssize_t)s->n_r * 16, 8, "prefix_out")) {
        return 0;
    }
    memcpy(out[2].buf, s->tools_n, (size_t)out[2].len);
    memcpy(out[3].buf, s->screws_n, (size_t)out[3].len);
    memcpy(out[4].buf, s->prefix_n, (size_t)out[4].len);
    return 1;
}

/* The caller's rows G (m_in x nj) and h (m_in) for this step (empty: none). */
static int set_rows(Step *s, const Py_buffer *g, const Py_buffer *h) {
    const Py_ssize_t m_in = h->len / 8;
    if (h->len % 8 || !need(g, m_in * s->nj, 8, "G") || m_in > INT_MAX / 2 ||
        !ensure_rows(s, (int)m_in)) {
        return 0;
    }
    s->G = g->buf;
    s->h_in = h->buf;
    s->m_in = (int)m_in;
    return 1;
}

/*
 * step(q, targets, nxt, h, previous_dt, stops, correct, previous, earlier, predicted,
 *      G, h_rows, linear, x_out, q_out, tools_out, screws_out, prefix_out[, k])
 *   -> (code, residual, corrections, error, solve_time, condition, relaxed, slack,
 *       clearance, closest, rows, held)
 * (condition: of N_s N_s' for the pseudo-inverse, else 0)
 * G, h_rows: the step's rows G x <= h_rows from the collision terms (empty: none).
 * k >= 0 after set_collision: step k computes the damper's rows itself (G, h_rows empty),
 * its memory linked when it is of step k - 1 and, once solved, of step k; it answers the
 * clearance [m], the closest pair (-1: no row), the rows and the remembered rows held
 * tight (VelocityDamper.diagnose; NaN, -1, 0, 0 otherwise).
 */
static PyObject *step_call(Step *s, PyObject *args) {
    Py_buffer in[9], out[5];
    StepInput si;
    long long k = -1;
    memset(in, 0, sizeof(in));
    memset(out, 0, sizeof(out));
    memset(&si, 0, sizeof(si));
    if (!PyArg_ParseTuple(args, "y*y*y*ddppy*y*y*y*y*y*w*w*w*w*w*|L", &in[0], &in[1], &in[2],
                          &si.h, &si.previous_dt, &si.stops, &si.correct, &in[3], &in[4],
                          &in[5], &in[6], &in[7], &in[8], &out[0], &out[1], &out[2],
                          &out[3], &out[4], &k)) {
        return NULL;
    }
    PyObject *result = NULL;
    if (daqp_quadprog_entry == NULL) {
        PyErr_SetString(PyExc_RuntimeError, "daqp is not bound (bind_daqp)");
        goto done;
    }
    if (!need(&in[0], s->nj, 8, "q") || !need(&in[1], (Py_ssize_t)s->n_r * 16, 8, "targets") ||
        !need(&in[2], (Py_ssize_t)s->n_r * 16, 8, "nxt") ||
        !optional(&in[3], s->nj, &si.previous, "previous") ||
        !optional(&in[4], s->nj, &si.earlier, "earlier") ||
        !optional(&in[5], s->nj, &si.predicted, "predicted") ||
        !optional(&in[8], s->nj, &s->linear, "linear") ||
        !set_rows(s, &in[6], &in[7])) {
        goto done;
    }
    if (!(si.h > 0.0) || !isfinite(si.h)) {
        PyErr_SetString(PyExc_ValueError, "h must be positive and finite");
        goto done;
    }
    si.collide = k >= 0 && s->coll != NULL;
    si.k = (int64_t)k;
    if (si.collide && s->m_in) {
        PyErr_SetString(PyExc_ValueError, "the step computes its collision rows: G, h_rows "
                        "must be empty");
        goto done;
    }
    si.q = in[0].buf;
    si.want_kinematics = out[2].len != 0;
    si.targets = in[1].buf;
    si.nxt = in[2].buf;
    int corrections = 0;
    double error = 0.0, solve_time = 0.0;
    s->residual = s->condition = s->slack = 0.0;
    s->relaxed = 0;
    const int code = run_step(s, &si, &corrections, &error, &solve_time);
    if (code == STEP_OK && !write_out(s, out)) {
        goto done;
    }
    const Collision *c = s->coll;
    const int fused = si.collide && code == STEP_OK;
    if (fused) {
        collision_commit(s, si.q, si.h, si.k);
    }
    result = Py_BuildValue("(ididddiddnnn)", code, s->residual, corrections, error, solve_time,
                           s->condition, s->relaxed, s->slack, fused ? c->clearance : NAN,
                           (Py_ssize_t)(fused ? c->closest : -1),
                           (Py_ssize_t)(fused ? c->mp : 0), (Py_ssize_t)(fused ? c->held : 0));
done:
    s->m_in = 0;
    s->linear = NULL;
    for (int i = 0; i < 9; i++) {
        PyBuffer_Release(&in[i]);
    }
    for (int i = 0; i < 5; i++) {
        PyBuffer_Release(&out[i]);
    }
    return result;
}

/* ---- the online controller's tick ---------------------------------------------------- */

/* exp of a twist xi = [w; v] to a 4x4 pose (kdqp.se3.exp6). */
static void exp_twist(const double *xi, double *out) {
    const double *w = xi, *v = xi + 3;
    const double theta = sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2]);
    double a, b, c;
    if (theta < 1e-6) {
        a = 1.0 - theta * theta / 6.0;
        b = 0.5 - theta * theta / 24.0;
        c = 1.0 / 6.0 - theta * theta / 120.0;
    } else {
        a = sin(theta) / theta;
        const double half = sin(0.5 * theta) / theta;
        b = 2.0 * half * half;
        c = (theta - sin(theta)) / (theta * theta * theta);
    }
    const double k[9] = {0.0, -w[2], w[1], w[2], 0.0, -w[0], -w[1], w[0], 0.0};
    double k2[9];
    for (int i = 0; i < 3; i++) {
        for (int j = 0; j < 3; j++) {
            k2[3 * i + j] = k[3 * i] * k[j] + k[3 * i + 1] * k[3 + j] + k[3 * i + 2] * k[6 + j];
        }
    }
    memset(out, 0, 16 * sizeof(double));
    out[15] = 1.0;
    for (int i = 0; i < 3; i++) {
        double p = 0.0;
        for (int j = 0; j < 3; j++) {
            const double eye = i == j ? 1.0 : 0.0;
            out[4 * i + j] = eye + a * k[3 * i + j] + b * k2[3 * i + j];
            p += (eye + b * k[3 * i + j] + c * k2[3 * i + j]) * v[j];
        }
        out[4 * i + 3] = p;
    }
}

/* out = a b^-1 for rigid 4x4 poses. */
static void times_inverse(const double *a, const double *b, double *out) {
    double inv[16];
    memset(inv, 0, sizeof(inv));
    for (int i = 0; i < 3; i++) {
        for (int j = 0; j < 3; j++) {
            inv[4 * i + j] = b[4 * j + i];
        }
        inv[4 * i + 3] = -(b[i] * b[3] + b[4 + i] * b[7] + b[8 + i] * b[11]);
    }
    inv[15] = 1.0;
    matmul44(a, inv, out);
}

/* The tick's poses: desired tools (pose grasp_r, or the given tool poses), where they
 * are wanted after dt (exp(dt twist_r) desired_r), and the equality's targets (with a
 * share alpha of the error fed back: nxt_r desired_r^-1 exp(alpha log(desired_r tools_r^-1))
 * tools_r, Planner._partial_targets). 0 when a rotation error is near pi. */
static int tick_poses(Step *s, const double *pose, const double *twist, int per_tool,
                      double dt) {
    for (int r = 0; r < s->n_r; r++) {
        double *d = s->desired + 16 * r, *nx = s->nxt + 16 * r, step[6], e[16];
        if (s->n_grasps) {
            matmul44(pose, s->grasps + 16 * r, d);
        } else {
            memcpy(d, pose + 16 * r, 16 * sizeof(double));
        }
        const double *tw = twist + (per_tool ? 6 * r : 0);
        for (int k = 0; k < 6; k++) {
            step[k] = dt * tw[k];
        }
        exp_twist(step, e);
        matmul44(e, d, nx);
        if (s->alpha == 1.0) {
            memcpy(s->targets + 16 * r, nx, 16 * sizeof(double));
            continue;
        }
        double err[6], share[16], left[16];
        if (!log_relative(d, s->tools + 16 * r, err)) {
            return 0;
        }
        for (int k = 0; k < 6; k++) {
            err[k] *= s->alpha;
        }
        exp_twist(err, share);
        times_inverse(nx, d, left);
        matmul44(left, share, s->tmp44);
        matmul44(s->tmp44, s->tools + 16 * r, s->targets + 16 * r);
    }
    return 1;
}

/* After a solved tick: the prediction, the previous speeds (Planner._finish), dt.
 * used_speed0 may be s->speed0 itself: it is copied before speed0 is overwritten. */
static void tick_remember(Step *s, const double *used_speed0, int has_used0, double dt) {
    for (int i = 0; i < s->nj; i++) {
        s->pred[i] = s->has_prevx ? 2.0 * s->x[i] - s->prevx[i] : s->x[i];
        s->prevx[i] = s->x[i];
    }
    if (has_used0) {
        memcpy(s->speed1, used_speed0, (size_t)s->nj * sizeof(double));
    }
    memcpy(s->speed0, s->x, (size_t)s->nj * sizeof(double));
    s->has_speed1 = has_used0;
    s->has_speed0 = s->has_pred = s->has_prevx = 1;
    s->previous_dt = dt;
}

/* A C-contiguous float64 buffer of obj (writable when asked); TypeError otherwise. */
static int get_doubles(PyObject *obj, Py_buffer *view, const char *name, int writable) {
    const int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, view, flags) < 0) {
        return 0;
    }
    const char *f = view->format;
    if (view->itemsize != 8 || f == NULL ||
        !(strcmp(f, "d") == 0 || strcmp(f, "<d") == 0 || strcmp(f, "=d") == 0)) {
        PyBuffer_Release(view);
        memset(view, 0, sizeof(*view));
        PyErr_Format(PyExc_TypeError, "%s must be a C-contiguous float64 array", name);
        return 0;
    }
    return 1;
}

/* A target array, or a list/tuple of up to cap arrays of width numbers each gathered into
 * room (the view then describes room; view->obj stays NULL: nothing to release). */
static int get_targets(PyObject *obj, Py_buffer *view, const char *name, int width,
                       double *room, int cap) {
    if (!PyList_Check(obj) && !PyTuple_Check(obj)) {
        return get_doubles(obj, view, name, 0);
    }
    const Py_ssize_t count = PySequence_Fast_GET_SIZE(obj);
    if (count > cap) {
        PyErr_Format(PyExc_ValueError, "%s: %zd targets for %d robots", name, count, cap);
        return 0;
    }
    for (Py_ssize_t i = 0; i < count; i++) {
        Py_buffer item;
        if (!get_doubles(PySequence_Fast_GET_ITEM(obj, i), &item, name, 0)) {
            return 0;
        }
        const int fits = item.len == (Py_ssize_t)width * 8;
        if (fits) {
            memcpy(room + (ptrdiff_t)i * width, item.buf, (size_t)item.len);
        }
        PyBuffer_Release(&item);
        if (!fits) {
            PyErr_Format(PyExc_ValueError, "%s[%zd] must hold %d numbers", name, i, width);
            return 0;
        }
    }
    memset(view, 0, sizeof(*view));
    view->buf = room;
    view->len = count * width * 8;
    return 1;
}

/* CollisionModel.distances' generic pairs (rows sub = -1 of the exact phase): their
 * distance by the polytope cores (distance.shape_distance: core), the witness a in shape
 * a's frame, kept when within d_i (in order); *lower takes their distances. Returns the
 * rows left. */
static ptrdiff_t generic_rows(Collision *c, rows_out *out, double *lower) {
    ptrdiff_t kept = 0;
    for (ptrdiff_t i = 0; i < out->m; i++) {
        if (out->sub[i] == -1) {
            const int64_t e[2] = {c->in.IA[out->pairs[i]], c->in.IB[out->pairs[i]]};
            core_t core[2];
            double *work = c->core_work, w[10];
            for (int k = 0; k < 2; k++) {
                const int kind = (int)c->core_kind[e[k]];
                core_place(&core[k], kind, c->in.RAD[e[k]], c->in.HL[e[k]],
                           c->core_floats + c->core_float_at[e[k]],
                           c->core_ints + c->core_int_at[e[k]], c->core_cnt + 5 * e[k],
                           c->poses + 16 * e[k], work);
                work += core_scratch(kind, c->core_cnt + 5 * e[k]);
            }
            core_distance(&core[0], &core[1], w);
            out->d[i] = w[0];
            memcpy(out->pa + 3 * i, w + 1, 3 * sizeof(double));
            memcpy(out->pb + 3 * i, w + 4, 3 * sizeof(double));
            memcpy(out->n + 3 * i, w + 7, 3 * sizeof(double));
            out->sub[i] = 0;
            *lower = w[0] < *lower ? w[0] : *lower;
            const double *pose = c->poses + 16 * e[0];
            for (int j = 0; j < 3; j++) {  /* (p_a - t_a) @ R_a */
                double u = 0.0;
                for (int k = 0; k < 3; k++) {
                    u += (w[1 + k] - pose[4 * k + 3]) * pose[4 * k + j];
                }
                c->local[3 * i + j] = u;
            }
            if (!(w[0] <= c->d_i)) {
                continue;  /* beyond d_i: no row */
            }
        }
        if (kept != i) {
            out->pairs[kept] = out->pairs[i];
            out->sub[kept] = out->sub[i];
            out->d[kept] = out->d[i];
            memcpy(out->pa + 3 * kept, out->pa + 3 * i, 3 * sizeof(double));
            memcpy(out->pb + 3 * kept, out->pb + 3 * i, 3 * sizeof(double));
            memcpy(out->n + 3 * kept, out->n + 3 * i, 3 * sizeof(double));
            memcpy(c->local + 3 * kept, c->local + 3 * i, 3 * sizeof(double));
        }
        kept++;
    }
    return kept;
}

/* The damper's rows of the tick at q (kinematics at q in s->prefix, s->screws, s->tools)
 * into s->G, s->h_in, s->m_in, the clearance, the closest pair and the rows of the
 * remembered step held tight (VelocityDamper.diagnose); 0 (nothing set) for a non-finite
 * shape pose or a row the kernels leave to Python: the Python tick redoes it. link: whether
 * the memory is of the previous step (a tick's always is; a planner step's when it is of
 * step k - 1, as VelocityDamper._rows links it). */
static int collide(Step *s, const double *q, double dt, int link) {
    Collision *c = s->coll;
    const int n_r = s->n_r, nj = s->nj;
    if (c->carrier >= 0) {
        matmul44(s->tools + 16 * c->carrier, c->obj_in_tool, c->obj);
    }
    for (ptrdiff_t e = 0; e < c->n_el; e++) {  /* CollisionModel.place */
        const int64_t r = c->place_robot[e];
        if (r < 0) {
            continue;  /* static: its pose was set once */
        }
        const double *disp = r == n_r ? c->obj
                                      : s->prefix + 16 * (c->place_body[e] * n_r + r);
        matmul44(disp, c->frames + 16 * e, c->poses + 16 * e);
    }
    double lower_sq, lower;
    ptrdiff_t n_extra, n_generic;
    const ptrdiff_t n_cand = exact_prepare(&c->in, c->box_center, c->box_half, c->offset,
                                           c->work, c->cand, &lower_sq, &n_extra);
    if (n_cand < 0 || n_extra > c->n_extra) {
        return 0;
    }
    rows_out out = {c->cap, 0, c->pairs, c->sub, c->d, c->pa, c->pb, c->nrm};
    if (!exact_finish(&c->in, c->cand, n_cand, lower_sq, c->xs, &out, c->local, &lower,
                      &n_generic)) {
        return 0;
    }
    const ptrdiff_t m = n_generic ? generic_rows(c, &out, &lower) : out.m;
    rate_rows(m, c->pairs, c->pa, c->pb, c->nrm, c->in.IA, c->in.IB, c->mover, c->body,
              c->sv, c->starts, nj, c->J);
    double clearance = m ? c->d[0] : lower;  /* the smallest distance, NaN propagating */
    ptrdiff_t closest = m ? 0 : -1;           /* its first row (numpy's argmin) */
    for (ptrdiff_t i = 0; i < m; i++) {
        c->keys[i] = 16 * c->pairs[i] + c->sub[i];
        if (clearance == clearance && (c->d[i] < clearance || c->d[i] != c->d[i])) {
            closest = i;
        }
        clearance = (c->d[i] < clearance || c->d[i] != c->d[i]) ? c->d[i] : clearance;
    }
    const int linked = c->linked && link;
    const double share = -expm1(-c->gain * dt / (c->d_i - c->d_s));  /* damper.share */
    const damper_memory prev = {c->mp, nj, c->keys_prev, c->d_prev, c->J_prev, c->local_prev,
                                c->h_prev, c->dt_prev};
    for (int j = 0; linked && j < nj; j++) {
        c->dq[j] = q[j] - c->q_prev[j];
    }
    c->held = damper_bounds(m, c->keys, c->d, c->local, c->kind, c->slot,
                            linked ? &prev : NULL, linked ? nj : 0, c->dq, &c->par, share, dt,
                            c->h);
    c->closest = closest < 0 ? -1 : c->pairs[closest];
    for (ptrdiff_t i = 0; i < m * nj; i++) {
        c->G[i] = -c->J[i];
    }
    s->G = c->G;
    s->h_in = c->h;
    s->m_in = (int)m;
    c->m = m;
    c->clearance = clearance;
    return 1;
}

/* After a solved tick (or step k): its rows become the damper's memory
 * (VelocityDamper._prev, of step k). */
static void collision_commit(Step *s, const double *q, double dt, int64_t k) {
    Collision *c = s->coll;
#define SWAP(T, a, b) do { T t_ = c->a; c->a = c->b; c->b = t_; } while (0)
    SWAP(int64_t *, keys, keys_prev);
    SWAP(double *, d, d_prev);
    SWAP(double *, J, J_prev);
    SWAP(double *, local, local_prev);
    SWAP(double *, h, h_prev);
#undef SWAP
    c->mp = c->m;
    memcpy(c->q_prev, q, (size_t)s->nj * sizeof(double));
    c->dt_prev = dt;
    c->step_prev = k;
    c->linked = 1;
}

/* Copy and check the model's tables (b: the buffers of set_collision's order). */
enum { C_RADIUS, C_HL, C_HE, C_BC, C_BH, C_IA, C_IB, C_KIND, C_PROBOT, C_PBODY, C_FRAMES,
       C_POSES, C_MOVER, C_BODY, C_STARTS, C_OBJ, C_CKIND, C_CFAT, C_CIAT, C_CFLOATS, C_CINTS,
       C_COUNT };

static int collision_check(const Step *s, Py_buffer *b, ptrdiff_t n, ptrdiff_t np_,
                           int carrier) {
    static const char *names[C_COUNT] = {
        "radius", "half_length", "half_extents", "box_center", "box_half", "ia", "ib",
        "kind", "place_robot", "place_body", "frames", "poses", "mover", "body", "starts",
        "object_in_tool", "core_kind", "core_float_at", "core_int_at", "core_floats",
        "core_ints"};
    const Py_ssize_t sizes[C_COUNT] = {n, n, 3 * n, 3 * n, 3 * n, np_, np_, np_, n, n,
                                       16 * n, 16 * n, n, n, s->n_r,
                                       b[C_OBJ].len ? 16 : 0, n, n + 1, n + 1,
                                       b[C_CFLOATS].len / 8, b[C_CINTS].len / 8};
    for (int k = 0; k < C_COUNT; k++) {
        if (!need(&b[k], sizes[k], 8, names[k])) {
            return 0;
        }
    }
    const int64_t *ia = b[C_IA].buf, *ib = b[C_IB].buf, *kind = b[C_KIND].buf;
    const int64_t *pr = b[C_PROBOT].buf, *pb = b[C_PBODY].buf, *mv = b[C_MOVER].buf,
                  *bd = b[C_BODY].buf, *st = b[C_STARTS].buf;
    for (ptrdiff_t p = 0; p < np_; p++) {
        if (ia[p] < 0 || ia[p] >= n || ib[p] < 0 || ib[p] >= n ||
            kind[p] < KIND_SS || kind[p] > KIND_GENERIC) {
            PyErr_SetString(PyExc_ValueError, "pair elements or kind out of range");
            return 0;
        }
    }
    for (ptrdiff_t e = 0; e < n; e++) {
        const int on_robot = pr[e] >= 0 && pr[e] < s->n_r;
        if (pr[e] < -1 || pr[e] > s->n_r || (on_robot && (pb[e] < 0 || pb[e] > s->dof[pr[e]]))
            || (pr[e] == s->n_r && (carrier < 0 || b[C_OBJ].len == 0)) ||
            mv[e] < -1 || mv[e] >= s->n_r || (mv[e] >= 0 && (bd[e] < 0 || bd[e] > s->dof[mv[e]]))) {
            PyErr_SetString(PyExc_ValueError, "element robot or body out of range");
            return 0;
        }
    }
    for (int r = 0; r < s->n_r; r++) {
        if (st[r] < 0 || st[r] + s->dof[r] > s->nj) {
            PyErr_SetString(PyExc_ValueError, "robot columns beyond the joints");
            return 0;
        }
    }
    if (carrier < -1 || carrier >= s->n_r) {
        PyErr_SetString(PyExc_ValueError, "carrier out of range");
        return 0;
    }
    return 1;
}

/* Check the cores of the generic pairs (each a polytope, or a polytope and a segment) and
 * copy them into c (one more allocation); 0 with the error set. */
static int collision_cores(Collision *c, Py_buffer *b) {
    const ptrdiff_t n = c->n_el, n_fl = b[C_CFLOATS].len / 8, n_in = b[C_CINTS].len / 8;
    const int64_t *kind = b[C_CKIND].buf, *fat = b[C_CFAT].buf, *iat = b[C_CIAT].buf;
    const size_t bytes = (size_t)(3 * n + 2 + n_in) * sizeof(int64_t) +
                         (size_t)(5 * n) * sizeof(ptrdiff_t) + (size_t)n_fl * sizeof(double);
    char *block = PyMem_Calloc(bytes, 1);
    if (block == NULL) {
        PyErr_NoMemory();
        return 0;
    }
    c->core_block = block;
    c->core_kind = (int64_t *)block;
    c->core_float_at = c->core_kind + n;
    c->core_int_at = c->core_float_at + n + 1;
    c->core_ints = c->core_int_at + n + 1;
    c->core_cnt = (ptrdiff_t *)(c->core_ints + n_in);
    c->core_floats = (double *)(c->core_cnt + 5 * n);
    memcpy(c->core_floats, b[C_CFLOATS].buf, (size_t)b[C_CFLOATS].len);
    memcpy(c->core_ints, b[C_CINTS].buf, (size_t)b[C_CINTS].len);
    const char *bad = NULL;
    for (ptrdiff_t e = 0; e < n && bad == NULL; e++) {
        c->core_kind[e] = kind[e];
        c->core_float_at[e] = fat[e];
        c->core_int_at[e] = iat[e];
        if (kind[e] < -1 || kind[e] > CORE_SEGMENT || fat[e] < 0 || fat[e] > fat[e + 1] ||
            fat[e + 1] > n_fl || iat[e] < 0 || iat[e] > iat[e + 1] || iat[e + 1] > n_in) {
            bad = "core kinds or packed polytope offsets out of range";
        } else if (kind[e] == CORE_POLYTOPE &&
                   packed_check(c->core_ints + iat[e], iat[e + 1] - iat[e],
                                fat[e + 1] - fat[e], c->core_cnt + 5 * e) != PACKED_OK) {
            bad = "a packed polytope of the wrong size or with indices out of range";
        }
    }
    ptrdiff_t work = 0;
    for (ptrdiff_t p = 0; p < c->n_pairs && bad == NULL; p++) {
        const int64_t a = c->in.IA[p], bb = c->in.IB[p];
        if (c->kind[p] != KIND_GENERIC) {
            continue;
        }
        if (kind[a] < 0 || kind[bb] < 0 || (kind[a] == CORE_SEGMENT && kind[bb] == CORE_SEGMENT)) {
            bad = "a generic pair without polytope cores (e.g. a cylinder)";
        } else {
            const ptrdiff_t need_ = core_scratch((int)kind[a], c->core_cnt + 5 * a) +
                                    core_scratch((int)kind[bb], c->core_cnt + 5 * bb);
            work = need_ > work ? need_ : work;
        }
    }
    if (bad == NULL) {
        c->core_work = PyMem_Malloc((size_t)(work + 1) * sizeof(double));
        if (c->core_work == NULL) {
            PyErr_NoMemory();
            return 0;
        }
        return 1;
    }
    PyErr_SetString(PyExc_ValueError, bad);
    return 0;
}

static void collision_free(Collision *c) {
    PyMem_Free(c->core_work);
    PyMem_Free(c->core_block);
    PyMem_Free(c->block);
}

/* Carve the collision buffers out of one allocation. */
static Collision *collision_allocate(const Step *s, ptrdiff_t n, ptrdiff_t np_, ptrdiff_t cap,
                                     ptrdiff_t n_extra) {
    const size_t nj = (size_t)s->nj, un = (size_t)n, uc = (size_t)cap;
    const size_t doubles = un * (1 + 1 + 3 + 3 + 3 + 16 + 16 + 12) + uc * (3 * 3 + 2 + 2 * 3 + 2) +
                           uc * nj * 3 + 2 * nj + 16;
    const size_t ints = (size_t)np_ * (3 + 16 + 1) + un * 4 + (size_t)s->n_r + uc * 4;
    const size_t bytes = sizeof(Collision) + doubles * sizeof(double) + ints * sizeof(int64_t) +
                         ((size_t)n_extra + 1) * sizeof(extra_row) +
                         (size_t)s->n_r * sizeof(screw_view);
    char *block = PyMem_Calloc(bytes, 1);
    if (block == NULL) {
        PyErr_NoMemory();
        return NULL;
    }
    Collision *c = (Collision *)block;
    c->block = block;
    double *d = (double *)(block + sizeof(Collision));
#define TAKE(field, count) do { c->field = d; d += (count); } while (0)
    double *rad = d, *hl = d + un, *he = d + 2 * un;
    d += 5 * un;
    c->box_center = d;
    d += 3 * un;
    c->box_half = d;
    d += 3 * un;
    c->in.RAD = rad;
    c->in.HL = hl;
    c->in.HE = he;
    TAKE(frames, 16 * un); TAKE(poses, 16 * un); TAKE(work, 12 * un);
    TAKE(pa, 3 * uc); TAKE(pb, 3 * uc); TAKE(nrm, 3 * uc);
    TAKE(d, uc); TAKE(d_prev, uc); TAKE(local, 3 * uc); TAKE(local_prev, 3 * uc);
    TAKE(h, uc); TAKE(h_prev, uc);
    TAKE(G, uc * nj); TAKE(J, uc * nj); TAKE(J_prev, uc * nj);
    TAKE(dq, nj); TAKE(q_prev, nj); TAKE(obj_in_tool, 16);
#undef TAKE
    int64_t *ip = (int64_t *)d;
#define TAKE(field, count) do { c->field = ip; ip += (count); } while (0)
    TAKE(kind, (size_t)np_);
    c->in.IA = ip;
    ip += np_;
    c->in.IB = ip;
    ip += np_;
    TAKE(slot, 16 * (size_t)np_); TAKE(cand, (size_t)np_);
    TAKE(place_robot, un); TAKE(place_body, un); TAKE(mover, un); TAKE(body, un);
    TAKE(starts, (size_t)s->n_r);
    TAKE(pairs, uc); TAKE(sub, uc); TAKE(keys, uc); TAKE(keys_prev, uc);
#undef TAKE
    c->xs = (extra_row *)ip;
    c->sv = (screw_view *)(c->xs + n_extra + 1);
    return c;
}

/* The most rows (model.ROWS_PER_KIND) and extra rows the exact phase may give. */
static void collision_capacity(const int64_t *kind, ptrdiff_t np_, ptrdiff_t *cap,
                               ptrdiff_t *n_extra) {
    *cap = *n_extra = 0;
    for (ptrdiff_t p = 0; p < np_; p++) {
        const ptrdiff_t rows = kind[p] == KIND_SS ? ROWS_SS : (kind[p] == KIND_SB ? ROWS_SB : 1);
        *cap += rows;
        *n_extra += rows - 1;
    }
}

/* Room for the stacked QP and the relaxed QP with cap rows: no allocation in a tick. */
static int collision_room(Step *s, ptrdiff_t cap) {
    if (cap > INT_MAX / 4 || !ensure_rows(s, (int)cap)) {
        if (!PyErr_Occurred()) {
            PyErr_SetString(PyExc_ValueError, "too many collision rows");
        }
        return 0;
    }
    if (s->relax && !s->pinv && s->n_slack > 0) {
        s->m_in = (int)cap;
        const int ok = ensure_relaxed(s);
        s->m_in = 0;
        if (!ok) {
            PyErr_NoMemory();
            return 0;
        }
    }
    return 1;
}

/* Fill c (allocated by collision_allocate for the checked buffers b): the constants of
 * the exact phase (in: d_i, feature_distance, band, dedup, cos2), the damper's, the tables,
 * the polytope cores and the views of the tick's screws. 0 with the error set. */
static int collision_fill(const Step *s, Collision *c, Py_buffer *b, const exact_in *in,
                          int offset, int carrier, double gain, const damper_params *par) {
    const ptrdiff_t n = c->n_el, np_ = c->n_pairs;
    c->offset = offset;
    c->carrier = b[C_OBJ].len ? carrier : -1;
    c->par = *par;
    c->gain = gain;
    c->d_i = in->d_i;
    c->d_s = par->d_s;
    c->in.n = n;
    c->in.n_pairs = np_;
    c->in.P = c->poses;
    c->in.KIND = c->kind;
    c->in.d_i = in->d_i;
    c->in.feature_distance = in->feature_distance;
    c->in.band = in->band;
    c->in.dedup = in->dedup;
    c->in.cos2 = in->cos2;
    void *to[C_CKIND] = {(void *)c->in.RAD, (void *)c->in.HL, (void *)c->in.HE,
                         (void *)c->box_center, (void *)c->box_half, (void *)c->in.IA,
                         (void *)c->in.IB, c->kind, c->place_robot, c->place_body, c->frames,
                         c->poses, c->mover, c->body, c->starts, c->obj_in_tool};
    for (int k = 0; k < C_CKIND; k++) {
        memcpy(to[k], b[k].buf, (size_t)b[k].len);
    }
    for (ptrdiff_t i = 0; i < 16 * np_; i++) {
        c->slot[i] = -1;
    }
    for (int r = 0; r < s->n_r; r++) {  /* the screws of robot r at q: s->screws[j, r, :] */
        c->sv[r].base = (const char *)(s->screws + 6 * r);
        c->sv[r].stride_c = (ptrdiff_t)sizeof(double);
        c->sv[r].stride_j = 6 * (ptrdiff_t)s->n_r * (ptrdiff_t)sizeof(double);
    }
    return collision_cores(c, b);
}

/*
 * set_collision(radius, half_length, half_extents, box_center, box_half, offset, ia, ib,
 *     kind, place_robot, place_body, frames, poses, mover, body, starts, object_in_tool,
 *     carrier, d_i, feature_distance, band, dedup, cos2, d_s, gain, switch_limit,
 *     witness_jump, active_tol, curvature, core_kind, core_float_at, core_int_at,
 *     core_floats, core_ints): from now on each tick computes the velocity damper's rows
 * itself (kdqp.collision.damper.VelocityDamper.kernel_tables gives the arguments).
 */
static PyObject *set_collision_call(Step *s, PyObject *args, PyObject *kwds) {
    static char *kw[] = {"radius", "half_length", "half_extents", "box_center", "box_half",
                         "offset", "ia", "ib", "kind", "place_robot", "place_body", "frames",
                         "poses", "mover", "body", "starts", "object_in_tool", "carrier",
                         "d_i", "feature_distance", "band", "dedup", "cos2", "d_s", "gain",
                         "switch_limit", "witness_jump", "active_tol", "curvature",
                         "core_kind", "core_float_at", "core_int_at", "core_floats",
                         "core_ints", NULL};
    Py_buffer b[C_COUNT];
    int offset, carrier;
    double gain;
    exact_in in;
    damper_params par;
    memset(b, 0, sizeof(b));
    if (!PyArg_ParseTupleAndKeywords(
            args, kwds, "y*y*y*y*y*py*y*y*y*y*y*y*y*y*y*y*idddddddddddy*y*y*y*y*", kw,
            &b[C_RADIUS], &b[C_HL], &b[C_HE], &b[C_BC], &b[C_BH], &offset, &b[C_IA], &b[C_IB],
            &b[C_KIND], &b[C_PROBOT], &b[C_PBODY], &b[C_FRAMES], &b[C_POSES], &b[C_MOVER],
            &b[C_BODY], &b[C_STARTS], &b[C_OBJ], &carrier, &in.d_i, &in.feature_distance,
            &in.band, &in.dedup, &in.cos2, &par.d_s, &gain, &par.switch_limit,
            &par.witness_jump, &par.active_tol, &par.curvature, &b[C_CKIND], &b[C_CFAT],
            &b[C_CIAT], &b[C_CFLOATS], &b[C_CINTS])) {
        return NULL;
    }
    PyObject *result = NULL;
    const ptrdiff_t n = b[C_RADIUS].len / 8, np_ = b[C_IA].len / 8;
    ptrdiff_t cap, n_extra;
    if (s->coll != NULL || s->pinv || !(gain > 0.0) || !(in.d_i > par.d_s) ||
        !isfinite(in.d_i)) {
        PyErr_SetString(PyExc_ValueError, "collision already set, a pseudo-inverse step, or "
                        "bad damper settings");
        goto done;
    }
    if (!collision_check(s, b, n, np_, carrier)) {
        goto done;
    }
    collision_capacity(b[C_KIND].buf, np_, &cap, &n_extra);
    Collision *c = collision_allocate(s, n, np_, cap, n_extra);
    if (c == NULL) {
        goto done;
    }
    c->n_el = n;
    c->n_pairs = np_;
    c->cap = cap;
    c->n_extra = n_extra;
    if (!collision_fill(s, c, b, &in, offset, carrier, gain, &par) || !collision_room(s, cap)) {
        collision_free(c);
        goto done;
    }
    s->coll = c;
    result = Py_NewRef(Py_None);
done:
    for (int k = 0; k < C_COUNT; k++) {
        PyBuffer_Release(&b[k]);
    }
    return result;
}

static int need_collision(const Step *s) {
    if (s->coll == NULL) {
        PyErr_SetString(PyExc_RuntimeError, "no collision model (set_collision)");
        return 0;
    }
    return 1;
}

/* collision_state() -> None (no previous tick), or (keys, d, J, q, h, dt, local): the
 * damper's memory of the previous tick (bytes of int64 / float64; J m x nj, local m x 3). */
static PyObject *collision_state_get(Step *s, PyObject *noargs) {
    (void)noargs;
    if (!need_collision(s)) {
        return NULL;
    }
    const Collision *c = s->coll;
    if (!c->linked) {
        Py_RETURN_NONE;
    }
    const Py_ssize_t m = c->mp, d8 = (Py_ssize_t)sizeof(double);
    return Py_BuildValue("(y#y#y#y#y#dy#)", (const char *)c->keys_prev, m * 8,
                         (const char *)c->d_prev, m * d8, (const char *)c->J_prev,
                         m * s->nj * d8, (const char *)c->q_prev, s->nj * d8,
                         (const char *)c->h_prev, m * d8, c->dt_prev,
                         (const char *)c->local_prev, 3 * m * d8);
}

/* collision_step() -> None (no memory), or the index of the planner step the damper's
 * memory is of (-1: of a tick). */
static PyObject *collision_step_get(Step *s, PyObject *noargs) {
    (void)noargs;
    if (!need_collision(s)) {
        return NULL;
    }
    if (!s->coll->linked) {
        Py_RETURN_NONE;
    }
    return PyLong_FromLongLong((long long)s->coll->step_prev);
}

/* set_collision_state(linked, keys, d, J, q, h, dt, local[, k]): set the damper's memory
 * (as collision_state gives it; linked false: none, the other buffers may be empty), of
 * planner step k (default -1: a tick's). */
static PyObject *collision_state_set(Step *s, PyObject *args) {
    Py_buffer b[6];
    int linked;
    double dt;
    long long k = -1;
    memset(b, 0, sizeof(b));
    if (!need_collision(s) ||
        !PyArg_ParseTuple(args, "py*y*y*y*y*dy*|L", &linked, &b[0], &b[1], &b[2], &b[3],
                          &b[4], &dt, &b[5], &k)) {
        return NULL;
    }
    Collision *c = s->coll;
    PyObject *result = NULL;
    const Py_ssize_t m = b[0].len / 8;
    if (!linked) {
        c->linked = 0;
        c->mp = 0;
        result = Py_NewRef(Py_None);
        goto done;
    }
    if (m > c->cap) {
        PyErr_SetString(PyExc_ValueError, "more rows than the model has");
        goto done;
    }
    if (!need(&b[0], m, 8, "keys") || !need(&b[1], m, 8, "d") ||
        !need(&b[2], m * s->nj, 8, "J") || !need(&b[3], s->nj, 8, "q") ||
        !need(&b[4], m, 8, "h") || !need(&b[5], 3 * m, 8, "local")) {
        goto done;
    }
    const int64_t *keys = b[0].buf;
    for (Py_ssize_t i = 0; i < m; i++) {
        if (keys[i] < 0 || keys[i] >= 16 * c->n_pairs) {
            PyErr_SetString(PyExc_ValueError, "row key out of range");
            goto done;
        }
    }
    double *to[6] = {NULL, c->d_prev, c->J_prev, c->q_prev, c->h_prev, c->local_prev};
    memcpy(c->keys_prev, b[0].buf, (size_t)b[0].len);
    for (int k = 1; k < 6; k++) {
        memcpy(to[k], b[k].buf, (size_t)b[k].len);
    }
    c->mp = m;
    c->dt_prev = dt;
    c->step_prev = (int64_t)k;
    c->linked = 1;
    result = Py_NewRef(Py_None);
done:
    for (int k = 0; k < 6; k++) {
        PyBuffer_Release(&b[k]);
    }
    return result;
}

/* collision_rows(q, dt) -> None (the Python tick would compute them), or (G, h, keys, d,
 * clearance): the rows G x <= h the tick at q would stack (bytes; G m x nj), from the
 * damper's memory, which is left as it was (for tests and diagnostics). */
static PyObject *collision_rows_call(Step *s, PyObject *args) {
    PyObject *obj;
    Py_buffer q;
    double dt;
    if (!need_collision(s) || !PyArg_ParseTuple(args, "Od", &obj, &dt)) {
        return NULL;
    }
    if (!get_doubles(obj, &q, "q", 0)) {
        return NULL;
    }
    PyObject *result = NULL;
    if (need(&q, s->nj, 8, "q")) {
        if (!(dt > 0.0) || !kd_all_finite(q.buf, s->nj)) {
            result = Py_NewRef(Py_None);
        } else {
            kinematics(s, q.buf, s->prefix, s->screws, s->tools, s->qq);
            if (!collide(s, q.buf, dt, 1)) {
                result = Py_NewRef(Py_None);
            } else {
                const Collision *c = s->coll;
                const Py_ssize_t m = c->m, d8 = (Py_ssize_t)sizeof(double);
                result = Py_BuildValue("(y#y#y#y#d)", (const char *)c->G, m * s->nj * d8,
                                       (const char *)c->h, m * d8, (const char *)c->keys, m * 8,
                                       (const char *)c->d, m * d8, c->clearance);
            }
        }
    }
    s->m_in = 0;
    PyBuffer_Release(&q);
    return result;
}

/*
 * tick(q, pose, twist, dt, qd_previous, qd_out, G, h_rows)
 *   -> (code, task_error, active, relaxed, slack, clearance)
 *   pose: carry 4x4 (object), track R x 4 x 4; twist: 6, or R x 6 (one per tool);
 *   qd_previous: empty (the previous tick's answer) or nj; active: joints at their speed
 *   limit; G, h_rows: the collision rows (empty: none, and always empty after
 *   set_collision: the tick computes them, and the clearance, else NaN). On code 1 (also
 *   for a non-finite input) nothing is written or remembered: the Python tick redoes it.
 *   Every array must be C-contiguous float64 (TypeError otherwise).
 */
/* A carry by two or more robots: the largest gap (as kd_pose_gap) between each tool at
 * the tick's start and tool_0 grasp_0^-1 grasp_r, where the first tool and the grasps
 * put it (kdqp.controller.Tick.closure_error); NaN otherwise. */
static double closure_gap(const Step *s) {
    if (s->n_grasps < 2) {
        return NAN;
    }
    double object[16], wanted[16], worst = 0.0;
    times_inverse(s->tools, s->grasps, object);
    for (int r = 1; r < s->n_r; r++) {
        matmul44(object, s->grasps + 16 * r, wanted);
        const double gap = kd_pose_gap(1, s->tools + 16 * r, wanted);
        worst = (gap > worst || gap != gap) ? gap : worst;
    }
    return worst;
}

static PyObject *tick_call(Step *s, PyObject *args) {
    Py_buffer b[6], out;
    PyObject *obj[7];
    double dt;
    memset(b, 0, sizeof(b));
    memset(&out, 0, sizeof(out));
    if (!PyArg_ParseTuple(args, "OOOdOOOO", &obj[0], &obj[1], &obj[2], &dt, &obj[3],
                          &obj[4], &obj[5], &obj[6])) {
        return NULL;
    }
    PyObject *result = NULL;
    const char *names[6] = {"q", "pose", "twist", "qd_previous", "G", "h_rows"};
    for (int i = 0; i < 6; i++) {
        int ok;
        if (i == 1 || i == 2) {  /* one pose (twist) per tool may come as a list of arrays */
            ok = get_targets(obj[i], &b[i], names[i], i == 1 ? 16 : 6,
                             i == 1 ? s->pose_in : s->twist_in, s->n_r);
        } else {
            ok = get_doubles(obj[i < 4 ? i : i + 1], &b[i], names[i], 0);
        }
        if (!ok) {
            goto done;
        }
    }
    if (!get_doubles(obj[4], &out, "qd_out", 1) || !set_rows(s, &b[4], &b[5])) {
        goto done;
    }
    if (s->coll != NULL && s->m_in) {
        PyErr_SetString(PyExc_ValueError, "the tick computes its collision rows: G, h_rows "
                        "must be empty");
        goto done;
    }
    const Py_ssize_t n_pose = s->n_grasps ? 16 : (Py_ssize_t)s->n_r * 16;
    const int per_tool = b[2].len == (Py_ssize_t)s->n_r * 48 && !s->n_grasps;
    const double *qd_prev = NULL;
    if (daqp_quadprog_entry == NULL) {
        PyErr_SetString(PyExc_RuntimeError, "daqp is not bound (bind_daqp)");
        goto done;
    }
    if (!need(&b[0], s->nj, 8, "q") || !need(&b[1], n_pose, 8, "pose") ||
        (!per_tool && !need(&b[2], 6, 8, "twist")) ||
        !optional(&b[3], s->nj, &qd_prev, "qd_previous") || !need(&out, s->nj, 8, "qd_out")) {
        goto done;
    }
    if (!(dt > 0.0) || !isfinite(dt)) {
        PyErr_SetString(PyExc_ValueError, "dt must be positive and finite");
        goto done;
    }
    const double *q = b[0].buf;
    int code = STEP_FALLBACK, active = 0;
    double task_error = NAN, closure = NAN;
    const int finite = kd_all_finite(b[0].buf, b[0].len / 8) && kd_all_finite(b[1].buf, b[1].len / 8)
                       && kd_all_finite(b[2].buf, b[2].len / 8) && kd_all_finite(b[3].buf, b[3].len / 8)
                       && kd_all_finite(b[4].buf, b[4].len / 8) && kd_all_finite(b[5].buf, b[5].len / 8);
    if (finite) {
        kinematics(s, q, s->prefix, s->screws, s->tools, s->qq);
    }
    if (finite && tick_poses(s, b[1].buf, b[2].buf, per_tool, dt) &&
        (s->coll == NULL || collide(s, q, dt, 1))) {
        task_error = kd_pose_gap(s->n_r, s->tools, s->desired);
        closure = closure_gap(s);
        const double *speed0 = qd_prev != NULL ? qd_prev : (s->has_speed0 ? s->speed0 : NULL);
        StepInput in = {q, s->targets, s->nxt, speed0, s->has_speed1 ? s->speed1 : NULL,
                        s->has_pred ? s->pred : NULL, dt, s->previous_dt, 0, 0, 0, 0, -1};
        int corrections = 0;
        double error = 0.0, solve_time = 0.0;
        s->relaxed = 0;
        s->slack = 0.0;
        code = run_step(s, &in, &corrections, &error, &solve_time);
    }
    if (code == STEP_OK) {
        /* the speed the tick used as its previous one becomes the one before */
        tick_remember(s, qd_prev != NULL ? qd_prev : s->speed0,
                      qd_prev != NULL || s->has_speed0, dt);
        if (s->coll != NULL) {
            collision_commit(s, q, dt, -1);
        }
        memcpy(out.buf, s->x, (size_t)s->nj * sizeof(double));
        for (int i = 0; i < s->nj; i++) {
            active += fabs(s->x[i]) >= s->vmax[i] * (1.0 - 1e-9);
        }
    }
    result = Py_BuildValue("(idiiddd)", code, task_error, active, s->relaxed, s->slack,
                           s->coll != NULL ? s->coll->clearance : NAN, closure);
done:
    s->m_in = 0;
    for (int i = 0; i < 6; i++) {
        if (b[i].obj != NULL) {
            PyBuffer_Release(&b[i]);
        }
    }
    if (out.obj != NULL) {
        PyBuffer_Release(&out);
    }
    return result;
}

/* kinematics(q, tools_out, screws_out, prefix_out): the robots' kinematics at q into the
 * caller's buffers (RobotGroup.kinematics' arrays, joint axis first). */
static PyObject *kinematics_call(Step *s, PyObject *args) {
    PyObject *obj[4];
    Py_buffer b[4];
    memset(b, 0, sizeof(b));
    if (!PyArg_ParseTuple(args, "OOOO", &obj[0], &obj[1], &obj[2], &obj[3])) {
        return NULL;
    }
    PyObject *result = NULL;
    const char *names[4] = {"q", "tools_out", "screws_out", "prefix_out"};
    const Py_ssize_t nn = (Py_ssize_t)s->n * s->n_r;
    const Py_ssize_t sizes[4] = {s->nj, (Py_ssize_t)s->n_r * 16, nn * 6,
                                 nn * 16 + (Py_ssize_t)s->n_r * 16};
    for (int i = 0; i < 4; i++) {
        if (!get_doubles(obj[i], &b[i], names[i], i > 0) || !need(&b[i], sizes[i], 8, names[i])) {
            goto done;
        }
    }
    kinematics(s, b[0].buf, b[3].buf, b[2].buf, b[1].buf, s->qq);
    result = Py_NewRef(Py_None);
done:
    for (int i = 0; i < 4; i++) {
        if (b[i].obj != NULL) {
            PyBuffer_Release(&b[i]);
        }
    }
    return result;
}

/* reset(at_rest): forget the previous ticks (at rest: the previous speeds are zero). */
static PyObject *reset_call(Step *s, PyObject *args) {
    int at_rest;
    if (!PyArg_ParseTuple(args, "p", &at_rest)) {
        return NULL;
    }
    memset(s->speed0, 0, (size_t)s->nj * sizeof(double));
    memset(s->speed1, 0, (size_t)s->nj * sizeof(double));
    s->has_speed0 = s->has_speed1 = at_rest;
    s->has_pred = s->has_prevx = 0;
    s->previous_dt = 0.0;
    if (s->coll != NULL) {  /* VelocityDamper.reset */
        s->coll->linked = 0;
        s->coll->mp = 0;
    }
    Py_RETURN_NONE;
}

/* set_reference(diag): the Hessian diagonal of a path reference cost (kdqp.objectives.
 * PathReference), added to the speed norm's in each step's first solve. */
static PyObject *set_reference_call(Step *s, PyObject *args) {
    Py_buffer diag;
    if (!PyArg_ParseTuple(args, "y*", &diag)) {
        return NULL;
    }
    PyObject *result = NULL;
    if (need(&diag, s->nj, 8, "diag")) {
        copy_doubles(s->ref_diag, &diag);
        for (int j = 0; j < s->nj; j++) {
            s->H1[(ptrdiff_t)j * s->nj + j] = s->weights[j] + s->ref_diag[j];
        }
        result = Py_None;
        Py_INCREF(result);
    }
    PyBuffer_Release(&diag);
    return result;
}

/* state() -> (speed0, speed1, predicted, previous, previous_dt): None where unset. */
static PyObject *state_get(Step *s, PyObject *noargs) {
    (void)noargs;
    const double *bufs[4] = {s->speed0, s->speed1, s->pred, s->prevx};
    const int has[4] = {s->has_speed0, s->has_speed1, s->has_pred, s->has_prevx};
    PyObject *t = PyTuple_New(5);
    if (t == NULL) {
        return NULL;
    }
    for (int i = 0; i < 4; i++) {
        PyObject *item;
        if (has[i]) {
            item = PyBytes_FromStringAndSize((const char *)bufs[i],
                                             (Py_ssize_t)s->nj * (Py_ssize_t)sizeof(double));
        } else {
            item = Py_NewRef(Py_None);
        }
        if (item == NULL) {
            Py_DECREF(t);
            return NULL;
        }
        PyTuple_SET_ITEM(t, i, item);
    }
    PyObject *dt = PyFloat_FromDouble(s->previous_dt);
    if (dt == NULL) {
        Py_DECREF(t);
        return NULL;
    }
    PyTuple_SET_ITEM(t, 4, dt);
    return t;
}

/* set_state(speed0, speed1, predicted, previous, previous_dt): empty buffers for None. */
static PyObject *state_set(Step *s, PyObject *args) {
    Py_buffer b[4];
    double previous_dt;
    memset(b, 0, sizeof(b));
    if (!PyArg_ParseTuple(args, "y*y*y*y*d", &b[0], &b[1], &b[2], &b[3], &previous_dt)) {
        return NULL;
    }
    double *bufs[4] = {s->speed0, s->speed1, s->pred, s->prevx};
    int *has[4] = {&s->has_speed0, &s->has_speed1, &s->has_pred, &s->has_prevx};
    const char *names[4] = {"speed0", "speed1", "predicted", "previous"};
    int ok = 1;
    for (int i = 0; i < 4 && ok; i++) {
        ok = b[i].len == 0 || need(&b[i], s->nj, 8, names[i]);
    }
    for (int i = 0; i < 4 && ok; i++) {
        *has[i] = b[i].len != 0;
        if (*has[i]) {
            memcpy(bufs[i], b[i].buf, (size_t)b[i].len);
        }
    }
    if (ok) {
        s->previous_dt = previous_dt;
    }
    for (int i = 0; i < 4; i++) {
        PyBuffer_Release(&b[i]);
    }
    if (!ok) {
        return NULL;
    }
    Py_RETURN_NONE;
}

static PyMethodDef step_methods[] = {
    {"step", (PyCFunction)step_call, METH_VARARGS,
     "step(q, targets, nxt, h, previous_dt, stops, correct, previous, earlier, predicted, "
     "G, h_rows, linear, x_out, q_out, tools_out, screws_out, prefix_out[, k]) -> (code, "
     "residual, corrections, error, solve_time, condition, relaxed, slack, clearance, "
     "closest, rows, held): one planner step (k >= 0: step k computing the damper's rows "
     "itself); code 0 = solved, 1 = redo it in Python."},
    {"tick", (PyCFunction)tick_call, METH_VARARGS,
     "tick(q, pose, twist, dt, qd_previous, qd_out, G, h_rows) -> (code, task_error, "
     "active, relaxed, slack, clearance, closure): one "
     "controller tick from the state it remembers; code 1 = redo it in Python."},
    {"kinematics", (PyCFunction)kinematics_call, METH_VARARGS,
     "kinematics(q, tools_out, screws_out, prefix_out): the kinematics at q."},
    {"set_reference", (PyCFunction)set_reference_call, METH_VARARGS,
     "set_reference(diag): the Hessian diagonal of a path reference cost (first solves)."},
    {"set_collision", (PyCFunction)(void (*)(void))set_collision_call,
     METH_VARARGS | METH_KEYWORDS,
     "set_collision(...): the collision model and damper whose rows each tick computes."},
    {"collision_state", (PyCFunction)collision_state_get, METH_NOARGS,
     "collision_state() -> None or (keys, d, J, q, h, dt, local): the damper's memory."},
    {"set_collision_state", (PyCFunction)collision_state_set, METH_VARARGS,
     "set_collision_state(linked, keys, d, J, q, h, dt, local[, k]): set the damper's "
     "memory (of planner step k)."},
    {"collision_step", (PyCFunction)collision_step_get, METH_NOARGS,
     "collision_step() -> None or the planner step the damper's memory is of."},
    {"collision_rows", (PyCFunction)collision_rows_call, METH_VARARGS,
     "collision_rows(q, dt) -> None or (G, h, keys, d, clearance): the tick's rows at q."},
    {"reset", (PyCFunction)reset_call, METH_VARARGS,
     "reset(at_rest): forget the previous ticks."},
    {"state", (PyCFunction)state_get, METH_NOARGS,
     "state() -> (speed0, speed1, predicted, previous, previous_dt) as bytes or None."},
    {"set_state", (PyCFunction)state_set, METH_VARARGS,
     "set_state(speed0, speed1, predicted, previous, previous_dt); empty buffer: None."},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject StepType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "kdqp._tick.Step",
    .tp_basicsize = sizeof(Step),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "The compiled planner step of one system (kdqp.tick.CompiledStep).",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)step_init,
    .tp_dealloc = (destructor)step_dealloc,
    .tp_methods = step_methods,
};

/* bind_daqp(path, primal_tol) -> bool: find daqp_quadprog in the installed daqp module. */
static PyObject *bind_daqp(PyObject *self, PyObject *args) {
    (void)self;
    const char *path;
    double primal_tol;
    if (!PyArg_ParseTuple(args, "sd", &path, &primal_tol)) {
        return NULL;
    }
    void *handle = dlopen(path, RTLD_NOW | RTLD_LOCAL);
    if (handle == NULL) {
        Py_RETURN_FALSE;
    }
    quadprog_fn solve = (quadprog_fn)dlsym(handle, "daqp_quadprog");
    default_settings_fn defaults = (default_settings_fn)dlsym(handle, "daqp_default_settings");
    if (solve == NULL || defaults == NULL) {
        Py_RETURN_FALSE;
    }
    defaults(&daqp_settings);
    daqp_settings.primal_tol = primal_tol;
    daqp_quadprog_entry = solve;
    Py_RETURN_TRUE;
}

/*
 * quadprog(H, f, A, bupper, blower, sense, x_out) -> exit flag: daqp_quadprog on raw
 * buffers (n = len(f), ms = len(bupper) - rows of A), for the binding's self-check.
 */
static PyObject *quadprog(PyObject *self, PyObject *args) {
    (void)self;
    Py_buffer b[7];
    memset(b, 0, sizeof(b));
    if (!PyArg_ParseTuple(args, "w*y*y*y*y*w*w*", &b[0], &b[1], &b[2], &b[3], &b[4], &b[5],
                          &b[6])) {
        return NULL;
    }
    PyObject *result = NULL;
    const Py_ssize_t n = b[1].len / 8, m = b[3].len / 8;
    const Py_ssize_t rows = n ? b[2].len / 8 / n : 0;
    if (daqp_quadprog_entry == NULL) {
        PyErr_SetString(PyExc_RuntimeError, "daqp is not bound (bind_daqp)");
    } else if (!need(&b[0], n * n, 8, "H") || !need(&b[4], m, 8, "blower") ||
               !need(&b[5], m, 4, "sense") || !need(&b[6], n, 8, "x_out") || rows > m ||
               b[2].len != rows * n * 8) {
        if (!PyErr_Occurred()) {
            PyErr_SetString(PyExc_ValueError, "inconsistent QP sizes");
        }
    } else {
        double *lam = PyMem_Calloc((size_t)(m ? m : 1), sizeof(double));
        if (lam == NULL) {
            PyErr_NoMemory();
        } else {
            DAQPProblem qp = {(int)n, (int)m, (int)(m - rows), b[0].buf, (double *)b[1].buf,
                              (double *)b[2].buf, (double *)b[3].buf, (double *)b[4].buf,
                              b[5].buf, NULL, 0, 0};
            DAQPResult res = {b[6].buf, lam, 0.0, 0.0, 0, 0, 0, 0.0, 0.0};
            DAQPSettings settings = daqp_settings;
            daqp_quadprog_entry(&res, &qp, &settings);
            PyMem_Free(lam);
            result = PyLong_FromLong(res.exitflag);
        }
    }
    for (int i = 0; i < 7; i++) {
        PyBuffer_Release(&b[i]);
    }
    return result;
}

static PyMethodDef methods[] = {
    {"bind_daqp", bind_daqp, METH_VARARGS,
     "bind_daqp(path, primal_tol) -> bool: bind daqp_quadprog of the daqp module at path."},
    {"quadprog", quadprog, METH_VARARGS,
     "quadprog(H, f, A, bupper, blower, sense, x_out) -> exit flag (self-check)."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_tick",
                                    "The planner's step compiled in C (optional).", -1,
                                    methods};

PyMODINIT_FUNC PyInit__tick(void) {
    if (PyType_Ready(&StepType) < 0) {
        return NULL;
    }
    PyObject *m = PyModule_Create(&module);
    if (m == NULL) {
        return NULL;
    }
    Py_INCREF(&StepType);
    PyObject *consts = Py_BuildValue("{s:d,s:i,s:i}", "BOUND_TOLERANCE", BOUND_TOLERANCE,
                                     "DAQP_EQUALITY", DAQP_EQUALITY, "DAQP_INFEASIBLE",
                                     DAQP_PRIMAL_INFEASIBLE);
    if (PyModule_AddObject(m, "Step", (PyObject *)&StepType) < 0 || consts == NULL ||
        PyModule_AddObject(m, "CONSTANTS", consts) < 0) {
        Py_XDECREF(consts);
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
