/*
 * Collision kernels of one planning step (kdqp.collision.model.CollisionModel), in C.
 *
 * The same computations as the numpy path of kdqp.collision (distance.swept_segments,
 * distance.swept_box, CollisionModel.place / broad_phase / distances / rate_rows), without
 * numpy's per-call overhead on arrays of a few rows. Lengths in metres, world frame
 * unless said otherwise, poses are 4x4 row-major homogeneous matrices.
 *
 *   place        poses[e] = bodies[robot[e]][body[e]] @ frames[e]   (moving elements)
 *   broad_phase  squared gap of the world AABBs of every pair, AABB of a shape from its
 *                local box (centre c, half sizes h): centre R c + p, half sizes |R| h
 *   segments     ball-swept segment pairs (capsules, spheres): closest points by Ericson's
 *                closed form (Real-Time Collision Detection 5.1.9), signed distance
 *                d = |cb - ca| - ra - rb, witnesses pa = ca + ra n, pb = cb - rb n, and the
 *                segment parameters (s, t) of ca, cb
 *   segment_box  ball-swept segment against a box in the box frame: the squared distance
 *                along the segment is convex piecewise quadratic with breakpoints at the
 *                face-plane crossings, so the minimiser is the root of its piecewise linear
 *                derivative between two breakpoints; segments meeting the box get the
 *                separating-axis depth; also the distances at the sorted breakpoints
 *   exact        the exact phase of a step: broad phase, then for the candidates closer
 *                than d_i capsule pairs (closest points, plus the four segment ends against
 *                the other segment for near-parallel pairs near d_s) and capsule-box pairs
 *                (closest points, plus the breakpoints near d_s), in the row order of the
 *                numpy path; other pair kinds are left to Python (rows marked sub = -1)
 *   rows         distance-rate rows J[i] = [pb x n; n]^T S_b - [pa x n; n]^T S_a, S_e the
 *                current screws [w; v_O] of the joints moving element e
 *   damper_terms the velocity damper's bounds h = (share (d - d_s) + c e_hat) / dt, with
 *                e_hat the unpredicted distance change of the same row over the previous
 *                step (kdqp.collision.damper), and the count of the previous tight rows
 *   polish       closest points of two convex shapes (a cylinder against a sphere, capsule,
 *                box or cylinder; distance.polish_pair): Newton steps on the fixed point
 *                y = P_B(P_A(y)) of alternating exact projections, with the projections'
 *                Jacobians, cut at the first boundary of their pieces, line-searched on
 *                the pair distance, plain alternating steps as the fallback; stopped when
 *                the support planes normal to the pair direction certify the distance
 *   core         polytope cores (distance._core_distance: box-box, box/mesh-mesh, swept
 *                shapes against meshes): separating-axis test (early exit when apart),
 *                then vertex-triangle and edge-edge pairs pruned by bounding spheres, ties
 *                within CORE_TIE resolved to the first in numpy's order
 *   mesh_project the closest point of a packed polytope to a point (distance._mesh_closest)
 *
 * The step's kernels without Python API (segment pairs, segment-box pairs, the exact phase,
 * the rows, the damper's bounds) are in _kernels.h, which the compiled tick (kdqp/_tick.c)
 * includes too; this file checks the buffers and calls them.
 * Float buffers are C-contiguous float64 and index buffers C-contiguous int64, all checked
 * by size; body displacements and screws may be strided views (buffer strides are used).
 * Built as an optional extension: kdqp falls back to numpy when it is missing.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

#include "../_kdcore.h"
#include "_kernels.h"

/* The pair kinds, row counts and tolerances shared with the Python code (KIND_SS, ROWS_SS,
 * EPS, ...) are defined in _kernels.h, with the kernels of a step. */

/* -- buffers ------------------------------------------------------------------------ */
static int check_size(Py_buffer *b, Py_ssize_t count, const char *name) {
    if (b->len != count * 8) {
        PyErr_Format(PyExc_ValueError, "%s has %zd bytes, expected %zd", name, b->len,
                     count * 8);
        return 0;
    }
    return 1;
}

/* A strided float64 array of ndim dimensions (shape[k] < 0: any). */
static int get_strided(PyObject *obj, Py_buffer *view, int ndim, const Py_ssize_t *shape,
                       const char *name) {
    if (PyObject_GetBuffer(obj, view, PyBUF_STRIDED_RO | PyBUF_FORMAT) < 0) {
        return 0;
    }
    int ok = view->ndim == ndim && view->itemsize == 8 && view->format != NULL &&
             strcmp(view->format, "d") == 0;
    for (int k = 0; ok && k < ndim; k++) {
        ok = shape[k] < 0 || view->shape[k] == shape[k];
    }
    if (!ok) {
        PyErr_Format(PyExc_ValueError, "%s must be a float64 array of %d dimensions with "
                     "the expected shape", name, ndim);
        PyBuffer_Release(view);
        return 0;
    }
    return 1;
}

/* Release the first `count` views of get_views and free the array (NULL is fine). */
static void release_views(Py_buffer *views, Py_ssize_t count) {
    for (Py_ssize_t i = 0; i < count && views != NULL; i++) {
        PyBuffer_Release(&views[i]);
    }
    PyMem_Free(views);
}

/* Strided float64 views (get_strided) of every item of a PySequence_Fast `seq`; NULL
 * with an exception set on failure (nothing held then). Release with release_views. */
static Py_buffer *get_views(PyObject *seq, int ndim, const Py_ssize_t *shape,
                            const char *name) {
    const Py_ssize_t n = PySequence_Fast_GET_SIZE(seq);
    Py_buffer *views = PyMem_Calloc(n > 0 ? n : 1, sizeof(Py_buffer));
    if (views == NULL) {
        PyErr_NoMemory();
        return NULL;
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        if (!get_strided(PySequence_Fast_GET_ITEM(seq, i), &views[i], ndim, shape, name)) {
            release_views(views, i);
            return NULL;
        }
    }
    return views;
}

static inline double at2(const Py_buffer *v, Py_ssize_t i, Py_ssize_t j) {
    return *(const double *)((const char *)v->buf + i * v->strides[0] + j * v->strides[1]);
}

static inline double at3(const Py_buffer *v, Py_ssize_t i, Py_ssize_t j, Py_ssize_t k) {
    return *(const double *)((const char *)v->buf + i * v->strides[0] + j * v->strides[1] +
                             k * v->strides[2]);
}

/* -- cylinder pairs: certified Newton-accelerated alternating projections ------------------ */
/* Shape codes of the polish (distance._NATIVE_KIND). */
#define SHAPE_SPHERE 0
#define SHAPE_CAPSULE 1
#define SHAPE_BOX 2
#define SHAPE_CYLINDER 3
/* distance.POLISH_* (exposed as the module's POLISH dict, checked by a test) */
#define POLISH_ITERATIONS 60
#define POLISH_LINE_SEARCH 20
#define POLISH_GAP 1e-13
#define POLISH_TOUCH 1e-13
#define POLISH_STEP 1e-9
#define POLISH_SINGULAR 1e-14
#define POLISH_DEAD_ZONE 1e-14
#define POLISH_CROSSING 1e-12
#define POLISH_SLACK 1e-15
#define POLISH_STALL 3
#define POLISH_STALL_STEP 1e-16

