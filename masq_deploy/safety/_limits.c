/* The supervisor's per-tick limits in C: position clamp, rate limit and predicted-torque clamp, into the command.
 *
 * This is the compiled twin of TargetLimiter.apply in limits.py, which stays the reference (as do the array methods
 * there, which give the same bits). Each joint goes through the same IEEE operations in the same order, so the two
 * agree to the bit; the tests compare them on random commands, NaN and infinite values and zero gains among them.
 * The build turns off floating-point contraction, as for the estimator: a fused multiply-add rounds once where
 * Python rounds twice.
 *
 * command(cmd, target, prev, use_prev, q, dq, limits, step) -> flags
 *   cmd     (5, 12) float64, JointCommand.buf: rows q, dq, kp, kd, tau. kp and kd are read; q gets the limited
 *           targets, dq and tau are zeroed.
 *   target  (12,) float64: the targets before the limits.
 *   prev    (12,) float64: the previous tick's limited targets (read when use_prev), then this tick's.
 *   q, dq   (12,) float64: the measured joints.
 *   limits  (36,) float64: the low position limits, the high ones, the torque limits.
 *   step    the largest change of a target per tick (rad).
 *   flags   1: a position was clamped, 2: a change was limited, 4: a torque was clamped.
 */

#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <string.h>

enum { N = 12, ROW_Q = 0, ROW_DQ = 1, ROW_KP = 2, ROW_KD = 3, ROW_TAU = 4 };

static int get(PyObject *obj, Py_buffer *b, const char *name, Py_ssize_t n, int writable)
{
    if (PyObject_GetBuffer(obj, b, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0)) < 0)
        return -1;
    if (b->len != n * 8 || (b->format != NULL && strcmp(b->format, "d") != 0)) {
        PyErr_Format(PyExc_ValueError, "command: %s must be %zd float64 values, got %zd bytes of format %s", name,
                     n, b->len, b->format != NULL ? b->format : "B");
        PyBuffer_Release(b);
        return -1;
    }
    return 0;
}

static PyObject *limits_command(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    if (nargs != 8) {
        PyErr_Format(PyExc_TypeError, "command(cmd, target, prev, use_prev, q, dq, limits, step) takes 8 arguments, "
                     "got %zd", nargs);
        return NULL;
    }
    int use_prev = PyObject_IsTrue(args[3]);
    if (use_prev < 0)
        return NULL;
    double step = PyFloat_AsDouble(args[7]);
    if (step == -1.0 && PyErr_Occurred())
        return NULL;
    static const char *names[] = {"cmd", "target", "prev", NULL, "q", "dq", "limits"};
    static const Py_ssize_t sizes[] = {5 * N, N, N, 0, N, N, 3 * N};
    static const int writable[] = {1, 0, 1, 0, 0, 0, 0};
    Py_buffer b[7];
    int got = 0;
    for (int i = 0; i < 7; i++) {
        if (i == 3)
            continue;
        if (get(args[i], &b[i], names[i], sizes[i], writable[i]) < 0)
            goto fail;
        got |= 1 << i;
    }
    double *cmd = (double *)b[0].buf, *prev = (double *)b[2].buf;
    const double *target = (const double *)b[1].buf, *q = (const double *)b[4].buf, *dq = (const double *)b[5].buf;
    const double *lo = (const double *)b[6].buf, *hi = lo + N, *tau_max = lo + 2 * N;
    const double *kp = cmd + ROW_KP * N, *kd = cmd + ROW_KD * N;
    const double neg_step = -step;
    int clamped = 0, rated = 0, torqued = 0;
    for (int j = 0; j < N; j++) {
        double v = target[j];
        if (v < lo[j]) {
            v = lo[j];
            clamped = 1;
        } else if (v > hi[j]) {
            v = hi[j];
            clamped = 1;
        }
        if (use_prev) {
            const double p = prev[j];
            double d = v - p;
            if (d > step) {
                d = step;
                rated = 1;
            } else if (d < neg_step) {
                d = neg_step;
                rated = 1;
            }
            v = p + d; /* also when not limited, as the array form adds the step back to prev */
        }
        const double k = kp[j], damp = kd[j] * dq[j];
        const double tau = k * (v - q[j]) - damp, lim = tau_max[j];
        if (tau > lim || tau < -lim) {
            torqued = 1;
            if (k > 0.0)
                v = q[j] + ((tau > 0.0 ? lim : -lim) + damp) / k;
        }
        cmd[ROW_Q * N + j] = v;
        cmd[ROW_DQ * N + j] = 0.0;
        cmd[ROW_TAU * N + j] = 0.0;
        prev[j] = v;
    }
    for (int i = 0; i < 7; i++)
        if (got & (1 << i))
            PyBuffer_Release(&b[i]);
    return PyLong_FromLong(clamped | rated << 1 | torqued << 2);
fail:
    for (int i = 0; i < 7; i++)
        if (got & (1 << i))
            PyBuffer_Release(&b[i]);
    return NULL;
}

static PyMethodDef methods[] = {
    {"command", (PyCFunction)(void (*)(void))limits_command, METH_FASTCALL,
     "command(cmd, target, prev, use_prev, q, dq, limits, step) -> int: the limits into the command; flags "
     "1 clamped, 2 rate-limited, 4 torque-clamped."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_limits", "The supervisor's per-tick limits in C (see limits.py for the reference).", -1,
    methods, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__limits(void) { return PyModule_Create(&module); }
