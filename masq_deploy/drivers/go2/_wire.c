/* The Go2 wire codec's byte work in C: the CRC, and the copies between a frame and its C record.
 *
 * This is the compiled twin of the pure-Python path in crc.py and codec.py, which stays the reference: the tests
 * run both on the same frames and compare every byte. It exists for the control tick's cost. On the Python path a
 * LowState check and a LowCmd encode are each a dozen interpreter and numpy calls, and on a host whose caches are
 * cold at the loop's rate each such call costs several microseconds; here each is one call.
 *
 * The CRC is Unitree's crc32_core: register 0xFFFFFFFF, polynomial 0x04C11DB7, no reflection, no final xor, fed
 * one little-endian uint32 word at a time, most significant bit first. Taken a byte at a time (the word's most
 * significant byte first) it is the table-driven MSB-first CRC below.
 *
 * Besides the frame codec, the driver's two per-tick copies (fastpath.py): a LowState record's scattered fields into
 * a RobotState's float64 buffer, and a JointCommand into a LowCmd record's motor slots (finite check and torque clamp
 * included).
 */

#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

#define POLY 0x04C11DB7u
#define INIT 0xFFFFFFFFu

/* table[k][b]: the register after byte b went in at the top and k more zero bytes followed it. */
static uint32_t table[4][256];

static void build_table(void)
{
    for (uint32_t b = 0; b < 256; b++) {
        uint32_t r = b << 24;
        for (int i = 0; i < 8; i++)
            r = (r & 0x80000000u) ? (r << 1) ^ POLY : r << 1;
        table[0][b] = r;
    }
    for (int k = 1; k < 4; k++)
        for (uint32_t b = 0; b < 256; b++)
            table[k][b] = (table[k - 1][b] << 8) ^ table[0][table[k - 1][b] >> 24];
}

/* The CRC of n little-endian words at p, a word at a time: the word's value goes into the register whole (its most
 * significant bit is the first fed), and each of the register's four bytes is then shifted out through its table. */
static uint32_t crc_words(const uint8_t *p, Py_ssize_t n)
{
    uint32_t crc = INIT;
    for (Py_ssize_t i = 0; i < n; i++, p += 4) {
        uint32_t w = (uint32_t)p[0] | (uint32_t)p[1] << 8 | (uint32_t)p[2] << 16 | (uint32_t)p[3] << 24;
        crc ^= w;
        crc = table[3][crc >> 24] ^ table[2][(crc >> 16) & 0xFF] ^ table[1][(crc >> 8) & 0xFF] ^ table[0][crc & 0xFF];
    }
    return crc;
}

static PyObject *wire_crc(PyObject *self, PyObject *arg)
{
    Py_buffer b;
    if (PyObject_GetBuffer(arg, &b, PyBUF_SIMPLE) < 0)
        return NULL;
    if (b.len % 4 != 0) {
        PyErr_Format(PyExc_ValueError, "crc: expected a whole number of 4-byte words, got %zd bytes", b.len);
        PyBuffer_Release(&b);
        return NULL;
    }
    uint32_t crc = crc_words((const uint8_t *)b.buf, b.len / 4);
    PyBuffer_Release(&b);
    return PyLong_FromUnsignedLong(crc);
}

/* A copy plan: n runs of (record offset, frame offset, length), int64 each, checked once against both sizes. */
typedef struct {
    const int64_t *runs;
    Py_ssize_t n;
} plan_t;

static int plan_check(const Py_buffer *plan, Py_ssize_t record_len, Py_ssize_t frame_len, plan_t *out)
{
    if (plan->len % (3 * (Py_ssize_t)sizeof(int64_t)) != 0) {
        PyErr_SetString(PyExc_ValueError, "plan: expected int64 triples (record offset, frame offset, length)");
        return -1;
    }
    out->runs = (const int64_t *)plan->buf;
    out->n = plan->len / (3 * (Py_ssize_t)sizeof(int64_t));
    for (Py_ssize_t i = 0; i < out->n; i++) {
        int64_t c = out->runs[3 * i], f = out->runs[3 * i + 1], len = out->runs[3 * i + 2];
        if (c < 0 || f < 0 || len < 0 || c + len > record_len || f + len > frame_len) {
            PyErr_Format(PyExc_ValueError, "plan: run %zd (%lld, %lld, %lld) is outside a %zd-byte record or a "
                         "%zd-byte frame", i, (long long)c, (long long)f, (long long)len, record_len, frame_len);
            return -1;
        }
    }
    return 0;
}

static void and_mask(uint8_t *record, const uint8_t *mask, Py_ssize_t len)
{
    for (Py_ssize_t i = 0; i < len; i++)
        record[i] &= mask[i];
}

