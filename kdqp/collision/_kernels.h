/*
 * The pure-C collision kernels of one step (no Python API), shared by the collision
 * extension (kdqp/collision/_native.c, which wraps them for kdqp.collision.model) and the
 * compiled tick (kdqp/_tick.c, which runs them inside one controller tick):
 *
 *   swept_segment_pair, swept_box_pair   ball-swept segment pairs and segment-box pairs
 *                                        (distance.swept_segments, distance.swept_box)
 *   exact_prepare, exact_finish          the exact phase of a step: world boxes, broad
 *                                        phase, closest points and the extra feature rows
 *                                        (CollisionModel.distances; generic pairs are
 *                                        marked sub = -1 and left to the caller)
 *   rate_rows                            distance-rate rows J (CollisionModel.rate_rows)
 *   damper_bounds                        the velocity damper's bounds h and the previous
 *                                        step's tight rows (damper.VelocityDamper)
 *   packed_check, core_place,            polytope cores (boxes, convex meshes; a swept
 *   core_distance                        segment against one): distance._core_distance
 *
 * Lengths in metres, world frame unless said otherwise, poses 4x4 row-major homogeneous
 * matrices, indices int64. Every function here reads and writes only the arrays it is
 * given (the callers check their sizes); none allocates.
 */
#ifndef KDQP_COLLISION_KERNELS_H
#define KDQP_COLLISION_KERNELS_H

#include <math.h>
#include <stddef.h>
#include <stdint.h>
#include <string.h>

#include "../_kdcore.h"

/* The constants shared with the Python code: exported as CONSTANTS (and POLISH) by
 * kdqp.collision._native and tested equal to kdqp.collision.model's and
 * kdqp.collision.distance's (tests/test_kernels.py).
 * Pair kinds (model.SWEPT_SWEPT, SWEPT_BOX, GENERIC) and their most rows at a step
 * (model.ROWS_PER_KIND). */
#define KIND_SS 0
#define KIND_SB 1
#define KIND_GENERIC 2
#define ROWS_SS 5
#define ROWS_SB 9
/* distance._EPS and DEPTH_TIE */
#define EPS 1e-12
#define DEPTH_TIE 1e-12

/* -- small vector helpers (numpy's operation order) ------------------------------------ */
static inline double dot3(const double *a, const double *b) {
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
}

/* np.minimum(np.maximum(x, 0), 1), NaN propagating */
static inline double clip01(double x) { return x < 0.0 ? 0.0 : (x > 1.0 ? 1.0 : x); }

/* np.maximum(x, lo) then np.minimum(., hi), NaN propagating */
static inline double clamp(double x, double lo, double hi) {
    double y = (x >= lo || isnan(x)) ? x : lo;
    return (y <= hi || isnan(y)) ? y : hi;
}

/* -- segment pairs ------------------------------------------------------------------- */
/* distance.closest_segment_params for one pair */
static void segment_params(const double *p1, const double *d1, const double *p2,
                           const double *d2, double *s_out, double *t_out) {
    double r[3] = {p1[0] - p2[0], p1[1] - p2[1], p1[2] - p2[2]};
    double a = dot3(d1, d1), e = dot3(d2, d2), b = dot3(d1, d2);
    double c = dot3(d1, r), f = dot3(d2, r);
    double a_safe = (a >= 1e-300 || isnan(a)) ? a : 1e-300;
    double e_safe = (e >= 1e-300 || isnan(e)) ? e : 1e-300;
    double denom = a * e - b * b;
    double s;
    if (denom > 1e-12 * a * e) {
        s = clip01((b * f - c * e) / denom);
    } else {
        s = clip01(-c / a_safe);
    }
    double t = (b * s + f) / e_safe;
    double tc = clip01(t);
    if (t != tc) {
        s = clip01((b * tc - c) / a_safe);
    }
    *s_out = s;
    *t_out = tc;
}

/* distance._any_perpendicular for one vector */
static void any_perpendicular(const double *d, double *out) {
    const double x[3] = {1.0, 0.0, 0.0}, y[3] = {0.0, 1.0, 0.0};
    double c[3];
    cross3(d, fabs(d[0]) < 0.9 ? x : y, c);
    double norm = sqrt(dot3(c, c));
    if (norm > EPS) {
        out[0] = c[0] / norm;
        out[1] = c[1] / norm;
        out[2] = c[2] / norm;
    } else {
        out[0] = 1.0;
        out[1] = 0.0;
        out[2] = 0.0;
    }
}

/* distance.swept_segments for one pair */
static void swept_segment_pair(const double *a0, const double *a1, double ra, const double *b0,
                               const double *b1, double rb, double *d, double *pa, double *pb,
                               double *n, double *s_out, double *t_out) {
    double da[3], db[3], ca[3], cb[3], diff[3], s, t;
    for (int k = 0; k < 3; k++) {
        da[k] = a1[k] - a0[k];
        db[k] = b1[k] - b0[k];
    }
    segment_params(a0, da, b0, db, &s, &t);
    for (int k = 0; k < 3; k++) {
        ca[k] = a0[k] + s * da[k];
        cb[k] = b0[k] + t * db[k];
        diff[k] = cb[k] - ca[k];
    }
    double core = sqrt(dot3(diff, diff));
    if (core > 1e-12) {
        for (int k = 0; k < 3; k++) {
            n[k] = diff[k] / core;
        }
    } else { /* coincident cores: perpendicular to both segments */
        double perp[3];
        cross3(da, db, perp);
        double pn = sqrt(dot3(perp, perp));
        if (pn > EPS) {
            for (int k = 0; k < 3; k++) {
                n[k] = perp[k] / pn;
            }
        } else {
            any_perpendicular(sqrt(dot3(da, da)) > EPS ? da : db, n);
        }
    }
    *d = core - ra - rb;
    for (int k = 0; k < 3; k++) {
        pa[k] = ca[k] + ra * n[k];
        pb[k] = cb[k] - rb * n[k];
    }
    *s_out = s;
    *t_out = t;
}

