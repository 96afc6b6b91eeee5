/*
 * Batched forward kinematics and current screws of serial robots (kdqp.robot.RobotGroup).
 *
 * The same computation as the numpy path of RobotGroup.kinematics, without numpy's
 * per-call overhead on 4x4 arrays: for each robot r and joint j (joint axis first),
 *
 *   [R | p]_j = sum_c coef_c(q) basis[j, r, c]      coef = [1, sin q, 1 - cos q, q]
 *   prefix[j + 1, r] = prefix[j, r] @ A_j
 *   screw[j, r] = [R w0; R v0 + p x (R w0)]          (R, p) = prefix[j, r]
 *   tool[r] = prefix[n, r] @ tool0[r]
 *
 * Twists are [w; v_O] (kdqp.se3). All buffers are C-contiguous float64, checked by size.
 * Built as an optional extension: kdqp falls back to numpy when it is missing.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <string.h>

static int check_size(Py_buffer *b, Py_ssize_t count, const char *name) {
    if (b->len != count * (Py_ssize_t)sizeof(double)) {
        PyErr_Format(PyExc_ValueError, "%s has %zd bytes, expected %zd", name, b->len,
                     count * (Py_ssize_t)sizeof(double));
        return 0;
    }
    return 1;
}

static void matmul44(const double *a, const double *b, double *out) {
    for (int i = 0; i < 4; i++) {
        for (int k = 0; k < 4; k++) {
            out[4 * i + k] = a[4 * i] * b[k] + a[4 * i + 1] * b[4 + k] +
                             a[4 * i + 2] * b[8 + k] + a[4 * i + 3] * b[12 + k];
        }
    }
}

static PyObject *forward(PyObject *self, PyObject *args) {
    int n_r, n;
    Py_buffer basis, s0, tool0, q, prefix, screws, tools;
    if (!PyArg_ParseTuple(args, "iiy*y*y*y*w*w*w*", &n_r, &n, &basis, &s0, &tool0, &q,
                          &prefix, &screws, &tools)) {
        return NULL;
    }
    PyObject *result = NULL;
    if (n_r < 0 || n < 0) {
        PyErr_SetString(PyExc_ValueError, "negative sizes");
        goto done;
    }
    Py_ssize_t nr = (Py_ssize_t)n_r * n;
    if (!check_size(&basis, nr * 48, "basis") || !check_size(&s0, nr * 6, "s0") ||
        !check_size(&tool0, (Py_ssize_t)n_r * 16, "tool0") || !check_size(&q, nr, "q") ||
        !check_size(&prefix, ((Py_ssize_t)n + 1) * n_r * 16, "prefix") ||
        !check_size(&screws, nr * 6, "screws") ||
        !check_size(&tools, (Py_ssize_t)n_r * 16, "tools")) {
        goto done;
    }
    {
        const double *B = (const double *)basis.buf, *S0 = (const double *)s0.buf;
        const double *T0 = (const double *)tool0.buf, *Q = (const double *)q.buf;
        double *P = (double *)prefix.buf, *S = (double *)screws.buf, *T = (double *)tools.buf;
        for (int r = 0; r < n_r; r++) {
            double *p0 = P + 16 * r;
            memset(p0, 0, 16 * sizeof(double));
            p0[0] = p0[5] = p0[10] = p0[15] = 1.0;
        }
        for (int j = 0; j < n; j++) {
            for (int r = 0; r < n_r; r++) {
                const Py_ssize_t jr = (Py_ssize_t)j * n_r + r;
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
            matmul44(P + 16 * ((Py_ssize_t)n * n_r + r), T0 + 16 * r, T + 16 * r);
        }
    }
    Py_INCREF(Py_None);
    result = Py_None;
done:
    PyBuffer_Release(&basis);
    PyBuffer_Release(&s0);
    PyBuffer_Release(&tool0);
    PyBuffer_Release(&q);
    PyBuffer_Release(&prefix);
    PyBuffer_Release(&screws);
    PyBuffer_Release(&tools);
    return result;
}

static PyMethodDef methods[] = {
    {"forward", forward, METH_VARARGS,
     "forward(n_robots, n_joints, basis, s0, tool0, q, prefix, screws, tools): batched "
     "kinematics into the preallocated prefix, screws and tools buffers."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_kinematics",
                                    "Batched serial-robot kinematics (optional C path).", -1,
                                    methods};

PyMODINIT_FUNC PyInit__kinematics(void) { return PyModule_Create(&module); }