/* The two directions of the frame codec, on the same four buffers: the record, the frame, the copy plan and the
 * padding mask (one byte per record byte).
 *
 * unpack(frame, record, plan, mask, check_crc) -> bool
 *     Copy the plan's runs from the frame into the record, zero the record's padding, and, with check_crc, say
 *     whether the record's last word is the CRC of the words before it (True without check_crc). The caller has
 *     checked the frame's length and header.
 * pack(record, frame, plan, mask, fill_crc) -> int
 *     Zero the record's padding; with fill_crc, store the CRC of every word but the last in the last; copy the plan's
 *     runs from the record into the frame. Returns the record's last word (the CRC with fill_crc). */
static PyObject *frame_codec(PyObject *args, int packing)
{
    const char *name = packing ? "pack" : "unpack";
    Py_buffer record, frame, plan, mask;
    int crc;
    int parsed = packing ? PyArg_ParseTuple(args, "w*w*y*y*p", &record, &frame, &plan, &mask, &crc)
                         : PyArg_ParseTuple(args, "y*w*y*y*p", &frame, &record, &plan, &mask, &crc);
    if (!parsed)
        return NULL;
    PyObject *result = NULL;
    plan_t p;
    if (mask.len != record.len) {
        PyErr_Format(PyExc_ValueError, "%s: mask is %zd bytes, the record %zd", name, mask.len, record.len);
        goto done;
    }
    if (record.len < 4 || record.len % 4 != 0) {
        PyErr_Format(PyExc_ValueError, "%s: expected a record of whole words, got %zd bytes", name, record.len);
        goto done;
    }
    if (plan_check(&plan, record.len, frame.len, &p) < 0)
        goto done;
    uint8_t *rec = (uint8_t *)record.buf, *frm = (uint8_t *)frame.buf;
    Py_ssize_t n = record.len / 4 - 1;
    uint32_t last;
    if (!packing)
        for (Py_ssize_t i = 0; i < p.n; i++)
            memcpy(rec + p.runs[3 * i], frm + p.runs[3 * i + 1], (size_t)p.runs[3 * i + 2]);
    and_mask(rec, (const uint8_t *)mask.buf, record.len);
    memcpy(&last, rec + 4 * n, 4);
    if (!packing) {
        result = PyBool_FromLong(!crc || crc_words(rec, n) == last);
        goto done;
    }
    if (crc) {
        last = crc_words(rec, n);
        memcpy(rec + 4 * n, &last, 4);
    }
    for (Py_ssize_t i = 0; i < p.n; i++)
        memcpy(frm + p.runs[3 * i + 1], rec + p.runs[3 * i], (size_t)p.runs[3 * i + 2]);
    result = PyLong_FromUnsignedLong(last);
done:
    PyBuffer_Release(&record);
    PyBuffer_Release(&frame);
    PyBuffer_Release(&plan);
    PyBuffer_Release(&mask);
    return result;
}

static PyObject *wire_unpack(PyObject *self, PyObject *args)
{
    return frame_codec(args, 0);
}

static PyObject *wire_pack(PyObject *self, PyObject *args)
{
    return frame_codec(args, 1);
}

/* gather_f64(record, out, plan) -> None
 *
 * out[i] = the number at byte offset o of the record, for each (i, o, kind) int64 triple of the plan; kind 0 is a
 * little-endian float32, 1 an int16, 2 a uint8, 3 a uint32. Every triple is checked against both sizes first. */
static PyObject *wire_gather_f64(PyObject *self, PyObject *args)
{
    Py_buffer record, out, plan;
    if (!PyArg_ParseTuple(args, "y*w*y*", &record, &out, &plan))
        return NULL;
    PyObject *result = NULL;
    static const Py_ssize_t size[4] = {4, 2, 1, 4};
    const int64_t *t = (const int64_t *)plan.buf;
    Py_ssize_t n = plan.len / (3 * (Py_ssize_t)sizeof(int64_t)), n_out = out.len / (Py_ssize_t)sizeof(double);
    if (plan.len % (3 * (Py_ssize_t)sizeof(int64_t)) != 0 || out.len % (Py_ssize_t)sizeof(double) != 0) {
        PyErr_SetString(PyExc_ValueError, "gather_f64: expected int64 triples and a float64 output");
        goto done;
    }
    for (Py_ssize_t k = 0; k < n; k++) {
        int64_t i = t[3 * k], o = t[3 * k + 1], kind = t[3 * k + 2];
        if (i < 0 || i >= n_out || kind < 0 || kind > 3 || o < 0 || o + size[kind] > record.len) {
            PyErr_Format(PyExc_ValueError, "gather_f64: entry %zd (%lld, %lld, %lld) is outside a %zd-byte record, a "
                         "%zd-element output or kinds 0-3", k, (long long)i, (long long)o, (long long)kind,
                         record.len, n_out);
            goto done;
        }
    }
    const uint8_t *src = (const uint8_t *)record.buf;
    double *dst = (double *)out.buf;
    for (Py_ssize_t k = 0; k < n; k++) {
        const uint8_t *at = src + t[3 * k + 1];
        double v;
        switch (t[3 * k + 2]) {
        case 0: { float f; memcpy(&f, at, 4); v = f; break; }
        case 1: { int16_t h; memcpy(&h, at, 2); v = h; break; }
        case 2: v = *at; break;
        default: { uint32_t w; memcpy(&w, at, 4); v = w; break; }
        }
        dst[t[3 * k]] = v;
    }
    result = Py_NewRef(Py_None);
done:
    PyBuffer_Release(&record);
    PyBuffer_Release(&out);
    PyBuffer_Release(&plan);
    return result;
}