/* A placed shape: its code, sizes (shape frame) and 4x4 row-major pose (world <- shape). */
typedef struct {
    int kind;
    double radius, half_length, half[3];
    const double *pose;
} shape_t;

/* R^T (p - t): a world point in the shape frame */
static inline void point_to_local(const double *pose, const double *p, double *q) {
    double d[3] = {p[0] - pose[3], p[1] - pose[7], p[2] - pose[11]};
    for (int j = 0; j < 3; j++) {
        q[j] = pose[j] * d[0] + pose[4 + j] * d[1] + pose[8 + j] * d[2];
    }
}

/* R^T v: a world vector in the shape frame */
static inline void vector_to_local(const double *pose, const double *v, double *q) {
    for (int j = 0; j < 3; j++) {
        q[j] = pose[j] * v[0] + pose[4 + j] * v[1] + pose[8 + j] * v[2];
    }
}

/* distance._project_jacobian: the closest point `out` of the solid to the world point p and
   the Jacobian J (3x3 row-major, world frame) of that projection, R J_local R^T */
static void project_jacobian(const shape_t *s, const double *p, double *out, double *J) {
    double q[3], c[3], L[9] = {1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0};
    point_to_local(s->pose, p, q);
    c[0] = q[0];
    c[1] = q[1];
    c[2] = q[2];
    if (s->kind == SHAPE_BOX) {
        for (int k = 0; k < 3; k++) {
            c[k] = clamp(q[k], -s->half[k], s->half[k]);
            L[4 * k] = fabs(q[k]) <= s->half[k] ? 1.0 : 0.0;
        }
    } else if (s->kind == SHAPE_CYLINDER) {
        double rho = hypot(q[0], q[1]);
        if (rho > s->radius) { /* outside the lateral surface: radial scaling */
            double f = s->radius / rho, tx = -q[1] / rho, ty = q[0] / rho;
            c[0] = q[0] * f;
            c[1] = q[1] * f;
            L[0] = f * tx * tx;
            L[1] = L[3] = f * tx * ty;
            L[4] = f * ty * ty;
        }
        if (fabs(q[2]) > s->half_length) { /* beyond a cap */
            c[2] = copysign(s->half_length, q[2]);
            L[8] = 0.0;
        }
    } else { /* sphere, capsule: a point or segment core swept by the radius */
        double h = s->half_length;
        double z = clamp(q[2], -h, h);
        double off[3] = {q[0], q[1], q[2] - z};
        double r_off = sqrt(dot3(off, off));
        if (r_off > s->radius) {
            double f = s->radius / r_off, u[3] = {off[0] / r_off, off[1] / r_off, off[2] / r_off};
            int side = h > 0.0 && fabs(q[2]) <= h; /* closest core point inside the segment */
            for (int i = 0; i < 3; i++) {
                c[i] = (i == 2 ? z : 0.0) + s->radius * u[i];
                for (int k = 0; k < 3; k++) {
                    L[3 * i + k] = f * ((i == k ? 1.0 : 0.0) - u[i] * u[k]);
                }
            }
            if (side) { /* J = f (I - e_z e_z^T - u u^T) + e_z e_z^T (u is normal to z) */
                L[8] = 1.0;
            }
        }
    }
    const double *P = s->pose;
    double T[9];
    for (int i = 0; i < 3; i++) {
        out[i] = P[4 * i] * c[0] + P[4 * i + 1] * c[1] + P[4 * i + 2] * c[2] + P[4 * i + 3];
        for (int k = 0; k < 3; k++) {
            T[3 * i + k] = P[4 * i] * L[k] + P[4 * i + 1] * L[3 + k] + P[4 * i + 2] * L[6 + k];
        }
    }
    for (int i = 0; i < 3; i++) {
        for (int k = 0; k < 3; k++) {
            J[3 * i + k] = T[3 * i] * P[4 * k] + T[3 * i + 1] * P[4 * k + 1] +
                           T[3 * i + 2] * P[4 * k + 2];
        }
    }
}

/* distance._support: max over the solid of n . x (n a world unit vector) */
static double support(const shape_t *s, const double *n) {
    const double *P = s->pose;
    double m[3];
    vector_to_local(P, n, m);
    double base = P[3] * n[0] + P[7] * n[1] + P[11] * n[2];
    if (s->kind == SHAPE_BOX) {
        return base + (fabs(m[0]) * s->half[0] + fabs(m[1]) * s->half[1] +
                       fabs(m[2]) * s->half[2]);
    }
    if (s->kind == SHAPE_CYLINDER) {
        return base + (s->half_length * fabs(m[2]) + s->radius * hypot(m[0], m[1]));
    }
    return base + (s->half_length * fabs(m[2]) + s->radius * sqrt(dot3(m, m)));
}

/* distance._crossing: the first alpha in (0, 1] where p + alpha d (world) crosses a boundary
   of the shape's projection regions (box face planes; cap planes; the lateral cylinder);
   crossings closer than POLISH_CROSSING along the step are ignored */
static double crossing(const shape_t *s, const double *p, const double *d) {
    double q[3], e[3];
    point_to_local(s->pose, p, q);
    vector_to_local(s->pose, d, e);
    double length = sqrt(dot3(e, e));
    if (!(length > 0.0) || s->kind == SHAPE_SPHERE) {
        return 1.0;
    }
    double lo = POLISH_CROSSING / length, best = 1.0;
    int first = s->kind == SHAPE_BOX ? 0 : 2;
    for (int k = first; k < 3; k++) {
        double bound = s->kind == SHAPE_BOX ? s->half[k] : s->half_length;
        if (e[k] != 0.0) {
            for (int side = 0; side < 2; side++) {
                double a = ((side ? -bound : bound) - q[k]) / e[k];
                if (lo < a && a < best) {
                    best = a;
                }
            }
        }
    }
    if (s->kind == SHAPE_CYLINDER) { /* |q_xy + a e_xy| = r */
        double a2 = e[0] * e[0] + e[1] * e[1];
        double b1 = q[0] * e[0] + q[1] * e[1];
        double c0 = q[0] * q[0] + q[1] * q[1] - s->radius * s->radius;
        double disc = b1 * b1 - a2 * c0;
        if (a2 > 0.0 && disc >= 0.0) {
            double r = sqrt(disc);
            double roots[2] = {(-b1 - r) / a2, (-b1 + r) / a2};
            for (int k = 0; k < 2; k++) {
                if (lo < roots[k] && roots[k] < best) {
                    best = roots[k];
                }
            }
        }
    }
    return best;
}

/* One-sided Jacobi SVD of a 3x3 matrix: M V = W with orthogonal columns, s[i] = |W_i|
   (row-major; the columns of V are the right singular vectors, W_i / s[i] the left ones). */
