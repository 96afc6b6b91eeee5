/*
 * Batched forward kinematics and current screws of serial robots (kdqp.robot.RobotGroup),
 *
 * The same computation as the numpy path of RobotGroup.kinematics (the C core is in
 * _kdcore.h, shared with the compiled step _tick.c), without numpy's
 * per-call overhead on 4x4 arrays: for each robot r and joint j (joint axis first),
 *
 *   [R | p]_j = sum_c coef_c(q) basis[j, r, c]      coef = [1, sin q, 1 - cos q, q]
 *   prefix[j + 1, r] = prefix[j, r] @ A_j
 *   screw[j, r] = [R w0; R v0 + p x (R w0)]          (R, p) = prefix[j, r]
 *   tool[r] = prefix[n, r] @ tool0[r]
 *
 * and, for the planner's step (kdqp.equality), the Kirchhoff-Davies equality of the robot
 * columns (log of each tool's pose error, the second-order BCH term, A and b) and the
 * sample's pose gap.
 *
 * Twists are [w; v_O] (kdqp.se3). Buffers are C-contiguous float64 (index buffers int64,
 * screws of the equality strided views), checked by size. The tolerances are the
 * LOG_* macros of _kdcore.h, exported as CONSTANTS and tested equal to kdqp.se3.log6's.
 * Built as an optional extension: kdqp falls back to numpy when it is missing.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

#include "_kdcore.h"

static int check_size(Py_buffer *b, Py_ssize_t count, const char *name) {
    if (b->len != count * (Py_ssize_t)sizeof(double)) {
        PyErr_Format(PyExc_ValueError, "%s has %zd bytes, expected %zd", name, b->len,
                     count * (Py_ssize_t)sizeof(double));
        return 0;
    }
    return 1;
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
    kd_forward(n_r, n, (const double *)basis.buf, (const double *)s0.buf,
               (const double *)tool0.buf, (const double *)q.buf, (double *)prefix.buf,
               (double *)screws.buf, (double *)tools.buf);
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

/* ---- the step's Kirchhoff-Davies equality (kdqp.equality.StepEquality) ---------------- */

/* One robot's current screws: a strided float64 view of shape 6 x dof (or NULL). */
static int get_screws(PyObject *obj, Py_buffer *view, int n) {
    if (PyObject_GetBuffer(obj, view, PyBUF_STRIDED_RO | PyBUF_FORMAT) < 0) {
        return 0;
    }
    if (view->ndim != 2 || view->itemsize != 8 || view->format == NULL ||
        strcmp(view->format, "d") != 0 || view->shape[0] != 6 || view->shape[1] > n ||
        view->strides[0] % 8 || view->strides[1] % 8) {
        PyErr_SetString(PyExc_ValueError,
                        "screws[i] must be a 6 x n_i float64 array with n_i <= n");
        PyBuffer_Release(view);
        return 0;
    }
    return 1;
}

static inline double screw_at(const Py_buffer *v, Py_ssize_t k, Py_ssize_t j) {
    return *(const double *)((const char *)v->buf + k * v->strides[0] + j * v->strides[1]);
}

/* eps_r -= the BCH second-order term of robot r's step (its strided 6 x n_r screws). */
static void subtract_second_order(const Py_buffer *sc, const double *step, double *eps) {
    kd_second_order(sc->buf, sc->strides[0] / 8, sc->strides[1] / 8, (int)sc->shape[1], step,
                    eps);
}

/* Index buffers of the equality: in range for n_r robots, lam rows, n_vars columns. */
static int check_layout(const Py_buffer *sc, Py_ssize_t n_r, int lam, int n_vars,
                        const int64_t *row, const int64_t *cr, Py_ssize_t n_c,
                        const int64_t *cs) {
    for (int i = 0; i < lam; i++) {
        if (row[i] < 0 || row[i] > 5) {
            PyErr_SetString(PyExc_ValueError, "row index out of range");
            return 0;
        }
    }
    for (Py_ssize_t r = 0; r < n_r; r++) {
        if (cs[r] < 0 || cs[r] + sc[r].shape[1] > n_vars) {
            PyErr_SetString(PyExc_ValueError, "robot columns out of range");
            return 0;
        }
    }
    for (Py_ssize_t c = 0; c < n_c; c++) {
        if (cr[c] < 0 || cr[c] >= n_r) {
            PyErr_SetString(PyExc_ValueError, "circuit robot out of range");
            return 0;
        }
    }
    return 1;
}