/* -- segment against box (box frame) --------------------------------------------------- */
/* distance._segment_box_depth: separating-axis depth of a segment meeting a box */
static void segment_box_depth(const double *a0, const double *a1, double ra,
                              const double *half, double *d_out, double *pa, double *pb,
                              double *n_out) {
    double axes[9][3];
    int k_axes = 0;
    for (int s = 0; s < 2; s++) { /* box normals: eye(3), then -eye(3) */
        for (int i = 0; i < 3; i++) {
            for (int k = 0; k < 3; k++) {
                axes[k_axes][k] = (k == i) ? (s ? -1.0 : 1.0) : (s ? -0.0 : 0.0);
            }
            k_axes++;
        }
    }
    double dir[3] = {a1[0] - a0[0], a1[1] - a0[1], a1[2] - a0[2]};
    double len = sqrt(dot3(dir, dir));
    if (len > EPS) { /* edge-edge axes: segment direction x box edge directions */
        double u[3] = {dir[0] / len, dir[1] / len, dir[2] / len};
        for (int i = 0; i < 3; i++) {
            double e[3] = {0.0, 0.0, 0.0}, c[3];
            e[i] = 1.0;
            cross3(u, e, c);
            double norm = sqrt(dot3(c, c));
            if (norm > 1e-9) {
                for (int k = 0; k < 3; k++) {
                    axes[k_axes][k] = c[k] / norm;
                }
                k_axes++;
            }
        }
    }
    double amin[9], amax[9], bmin[9], bmax[9], gap_pos[9], gap_neg[9];
    for (int j = 0; j < k_axes; j++) {
        const double *u = axes[j];
        double p0 = dot3(a0, u), p1 = dot3(a1, u);
        amin[j] = p0 < p1 ? p0 : p1;
        amax[j] = p0 > p1 ? p0 : p1;
        double lo = INFINITY, hi = -INFINITY;
        for (int v = 0; v < 8; v++) { /* vertices [x, y, z] for x, y, z in (-1, 1), * half */
            double w[3] = {((v >> 2) & 1 ? 1.0 : -1.0) * half[0],
                           ((v >> 1) & 1 ? 1.0 : -1.0) * half[1],
                           (v & 1 ? 1.0 : -1.0) * half[2]};
            double p = dot3(w, u);
            lo = p < lo ? p : lo;
            hi = p > hi ? p : hi;
        }
        bmin[j] = lo;
        bmax[j] = hi;
        gap_pos[j] = bmin[j] - amax[j];
        gap_neg[j] = amin[j] - bmax[j];
    }
    int best = 0;
    double best_gap = -INFINITY;
    for (int j = 0; j < k_axes; j++) {
        double g = gap_pos[j] > gap_neg[j] ? gap_pos[j] : gap_neg[j];
        if (j == 0 || g > best_gap) {
            best_gap = g;
            best = j;
        }
    }
    double depth, sign;
    if (best_gap >= 0.0) { /* touching (to rounding): the core distance is zero */
        sign = gap_pos[best] >= gap_neg[best] ? 1.0 : -1.0;
        depth = 0.0;
    } else {
        double best_over = INFINITY;
        for (int j = 0; j < k_axes; j++) {
            double op = amax[j] - bmin[j], on = bmax[j] - amin[j];
            double o = op < on ? op : on;
            if (j == 0 || o < best_over) {
                best_over = o;
                best = j;
            }
        }
        sign = (amax[best] - bmin[best]) <= (bmax[best] - amin[best]) ? 1.0 : -1.0;
        depth = best_over;
    }
    double n[3] = {sign * axes[best][0], sign * axes[best][1], sign * axes[best][2]};
    /* the deepest end; a0 unless a1 is deeper by more than DEPTH_TIE (for an edge-edge
       axis both ends are equally deep) */
    const double *core = dot3(a1, n) > dot3(a0, n) + DEPTH_TIE ? a1 : a0;
    double d = -depth - ra;
    for (int k = 0; k < 3; k++) {
        n_out[k] = n[k];
        pa[k] = core[k] + ra * n[k];
        pb[k] = pa[k] + d * n[k];
    }
    *d_out = d;
}

/* distance.swept_box for one segment, with features: fd, fa, fb, fn (8 breakpoints) */
static void swept_box_pair(const double *a0, const double *a1, double ra, const double *half,
                           double *d, double *pa, double *pb, double *n, double *t_out,
                           double *fd, double *fa, double *fb, double *fn, double *ts) {
    double b[3], inv[3], bp[6];
    for (int k = 0; k < 3; k++) {
        b[k] = a1[k] - a0[k];
        inv[k] = fabs(b[k]) > 1e-300 ? 1.0 / b[k] : 0.0;
    }
    for (int k = 0; k < 3; k++) {
        bp[k] = (half[k] - a0[k]) * inv[k];
        bp[3 + k] = (-half[k] - a0[k]) * inv[k];
    }
    ts[0] = 0.0;
    ts[7] = 1.0;
    for (int k = 0; k < 6; k++) { /* insertion sort of the clipped breakpoints */
        double x = clip01(bp[k]);
        int j = k;
        while (j > 0 && ts[j] > x) {
            ts[j + 1] = ts[j];
            j--;
        }
        ts[j + 1] = x;
    }
    double res[8][3], grad[8];
    double t_lo = -INFINITY, t_hi = INFINITY, g_lo = -INFINITY, g_hi = INFINITY;
    for (int c = 0; c < 8; c++) {
        for (int k = 0; k < 3; k++) {
            double p = a0[k] + ts[c] * b[k];
            double q = clamp(p, -half[k], half[k]);
            fb[3 * c + k] = q;
            res[c][k] = p - q;
            fa[3 * c + k] = p; /* the point itself, shifted below */
        }
        grad[c] = dot3(res[c], b);
        int neg = grad[c] < 0.0;
        double tl = neg ? ts[c] : -1.0, th = neg ? 2.0 : ts[c];
        double gl = neg ? grad[c] : -1e300, gh = neg ? 1e300 : grad[c];
        t_lo = tl > t_lo ? tl : t_lo;
        t_hi = th < t_hi ? th : t_hi;
        g_lo = gl > g_lo ? gl : g_lo;
        g_hi = gh < g_hi ? gh : g_hi;
    }
    double t;
    if (t_lo < 0.0) {
        t = 0.0;
    } else if (t_hi > 1.0) {
        t = 1.0;
    } else {
        double t_root = t_lo - g_lo * (t_hi - t_lo) / (g_hi - g_lo);
        double y = (t_root >= t_lo || isnan(t_root)) ? t_root : t_lo;
        t = (y <= t_hi || isnan(y)) ? y : t_hi;
    }
    double ca[3], cb[3], diff[3];
    for (int k = 0; k < 3; k++) {
        ca[k] = a0[k] + t * b[k];
        cb[k] = clamp(ca[k], -half[k], half[k]);
        diff[k] = cb[k] - ca[k];
    }
    double core = sqrt(dot3(diff, diff));
    if (core > 1e-12) {
        for (int k = 0; k < 3; k++) {
            n[k] = diff[k] / core;
            pa[k] = ca[k] + ra * n[k];
            pb[k] = cb[k];
        }
        *d = core - ra;
    } else { /* the segment meets the box */
        segment_box_depth(a0, a1, ra, half, d, pa, pb, n);
    }
    *t_out = t;
    for (int c = 0; c < 8; c++) {
        double fcore = sqrt(dot3(res[c], res[c]));
        int fok = fcore > 1e-12;
        double div = fok ? fcore : 1.0;
        for (int k = 0; k < 3; k++) {
            double v = -res[c][k] / div;
            fn[3 * c + k] = v;
            fa[3 * c + k] = fa[3 * c + k] + ra * v;
        }
        fd[c] = fok ? fcore - ra : INFINITY;
    }
}