static void svd3(const double *M, double *W, double *V, double *s) {
    memcpy(W, M, 9 * sizeof(double));
    for (int k = 0; k < 9; k++) {
        V[k] = (k % 4 == 0) ? 1.0 : 0.0;
    }
    for (int sweep = 0; sweep < 40; sweep++) {
        int rotated = 0;
        for (int p = 0; p < 2; p++) {
            for (int q = p + 1; q < 3; q++) {
                double a = 0.0, b = 0.0, g = 0.0;
                for (int i = 0; i < 3; i++) {
                    a += W[3 * i + p] * W[3 * i + p];
                    b += W[3 * i + q] * W[3 * i + q];
                    g += W[3 * i + p] * W[3 * i + q];
                }
                if (!(fabs(g) > 2.2e-16 * sqrt(a * b)) || !(fabs(g) > 1e-300)) {
                    continue;
                }
                rotated = 1;
                double zeta = (b - a) / (2.0 * g);
                double t = copysign(1.0, zeta) / (fabs(zeta) + sqrt(1.0 + zeta * zeta));
                double cs = 1.0 / sqrt(1.0 + t * t), sn = cs * t;
                for (int i = 0; i < 3; i++) {
                    double wp = W[3 * i + p], wq = W[3 * i + q];
                    W[3 * i + p] = cs * wp - sn * wq;
                    W[3 * i + q] = sn * wp + cs * wq;
                    double vp = V[3 * i + p], vq = V[3 * i + q];
                    V[3 * i + p] = cs * vp - sn * vq;
                    V[3 * i + q] = sn * vp + cs * vq;
                }
            }
        }
        if (!rotated) {
            break;
        }
    }
    for (int i = 0; i < 3; i++) {
        s[i] = sqrt(W[i] * W[i] + W[3 + i] * W[3 + i] + W[6 + i] * W[6 + i]);
    }
}

/* distance._newton_step: the step d with (I - Jb Ja) d = r by the pseudo-inverse; along
   flat directions (singular value < POLISH_SINGULAR) r's component is taken as a long step
   (the fixed point lies at a region boundary), unless it is rounding (< POLISH_DEAD_ZONE) */
static void newton_step(const double *Ja, const double *Jb, const double *r, double *d) {
    double M[9], W[9], V[9], s[3];
    for (int i = 0; i < 3; i++) {
        for (int k = 0; k < 3; k++) {
            double x = Jb[3 * i] * Ja[k] + Jb[3 * i + 1] * Ja[3 + k] + Jb[3 * i + 2] * Ja[6 + k];
            M[3 * i + k] = (i == k ? 1.0 : 0.0) - x;
        }
    }
    svd3(M, W, V, s);
    d[0] = d[1] = d[2] = 0.0;
    for (int i = 0; i < 3; i++) {
        double coef;
        if (s[i] >= POLISH_SINGULAR) {
            double ur = (W[i] * r[0] + W[3 + i] * r[1] + W[6 + i] * r[2]) / s[i];
            coef = ur / s[i];
        } else {
            double vr = V[i] * r[0] + V[3 + i] * r[1] + V[6 + i] * r[2];
            coef = fabs(vr) > POLISH_DEAD_ZONE ? vr / POLISH_SINGULAR : 0.0;
        }
        for (int k = 0; k < 3; k++) {
            d[k] += V[3 * k + i] * coef;
        }
    }
}

/* One evaluation of the polish at y: x = P_A(y), yb = P_B(x), their Jacobians, f = |yb - x|
   and the duality gap f + h_B(-n) + h_A(n), n = (yb - x) / f (inf when f = 0). */
typedef struct {
    double x[3], yb[3], Ja[9], Jb[9], f, gap;
} polish_eval;

static void polish_evaluate(const shape_t *a, const shape_t *b, const double *y,
                            polish_eval *e) {
    project_jacobian(a, y, e->x, e->Ja);
    project_jacobian(b, e->x, e->yb, e->Jb);
    double diff[3] = {e->yb[0] - e->x[0], e->yb[1] - e->x[1], e->yb[2] - e->x[2]};
    e->f = sqrt(dot3(diff, diff));
    if (e->f > 0.0) {
        double n[3] = {diff[0] / e->f, diff[1] / e->f, diff[2] / e->f};
        double m[3] = {-n[0], -n[1], -n[2]};
        e->gap = e->f + support(b, m) + support(a, n);
    } else {
        e->gap = INFINITY;
    }
}

/* distance._polish_numpy: returns the number of evaluations; the last pair in *e */
static int polish_run(const shape_t *a, const shape_t *b, const double *start,
                      polish_eval *e) {
    double y[3], J[9];
    project_jacobian(b, start, y, J);
    polish_evaluate(a, b, y, e);
    int evals = 1, stall = 0;
    double moved = INFINITY;
    polish_eval c;
    for (int it = 0; it < POLISH_ITERATIONS; it++) {
        if ((e->gap <= POLISH_GAP && e->f - e->gap > 0.0 && moved <= POLISH_STEP) ||
            e->f <= POLISH_TOUCH) {
            break;
        }
        double r[3] = {e->yb[0] - y[0], e->yb[1] - y[1], e->yb[2] - y[2]}, d[3], jd[3];
        newton_step(e->Ja, e->Jb, r, d);
        for (int i = 0; i < 3; i++) {
            jd[i] = e->Ja[3 * i] * d[0] + e->Ja[3 * i + 1] * d[1] + e->Ja[3 * i + 2] * d[2];
        }
        double alpha = crossing(a, y, d), alpha_b = crossing(b, e->x, jd);
        alpha = alpha_b < alpha ? alpha_b : alpha;
        double f_old = e->f, gap_old = e->gap;
        int accepted = 0;
        for (int ls = 0; ls < POLISH_LINE_SEARCH; ls++) {
            double trial[3] = {y[0] + alpha * d[0], y[1] + alpha * d[1], y[2] + alpha * d[2]};
            double yc[3];
            project_jacobian(b, trial, yc, J);
            polish_evaluate(a, b, yc, &c);
            evals++;
            if (c.f <= e->f ||
                (c.f <= e->f + POLISH_SLACK && (c.gap < e->gap || c.gap <= POLISH_GAP))) {
                double dy[3] = {yc[0] - y[0], yc[1] - y[1], yc[2] - y[2]};
                moved = sqrt(dot3(dy, dy));
                memcpy(y, yc, sizeof y);
                *e = c;
                accepted = 1;
                break;
            }
            alpha *= 0.5;
        }
        if (!accepted) { /* alternating projection step */
            double dy[3] = {e->yb[0] - y[0], e->yb[1] - y[1], e->yb[2] - y[2]};
            moved = sqrt(dot3(dy, dy));
            memcpy(y, e->yb, sizeof y);
            polish_evaluate(a, b, y, e);
            evals++;
        }
        if (f_old - e->f <= POLISH_STALL_STEP && gap_old - e->gap <= POLISH_STALL_STEP) {
            if (++stall >= POLISH_STALL) {
                break;
            }
        } else {
            stall = 0;
        }
    }
    return evals;
}