#define MAX_ROBOTS_ON_STACK 16

/*
 * equality(n, lam, n_vars, h, screws, tools, targets, step, rows, c_robot, c_sign,
 *          col_start, a_out, b_out, raw_out) -> bool
 *
 *   raw_r  = log(targets_r tools_r^-1)                          (per robot, 6)
 *   eps_r  = raw_r - 1/2 sum_{i<j} [$_i step_i, $_j step_j]     (when step is given)
 *   A[c lam + i, col_start[r] + j] = sign_c screws[r][rows[i], j]   (r = c_robot[c])
 *   b[c lam + i] = sign_c / h * eps_r[rows[i]]
 *
 * screws: a sequence of R strided 6 x n_r float64 arrays (n_r <= n), tools/targets:
 * R x 4 x 4, step: R x n (padded) or empty; rows/c_robot/col_start: int64. A is zero
 * outside the robot blocks. Returns False (nothing usable written) when some rotation
 * error is near pi.
 */
static PyObject *equality(PyObject *self, PyObject *args) {
    int n, lam, n_vars;
    double h;
    PyObject *seq_obj;
    Py_buffer tools, targets, step, rows, c_robot, c_sign, col_start, a_out, b_out, raw_out;
    if (!PyArg_ParseTuple(args, "iiidOy*y*y*y*y*y*y*w*w*w*", &n, &lam, &n_vars, &h, &seq_obj,
                          &tools, &targets, &step, &rows, &c_robot, &c_sign, &col_start,
                          &a_out, &b_out, &raw_out)) {
        return NULL;
    }
    PyObject *result = NULL, *seq = NULL;
    Py_buffer stack_views[MAX_ROBOTS_ON_STACK], *sc = stack_views;
    Py_ssize_t n_views = 0, n_r = 0;
    const Py_ssize_t n_c = c_sign.len / 8;
    const int has_step = step.len != 0;
    if (n < 0 || lam < 1 || lam > 6 || n_vars < 0) {
        PyErr_SetString(PyExc_ValueError, "bad sizes");
        goto done;
    }
    seq = PySequence_Fast(seq_obj, "screws must be a sequence");
    if (seq == NULL) {
        goto done;
    }
    n_r = PySequence_Fast_GET_SIZE(seq);
    if (n_r > MAX_ROBOTS_ON_STACK) {
        sc = PyMem_Calloc((size_t)n_r, sizeof(Py_buffer));
        if (sc == NULL) {
            PyErr_NoMemory();
            goto done;
        }
    }
    for (; n_views < n_r; n_views++) {
        if (!get_screws(PySequence_Fast_GET_ITEM(seq, n_views), &sc[n_views], n)) {
            goto done;
        }
    }
    if (!check_size(&tools, n_r * 16, "tools") || !check_size(&targets, n_r * 16, "targets") ||
        (has_step && !check_size(&step, n_r * n, "step")) ||
        !check_size(&a_out, n_c * lam * n_vars, "a_out") ||
        !check_size(&b_out, n_c * lam, "b_out") || !check_size(&raw_out, n_r * 6, "raw_out")) {
        goto done;
    }
    if (rows.len != lam * 8 || c_robot.len != n_c * 8 || col_start.len != n_r * 8) {
        PyErr_SetString(PyExc_ValueError, "index buffers have the wrong size");
        goto done;
    }
    const int64_t *row = rows.buf, *cr = c_robot.buf, *cs = col_start.buf;
    if (!check_layout(sc, n_r, lam, n_vars, row, cr, n_c, cs)) {
        goto done;
    }
    {
        const double *T = tools.buf, *D = targets.buf, *St = step.buf, *sign = c_sign.buf;
        double *A = a_out.buf, *b = b_out.buf, *raw = raw_out.buf;
        double eps[6 * MAX_ROBOTS_ON_STACK];
        double *e = n_r <= MAX_ROBOTS_ON_STACK ? eps
                                               : PyMem_Malloc(6 * (size_t)n_r * sizeof(double));
        if (e == NULL) {
            PyErr_NoMemory();
            goto done;
        }
        int ok = 1;
        for (Py_ssize_t r = 0; r < n_r && ok; r++) {
            ok = log_relative(D + 16 * r, T + 16 * r, raw + 6 * r);
            memcpy(e + 6 * r, raw + 6 * r, 6 * sizeof(double));
            if (ok && has_step) {
                subtract_second_order(&sc[r], St + r * n, e + 6 * r);
            }
        }
        if (ok) {
            memset(A, 0, (size_t)n_c * lam * n_vars * sizeof(double));
            for (Py_ssize_t c = 0; c < n_c; c++) {
                const int64_t r = cr[c];
                for (int i = 0; i < lam; i++) {
                    double *arow = A + (c * lam + i) * n_vars + cs[r];
                    for (Py_ssize_t j = 0; j < sc[r].shape[1]; j++) {
                        arow[j] = sign[c] * screw_at(&sc[r], row[i], j);
                    }
                    b[c * lam + i] = sign[c] / h * e[6 * r + row[i]];
                }
            }
        }
        if (e != eps) {
            PyMem_Free(e);
        }
        result = PyBool_FromLong(ok);
    }
done:
    for (Py_ssize_t i = 0; i < n_views; i++) {
        PyBuffer_Release(&sc[i]);
    }
    if (sc != stack_views) {
        PyMem_Free(sc);
    }
    Py_XDECREF(seq);
    PyBuffer_Release(&tools);
    PyBuffer_Release(&targets);
    PyBuffer_Release(&step);
    PyBuffer_Release(&rows);
    PyBuffer_Release(&c_robot);
    PyBuffer_Release(&c_sign);
    PyBuffer_Release(&col_start);
    PyBuffer_Release(&a_out);
    PyBuffer_Release(&b_out);
    PyBuffer_Release(&raw_out);
    return result;
}