/* World AABBs (centre, half sizes) of every element: n x 3 each. */
static void world_boxes(ptrdiff_t n, const double *P, const double *C, const double *H,
                        int offset, double *centre, double *halfw) {
    for (ptrdiff_t e = 0; e < n; e++) {
        const double *p = P + 16 * e;
        for (int i = 0; i < 3; i++) {
            const double *row = p + 4 * i;
            const double *c = C + 3 * e, *h = H + 3 * e;
            centre[3 * e + i] =
                offset ? (row[0] * c[0] + row[1] * c[1] + row[2] * c[2]) + row[3] : row[3];
            halfw[3 * e + i] = fabs(row[0]) * h[0] + fabs(row[1]) * h[1] + fabs(row[2]) * h[2];
        }
    }
}

static inline double pair_gap_sq(const double *centre, const double *halfw, int64_t a,
                                 int64_t b) {
    double sq = 0.0;
    for (int k = 0; k < 3; k++) {
        double g = fabs(centre[3 * a + k] - centre[3 * b + k]) - halfw[3 * a + k] -
                   halfw[3 * b + k];
        g = (g >= 0.0 || isnan(g)) ? g : 0.0;
        sq += g * g;
    }
    return sq;
}

/* One extra row of a pair, kept aside until the primary rows are written. */
typedef struct {
    double d, pa[3], pb[3], n[3];
    int64_t pair, sub;
    int keep;
} extra_row;

typedef struct {
    ptrdiff_t cap, m;
    int64_t *pairs, *sub;
    double *d, *pa, *pb, *n;
} rows_out;

static int push_row(rows_out *o, int64_t pair, int64_t sub, double d, const double *pa,
                    const double *pb, const double *n) {
    if (o->m >= o->cap) {
        return 0; /* row capacity exceeded */
    }
    ptrdiff_t i = o->m++;
    o->pairs[i] = pair;
    o->sub[i] = sub;
    o->d[i] = d;
    for (int k = 0; k < 3; k++) {
        o->pa[3 * i + k] = pa[k];
        o->pb[3 * i + k] = pb[k];
        o->n[3 * i + k] = n[k];
    }
    return 1;
}

/* R v + p (rotate a box-frame vector into the world; p = NULL: no translation) */
static inline void to_world(const double *pose, const double *v, const double *add,
                            double *out) {
    for (int i = 0; i < 3; i++) {
        const double *row = pose + 4 * i;
        double x = v[0] * row[0] + v[1] * row[1] + v[2] * row[2];
        out[i] = add ? x + add[i] : x;
    }
}

/* The constant inputs of the exact phase and the segment ends of the step. */
typedef struct {
    ptrdiff_t n, n_pairs;
    const double *P, *RAD, *HL, *HE;
    const int64_t *IA, *IB, *KIND;
    double d_i, feature_distance, band, dedup, cos2;
    const double *e0, *e1;
} exact_in;

/* A capsule pair: closest points, and (near parallel, near d_s) each segment end against
 * the other segment into rec[j * stride], j = 0..3, kept unless they repeat a row. */
static void exact_swept_swept(const exact_in *in, int64_t p, extra_row *rec, ptrdiff_t stride,
                              double *d, double *pa, double *pb, double *nn) {
    const int64_t a = in->IA[p], b = in->IB[p];
    const double *a0 = in->e0 + 3 * a, *a1 = in->e1 + 3 * a;
    const double *b0 = in->e0 + 3 * b, *b1 = in->e1 + 3 * b;
    const double ra = in->RAD[a], rb = in->RAD[b];
    double s0, t0, da[3], db[3];
    swept_segment_pair(a0, a1, ra, b0, b1, rb, d, pa, pb, nn, &s0, &t0);
    for (int k = 0; k < 3; k++) {
        da[k] = a1[k] - a0[k];
        db[k] = b1[k] - b0[k];
    }
    const double dot = dot3(da, db);
    if (!(dot * dot > in->cos2 * dot3(da, da) * dot3(db, db) && *d <= in->feature_distance)) {
        for (int j = 0; j < 4; j++) {
            rec[j * stride].keep = 0;
        }
        return;
    }
    /* each end against the other segment: a0, a1 vs b; a vs b0, b1 */
    const double *qa0[4] = {a0, a1, a0, a0}, *qa1[4] = {a0, a1, a1, a1};
    const double *qb0[4] = {b0, b0, b0, b1}, *qb1[4] = {b1, b1, b0, b1};
    double ps[5] = {s0, 0.0, 1.0, 0.0, 0.0}, pt[5] = {t0, 0.0, 0.0, 0.0, 1.0}, xd[4];
    for (int j = 0; j < 4; j++) {
        extra_row *r = rec + j * stride;
        swept_segment_pair(qa0[j], qa1[j], ra, qb0[j], qb1[j], rb, &r->d, r->pa, r->pb, r->n,
                           &ps[j + 1], &pt[j + 1]);
        r->pair = p;
        r->sub = j + 1;
        xd[j] = r->d;
    }
    ps[1] = 0.0;
    ps[2] = 1.0;
    pt[3] = 0.0;
    pt[4] = 1.0;
    const double la = 2.0 * in->HL[a], lb = 2.0 * in->HL[b];
    const double bound = *d + in->band < in->d_i ? *d + in->band : in->d_i;
    for (int i = 1; i < 5; i++) {
        int dup = 0;
        for (int j = 0; j < i; j++) {
            dup |= fabs(ps[i] - ps[j]) * la < in->dedup && fabs(pt[i] - pt[j]) * lb < in->dedup;
        }
        rec[(i - 1) * stride].keep = !dup && xd[i - 1] <= bound;
    }
}

/* A capsule-box pair: closest points (world), and (near d_s) the 8 breakpoint rows into
 * rec[0..7] (returns how many rows it wrote: 0 or 8). */