/* -- Python entry points ------------------------------------------------------------- */
static PyObject *py_segments(PyObject *self, PyObject *args) {
    Py_buffer a0, a1, ra, b0, b1, rb, d, pa, pb, n, s, t;
    if (!PyArg_ParseTuple(args, "y*y*y*y*y*y*w*w*w*w*w*w*", &a0, &a1, &ra, &b0, &b1, &rb,
                          &d, &pa, &pb, &n, &s, &t)) {
        return NULL;
    }
    PyObject *result = NULL;
    Py_ssize_t m = ra.len / 8;
    if (!check_size(&a0, 3 * m, "a0") || !check_size(&a1, 3 * m, "a1") ||
        !check_size(&ra, m, "ra") || !check_size(&b0, 3 * m, "b0") ||
        !check_size(&b1, 3 * m, "b1") || !check_size(&rb, m, "rb") ||
        !check_size(&d, m, "d") || !check_size(&pa, 3 * m, "pa") ||
        !check_size(&pb, 3 * m, "pb") || !check_size(&n, 3 * m, "n") ||
        !check_size(&s, m, "s") || !check_size(&t, m, "t")) {
        goto done;
    }
    {
        const double *A0 = a0.buf, *A1 = a1.buf, *RA = ra.buf, *B0 = b0.buf, *B1 = b1.buf,
                     *RB = rb.buf;
        double *D = d.buf, *PA = pa.buf, *PB = pb.buf, *N = n.buf, *S = s.buf, *T = t.buf;
        for (Py_ssize_t i = 0; i < m; i++) {
            swept_segment_pair(A0 + 3 * i, A1 + 3 * i, RA[i], B0 + 3 * i, B1 + 3 * i, RB[i],
                               D + i, PA + 3 * i, PB + 3 * i, N + 3 * i, S + i, T + i);
        }
    }
    Py_INCREF(Py_None);
    result = Py_None;
done:
    PyBuffer_Release(&a0);
    PyBuffer_Release(&a1);
    PyBuffer_Release(&ra);
    PyBuffer_Release(&b0);
    PyBuffer_Release(&b1);
    PyBuffer_Release(&rb);
    PyBuffer_Release(&d);
    PyBuffer_Release(&pa);
    PyBuffer_Release(&pb);
    PyBuffer_Release(&n);
    PyBuffer_Release(&s);
    PyBuffer_Release(&t);
    return result;
}

static PyObject *py_segment_box(PyObject *self, PyObject *args) {
    Py_buffer a0, a1, ra, half, d, pa, pb, n, t, fd, fa, fb, fn, ts;
    if (!PyArg_ParseTuple(args, "y*y*y*y*w*w*w*w*w*w*w*w*w*w*", &a0, &a1, &ra, &half, &d, &pa,
                          &pb, &n, &t, &fd, &fa, &fb, &fn, &ts)) {
        return NULL;
    }
    PyObject *result = NULL;
    Py_ssize_t m = ra.len / 8;
    if (!check_size(&a0, 3 * m, "a0") || !check_size(&a1, 3 * m, "a1") ||
        !check_size(&ra, m, "ra") || !check_size(&half, 3 * m, "half") ||
        !check_size(&d, m, "d") || !check_size(&pa, 3 * m, "pa") ||
        !check_size(&pb, 3 * m, "pb") || !check_size(&n, 3 * m, "n") ||
        !check_size(&t, m, "t") || !check_size(&fd, 8 * m, "fd") ||
        !check_size(&fa, 24 * m, "fa") || !check_size(&fb, 24 * m, "fb") ||
        !check_size(&fn, 24 * m, "fn") || !check_size(&ts, 8 * m, "ts")) {
        goto done;
    }
    {
        const double *A0 = a0.buf, *A1 = a1.buf, *RA = ra.buf, *H = half.buf;
        double *D = d.buf, *PA = pa.buf, *PB = pb.buf, *N = n.buf, *T = t.buf, *FD = fd.buf,
               *FA = fa.buf, *FB = fb.buf, *FN = fn.buf, *TS = ts.buf;
        for (Py_ssize_t i = 0; i < m; i++) {
            swept_box_pair(A0 + 3 * i, A1 + 3 * i, RA[i], H + 3 * i, D + i, PA + 3 * i,
                           PB + 3 * i, N + 3 * i, T + i, FD + 8 * i, FA + 24 * i, FB + 24 * i,
                           FN + 24 * i, TS + 8 * i);
        }
    }
    Py_INCREF(Py_None);
    result = Py_None;
done:
    PyBuffer_Release(&a0);
    PyBuffer_Release(&a1);
    PyBuffer_Release(&ra);
    PyBuffer_Release(&half);
    PyBuffer_Release(&d);
    PyBuffer_Release(&pa);
    PyBuffer_Release(&pb);
    PyBuffer_Release(&n);
    PyBuffer_Release(&t);
    PyBuffer_Release(&fd);
    PyBuffer_Release(&fa);
    PyBuffer_Release(&fb);
    PyBuffer_Release(&fn);
    PyBuffer_Release(&ts);
    return result;
}

static PyObject *py_place(PyObject *self, PyObject *args) {
    PyObject *seq_obj;
    Py_buffer robot, body, frames, poses;
    if (!PyArg_ParseTuple(args, "Oy*y*y*w*", &seq_obj, &robot, &body, &frames, &poses)) {
        return NULL;
    }
    PyObject *result = NULL, *seq = NULL;
    Py_buffer *views = NULL;
    Py_ssize_t n_views = 0;
    Py_ssize_t n = robot.len / 8;
    if (!check_size(&robot, n, "robot") || !check_size(&body, n, "body") ||
        !check_size(&frames, 16 * n, "frames") || !check_size(&poses, 16 * n, "poses")) {
        goto done;
    }
    seq = PySequence_Fast(seq_obj, "bodies must be a sequence");
    if (seq == NULL) {
        goto done;
    }
    Py_ssize_t n_b = PySequence_Fast_GET_SIZE(seq);
    const Py_ssize_t shape[3] = {-1, 4, 4};
    views = get_views(seq, 3, shape, "bodies[i]");
    if (views == NULL) {
        goto done;
    }
    n_views = n_b;
    {
        const int64_t *R = robot.buf, *B = body.buf;
        const double *F = frames.buf;
        double *P = poses.buf;
        for (Py_ssize_t e = 0; e < n; e++) {
            if (R[e] < 0) {
                continue; /* static: its pose is set once */
            }
            if (R[e] >= n_b || B[e] < 0 || B[e] >= views[R[e]].shape[0]) {
                PyErr_SetString(PyExc_IndexError, "element robot or body out of range");
                goto done;
            }
            const Py_buffer *v = &views[R[e]];
            double disp[16];
            for (int i = 0; i < 4; i++) {
                for (int k = 0; k < 4; k++) {
                    disp[4 * i + k] = at3(v, B[e], i, k);
                }
            }
            matmul44(disp, F + 16 * e, P + 16 * e);
        }
    }
    Py_INCREF(Py_None);
    result = Py_None;
done:
    release_views(views, n_views);
    Py_XDECREF(seq);
    PyBuffer_Release(&robot);
    PyBuffer_Release(&body);
    PyBuffer_Release(&frames);
    PyBuffer_Release(&poses);
    return result;
}


