/*
 * The C core shared by kdqp's extensions (kdqp/_kinematics.c, the compiled step
 * kdqp/_tick.c, the collision kernels kdqp/collision/_native.c): batched forward
 * kinematics and current screws, the log of a relative rigid displacement, the Lie
 * bracket, the BCH second-order term, and the sample's pose gap. Plain C on
 * row-major float64 arrays; twists are [w; v_O] (kdqp.se3).
 */
#ifndef KDQP_KDCORE_H
#define KDQP_KDCORE_H

#include <math.h>
#include <stddef.h>
#include <string.h>

static inline void matmul44(const double *a, const double *b, double *out) {
    for (int i = 0; i < 4; i++) {
        for (int k = 0; k < 4; k++) {
            out[4 * i + k] = a[4 * i] * b[k] + a[4 * i + 1] * b[4 + k] +
                             a[4 * i + 2] * b[8 + k] + a[4 * i + 3] * b[12 + k];
        }
    }
}

/*
 * Forward kinematics of n_r robots of n (padded) joints, joint axis first (jr = j n_r + r):
 *
 *   [R | p]_j = sum_c coef_c(q) basis[j, r, c]      coef = [1, sin q, 1 - cos q, q]
 *   prefix[j + 1, r] = prefix[j, r] @ A_j
 *   screw[j, r] = [R w0; R v0 + p x (R w0)]          (R, p) = prefix[j, r]
 *   tool[r] = prefix[n, r] @ tool0[r]
 *
 * B: n n_r 48, S0: n n_r 6, T0: n_r 16, Q: n n_r; out P: (n + 1) n_r 16, S: n n_r 6, T: n_r 16.
 */
static inline void kd_forward(int n_r, int n, const double *B, const double *S0,
                              const double *T0, const double *Q, double *P, double *S, double *T) {
    for (int r = 0; r < n_r; r++) {
        double *p0 = P + 16 * r;
        memset(p0, 0, 16 * sizeof(double));
        p0[0] = p0[5] = p0[10] = p0[15] = 1.0;
    }
    for (int j = 0; j < n; j++) {
        for (int r = 0; r < n_r; r++) {
            const ptrdiff_t jr = (ptrdiff_t)j * n_r + r;
            const double *pre = P + 16 * jr;
            double *next = P + 16 * (jr + n_r);
            /* current screw of joint j: Ad(prefix_j) applied to its screw at q = 0 */
            const double *w0 = S0 + 6 * jr, *v0 = w0 + 3;
            double *sc = S + 6 * jr;
            double w[3], v[3];
            for (int i = 0; i < 3; i++) {
                w[i] = pre[4 * i] * w0[0] + pre[4 * i + 1] * w0[1] + pre[4 * i + 2] * w0[2];
                v[i] = pre[4 * i] * v0[0] + pre[4 * i + 1] * v0[1] + pre[4 * i + 2] * v0[2];
            }
            const double px = pre[3], py = pre[7], pz = pre[11];
            sc[0] = w[0];
            sc[1] = w[1];
            sc[2] = w[2];
            sc[3] = v[0] + py * w[2] - pz * w[1];
            sc[4] = v[1] + pz * w[0] - px * w[2];
            sc[5] = v[2] + px * w[1] - py * w[0];
            /* displacement A_j(q_j) from the Rodrigues basis */
            const double qj = Q[jr];
            const double coef[4] = {1.0, sin(qj), 1.0 - cos(qj), qj};
            const double *b = B + 48 * jr;
            double a[16];
            for (int e = 0; e < 12; e++) {
                a[e] = coef[0] * b[e] + coef[1] * b[12 + e] + coef[2] * b[24 + e] +
                       coef[3] * b[36 + e];
            }
            a[12] = a[13] = a[14] = 0.0;
            a[15] = 1.0;
            matmul44(pre, a, next);
        }
    }
    for (int r = 0; r < n_r; r++) {
        matmul44(P + 16 * ((ptrdiff_t)n * n_r + r), T0 + 16 * r, T + 16 * r);
    }
}

static inline void cross3(const double *a, const double *b, double *out) {
    out[0] = a[1] * b[2] - a[2] * b[1];
    out[1] = a[2] * b[0] - a[0] * b[2];
    out[2] = a[0] * b[1] - a[1] * b[0];
}

/* Lie bracket of twists [w; v]: [wa x wb; wa x vb - wb x va] */
static inline void bracket6(const double *a, const double *b, double *out) {
    double t1[3], t2[3];
    cross3(a, b, out);
    cross3(a, b + 3, t1);
    cross3(b, a + 3, t2);
    out[3] = t1[0] - t2[0];
    out[4] = t1[1] - t2[1];
    out[5] = t1[2] - t2[2];
}

/* log6's branches: the numpy path below this cos(theta) (near pi), series below this angle */
#define LOG_NEAR_PI_COS (-0.99)
#define LOG_SMALL_ANGLE 1e-6