static int exact_swept_box(const exact_in *in, int64_t p, extra_row *rec, double *d,
                           double *pa, double *pb, double *nn) {
    const int64_t a = in->IA[p], b = in->IB[p];
    const double *pose = in->P + 16 * b;
    const double tb[3] = {pose[3], pose[7], pose[11]};
    double la[3], lb[3];
    for (int j = 0; j < 3; j++) { /* (e - t) @ R */
        double u0 = 0.0, u1 = 0.0;
        for (int i = 0; i < 3; i++) {
            u0 += (in->e0[3 * a + i] - tb[i]) * pose[4 * i + j];
            u1 += (in->e1[3 * a + i] - tb[i]) * pose[4 * i + j];
        }
        la[j] = u0;
        lb[j] = u1;
    }
    double qa[3], qb[3], qn[3], tm, fd[8], fa[24], fb[24], fn[24], ts[8];
    swept_box_pair(la, lb, in->RAD[a], in->HE + 3 * b, d, qa, qb, qn, &tm, fd, fa, fb, fn, ts);
    to_world(pose, qa, tb, pa);
    to_world(pose, qn, NULL, nn);
    for (int k = 0; k < 3; k++) {
        pb[k] = pa[k] + *d * nn[k];
    }
    if (!(*d <= in->feature_distance)) {
        return 0;
    }
    const double seg_len = 2.0 * in->HL[a];
    const double bound = *d + in->band < in->d_i ? *d + in->band : in->d_i;
    for (int c8 = 0; c8 < 8; c8++) { /* the breakpoints near the pair's distance */
        int fresh = fabs(ts[c8] - tm) * seg_len >= in->dedup;
        if (c8 > 0) {
            fresh = fresh && (ts[c8] - ts[c8 - 1]) * seg_len >= in->dedup;
        }
        extra_row *r = rec + c8;
        r->keep = fd[c8] <= bound && fresh;
        r->pair = p;
        r->sub = c8 + 1;
        r->d = fd[c8];
        to_world(pose, fa + 3 * c8, tb, r->pa);
        to_world(pose, fn + 3 * c8, NULL, r->n);
        for (int k = 0; k < 3; k++) {
            r->pb[k] = r->pa[k] + r->d * r->n[k];
        }
    }
    return 8;
}

/* The rows of the candidates, in the numpy path's order: the closest points of each
 * candidate within d_i (generic ones as sub = -1 placeholders), then the capsule pairs'
 * extra rows sub-major, then the capsule-box pairs' extra rows. xs holds 4 rows per
 * capsule candidate and 8 per capsule-box candidate. Returns 0 when out has no room. */
static int exact_rows(const exact_in *in, const int64_t *cand, ptrdiff_t n_cand,
                      extra_row *xs, rows_out *out, double *lower_d, ptrdiff_t *n_generic) {
    ptrdiff_t n_ss = 0, k_ss = 0, n_sb = 0;
    for (ptrdiff_t c = 0; c < n_cand; c++) { /* capsule extras go sub-major: count first */
        n_ss += in->KIND[cand[c]] == KIND_SS;
    }
    extra_row *x_sb = xs + (ROWS_SS - 1) * n_ss;
    for (ptrdiff_t c = 0; c < n_cand; c++) {
        const int64_t p = cand[c];
        double d, pa[3], pb[3], nn[3];
        if (in->KIND[p] == KIND_SS) {
            exact_swept_swept(in, p, xs + k_ss++, n_ss, &d, pa, pb, nn);
        } else if (in->KIND[p] == KIND_SB) {
            n_sb += exact_swept_box(in, p, x_sb + n_sb, &d, pa, pb, nn);
        } else { /* generic: filled in by Python */
            const double nan3[3] = {NAN, NAN, NAN};
            if (!push_row(out, p, -1, NAN, nan3, nan3, nan3)) {
                return 0;
            }
            (*n_generic)++;
            continue;
        }
        *lower_d = d < *lower_d ? d : *lower_d;
        if (d <= in->d_i && !push_row(out, p, 0, d, pa, pb, nn)) {
            return 0;
        }
    }
    for (ptrdiff_t i = 0; i < (ROWS_SS - 1) * n_ss + n_sb; i++) {
        const extra_row *r = xs + i;
        if (r->keep && !push_row(out, r->pair, r->sub, r->d, r->pa, r->pb, r->n)) {
            return 0;
        }
    }
    return 1;
}

/* Witness a of every row in the frame of shape a: (p_a - t_a) @ R_a. */
static void local_witnesses(const double *P, const int64_t *IA, const rows_out *out,
                            double *L) {
    for (ptrdiff_t i = 0; i < out->m; i++) {
        const double *pose = P + 16 * IA[out->pairs[i]];
        for (int j = 0; j < 3; j++) {
            double u = 0.0;
            for (int k = 0; k < 3; k++) {
                u += (out->pa[3 * i + k] - pose[4 * k + 3]) * pose[4 * k + j];
            }
            L[3 * i + j] = u;
        }
    }
}

/* Element boxes (centre, half sizes) and segment ends e0 = p - R_z l, e1 = p + R_z l
 * (n x 3 each, into work: 12 n doubles). */
static void exact_geometry(const exact_in *in, const double *bc, const double *bh, int offset,
                           double *work) {
    double *e0 = work + 6 * in->n, *e1 = work + 9 * in->n;
    world_boxes(in->n, in->P, bc, bh, offset, work, work + 3 * in->n);
    for (ptrdiff_t e = 0; e < in->n; e++) {
        for (int i = 0; i < 3; i++) {
            const double axis = in->P[16 * e + 4 * i + 2] * in->HL[e];
            e0[3 * e + i] = in->P[16 * e + 4 * i + 3] - axis;
            e1[3 * e + i] = in->P[16 * e + 4 * i + 3] + axis;
        }
    }
}

/* Broad phase into cand (returns the count); the smallest bound of the other pairs and
 * the number of extra rows the candidates may have. */
static ptrdiff_t exact_candidates(const exact_in *in, const double *work, int64_t *cand,
                                   double *lower_sq, ptrdiff_t *n_extra) {
    const double d_i_sq = in->d_i * in->d_i;
    ptrdiff_t n_cand = 0;
    for (ptrdiff_t p = 0; p < in->n_pairs; p++) {
        const double sq = pair_gap_sq(work, work + 3 * in->n, in->IA[p], in->IB[p]);
        if (sq <= d_i_sq) {
            cand[n_cand++] = p;
            *n_extra += in->KIND[p] == KIND_SS ? ROWS_SS - 1
                                               : (in->KIND[p] == KIND_SB ? ROWS_SB - 1 : 0);
        } else {
            *lower_sq = sq < *lower_sq ? sq : *lower_sq;
        }
    }
    return n_cand;
}