static int check_pairs(const int64_t *ia, const int64_t *ib, Py_ssize_t n_pairs, Py_ssize_t n) {
    for (Py_ssize_t p = 0; p < n_pairs; p++) {
        if (ia[p] < 0 || ia[p] >= n || ib[p] < 0 || ib[p] >= n) {
            PyErr_SetString(PyExc_IndexError, "pair element index out of range");
            return 0;
        }
    }
    return 1;
}

static PyObject *py_broad_phase(PyObject *self, PyObject *args) {
    Py_buffer poses, ia, ib, bc, bh, sq;
    int offset;
    if (!PyArg_ParseTuple(args, "y*y*y*y*y*pw*", &poses, &ia, &ib, &bc, &bh, &offset, &sq)) {
        return NULL;
    }
    PyObject *result = NULL;
    double *centre = NULL, *halfw = NULL;
    Py_ssize_t n = bc.len / 24, n_pairs = ia.len / 8;
    if (!check_size(&poses, 16 * n, "poses") || !check_size(&ia, n_pairs, "ia") ||
        !check_size(&ib, n_pairs, "ib") || !check_size(&bc, 3 * n, "box_center") ||
        !check_size(&bh, 3 * n, "box_half") || !check_size(&sq, n_pairs, "sq") ||
        !check_pairs(ia.buf, ib.buf, n_pairs, n)) {
        goto done;
    }
    centre = PyMem_Malloc((6 * n + 1) * sizeof(double));
    if (centre == NULL) {
        PyErr_NoMemory();
        goto done;
    }
    halfw = centre + 3 * n;
    world_boxes(n, poses.buf, bc.buf, bh.buf, offset, centre, halfw);
    {
        const int64_t *IA = ia.buf, *IB = ib.buf;
        double *SQ = sq.buf;
        for (Py_ssize_t p = 0; p < n_pairs; p++) {
            SQ[p] = pair_gap_sq(centre, halfw, IA[p], IB[p]);
        }
    }
    Py_INCREF(Py_None);
    result = Py_None;
done:
    PyMem_Free(centre);
    PyBuffer_Release(&poses);
    PyBuffer_Release(&ia);
    PyBuffer_Release(&ib);
    PyBuffer_Release(&bc);
    PyBuffer_Release(&bh);
    PyBuffer_Release(&sq);
    return result;
}


/* 0 (exception set) unless the buffers have the sizes of n elements, n_pairs pairs and
 * cap rows and the pair kinds and indices are valid. */
static int exact_check(Py_buffer *b, Py_ssize_t n, Py_ssize_t n_pairs, Py_ssize_t cap) {
    /* b: poses ia ib kind radius hl he bc bh | pairs sub d pa pb n local */
    if (!check_size(&b[0], 16 * n, "poses") || !check_size(&b[1], n_pairs, "ia") ||
        !check_size(&b[2], n_pairs, "ib") || !check_size(&b[3], n_pairs, "kind") ||
        !check_size(&b[5], n, "half_length") || !check_size(&b[6], 3 * n, "half_extents") ||
        !check_size(&b[7], 3 * n, "box_center") || !check_size(&b[8], 3 * n, "box_half") ||
        !check_size(&b[9], cap, "pairs") || !check_size(&b[10], cap, "sub") ||
        !check_size(&b[12], 3 * cap, "point_a") || !check_size(&b[13], 3 * cap, "point_b") ||
        !check_size(&b[14], 3 * cap, "normal") || !check_size(&b[15], 3 * cap, "local_a") ||
        !check_pairs(b[1].buf, b[2].buf, n_pairs, n)) {
        return 0;
    }
    const int64_t *kind = b[3].buf;
    for (Py_ssize_t p = 0; p < n_pairs; p++) {
        if (kind[p] < KIND_SS || kind[p] > KIND_GENERIC) {
            PyErr_SetString(PyExc_ValueError, "unknown pair kind");
            return 0;
        }
    }
    return 1;
}

/* exact(...) -> (rows, generic, lower): see the methods table. */
static PyObject *py_exact(PyObject *self, PyObject *args) {
    Py_buffer b[16]; /* poses ia ib kind radius hl he bc bh | pairs sub d pa pb n local */
    int offset;
    exact_in in;
    if (!PyArg_ParseTuple(args, "y*y*y*y*y*y*y*y*y*pdddddw*w*w*w*w*w*w*", &b[0], &b[1], &b[2],
                          &b[3], &b[4], &b[5], &b[6], &b[7], &b[8], &offset, &in.d_i,
                          &in.feature_distance, &in.band, &in.dedup, &in.cos2, &b[9], &b[10],
                          &b[11], &b[12], &b[13], &b[14], &b[15])) {
        return NULL;
    }
    PyObject *result = NULL;
    double *work = NULL;
    int64_t *cand = NULL;
    extra_row *xs = NULL;
    in.n = b[4].len / 8;
    in.n_pairs = b[1].len / 8;
    const Py_ssize_t cap = b[11].len / 8;
    if (!exact_check(b, in.n, in.n_pairs, cap)) {
        goto done;
    }
    in.P = b[0].buf, in.RAD = b[4].buf, in.HL = b[5].buf, in.HE = b[6].buf;
    in.IA = b[1].buf, in.IB = b[2].buf, in.KIND = b[3].buf;
    work = PyMem_Malloc((12 * in.n + 1) * sizeof(double));
    cand = PyMem_Malloc((in.n_pairs + 1) * sizeof(int64_t));
    if (work == NULL || cand == NULL) {
        PyErr_NoMemory();
        goto done;
    }
    double lower_sq, lower;
    ptrdiff_t n_extra, n_generic;
    const ptrdiff_t n_cand = exact_prepare(&in, b[7].buf, b[8].buf, offset, work, cand,
                                           &lower_sq, &n_extra);
    if (n_cand < 0) {
        result = Py_BuildValue("(nnd)", (Py_ssize_t)-1, (Py_ssize_t)0, 0.0);
        goto done;
    }
    xs = PyMem_Malloc((n_extra + 1) * sizeof(extra_row));
    if (xs == NULL) {
        PyErr_NoMemory();
        goto done;
    }
    rows_out out = {cap, 0, b[9].buf, b[10].buf, b[11].buf, b[12].buf, b[13].buf, b[14].buf};
    if (!exact_finish(&in, cand, n_cand, lower_sq, xs, &out, b[15].buf, &lower, &n_generic)) {
        PyErr_SetString(PyExc_ValueError, "row capacity exceeded");
        goto done;
    }
    result = Py_BuildValue("(nnd)", (Py_ssize_t)out.m, (Py_ssize_t)n_generic, lower);
done:
    PyMem_Free(work);
    PyMem_Free(cand);
    PyMem_Free(xs);
    for (int k = 0; k < 16; k++) {
        PyBuffer_Release(&b[k]);
    }
    return result;
}

