/* The state estimator's per-tick arithmetic in C: leg kinematics, contacts, stance weights, the Kalman filter.
 *
 * This is the compiled twin of StateEstimator's Python update in estimator.py (and Go2Kinematics.update in
 * kinematics.py), which stays the reference. Every operation is the Python one, in the Python order, on IEEE
 * doubles, and the sines and cosines are the C library's that Python's math module calls: the two give the same
 * bits, and the tests compare them bit for bit on long random runs, NaN samples included. That is why the build
 * turns off floating-point contraction (a fused multiply-add rounds once where Python rounds twice).
 *
 * What stays in Python: the sequence bookkeeping (how many periods an update spans), the dead-sensor watch, and the
 * gait-schedule contacts of a foot without a working sensor, which the caller passes in as an override.
 *
 * A Core holds the estimator's buffers for its lifetime:
 *   mem       float64 (14): the last contacts (0/1), ticks in stance per foot, the IMU point's world velocity (3),
 *             and the covariance (pvv, pvb, pbb);
 *   out       float64 (19): the estimate's vectors (stance weight 4, gravity 3, gyro 3, velocity 3, bias 3, leg
 *             odometry 3); the bias and the leg odometry are also filter state;
 *   contacts  bool (4): the estimate's contacts;
 *   kin       float64 (72): the kinematics' Jacobians (4 x 3 x 3) then leg states (4 x 9: pos, foot velocity, calf
 *             angular velocity).
 */

#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

enum { MEM_C = 0, MEM_T = 4, MEM_V = 8, MEM_PVV = 11, MEM_PVB = 12, MEM_PBB = 13, MEM_LEN = 14 };
enum { OUT_W = 0, OUT_G = 4, OUT_GYRO = 7, OUT_V = 10, OUT_B = 13, OUT_LEG = 16, OUT_LEN = 19 };
enum { KIN_JAC = 0, KIN_LEG = 36, KIN_LEN = 72 };
/* The constants, in the order the Python side packs them. */
enum {
    K_DT, K_GRAVITY, K_QV, K_QB, K_R_LEG, K_BIAS_MAX, K_R_FOOT, K_IMU_X, K_IMU_Y, K_IMU_Z, K_DELAY, K_INV_RAMP,
    K_ON = 12, K_OFF = 16, K_LEG = 20, K_LEN = 20 + 4 * 7
};
/* Where the state's float buffer keeps each field. */
enum { F_Q, F_DQ, F_QUAT, F_GYRO, F_ACC, F_FORCE, F_LEN };
static const Py_ssize_t field_len[F_LEN] = {12, 12, 4, 3, 3, 4};

typedef struct {
    PyObject_HEAD
    double k[K_LEN];
    Py_ssize_t at[F_LEN];
    Py_ssize_t f_len; /* the state buffer's length (float64 values) */
    Py_buffer mem, out, contacts, kin;
    int held; /* how many of the four buffers are held */
    /* Set by begin(): the IMU sample and the body -> world rotation, row-major. */
    double imu[10];
    double r[9];
    int begun;
} Core;

static void core_release(Core *self)
{
    Py_buffer *bufs[4] = {&self->mem, &self->out, &self->contacts, &self->kin};
    for (int i = 0; i < self->held; i++)
        PyBuffer_Release(bufs[i]);
    self->held = 0;
}