/* The exact phase's first half: element boxes, segment ends (into work, 12 n doubles; sets
 * in->e0, in->e1) and the broad phase into cand (room for n_pairs). Returns the number of
 * candidates, or -1 for a non-finite pose (nothing else done); *lower_sq: the smallest
 * squared bound of the other pairs (INFINITY: none); *n_extra: room the candidates'
 * extra rows need in exact_finish's xs. */
static ptrdiff_t exact_prepare(exact_in *in, const double *bc, const double *bh, int offset,
                               double *work, int64_t *cand, double *lower_sq,
                               ptrdiff_t *n_extra) {
    *lower_sq = INFINITY;
    *n_extra = 0;
    if (!kd_all_finite(in->P, 16 * in->n)) {
        return -1;
    }
    exact_geometry(in, bc, bh, offset, work);
    in->e0 = work + 6 * in->n;
    in->e1 = work + 9 * in->n;
    return exact_candidates(in, work, cand, lower_sq, n_extra);
}

/* The exact phase's second half: the candidates' rows into out (xs: room for n_extra rows
 * of exact_prepare), witnesses a in shape a's frame into local (3 per row). Returns 0 when
 * out has no room; *lower: the smallest bound over the pairs (the broad phase's of the
 * others, the candidates' distances), as the lower bound of py_exact. */
static int exact_finish(const exact_in *in, const int64_t *cand, ptrdiff_t n_cand,
                        double lower_sq, extra_row *xs, rows_out *out, double *local,
                        double *lower, ptrdiff_t *n_generic) {
    double lower_d = INFINITY;
    *n_generic = 0;
    if (!exact_rows(in, cand, n_cand, xs, out, &lower_d, n_generic)) {
        return 0;
    }
    local_witnesses(in->P, in->IA, out, local);
    const double bound = sqrt(lower_sq);
    *lower = lower_d < bound ? lower_d : bound;
    return 1;
}

/* Current screws [w; v_O] of one robot's joints: screw c of joint j at
 * base + c * stride_c + j * stride_j (in bytes: strided numpy views or the tick's grid). */
typedef struct {
    const char *base;
    ptrdiff_t stride_c, stride_j;
} screw_view;

/* Distance-rate rows J[i] = [pb x n; n]^T S_b - [pa x n; n]^T S_a (m x n_vars, zeroed
 * here): S_e the current screws of the first BD[e] joints of robot MV[e] (none when
 * MV[e] < 0), whose columns start at ST[MV[e]]. The caller checks the indices. */
static void rate_rows(ptrdiff_t m, const int64_t *PR, const double *PA, const double *PB,
                      const double *N, const int64_t *IA, const int64_t *IB,
                      const int64_t *MV, const int64_t *BD, const screw_view *sv,
                      const int64_t *ST, ptrdiff_t n_vars, double *J) {
    for (ptrdiff_t i = 0; i < m; i++) {
        double *row = J + i * n_vars;
        memset(row, 0, (size_t)n_vars * sizeof(double));
        const double *nn = N + 3 * i;
        for (int side = 0; side < 2; side++) { /* + b, then - a */
            const int64_t e = side ? IA[PR[i]] : IB[PR[i]];
            const int64_t r = MV[e];
            if (r < 0) {
                continue;
            }
            double w[6];
            cross3(side ? PA + 3 * i : PB + 3 * i, nn, w);
            w[3] = nn[0];
            w[4] = nn[1];
            w[5] = nn[2];
            const screw_view *v = &sv[r];
            double *col = row + ST[r];
            for (int64_t j = 0; j < BD[e]; j++) {
                double x = 0.0;
                for (int c = 0; c < 6; c++) {
                    x += w[c] * *(const double *)(v->base + c * v->stride_c + j * v->stride_j);
                }
                col[j] = side ? col[j] - x : col[j] + x;
            }
        }
    }
}

/* The velocity damper's constants (kdqp.collision.damper). */
typedef struct {
    double switch_limit, witness_jump, active_tol, d_s, curvature;
} damper_params;

/* The previous step's rows a damper remembers (mp rows; J_prev mp x n_prev). */
typedef struct {
    ptrdiff_t mp, n_prev;
    const int64_t *keys;
    const double *d, *J, *local, *h;
    double dt;
} damper_memory;

/*
 * damper.VelocityDamper: the bounds h of a step's m rows and the previous step's tight rows.
 *
 * Row i (key K[i] = 16 pair + sub) matches the previous step's row j with the same key
 * (SLOT: 16 n_pairs entries, all -1, left so). Its second-order term is
 * e = D[i] - d_prev_j - J_prev_j dq when the row follows a material point (not a
 * capsule-box face-plane crossing: sub 0, 1, 8 or not a box pair), its witness did not
 * jump (max |L[i] - local_prev_j| <= witness_jump) and e > -switch_limit; then
 * e_hat = min(e, 0), else 0, and h = (share (d - d_s) + curvature e_hat) / dt. prev = NULL:
 * no previous step (e_hat = 0). dq (nq <= n_prev joints): the joint motion since. Returns
 * the number of the previous rows whose slack h_prev + J_prev (dq / dt_prev) is at most
 * active_tol.
 */
static ptrdiff_t damper_bounds(ptrdiff_t m, const int64_t *K, const double *D,
                               const double *L, const int64_t *KIND, int64_t *SLOT,
                               const damper_memory *prev, ptrdiff_t nq, const double *DQ,
                               const damper_params *par, double share, double dt,
                               double *H) {
    ptrdiff_t active = 0;
    const ptrdiff_t mp = prev != NULL ? prev->mp : 0, np_ = prev != NULL ? prev->n_prev : 0;
    for (ptrdiff_t j = 0; j < mp; j++) {
        SLOT[prev->keys[j]] = j;
        double slack = 0.0;
        for (ptrdiff_t c = 0; c < nq; c++) {
            slack += prev->J[j * np_ + c] * (DQ[c] / prev->dt);
        }
        active += prev->h[j] + slack <= par->active_tol;
    }
    for (ptrdiff_t i = 0; i < m; i++) {
        double e_hat = 0.0;
        const int64_t j = mp ? SLOT[K[i]] : -1;
        const int64_t sub = K[i] % 16;
        const int material = KIND[K[i] / 16] != KIND_SB || sub == 0 || sub == 1 || sub == 8;
        if (j >= 0 && material) {
            double pred = 0.0;
            for (ptrdiff_t c = 0; c < nq; c++) {
                pred += prev->J[j * np_ + c] * DQ[c];
            }
            const double e = D[i] - prev->d[j] - pred;
            double jump = 0.0;
            for (int k = 0; k < 3; k++) {
                const double v = fabs(L[3 * i + k] - prev->local[3 * j + k]);
                jump = v > jump ? v : jump;
            }
            if (!(jump > par->witness_jump) && e > -par->switch_limit) {
                e_hat = e < 0.0 ? e : 0.0;
            }
        }
        H[i] = (share * (D[i] - par->d_s) + par->curvature * e_hat) / dt;
    }
    for (ptrdiff_t j = 0; j < mp; j++) {
        SLOT[prev->keys[j]] = -1;
    }
    return active;
}