static PyObject *py_rows(PyObject *self, PyObject *args) {
    Py_buffer pairs, pa, pb, nrm, ia, ib, mover, body, starts, out;
    PyObject *seq_obj;
    int n_vars;
    if (!PyArg_ParseTuple(args, "y*y*y*y*y*y*y*y*Oy*iw*", &pairs, &pa, &pb, &nrm, &ia, &ib,
                          &mover, &body, &seq_obj, &starts, &n_vars, &out)) {
        return NULL;
    }
    PyObject *result = NULL, *seq = NULL;
    Py_buffer *views = NULL;
    screw_view *sv = NULL;
    Py_ssize_t n_views = 0;
    Py_ssize_t m = pairs.len / 8, n_pairs = ia.len / 8, n = mover.len / 8;
    Py_ssize_t n_r = starts.len / 8;
    if (n_vars < 0 || !check_size(&pairs, m, "pairs") || !check_size(&pa, 3 * m, "point_a") ||
        !check_size(&pb, 3 * m, "point_b") || !check_size(&nrm, 3 * m, "normal") ||
        !check_size(&ib, n_pairs, "ib") || !check_size(&body, n, "body") ||
        !check_size(&out, m * (Py_ssize_t)n_vars, "out") ||
        !check_pairs(ia.buf, ib.buf, n_pairs, n)) {
        if (!PyErr_Occurred()) {
            PyErr_SetString(PyExc_ValueError, "negative n_vars");
        }
        goto done;
    }
    seq = PySequence_Fast(seq_obj, "screws must be a sequence");
    if (seq == NULL) {
        goto done;
    }
    if (PySequence_Fast_GET_SIZE(seq) != n_r) {
        PyErr_SetString(PyExc_ValueError, "one screw array and one start per robot");
        goto done;
    }
    const Py_ssize_t shape[2] = {6, -1};
    views = get_views(seq, 2, shape, "screws[i]");
    if (views == NULL) {
        goto done;
    }
    n_views = n_r;
    const int64_t *ST = starts.buf;
    for (Py_ssize_t r = 0; r < n_r; r++) {
        if (ST[r] < 0 || ST[r] + views[r].shape[1] > n_vars) {
            PyErr_SetString(PyExc_ValueError, "robot columns beyond n_vars");
            goto done;
        }
    }
    {
        const int64_t *PR = pairs.buf, *IA = ia.buf, *IB = ib.buf, *MV = mover.buf,
                      *BD = body.buf;
        for (Py_ssize_t e = 0; e < n; e++) {
            if (MV[e] >= n_r || (MV[e] >= 0 && (BD[e] < 0 || BD[e] > views[MV[e]].shape[1]))) {
                PyErr_SetString(PyExc_IndexError, "element robot or body out of range");
                goto done;
            }
        }
        for (Py_ssize_t i = 0; i < m; i++) {
            if (PR[i] < 0 || PR[i] >= n_pairs) {
                PyErr_SetString(PyExc_IndexError, "pair index out of range");
                goto done;
            }
        }
        sv = PyMem_Malloc((size_t)(n_r > 0 ? n_r : 1) * sizeof(screw_view));
        if (sv == NULL) {
            PyErr_NoMemory();
            goto done;
        }
        for (Py_ssize_t r = 0; r < n_r; r++) {
            sv[r].base = views[r].buf;
            sv[r].stride_c = views[r].strides[0];
            sv[r].stride_j = views[r].strides[1];
        }
        rate_rows(m, PR, pa.buf, pb.buf, nrm.buf, IA, IB, MV, BD, sv, ST, n_vars, out.buf);
    }
    Py_INCREF(Py_None);
    result = Py_None;
done:
    PyMem_Free(sv);
    release_views(views, n_views);
    Py_XDECREF(seq);
    PyBuffer_Release(&pairs);
    PyBuffer_Release(&pa);
    PyBuffer_Release(&pb);
    PyBuffer_Release(&nrm);
    PyBuffer_Release(&ia);
    PyBuffer_Release(&ib);
    PyBuffer_Release(&mover);
    PyBuffer_Release(&body);
    PyBuffer_Release(&starts);
    PyBuffer_Release(&out);
    return result;
}

/* damper.VelocityDamper: the bounds h of a step's rows and the previous step's tight rows
 * (damper_bounds of _kernels.h; linked = 0: no previous step). */
static PyObject *py_damper_terms(PyObject *self, PyObject *args) {
    Py_buffer keys, keys_prev, kind, slot, dist, d_prev, rows_prev, dq, local, local_prev,
        h_prev, h;
    int linked, n_prev;
    double dt_prev, switch_limit, witness_jump, active_tol, share, d_s, curvature, dt;
    if (!PyArg_ParseTuple(args, "py*y*y*w*y*y*y*iy*y*y*y*ddddddddw*", &linked, &keys,
                          &keys_prev, &kind, &slot, &dist, &d_prev, &rows_prev, &n_prev, &dq,
                          &local, &local_prev, &h_prev, &dt_prev, &switch_limit, &witness_jump,
                          &active_tol, &share, &d_s, &curvature, &dt, &h)) {
        return NULL;
    }
    PyObject *result = NULL;
    Py_ssize_t m = keys.len / 8, mp = keys_prev.len / 8, n_pairs = kind.len / 8;
    Py_ssize_t nq = dq.len / 8;
    if (n_prev < 0 || nq > n_prev || !check_size(&slot, 16 * n_pairs, "slot") ||
        !check_size(&dist, m, "distance") || !check_size(&d_prev, mp, "d_prev") ||
        !check_size(&rows_prev, mp * (Py_ssize_t)n_prev, "rows_prev") ||
        !check_size(&local, 3 * m, "local_a") || !check_size(&local_prev, 3 * mp, "local_prev") ||
        !check_size(&h_prev, mp, "h_prev") || !check_size(&h, m, "h")) {
        if (!PyErr_Occurred()) {
            PyErr_SetString(PyExc_ValueError, "rows_prev narrower than dq");
        }
        goto done;
    }
    const int64_t *K = keys.buf, *KP = keys_prev.buf, *KIND = kind.buf;
    for (Py_ssize_t i = 0; i < m; i++) {
        if (K[i] < 0 || K[i] >= 16 * n_pairs) {
            PyErr_SetString(PyExc_IndexError, "row key out of range");
            goto done;
        }
    }
    for (Py_ssize_t j = 0; linked && j < mp; j++) {
        if (KP[j] < 0 || KP[j] >= 16 * n_pairs) {
            PyErr_SetString(PyExc_IndexError, "row key out of range");
            goto done;
        }
    }
    {
        const damper_params par = {switch_limit, witness_jump, active_tol, d_s, curvature};
        const damper_memory prev = {mp, n_prev, KP, d_prev.buf, rows_prev.buf, local_prev.buf,
                                    h_prev.buf, dt_prev};
        const ptrdiff_t active = damper_bounds(m, K, dist.buf, local.buf, KIND, slot.buf,
                                               linked ? &prev : NULL, nq, dq.buf, &par, share,
                                               dt, h.buf);
        result = PyLong_FromSsize_t((Py_ssize_t)active);
    }
done:
    PyBuffer_Release(&keys);
    PyBuffer_Release(&keys_prev);
    PyBuffer_Release(&kind);
    PyBuffer_Release(&slot);
    PyBuffer_Release(&dist);
    PyBuffer_Release(&d_prev);
    PyBuffer_Release(&rows_prev);
    PyBuffer_Release(&dq);
    PyBuffer_Release(&local);
    PyBuffer_Release(&local_prev);
    PyBuffer_Release(&h_prev);
    PyBuffer_Release(&h);
    return result;
}