/* put_command(command, sent, record, index, tau_max, tau_row) -> bool
 *
 * command and sent: float64 (rows, joints) buffers, tau_max float64 (joints,), index int64 (rows * joints) float32
 * element indices into the record. When every number of command is finite (and so is their sum, in order): copy it
 * into sent, clamp sent's row tau_row to +-tau_max, store sent into the record as float32 at index, and return True.
 * Otherwise write nothing and return False. */
static PyObject *wire_put_command(PyObject *self, PyObject *args)
{
    Py_buffer cmd, sent, record, index, tau_max;
    Py_ssize_t tau_row;
    if (!PyArg_ParseTuple(args, "y*w*w*y*y*n", &cmd, &sent, &record, &index, &tau_max, &tau_row))
        return NULL;
    PyObject *result = NULL;
    Py_ssize_t n = cmd.len / (Py_ssize_t)sizeof(double), joints = tau_max.len / (Py_ssize_t)sizeof(double);
    Py_ssize_t n_rec = record.len / 4;
    if (sent.len != cmd.len || index.len != n * (Py_ssize_t)sizeof(int64_t) || joints == 0 || n % joints != 0
            || tau_row < 0 || (tau_row + 1) * joints > n) {
        PyErr_SetString(PyExc_ValueError, "put_command: command, sent, index and tau_max disagree in size");
        goto done;
    }
    const int64_t *idx = (const int64_t *)index.buf;
    for (Py_ssize_t k = 0; k < n; k++) {
        if (idx[k] < 0 || idx[k] >= n_rec) {
            PyErr_Format(PyExc_ValueError, "put_command: index %lld is outside a %zd-word record", (long long)idx[k],
                         n_rec);
            goto done;
        }
    }
    const double *c = (const double *)cmd.buf;
    double sum = 0.0;
    for (Py_ssize_t k = 0; k < n; k++)
        sum += c[k];
    if (!isfinite(sum)) {
        result = Py_NewRef(Py_False);
        goto done;
    }
    double *s = (double *)sent.buf;
    const double *lim = (const double *)tau_max.buf;
    memcpy(s, c, (size_t)cmd.len);
    double *tau = s + tau_row * joints;
    for (Py_ssize_t j = 0; j < joints; j++) {
        if (tau[j] > lim[j])
            tau[j] = lim[j];
        if (tau[j] < -lim[j])
            tau[j] = -lim[j];
    }
    uint8_t *rec = (uint8_t *)record.buf;
    for (Py_ssize_t k = 0; k < n; k++) {
        float f = (float)s[k];
        memcpy(rec + 4 * idx[k], &f, 4);
    }
    result = Py_NewRef(Py_True);
done:
    PyBuffer_Release(&cmd);
    PyBuffer_Release(&sent);
    PyBuffer_Release(&record);
    PyBuffer_Release(&index);
    PyBuffer_Release(&tau_max);
    return result;
}

static PyMethodDef methods[] = {
    {"crc", wire_crc, METH_O, "crc(buffer) -> int: the Go2 CRC of a buffer of little-endian uint32 words."},
    {"unpack", wire_unpack, METH_VARARGS,
     "unpack(frame, record, plan, mask, check_crc) -> bool: frame runs into the record, padding zeroed, CRC judged."},
    {"pack", wire_pack, METH_VARARGS,
     "pack(record, frame, plan, mask, fill_crc) -> int: padding zeroed, CRC filled, record runs into the frame."},
    {"gather_f64", wire_gather_f64, METH_VARARGS,
     "gather_f64(record, out, plan) -> None: out[i] = the record's number at (offset, kind), per plan triple."},
    {"put_command", wire_put_command, METH_VARARGS,
     "put_command(command, sent, record, index, tau_max, tau_row) -> bool: a finite command, clamped, into the record."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_wire", "The Go2 wire codec's byte work in C (see codec.py for the reference).", -1,
    methods, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__wire(void)
{
    build_table();
    return PyModule_Create(&module);
}