/* -- polytope cores (distance._core_distance) ------------------------------------------ */
/* distance.CORE_TIE; lower bounds of pruned candidates must exceed the threshold by
   CORE_SLACK (> CORE_TIE, far above their rounding), so no tie is ever pruned */
#define CORE_TIE 1e-12
#define CORE_SLACK 1e-9
#define CORE_POLYTOPE 0
#define CORE_SEGMENT 1
/* per triangle: ab, ac, ab x ac, |ab x ac|^2, bounding centre, bounding radius */
#define TRI_STRIDE 14
/* per edge: midpoint, half length */
#define EDGE_STRIDE 4

/* A core placed in the world (distance._Core), with bounding spheres for pruning. */
typedef struct {
    ptrdiff_t nv, nn, nd, nf, ne;
    double *v, *n, *d;         /* world vertices, facet normals, edge directions (x3) */
    const int64_t *tri, *edge; /* vertex indices: nf x 3, ne x 2 */
    double *tri_data, *edge_data;
    double radius;
    double c[3], r; /* bounding sphere of the vertices */
} core_t;

static const int64_t SEGMENT_EDGE[2] = {0, 1};

/* Counts of a packed polytope (geometry.Polytope.packed): ints h [V, N, D, F, E, triangles
   (F x 3), edges (E x 2)] (n_ints of them), floats [vertices (V x 3), normals (N x 3),
   offsets (N), directions (D x 3)] (n_floats); checked against the sizes, indices in range.
   Returns PACKED_OK, or why not. */
enum { PACKED_OK = 0, PACKED_SIZE, PACKED_COUNTS, PACKED_INDEX };
static int packed_check(const int64_t *h, ptrdiff_t n_ints, ptrdiff_t n_floats, ptrdiff_t *cnt) {
    if (n_ints < 5) {
        return PACKED_SIZE;
    }
    for (int k = 0; k < 5; k++) {
        if (h[k] < 0 || h[k] > (int64_t)1 << 40) {
            return PACKED_COUNTS;
        }
        cnt[k] = (ptrdiff_t)h[k];
    }
    if (cnt[0] < 1 || cnt[1] < 1 || cnt[4] < 1 || n_ints != 5 + 3 * cnt[3] + 2 * cnt[4] ||
        n_floats != 3 * cnt[0] + 4 * cnt[1] + 3 * cnt[2]) {
        return PACKED_SIZE;
    }
    for (ptrdiff_t k = 5; k < n_ints; k++) {
        if (h[k] < 0 || h[k] >= h[0]) {
            return PACKED_INDEX;
        }
    }
    return PACKED_OK;
}

/* Scratch doubles a core needs. */
static ptrdiff_t core_scratch(int kind, const ptrdiff_t *cnt) {
    if (kind == CORE_SEGMENT) {
        return 6 + 3 + EDGE_STRIDE;
    }
    return 3 * (cnt[0] + cnt[1] + cnt[2]) + TRI_STRIDE * cnt[3] + EDGE_STRIDE * cnt[4];
}

/* distance._core: the core in the world (vertices @ R^T + p), plus pruning data. */
static void core_place(core_t *c, int kind, double radius, double half_length,
                       const double *fl, const int64_t *in, const ptrdiff_t *cnt,
                       const double *pose, double *scratch) {
    c->radius = radius;
    c->v = scratch;
    if (kind == CORE_SEGMENT) { /* z = R[:, 2] hl, vertices p - z, p + z */
        c->nv = 2;
        c->nn = 0;
        c->nf = 0;
        c->ne = 1;
        c->n = scratch + 6;
        c->d = scratch + 6;
        for (int j = 0; j < 3; j++) {
            double z = pose[4 * j + 2] * half_length;
            c->v[j] = pose[4 * j + 3] - z;
            c->v[3 + j] = pose[4 * j + 3] + z;
        }
        double dir[3] = {c->v[3] - c->v[0], c->v[4] - c->v[1], c->v[5] - c->v[2]};
        double norm = sqrt(dot3(dir, dir));
        c->nd = norm > EPS ? 1 : 0; /* distance._segment_dirs */
        for (int j = 0; c->nd && j < 3; j++) {
            c->d[j] = dir[j] / norm;
        }
        c->tri = NULL;
        c->edge = SEGMENT_EDGE;
        c->tri_data = scratch + 9;
        c->edge_data = scratch + 9;
    } else {
        ptrdiff_t nv = cnt[0], nn = cnt[1], nd = cnt[2];
        c->nv = nv;
        c->nn = nn;
        c->nd = nd;
        c->nf = cnt[3];
        c->ne = cnt[4];
        c->n = scratch + 3 * nv;
        c->d = c->n + 3 * nn;
        c->tri_data = c->d + 3 * nd;
        c->edge_data = c->tri_data + TRI_STRIDE * c->nf;
        c->tri = in + 5;
        c->edge = in + 5 + 3 * c->nf;
        const double *lv = fl, *ln = fl + 3 * nv, *ld = fl + 3 * nv + 4 * nn;
        for (ptrdiff_t i = 0; i < nv; i++) {
            for (int j = 0; j < 3; j++) {
                c->v[3 * i + j] = lv[3 * i] * pose[4 * j] + lv[3 * i + 1] * pose[4 * j + 1] +
                                  lv[3 * i + 2] * pose[4 * j + 2] + pose[4 * j + 3];
            }
        }
        for (ptrdiff_t i = 0; i < nn; i++) {
            for (int j = 0; j < 3; j++) {
                c->n[3 * i + j] = ln[3 * i] * pose[4 * j] + ln[3 * i + 1] * pose[4 * j + 1] +
                                  ln[3 * i + 2] * pose[4 * j + 2];
            }
        }
        for (ptrdiff_t i = 0; i < nd; i++) {
            for (int j = 0; j < 3; j++) {
                c->d[3 * i + j] = ld[3 * i] * pose[4 * j] + ld[3 * i + 1] * pose[4 * j + 1] +
                                  ld[3 * i + 2] * pose[4 * j + 2];
            }
        }
        for (ptrdiff_t f = 0; f < c->nf; f++) {
            const double *A = c->v + 3 * c->tri[3 * f], *B = c->v + 3 * c->tri[3 * f + 1],
                         *C = c->v + 3 * c->tri[3 * f + 2];
            double *t = c->tri_data + TRI_STRIDE * f;
            for (int j = 0; j < 3; j++) {
                t[j] = B[j] - A[j];
                t[3 + j] = C[j] - A[j];
                t[10 + j] = (A[j] + B[j] + C[j]) / 3.0;
            }
            cross3(t, t + 3, t + 6);
            t[9] = dot3(t + 6, t + 6);
            double r = 0.0;
            for (int k = 0; k < 3; k++) {
                const double *P = k == 0 ? A : (k == 1 ? B : C);
                double e[3] = {P[0] - t[10], P[1] - t[11], P[2] - t[12]};
                double q = sqrt(dot3(e, e));
                r = q > r ? q : r;
            }
            t[13] = r;
        }
    }
    for (ptrdiff_t e = 0; e < c->ne; e++) {
        const double *P = c->v + 3 * c->edge[2 * e], *Q = c->v + 3 * c->edge[2 * e + 1];
        double *m = c->edge_data + EDGE_STRIDE * e;
        double h[3];
        for (int j = 0; j < 3; j++) {
            m[j] = 0.5 * (P[j] + Q[j]);
            h[j] = 0.5 * (Q[j] - P[j]);
        }
        m[3] = sqrt(dot3(h, h));
    }
    double s[3] = {0.0, 0.0, 0.0};
    for (ptrdiff_t i = 0; i < c->nv; i++) {
        for (int j = 0; j < 3; j++) {
            s[j] += c->v[3 * i + j];
        }
    }
    double r = 0.0;
    for (int j = 0; j < 3; j++) {
        c->c[j] = s[j] / (double)c->nv;
    }
    for (ptrdiff_t i = 0; i < c->nv; i++) {
        double e[3] = {c->v[3 * i] - c->c[0], c->v[3 * i + 1] - c->c[1],
                       c->v[3 * i + 2] - c->c[2]};
        double q = sqrt(dot3(e, e));
        r = q > r ? q : r;
    }
    c->r = r;
}