static void core_dealloc(Core *self)
{
    core_release(self);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static int hold(Core *self, Py_buffer *b, PyObject *obj, const char *name, Py_ssize_t n, Py_ssize_t itemsize)
{
    if (PyObject_GetBuffer(obj, b, PyBUF_WRITABLE | PyBUF_C_CONTIGUOUS) < 0)
        return -1;
    self->held++;
    if (b->len != n * itemsize) {
        PyErr_Format(PyExc_ValueError, "Core: %s must hold %zd values of %zd bytes, got %zd bytes", name, n,
                     itemsize, b->len);
        return -1;
    }
    return 0;
}

/* Core(constants, offsets, state_len, mem, out, contacts, kin) */
static int core_init(Core *self, PyObject *args, PyObject *kwds)
{
    PyObject *consts, *offsets, *mem, *out, *contacts, *kin;
    Py_ssize_t f_len;
    if (kwds != NULL && PyDict_Size(kwds) > 0) {
        PyErr_SetString(PyExc_TypeError, "Core takes positional arguments only");
        return -1;
    }
    if (!PyArg_ParseTuple(args, "OOnOOOO", &consts, &offsets, &f_len, &mem, &out, &contacts, &kin))
        return -1;
    core_release(self);
    self->begun = 0;
    PyObject *seq = PySequence_Fast(consts, "Core: constants must be a sequence of floats");
    if (seq == NULL)
        return -1;
    if (PySequence_Fast_GET_SIZE(seq) != K_LEN) {
        PyErr_Format(PyExc_ValueError, "Core: expected %d constants, got %zd", K_LEN, PySequence_Fast_GET_SIZE(seq));
        Py_DECREF(seq);
        return -1;
    }
    for (int i = 0; i < K_LEN; i++) {
        self->k[i] = PyFloat_AsDouble(PySequence_Fast_GET_ITEM(seq, i));
        if (self->k[i] == -1.0 && PyErr_Occurred()) {
            Py_DECREF(seq);
            return -1;
        }
    }
    Py_DECREF(seq);
    seq = PySequence_Fast(offsets, "Core: offsets must be a sequence of ints");
    if (seq == NULL)
        return -1;
    if (PySequence_Fast_GET_SIZE(seq) != F_LEN) {
        PyErr_Format(PyExc_ValueError, "Core: expected %d offsets, got %zd", F_LEN, PySequence_Fast_GET_SIZE(seq));
        Py_DECREF(seq);
        return -1;
    }
    for (int i = 0; i < F_LEN; i++) {
        Py_ssize_t at = PyNumber_AsSsize_t(PySequence_Fast_GET_ITEM(seq, i), PyExc_OverflowError);
        if (at == -1 && PyErr_Occurred()) {
            Py_DECREF(seq);
            return -1;
        }
        if (at < 0 || at + field_len[i] > f_len) {
            PyErr_Format(PyExc_ValueError, "Core: field %d at %zd does not fit a state of %zd values", i, at, f_len);
            Py_DECREF(seq);
            return -1;
        }
        self->at[i] = at;
    }
    Py_DECREF(seq);
    self->f_len = f_len;
    if (hold(self, &self->mem, mem, "mem", MEM_LEN, 8) < 0 || hold(self, &self->out, out, "out", OUT_LEN, 8) < 0 ||
        hold(self, &self->contacts, contacts, "contacts", 4, 1) < 0 || hold(self, &self->kin, kin, "kin", KIN_LEN, 8) < 0) {
        core_release(self);
        return -1;
    }
    return 0;
}

/* The state's float64 buffer, checked against the length the Core was made for. */
static int state_buffer(Core *self, PyObject *obj, Py_buffer *b)
{
    if (self->held != 4) {
        PyErr_SetString(PyExc_RuntimeError, "Core: not initialised");
        return -1;
    }
    if (PyObject_GetBuffer(obj, b, PyBUF_C_CONTIGUOUS) < 0)
        return -1;
    if (b->len != self->f_len * 8) {
        PyErr_Format(PyExc_ValueError, "Core: the state buffer must hold %zd float64 values, got %zd bytes",
                     self->f_len, b->len);
        PyBuffer_Release(b);
        return -1;
    }
    return 0;
}

/* One leg's Jacobian (9, row-major) and leg state (9): Go2Kinematics.update's _leg, operation for operation, with
 * _nan_hips's NaNs where the hip angle or rate is not finite. */
static void leg(const double *kc, double qh, double qt, double qc, double dqh, double dqt, double dqc, double *jac,
                double *st)
{
    const double l1 = kc[0], l2 = kc[1], nl2 = kc[2], beta = kc[3], hip_x = kc[4], hip_y = kc[5], y0 = kc[6];
    const double s1 = sin(qh), c1 = cos(qh);
    const double q23 = (qt + qc) + beta;
    const double s23 = sin(q23), c23 = cos(q23);
    const double a = l1 * sin(qt) + l2 * s23;
    const double b = l1 * cos(qt) + l2 * c23;
    const double ns1 = -s1;
    const double py_rel = y0 * c1 - b * ns1;
    const double pz_neg = b * c1 - y0 * s1;
    const double m = s23 * l2;
    const double j01 = -b, j02 = c23 * nl2, j11 = a * ns1, j12 = m * ns1, j21 = a * c1, j22 = m * c1;
    const double knee = dqt + dqc;
    jac[0] = 0.0, jac[1] = j01, jac[2] = j02;
    jac[3] = pz_neg, jac[4] = j11, jac[5] = j12;
    jac[6] = py_rel, jac[7] = j21, jac[8] = j22;
    st[0] = hip_x - a;
    st[1] = py_rel + hip_y;
    st[2] = -pz_neg;
    st[3] = j01 * dqt + j02 * dqc;
    st[4] = (pz_neg * dqh + j11 * dqt) + j12 * dqc;
    st[5] = (py_rel * dqh + j21 * dqt) + j22 * dqc;
    st[6] = dqh;
    st[7] = c1 * knee;
    st[8] = s1 * knee;
    if (!isfinite(qh))
        st[0] = jac[1] = NAN;
    if (!(isfinite(qh) && isfinite(dqh)))
        st[3] = NAN;
}

/* The IMU check, the rotation and the kinematics. Returns 0 when the IMU sample is not finite (nothing written). */
static int do_begin(Core *self, const double *f)
{
    const double *quat = f + self->at[F_QUAT], *gyro = f + self->at[F_GYRO], *acc = f + self->at[F_ACC];
    double *u = self->imu;
    u[0] = quat[0], u[1] = quat[1], u[2] = quat[2], u[3] = quat[3];
    u[4] = gyro[0], u[5] = gyro[1], u[6] = gyro[2];
    u[7] = acc[0], u[8] = acc[1], u[9] = acc[2];
    /* The Python sum, left to right: a finite sample whose sum overflows is skipped there too. */
    double sum = u[0];
    for (int i = 1; i < 10; i++)
        sum += u[i];
    if (!isfinite(sum)) {
        self->begun = 0;
        return 0;
    }
    const double w = u[0], x = u[1], y = u[2], z = u[3];
    const double n = w * w + x * x + y * y + z * z;
    const double s = n > 0.0 ? 2.0 / n : 0.0;
    double *r = self->r;
    r[0] = 1.0 - s * (y * y + z * z), r[1] = s * (x * y - w * z), r[2] = s * (x * z + w * y);
    r[3] = s * (x * y + w * z), r[4] = 1.0 - s * (x * x + z * z), r[5] = s * (y * z - w * x);
    r[6] = s * (x * z - w * y), r[7] = s * (y * z + w * x), r[8] = 1.0 - s * (x * x + y * y);
    const double *q = f + self->at[F_Q], *dq = f + self->at[F_DQ];
    double *kin = (double *)self->kin.buf;
    for (int i = 0; i < 4; i++)
        leg(self->k + K_LEG + 7 * i, q[3 * i], q[3 * i + 1], q[3 * i + 2], dq[3 * i], dq[3 * i + 1], dq[3 * i + 2],
            kin + KIN_JAC + 9 * i, kin + KIN_LEG + 9 * i);
    self->begun = 1;
    return 1;
}

static inline double clamp01(double v) { return v < 0.0 ? 0.0 : v > 1.0 ? 1.0 : v; }
static inline double clamp_pm(double v, double lim) { return v > lim ? lim : v < -lim ? -lim : v; }

/* Everything after begin: contacts (override[i] >= 0 replaces foot i's), stance weights, the filter, the outputs.
 * Returns the velocity's standard deviation. */
static double do_finish(Core *self, const double *f, double span, const int *override)
{
    const double *k = self->k;
    double *mem = (double *)self->mem.buf, *out = (double *)self->out.buf;
    const double *kin = (const double *)self->kin.buf;
    uint8_t *contacts = (uint8_t *)self->contacts.buf;
    const double *u = self->imu, *r = self->r;
    const double wx = u[4], wy = u[5], wz = u[6];
    double ax = u[7], ay = u[8], az = u[9];
    const double dt = k[K_DT] * span;
    const double r00 = r[0], r01 = r[1], r02 = r[2], r10 = r[3], r11 = r[4], r12 = r[5], r20 = r[6], r21 = r[7],
                 r22 = r[8];
    const double ix = k[K_IMU_X], iy = k[K_IMU_Y], iz = k[K_IMU_Z];
    const double ox = wy * iz - wz * iy, oy = wz * ix - wx * iz, oz = wx * iy - wy * ix;
    self->begun = 0;

    /* Contacts with hysteresis, then stance ticks and weights. */
    const double *force = f + self->at[F_FORCE];
    double wgt[4];
    for (int i = 0; i < 4; i++) {
        const double fi = force[i];
        int c = fi > k[K_ON + i] || (fi >= k[K_OFF + i] && mem[MEM_C + i] != 0.0);
        if (override != NULL && override[i] >= 0)
            c = override[i];
        mem[MEM_C + i] = c;
        contacts[i] = (uint8_t)c;
        const double t = c ? mem[MEM_T + i] + span : 0.0;
        mem[MEM_T + i] = t;
        wgt[i] = clamp01((t - k[K_DELAY]) * k[K_INV_RAMP]);
        out[OUT_W + i] = wgt[i];
    }

    /* Prediction at the IMU point. */
    double bx = out[OUT_B], by = out[OUT_B + 1], bz = out[OUT_B + 2];
    ax -= bx;
    ay -= by;
    az -= bz;
    double vx = mem[MEM_V], vy = mem[MEM_V + 1], vz = mem[MEM_V + 2];
    vx += (r00 * ax + r01 * ay + r02 * az) * dt;
    vy += (r10 * ax + r11 * ay + r12 * az) * dt;
    vz += (r20 * ax + r21 * ay + r22 * az - k[K_GRAVITY]) * dt;
    double pvv = mem[MEM_PVV], pvb = mem[MEM_PVB], pbb = mem[MEM_PBB];
    pvv += dt * (dt * pbb - 2.0 * pvb) + k[K_QV] * (span * span);
    pvb -= dt * pbb;
    pbb += k[K_QB] * span;

    /* Correction by the weighted leg odometry, when a leg is weighted and its joints are finite. */
    const double w_sum = wgt[0] + wgt[1] + wgt[2] + wgt[3];
    int finite = 0;
    double sums[9];
    if (w_sum > 0.0) {
        const double *ls = kin + KIN_LEG;
        double total = 0.0;
        for (int j = 0; j < 9; j++) {
            sums[j] = wgt[0] * ls[j] + wgt[1] * ls[9 + j] + wgt[2] * ls[18 + j] + wgt[3] * ls[27 + j];
            total += sums[j];
        }
        finite = isfinite(total);
    }
    if (finite) {
        const double px = sums[0], py = sums[1], pz = sums[2], fx = sums[3], fy = sums[4], fz = sums[5];
        const double cx = sums[6] + w_sum * wx, cy = sums[7] + w_sum * wy, cz = sums[8] + w_sum * wz;
        const double rf = k[K_R_FOOT];
        const double nx = rf * r20, ny = rf * r21, nz = rf * r22;
        const double inv = 1.0 / w_sum;
        const double leg_x = -(fx + wy * pz - wz * py - (cy * nz - cz * ny)) * inv;
        const double leg_y = -(fy + wz * px - wx * pz - (cz * nx - cx * nz)) * inv;
        const double leg_z = -(fz + wx * py - wy * px - (cx * ny - cy * nx)) * inv;
        const double lx = leg_x + ox, ly = leg_y + oy, lz = leg_z + oz;
        const double dx = r00 * lx + r01 * ly + r02 * lz - vx;
        const double dy = r10 * lx + r11 * ly + r12 * lz - vy;
        const double dz = r20 * lx + r21 * ly + r22 * lz - vz;
        const double s_inn = pvv + k[K_R_LEG] * inv;
        const double kv = pvv / s_inn, kb = pvb / s_inn;
        vx += kv * dx;
        vy += kv * dy;
        vz += kv * dz;
        const double lim = k[K_BIAS_MAX];
        bx = clamp_pm(bx + kb * (r00 * dx + r10 * dy + r20 * dz), lim);
        by = clamp_pm(by + kb * (r01 * dx + r11 * dy + r21 * dz), lim);
        bz = clamp_pm(bz + kb * (r02 * dx + r12 * dy + r22 * dz), lim);
        pbb -= kb * pvb;
        pvb *= 1.0 - kv;
        pvv *= 1.0 - kv;
        out[OUT_LEG] = leg_x, out[OUT_LEG + 1] = leg_y, out[OUT_LEG + 2] = leg_z;
    }
    mem[MEM_V] = vx, mem[MEM_V + 1] = vy, mem[MEM_V + 2] = vz;
    mem[MEM_PVV] = pvv, mem[MEM_PVB] = pvb, mem[MEM_PBB] = pbb;
    out[OUT_G] = -r20, out[OUT_G + 1] = -r21, out[OUT_G + 2] = -r22;
    out[OUT_GYRO] = wx, out[OUT_GYRO + 1] = wy, out[OUT_GYRO + 2] = wz;
    out[OUT_V] = r00 * vx + r10 * vy + r20 * vz - ox;
    out[OUT_V + 1] = r01 * vx + r11 * vy + r21 * vz - oy;
    out[OUT_V + 2] = r02 * vx + r12 * vy + r22 * vz - oz;
    out[OUT_B] = bx, out[OUT_B + 1] = by, out[OUT_B + 2] = bz;
    return sqrt(pvv);
}

static int parse_span(PyObject *obj, double *span)
{
    long v = PyLong_AsLong(obj);
    if (v == -1 && PyErr_Occurred())
        return -1;
    if (v < 1) {
        PyErr_Format(PyExc_ValueError, "Core: span must be >= 1 period, got %ld", v);
        return -1;
    }
    *span = (double)v;
    return 0;
}

/* step(f, span) -> float: the whole update from the sensors; -1.0 when the IMU sample is not finite. */
static PyObject *core_step(Core *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 2) {
        PyErr_Format(PyExc_TypeError, "step(f, span) takes 2 arguments, got %zd", nargs);
        return NULL;
    }
    double span;
    if (parse_span(args[1], &span) < 0)
        return NULL;
    Py_buffer b;
    if (state_buffer(self, args[0], &b) < 0)
        return NULL;
    const double *f = (const double *)b.buf;
    double std = do_begin(self, f) ? do_finish(self, f, span, NULL) : -1.0;
    PyBuffer_Release(&b);
    return PyFloat_FromDouble(std);
}