/*
 * log of the rigid displacement D A^-1 (D, A: 4x4 row-major) into xi = [w; v_O].
 * Returns 0 when the rotation angle is near pi (cos < -0.99): the caller then takes
 * the numpy path (kdqp.se3.log6), which handles that branch.
 */
static inline int log_relative(const double *d, const double *a, double *xi) {
    double r[9], p[3];
    for (int i = 0; i < 3; i++) {
        for (int k = 0; k < 3; k++) {
            r[3 * i + k] = d[4 * i] * a[4 * k] + d[4 * i + 1] * a[4 * k + 1] +
                           d[4 * i + 2] * a[4 * k + 2];
        }
    }
    for (int i = 0; i < 3; i++) {
        p[i] = d[4 * i + 3] -
               (r[3 * i] * a[3] + r[3 * i + 1] * a[7] + r[3 * i + 2] * a[11]);
    }
    double cos_theta = 0.5 * (r[0] + r[4] + r[8] - 1.0);
    if (!(cos_theta > LOG_NEAR_PI_COS)) {
        return 0;
    }
    if (cos_theta > 1.0) {
        cos_theta = 1.0;
    }
    double x = 0.5 * (r[7] - r[5]), y = 0.5 * (r[2] - r[6]), z = 0.5 * (r[3] - r[1]);
    const double sin_theta = sqrt(x * x + y * y + z * z);
    const double theta = atan2(sin_theta, cos_theta);
    double scale, c;
    if (theta < LOG_SMALL_ANGLE) {
        scale = 1.0 + theta * theta / 6.0;
        c = 1.0 / 12.0 + theta * theta / 720.0;
    } else {
        const double half = 0.5 * theta;
        scale = theta / sin_theta;
        c = (1.0 - half * cos(half) / sin(half)) / (theta * theta);
    }
    x *= scale;
    y *= scale;
    z *= scale;
    /* V^-1 p = p - w x p / 2 + c w x (w x p) */
    const double w[3] = {x, y, z};
    double cp[3], dp[3];
    cross3(w, p, cp);
    cross3(w, cp, dp);
    xi[0] = x;
    xi[1] = y;
    xi[2] = z;
    for (int i = 0; i < 3; i++) {
        xi[3 + i] = p[i] - 0.5 * cp[i] + c * dp[i];
    }
    return 1;
}

/*
 * eps -= 1/2 sum_j [C_j, a_j], C_j = sum_{i<j} a_i, a_j = screw_j step_j: the BCH
 * second-order term of a joint step (kdqp.equality.second_order_term) over dof joints
 * whose screws are screw[k * stride_k + j * stride_j] (k = 0..5, in doubles).
 */
static inline void kd_second_order(const double *screw, ptrdiff_t stride_k,
                                   ptrdiff_t stride_j, int dof, const double *step,
                                   double *eps) {
    double acc[6] = {0.0, 0.0, 0.0, 0.0, 0.0, 0.0}, sum[6] = {0.0, 0.0, 0.0, 0.0, 0.0, 0.0};
    for (int j = 0; j < dof; j++) {
        double aj[6], br[6];
        for (int k = 0; k < 6; k++) {
            aj[k] = screw[k * stride_k + j * stride_j] * step[j];
        }
        bracket6(acc, aj, br);
        for (int k = 0; k < 6; k++) {
            sum[k] += br[k];
            acc[k] += aj[k];
        }
    }
    for (int k = 0; k < 6; k++) {
        eps[k] -= 0.5 * sum[k];
    }
}

/* Whether count doubles are all finite. */
static inline int kd_all_finite(const double *v, ptrdiff_t count) {
    for (ptrdiff_t i = 0; i < count; i++) {
        if (!isfinite(v[i])) {
            return 0;
        }
    }
    return 1;
}

/*
 * The largest position gap [m] or rotation gap ||R_d - R_a||_F / sqrt(2) [rad] over n_r
 * pose pairs (a: actual, d: desired; n_r 4x4 each), as kdqp.equality.sample_error.
 */
static inline double kd_pose_gap(int n_r, const double *a, const double *d) {
    double worst = 0.0;
    for (int r = 0; r < n_r; r++) {
        double rot = 0.0;
        for (int i = 0; i < 3; i++) {
            for (int k = 0; k < 3; k++) {
                const double e = d[16 * r + 4 * i + k] - a[16 * r + 4 * i + k];
                rot += e * e;
            }
            const double gap = fabs(d[16 * r + 4 * i + 3] - a[16 * r + 4 * i + 3]);
            /* written so that NaN propagates (a NaN gap is never "small") */
            worst = (gap > worst || gap != gap) ? gap : worst;
        }
        const double g = sqrt(0.5 * rot);
        worst = (g > worst || g != g) ? g : worst;
    }
    return worst;
}

#endif /* KDQP_KDCORE_H */