static inline double dist3(const double *a, const double *b) {
    double e[3] = {a[0] - b[0], a[1] - b[1], a[2] - b[2]};
    return sqrt(dot3(e, e));
}

/* The k-th separating axis of distance._sat (normals of a, of b, then the unit cross
   products of a's and b's directions with norm > 1e-9, row major); 0 if a cross product
   is dropped. */
static int sat_axis(const core_t *a, const core_t *b, ptrdiff_t k, double *u) {
    if (k < a->nn) {
        memcpy(u, a->n + 3 * k, 3 * sizeof(double));
        return 1;
    }
    k -= a->nn;
    if (k < b->nn) {
        memcpy(u, b->n + 3 * k, 3 * sizeof(double));
        return 1;
    }
    k -= b->nn;
    double cr[3];
    cross3(a->d + 3 * (k / b->nd), b->d + 3 * (k % b->nd), cr);
    double norm = sqrt(dot3(cr, cr));
    if (!(norm > 1e-9)) {
        return 0;
    }
    u[0] = cr[0] / norm;
    u[1] = cr[1] / norm;
    u[2] = cr[2] / norm;
    return 1;
}

/* The gaps bmin - amax (b on the +u side) and amin - bmax of the projected cores. */
static void sat_gaps(const core_t *a, const core_t *b, const double *u, double *gp,
                     double *gn) {
    double amin = INFINITY, amax = -INFINITY, bmin = INFINITY, bmax = -INFINITY;
    for (ptrdiff_t i = 0; i < a->nv; i++) {
        double p = dot3(a->v + 3 * i, u);
        amin = p < amin ? p : amin;
        amax = p > amax ? p : amax;
    }
    for (ptrdiff_t i = 0; i < b->nv; i++) {
        double p = dot3(b->v + 3 * i, u);
        bmin = p < bmin ? p : bmin;
        bmax = p > bmax ? p : bmax;
    }
    *gp = bmin - amax;
    *gn = amin - bmax;
}

/* distance._sat with tie CORE_TIE. early: return 1 at the first axis with gap >= -tie
   (separated, n not set). Else the largest gap, the first axis within the tie of it, its
   side (n) and the depth -gap when penetrating; returns whether separated. */
static int core_sat(const core_t *a, const core_t *b, int early, double *depth, double *n) {
    ptrdiff_t total = a->nn + b->nn + (a->nd && b->nd ? a->nd * b->nd : 0);
    double u[3], gp, gn, top = -INFINITY;
    for (ptrdiff_t k = 0; k < total; k++) {
        if (!sat_axis(a, b, k, u)) {
            continue;
        }
        sat_gaps(a, b, u, &gp, &gn);
        double g = gp > gn ? gp : gn;
        if (early && g >= -CORE_TIE) {
            return 1;
        }
        top = g > top ? g : top;
    }
    if (early && top < -CORE_TIE) {
        early = 0; /* penetrating: the axis below */
    }
    for (ptrdiff_t k = 0; k < total; k++) {
        if (!sat_axis(a, b, k, u)) {
            continue;
        }
        sat_gaps(a, b, u, &gp, &gn);
        double g = gp > gn ? gp : gn;
        if (g >= top - CORE_TIE) {
            double sign = gp >= gn - CORE_TIE ? 1.0 : -1.0;
            n[0] = sign * u[0];
            n[1] = sign * u[1];
            n[2] = sign * u[2];
            *depth = -g;
            break;
        }
    }
    return top >= -CORE_TIE;
}