static int read_shape(int kind, double radius, double half_length, Py_buffer *half,
                      Py_buffer *pose, shape_t *s, const char *name) {
    if (kind < SHAPE_SPHERE || kind > SHAPE_CYLINDER) {
        PyErr_Format(PyExc_ValueError, "unknown shape code %d of %s", kind, name);
        return 0;
    }
    if (!check_size(half, 3, "half_extents") || !check_size(pose, 16, "pose")) {
        return 0;
    }
    const double *h = half->buf;
    s->kind = kind;
    s->radius = radius;
    s->half_length = half_length;
    s->half[0] = h[0];
    s->half[1] = h[1];
    s->half[2] = h[2];
    s->pose = pose->buf;
    return 1;
}

static PyObject *py_polish(PyObject *self, PyObject *args) {
    int ka, kb;
    double ra, la, rb, lb;
    Py_buffer ha, pa, hb, pb, out, st = {0};
    PyObject *start;
    if (!PyArg_ParseTuple(args, "iddy*y*iddy*y*Ow*", &ka, &ra, &la, &ha, &pa, &kb, &rb, &lb,
                          &hb, &pb, &start, &out)) {
        return NULL;
    }
    PyObject *result = NULL;
    shape_t a, b;
    int have_start = 0;
    if (!read_shape(ka, ra, la, &ha, &pa, &a, "a") || !read_shape(kb, rb, lb, &hb, &pb, &b, "b") ||
        !check_size(&out, 11, "out")) {
        goto done;
    }
    if (start != Py_None) {
        if (PyObject_GetBuffer(start, &st, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) {
            goto done;
        }
        have_start = 1;
        if (st.format == NULL || strcmp(st.format, "d") != 0 || !check_size(&st, 3, "start")) {
            if (!PyErr_Occurred()) {
                PyErr_SetString(PyExc_ValueError, "start must be 3 float64 values");
            }
            goto done;
        }
    }
    {
        const double *A = pa.buf, *B = pb.buf;
        for (int k = 0; k < 16; k++) {
            if (!isfinite(A[k]) || !isfinite(B[k])) {
                result = PyLong_FromLong(-1);
                goto done;
            }
        }
        double origin[3] = {A[3], A[7], A[11]};
        const double *s0 = have_start ? (const double *)st.buf : origin;
        if (!isfinite(s0[0]) || !isfinite(s0[1]) || !isfinite(s0[2])) {
            result = PyLong_FromLong(-1);
            goto done;
        }
        polish_eval e;
        int evals = polish_run(&a, &b, s0, &e);
        double *O = out.buf;
        for (int k = 0; k < 3; k++) {
            O[k] = e.x[k];
            O[3 + k] = e.yb[k];
            O[6 + k] = e.f > 0.0 ? (e.yb[k] - e.x[k]) / e.f : 0.0;
        }
        O[9] = e.f;
        O[10] = e.gap;
        result = PyLong_FromLong(evals);
    }
done:
    if (have_start) {
        PyBuffer_Release(&st);
    }
    PyBuffer_Release(&ha);
    PyBuffer_Release(&pa);
    PyBuffer_Release(&hb);
    PyBuffer_Release(&pb);
    PyBuffer_Release(&out);
    return result;
}

/* The polytope cores (core_t, core_place, core_distance) are in _kernels.h. */

/* packed_check of _kernels.h on the buffers of a packed polytope, with the error set. */
static int packed_counts(const Py_buffer *f, const Py_buffer *i, ptrdiff_t *cnt,
                         const char *name) {
    static const char *why[] = {"", "packed polytope buffers of the wrong size",
                                "negative or huge polytope counts",
                                "polytope vertex index out of range"};
    const int status = i->len % 8 || f->len % 8 ? PACKED_SIZE
                                                : packed_check(i->buf, i->len / 8, f->len / 8, cnt);
    if (status != PACKED_OK) {
        PyErr_Format(PyExc_ValueError, "%s: %s", name, why[status]);
        return 0;
    }
    return 1;
}

static PyObject *py_core(PyObject *self, PyObject *args) {
    int ka, kb;
    double ra, la, rb, lb;
    Py_buffer fa, ia, pa, fb, ib, pb, out;
    if (!PyArg_ParseTuple(args, "iddy*y*y*iddy*y*y*w*", &ka, &ra, &la, &fa, &ia, &pa, &kb, &rb,
                          &lb, &fb, &ib, &pb, &out)) {
        return NULL;
    }
    PyObject *result = NULL;
    double *scratch = NULL;
    ptrdiff_t ca[5] = {0}, cb[5] = {0};
    if ((ka != CORE_POLYTOPE && ka != CORE_SEGMENT) || (kb != CORE_POLYTOPE &&
                                                        kb != CORE_SEGMENT)) {
        PyErr_SetString(PyExc_ValueError, "core kinds are 0 (polytope) or 1 (segment)");
        goto done;
    }
    if (ka == CORE_SEGMENT && kb == CORE_SEGMENT) {
        PyErr_SetString(PyExc_ValueError, "two segment cores: use segments()");
        goto done;
    }
    if ((ka == CORE_POLYTOPE && !packed_counts(&fa, &ia, ca, "a")) ||
        (kb == CORE_POLYTOPE && !packed_counts(&fb, &ib, cb, "b")) ||
        !check_size(&pa, 16, "pose_a") || !check_size(&pb, 16, "pose_b") ||
        !check_size(&out, 10, "out")) {
        goto done;
    }
    {
        const double *A = pa.buf, *B = pb.buf;
        for (int k = 0; k < 16; k++) {
            if (!isfinite(A[k]) || !isfinite(B[k])) {
                result = PyLong_FromLong(-1);
                goto done;
            }
        }
        ptrdiff_t sa = core_scratch(ka, ca), sb = core_scratch(kb, cb);
        scratch = PyMem_Malloc((size_t)(sa + sb) * sizeof(double));
        if (scratch == NULL) {
            PyErr_NoMemory();
            goto done;
        }
        core_t a, b;
        core_place(&a, ka, ra, la, fa.buf, ia.buf, ca, A, scratch);
        core_place(&b, kb, rb, lb, fb.buf, ib.buf, cb, B, scratch + sa);
        core_distance(&a, &b, out.buf);
        result = PyLong_FromLong(0);
    }
done:
    PyMem_Free(scratch);
    PyBuffer_Release(&fa);
    PyBuffer_Release(&ia);
    PyBuffer_Release(&pa);
    PyBuffer_Release(&fb);
    PyBuffer_Release(&ib);
    PyBuffer_Release(&pb);
    PyBuffer_Release(&out);
    return result;
}

/* distance.project / _project_mesh: the closest point q of a convex polytope to p (shape
   frame); returns -1 when p is inside (q = p), else the first closest triangle. */
static PyObject *py_mesh_project(PyObject *self, PyObject *args) {
    Py_buffer f, in, p, out;
    if (!PyArg_ParseTuple(args, "y*y*y*w*", &f, &in, &p, &out)) {
        return NULL;
    }
    PyObject *result = NULL;
    double *scratch = NULL;
    ptrdiff_t cnt[5];
    if (!packed_counts(&f, &in, cnt, "polytope") || !check_size(&p, 3, "point") ||
        !check_size(&out, 3, "out")) {
        goto done;
    }
    {
        const double *fl = f.buf, *x = p.buf;
        double *q = out.buf;
        const double *nrm = fl + 3 * cnt[0], *off = nrm + 3 * cnt[1];
        int inside = 1;
        for (Py_ssize_t k = 0; k < cnt[1]; k++) {
            if (!(dot3(nrm + 3 * k, x) <= off[k])) {
                inside = 0;
                break;
            }
        }
        if (inside) {
            memcpy(q, x, 3 * sizeof(double));
            result = PyLong_FromLong(-1);
            goto done;
        }
        scratch = PyMem_Malloc((size_t)core_scratch(CORE_POLYTOPE, cnt) * sizeof(double));
        if (scratch == NULL) {
            PyErr_NoMemory();
            goto done;
        }
        const double eye[16] = {1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1};
        core_t c;
        core_place(&c, CORE_POLYTOPE, 0.0, 0.0, fl, in.buf, cnt, eye, scratch);
        double best = INFINITY, r[3];
        long k_best = 0;
        for (Py_ssize_t k = 0; k < c.nf; k++) {
            const double *t = c.tri_data + TRI_STRIDE * k;
            if (dist3(x, t + 10) - t[13] - CORE_SLACK > best) {
                continue;
            }
            double dd = point_triangle(&c, k, x, r);
            if (dd < best) {
                best = dd;
                k_best = (long)k;
                memcpy(q, r, 3 * sizeof(double));
            }
        }
        result = PyLong_FromLong(k_best);
    }
done:
    PyMem_Free(scratch);
    PyBuffer_Release(&f);
    PyBuffer_Release(&in);
    PyBuffer_Release(&p);
    PyBuffer_Release(&out);
    return result;
}

static PyMethodDef methods[] = {
    {"segments", py_segments, METH_VARARGS,
     "segments(a0, a1, ra, b0, b1, rb, d, pa, pb, n, s, t): swept-segment distances, "
     "witnesses, normals and segment parameters into the preallocated outputs."},
    {"segment_box", py_segment_box, METH_VARARGS,
     "segment_box(a0, a1, ra, half, d, pa, pb, n, t, fd, fa, fb, fn, ts): swept segment "
     "against box (box frame) with the breakpoint features, into the outputs."},
    {"place", py_place, METH_VARARGS,
     "place(bodies, robot, body, frames, poses): poses[e] = bodies[robot[e]][body[e]] @ "
     "frames[e] for the elements with robot[e] >= 0."},
    {"broad_phase", py_broad_phase, METH_VARARGS,
     "broad_phase(poses, ia, ib, box_center, box_half, offset, sq): squared AABB gaps."},
    {"exact", py_exact, METH_VARARGS,
     "exact(poses, ia, ib, kind, radius, half_length, half_extents, box_center, box_half, "
     "offset, d_i, feature_distance, band, dedup, parallel_cos2, pairs, sub, d, pa, pb, n, "
     "local_a) -> (rows, generic, lower): the exact phase of a step (rows = -1: non-finite "
     "pose)."},
    {"rows", py_rows, METH_VARARGS,
     "rows(pairs, pa, pb, n, ia, ib, mover, body, screws, starts, n_vars, out): "
     "distance-rate rows."},
    {"damper_terms", py_damper_terms, METH_VARARGS,
     "damper_terms(linked, keys, keys_prev, kind, slot, d, d_prev, rows_prev, n_prev, dq, "
     "local_a, local_prev, h_prev, dt_prev, switch_limit, witness_jump, active_tol, share, "
     "d_s, curvature, dt, h) -> active: the damper bounds h and the previous tight rows."},
    {"polish", py_polish, METH_VARARGS,
     "polish(kind_a, radius_a, half_length_a, half_extents_a, pose_a, kind_b, ..., pose_b, "
     "start, out) -> evaluations: the certified closest pair of two convex shapes (cylinder "
     "pairs), out = [p_a, p_b, n, distance, gap] (evaluations = -1: non-finite input)."},
    {"core", py_core, METH_VARARGS,
     "core(kind_a, radius_a, half_length_a, floats_a, ints_a, pose_a, kind_b, ..., pose_b, "
     "out) -> 0: signed distance of a polytope core against a polytope or segment core "
     "(kind 0: packed polytope, 1: segment of half length along z), swept by the radii, "
     "out = [d, p_a, p_b, n] (-1: non-finite pose)."},
    {"mesh_project", py_mesh_project, METH_VARARGS,
     "mesh_project(floats, ints, point, out) -> k: the closest point of a packed polytope "
     "to a point (shape frame) into out; k = -1 inside, else the closest triangle."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_native",
                                    "Collision kernels of a planning step (optional C path).",
                                    -1, methods};

PyMODINIT_FUNC PyInit__native(void) {
    PyObject *m = PyModule_Create(&module);
    if (m == NULL) {
        return NULL;
    }
    /* the shared constants, for the test that they match the Python ones */
    PyObject *shared = Py_BuildValue(
        "{s:d,s:d,s:d,s:i,s:i,s:i,s:i,s:i,s:i,s:i,s:i,s:i}", "EPS", EPS, "DEPTH_TIE",
        DEPTH_TIE, "CORE_TIE", CORE_TIE, "KIND_SWEPT_SWEPT", KIND_SS, "KIND_SWEPT_BOX", KIND_SB,
        "KIND_GENERIC", KIND_GENERIC, "SHAPE_SPHERE", SHAPE_SPHERE, "SHAPE_CAPSULE",
        SHAPE_CAPSULE, "SHAPE_BOX", SHAPE_BOX, "SHAPE_CYLINDER", SHAPE_CYLINDER,
        "ROWS_PER_SWEPT_SWEPT", ROWS_SS, "ROWS_PER_SWEPT_BOX", ROWS_SB);
    if (shared == NULL || PyModule_AddObject(m, "CONSTANTS", shared) < 0) {
        Py_XDECREF(shared);
        Py_DECREF(m);
        return NULL;
    }
    PyObject *consts = Py_BuildValue(
        "{s:i,s:i,s:d,s:d,s:d,s:d,s:d,s:d,s:d,s:i,s:d}", "ITERATIONS", POLISH_ITERATIONS,
        "LINE_SEARCH", POLISH_LINE_SEARCH, "GAP", POLISH_GAP, "TOUCH", POLISH_TOUCH, "STEP",
        POLISH_STEP,
        "SINGULAR", POLISH_SINGULAR, "DEAD_ZONE", POLISH_DEAD_ZONE, "CROSSING",
        POLISH_CROSSING, "SLACK", POLISH_SLACK, "STALL", POLISH_STALL, "STALL_STEP",
        POLISH_STALL_STEP);
    if (consts == NULL || PyModule_AddObject(m, "POLISH", consts) < 0) {
        Py_XDECREF(consts);
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