/*
 * pose_gap(n_r, actual, desired) -> float: the largest position gap [m] or rotation gap
 * ||R_d - R_a||_F / sqrt(2) [rad] over R pose pairs (R x 4 x 4 each), as
 * kdqp.equality.sample_error.
 */
static PyObject *pose_gap(PyObject *self, PyObject *args) {
    int n_r;
    Py_buffer actual, desired;
    if (!PyArg_ParseTuple(args, "iy*y*", &n_r, &actual, &desired)) {
        return NULL;
    }
    PyObject *result = NULL;
    if (n_r < 0 || !check_size(&actual, (Py_ssize_t)n_r * 16, "actual") ||
        !check_size(&desired, (Py_ssize_t)n_r * 16, "desired")) {
        if (n_r < 0) {
            PyErr_SetString(PyExc_ValueError, "negative sizes");
        }
        goto done;
    }
    {
        const double worst = kd_pose_gap(n_r, (const double *)actual.buf,
                                         (const double *)desired.buf);
        result = PyFloat_FromDouble(worst);
    }
done:
    PyBuffer_Release(&actual);
    PyBuffer_Release(&desired);
    return result;
}

static PyMethodDef methods[] = {
    {"forward", forward, METH_VARARGS,
     "forward(n_robots, n_joints, basis, s0, tool0, q, prefix, screws, tools): batched "
     "kinematics into the preallocated prefix, screws and tools buffers."},
    {"equality", equality, METH_VARARGS,
     "equality(n, lam, n_vars, h, screws, tools, targets, step, rows, c_robot, c_sign, "
     "col_start, a_out, b_out, raw_out) -> bool: the step's Kirchhoff-Davies equality of "
     "the robot columns (screws: one 6 x n_i array per robot; int64 indices); False when "
     "a rotation error is near pi."},
    {"pose_gap", pose_gap, METH_VARARGS,
     "pose_gap(n_r, actual, desired) -> float: largest position or rotation gap."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_kinematics",
                                    "Batched serial-robot kinematics and the step equality (optional C path).", -1,
                                    methods};

PyMODINIT_FUNC PyInit__kinematics(void) {
    PyObject *m = PyModule_Create(&module);
    if (m == NULL) {
        return NULL;
    }
    /* the tolerances of log_relative, for the test that they match kdqp.se3.log6 */
    PyObject *consts = Py_BuildValue("{s:d,s:d}", "LOG_NEAR_PI_COS", LOG_NEAR_PI_COS,
                                     "LOG_SMALL_ANGLE", LOG_SMALL_ANGLE);
    if (consts == NULL || PyModule_AddObject(m, "CONSTANTS", consts) < 0) {
        Py_XDECREF(consts);
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