/* begin(f) -> (r20, r21, r22) or None: the IMU check, the rotation and the kinematics of a two-part update. */
static PyObject *core_begin(Core *self, PyObject *arg)
{
    Py_buffer b;
    if (state_buffer(self, arg, &b) < 0)
        return NULL;
    int ok = do_begin(self, (const double *)b.buf);
    PyBuffer_Release(&b);
    if (!ok)
        Py_RETURN_NONE;
    return Py_BuildValue("(ddd)", self->r[6], self->r[7], self->r[8]);
}

/* finish(f, span, override) -> float: the rest of an update after begin(); override is None or four items, each
 * None (the sensor's contact) or a truth value that replaces it. */
static PyObject *core_finish(Core *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 3) {
        PyErr_Format(PyExc_TypeError, "finish(f, span, override) takes 3 arguments, got %zd", nargs);
        return NULL;
    }
    if (!self->begun) {
        PyErr_SetString(PyExc_RuntimeError, "Core.finish: no begin() with a finite IMU sample before it");
        return NULL;
    }
    double span;
    if (parse_span(args[1], &span) < 0)
        return NULL;
    int over[4], *use = NULL;
    if (args[2] != Py_None) {
        PyObject *seq = PySequence_Fast(args[2], "finish: override must be None or a sequence of four items");
        if (seq == NULL)
            return NULL;
        if (PySequence_Fast_GET_SIZE(seq) != 4) {
            PyErr_Format(PyExc_ValueError, "finish: override must hold 4 items, got %zd", PySequence_Fast_GET_SIZE(seq));
            Py_DECREF(seq);
            return NULL;
        }
        for (int i = 0; i < 4; i++) {
            PyObject *item = PySequence_Fast_GET_ITEM(seq, i);
            over[i] = item == Py_None ? -1 : PyObject_IsTrue(item);
            if (over[i] == -1 && item != Py_None) {
                Py_DECREF(seq);
                return NULL;
            }
        }
        Py_DECREF(seq);
        use = over;
    }
    Py_buffer b;
    if (state_buffer(self, args[0], &b) < 0)
        return NULL;
    double std = do_finish(self, (const double *)b.buf, span, use);
    PyBuffer_Release(&b);
    return PyFloat_FromDouble(std);
}