/* distance.closest_on_triangles for one point and one triangle (index f of core c). */
static double point_triangle(const core_t *c, ptrdiff_t f, const double *p, double *q) {
    const double *A = c->v + 3 * c->tri[3 * f];
    const double *t = c->tri_data + TRI_STRIDE * f;
    const double *ab = t, *ac = t + 3, *nrm = t + 6;
    double ap[3] = {p[0] - A[0], p[1] - A[1], p[2] - A[2]}, x[3];
    cross3(ap, ac, x);
    double v = dot3(x, nrm) / t[9];
    cross3(ab, ap, x);
    double w = dot3(x, nrm) / t[9];
    double best_d = INFINITY;
    for (int j = 0; j < 3; j++) {
        q[j] = A[j] + v * ab[j] + w * ac[j];
    }
    if (v >= 0.0 && w >= 0.0 && v + w <= 1.0) {
        best_d = dist3(p, q);
    }
    const double zero[3] = {0.0, 0.0, 0.0};
    for (int k = 0; k < 3; k++) {
        const double *e0 = c->v + 3 * c->tri[3 * f + k];
        const double *e1 = c->v + 3 * c->tri[3 * f + (k + 1) % 3];
        double de[3] = {e1[0] - e0[0], e1[1] - e0[1], e1[2] - e0[2]}, s, tt, r[3];
        segment_params(p, zero, e0, de, &s, &tt);
        for (int j = 0; j < 3; j++) {
            r[j] = e0[j] + tt * de[j];
        }
        double dq = dist3(p, r);
        if (dq < best_d) {
            best_d = dq;
            memcpy(q, r, 3 * sizeof(double));
        }
    }
    return best_d;
}

/* Closest points of edge i of a and edge j of b (distance._core_distance). */
static double edge_edge(const core_t *a, ptrdiff_t i, const core_t *b, ptrdiff_t j,
                        double *ca, double *cb) {
    const double *a0 = a->v + 3 * a->edge[2 * i], *a1 = a->v + 3 * a->edge[2 * i + 1];
    const double *b0 = b->v + 3 * b->edge[2 * j], *b1 = b->v + 3 * b->edge[2 * j + 1];
    double da[3] = {a1[0] - a0[0], a1[1] - a0[1], a1[2] - a0[2]};
    double db[3] = {b1[0] - b0[0], b1[1] - b0[1], b1[2] - b0[2]}, s, t;
    segment_params(a0, da, b0, db, &s, &t);
    for (int k = 0; k < 3; k++) {
        ca[k] = a0[k] + s * da[k];
        cb[k] = b0[k] + t * db[k];
    }
    return dist3(cb, ca);
}

/* One scan of the feature pairs in distance._core_distance's order. select = 0: the
   smallest distance, candidates pruned by lower bounds above *bound (updated); select = 1:
   the first pair within *bound, its points into pa, pb; returns its distance. */
static double feature_scan(const core_t *a, const core_t *b, int select, double *bound,
                           double *pa, double *pb) {
    double qa[3], qb[3];
    for (int side = 0; side < 2; side++) { /* vertices of one core x triangles of the other */
        const core_t *P = side ? b : a, *T = side ? a : b;
        for (ptrdiff_t i = 0; T->nf && i < P->nv; i++) {
            const double *p = P->v + 3 * i;
            if (dist3(p, T->c) - T->r - CORE_SLACK > *bound) {
                continue;
            }
            for (ptrdiff_t f = 0; f < T->nf; f++) {
                const double *t = T->tri_data + TRI_STRIDE * f;
                if (dist3(p, t + 10) - t[13] - CORE_SLACK > *bound) {
                    continue;
                }
                double dd = point_triangle(T, f, p, qb);
                if (select && dd <= *bound) {
                    memcpy(side ? pb : pa, p, 3 * sizeof(double));
                    memcpy(side ? pa : pb, qb, 3 * sizeof(double));
                    return dd;
                }
                if (!select && dd < *bound) {
                    *bound = dd;
                }
            }
        }
    }
    for (ptrdiff_t i = 0; i < a->ne; i++) {
        const double *m = a->edge_data + EDGE_STRIDE * i;
        if (dist3(m, b->c) - m[3] - b->r - CORE_SLACK > *bound) {
            continue;
        }
        for (ptrdiff_t j = 0; j < b->ne; j++) {
            const double *mb = b->edge_data + EDGE_STRIDE * j;
            if (dist3(m, mb) - m[3] - mb[3] - CORE_SLACK > *bound) {
                continue;
            }
            double dd = edge_edge(a, i, b, j, qa, qb);
            if (select && dd <= *bound) {
                memcpy(pa, qa, 3 * sizeof(double));
                memcpy(pb, qb, 3 * sizeof(double));
                return dd;
            }
            if (!select && dd < *bound) {
                *bound = dd;
            }
        }
    }
    return *bound;
}

/* distance._core_distance: out = [d, p_a, p_b, n]. */
static void core_distance(const core_t *a, const core_t *b, double *out) {
    double n[3] = {1.0, 0.0, 0.0}, depth = 0.0;
    double ra = a->radius, rb = b->radius;
    double *pa = out + 1, *pb = out + 4, *no = out + 7;
    if (!core_sat(a, b, 1, &depth, n)) { /* penetrating: the deepest vertex of a */
        double top = -INFINITY;
        for (ptrdiff_t i = 0; i < a->nv; i++) {
            double p = dot3(a->v + 3 * i, n);
            top = p > top ? p : top;
        }
        const double *core = a->v;
        for (ptrdiff_t i = 0; i < a->nv; i++) {
            if (dot3(a->v + 3 * i, n) >= top - CORE_TIE) {
                core = a->v + 3 * i;
                break;
            }
        }
        double d = -depth - ra - rb;
        for (int k = 0; k < 3; k++) {
            pa[k] = core[k] + ra * n[k];
            pb[k] = pa[k] + d * n[k];
            no[k] = n[k];
        }
        out[0] = d;
        return;
    }
    /* an upper bound to prune with: the closest pair of vertices */
    double bound = INFINITY;
    for (ptrdiff_t i = 0; i < a->nv; i++) {
        for (ptrdiff_t j = 0; j < b->nv; j++) {
            double q = dist3(a->v + 3 * i, b->v + 3 * j);
            bound = q < bound ? q : bound;
        }
    }
    double ba[3], bb[3];
    double smallest = feature_scan(a, b, 0, &bound, ba, bb);
    double thr = smallest + CORE_TIE;
    double best_d = feature_scan(a, b, 1, &thr, ba, bb);
    if (best_d > 1e-12) {
        for (int k = 0; k < 3; k++) {
            n[k] = (bb[k] - ba[k]) / best_d;
        }
    } else { /* touching: the separating axis */
        core_sat(a, b, 0, &depth, n);
    }
    for (int k = 0; k < 3; k++) {
        pa[k] = ba[k] + ra * n[k];
        pb[k] = bb[k] - rb * n[k];
        no[k] = n[k];
    }
    out[0] = best_d - ra - rb;
}

#endif /* KDQP_COLLISION_KERNELS_H */