static PyMethodDef core_methods[] = {
    {"step", (PyCFunction)(void (*)(void))core_step, METH_FASTCALL,
     "step(f, span) -> float: one update from the sensors; the velocity's std, or -1.0 (IMU not finite: skipped)."},
    {"begin", (PyCFunction)core_begin, METH_O,
     "begin(f) -> (r20, r21, r22) | None: the IMU check, rotation and kinematics; None when the IMU is not finite."},
    {"finish", (PyCFunction)(void (*)(void))core_finish, METH_FASTCALL,
     "finish(f, span, override) -> float: the rest of the update begun by begin(); the velocity's std."},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject CoreType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "masq_deploy.runtime._estimate.Core",
    .tp_basicsize = sizeof(Core),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "Core(constants, offsets, state_len, mem, out, contacts, kin): the estimator update on held buffers.",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)core_init,
    .tp_dealloc = (destructor)core_dealloc,
    .tp_methods = core_methods,
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_estimate", "The state estimator's update in C (see estimator.py for the reference).", -1,
    NULL, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__estimate(void)
{
    if (PyType_Ready(&CoreType) < 0)
        return NULL;
    PyObject *m = PyModule_Create(&module);
    if (m == NULL)
        return NULL;
    Py_INCREF(&CoreType);
    if (PyModule_AddObject(m, "Core", (PyObject *)&CoreType) < 0) {
        Py_DECREF(&CoreType);
        Py_DECREF(m);
        return NULL;
    }
    if (PyModule_AddIntConstant(m, "CONSTANTS", K_LEN) < 0 || PyModule_AddIntConstant(m, "MEM", MEM_LEN) < 0 ||
        PyModule_AddIntConstant(m, "MEM_PVV", MEM_PVV) < 0 || PyModule_AddIntConstant(m, "MEM_PBB", MEM_PBB) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
