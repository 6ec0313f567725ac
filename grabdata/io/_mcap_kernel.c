/* One chunk of grabdata's MCAP marker stream, packed in one pass.
 *
 * Why: on a small sequence (600 frames x 100 markers) the numpy writer in
 * grabdata/io/mcap.py spends most of its time in fixed per-call costs (a
 * few dozen numpy calls, one memoryview per record); this kernel builds a
 * chunk's Message records, and the entries of its MessageIndex, in one pass
 * over the points with no per-frame Python work. The numpy writer stays the
 * reference: the bytes must be the same (tests/test_mcap_kernel.py).
 *
 * Record of frame i (k visible points, D = 20 k), all integers little-endian:
 *
 *   0x05 | u64 length = 22 + payload | u16 channel | u32 sequence = i
 *   | u64 log_time = ns[i] | u64 publish_time = ns[i]
 *   | payload: 0x0a, S, [0x08 varint(seconds)], [0x10 varint(nanos)],
 *              constant (PointCloud fields 2-5, given by the caller),
 *              [0x32 varint(D)], the k points
 *
 * where S is the byte length of the two optional timestamp fields (each
 * omitted when zero) and the data field is omitted when D = 0, as protobuf's
 * SerializeToString does. A point: x, y, z float32 (the input's bits), the
 * residual float32 (NaN 0x7fc00000 without residuals), the marker index
 * u16 and two zero bytes. A marker is visible where x + y + z, added in
 * float32 in that order, is finite (the numpy writer's rule).
 *
 * The chunk closes right after the record that brings it to >= chunk_size
 * bytes (at least one record), the rule of a streaming MCAP writer.
 *
 * One pass: a frame's points are written before its prefix, at the place
 * they take when every marker is visible (the data length's varint as long
 * as for M points), every marker copied and the write position advanced past
 * the visible ones only; when fewer are visible and the varint is shorter,
 * the points move down by a byte or two (memmove). The caller's `out` holds
 * capacity() bytes, the worst case, so that it can be reused from chunk to
 * chunk (its pages are touched once); every write is checked against it.
 *
 * Python C API and buffer protocol only (no numpy headers); C99.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <math.h>
#include <stdint.h>
#include <string.h>

#define OPCODE_MESSAGE 0x05
#define MESSAGE_HEADER 31   /* opcode .. publish_time */
#define MESSAGE_FIXED 22    /* record body bytes before the payload */
#define KEY_TIMESTAMP 0x0a  /* PointCloud.timestamp, length-delimited */
#define KEY_SECONDS 0x08    /* Timestamp.seconds, varint */
#define KEY_NANOS 0x10      /* Timestamp.nanos, varint */
#define KEY_DATA 0x32       /* PointCloud.data, length-delimited */
#define POINT_STRIDE 20
#define VARINT_MAX 10
#define STAMP_MAX 12        /* 1 + 5 (seconds < 2**35) + 1 + 5 (nanos < 10**9) */
#define MAX_MARKERS 65535
#define INDEX_ENTRY 16      /* MessageIndex entry: log_time u64, offset u64 */
#define NS_PER_S 1000000000LL
#define NAN_BITS 0x7fc00000u /* float32 NaN as numpy writes np.nan */

static void put_u16(unsigned char *p, uint32_t v) {
    p[0] = (unsigned char)v;
    p[1] = (unsigned char)(v >> 8);
}

static void put_u32(unsigned char *p, uint32_t v) {
    p[0] = (unsigned char)v;
    p[1] = (unsigned char)(v >> 8);
    p[2] = (unsigned char)(v >> 16);
    p[3] = (unsigned char)(v >> 24);
}

static void put_u64(unsigned char *p, uint64_t v) {
    put_u32(p, (uint32_t)v);
    put_u32(p + 4, (uint32_t)(v >> 32));
}

static size_t varint_len(uint64_t v) {
    size_t n = 1;
    while (v >= 0x80) {
        v >>= 7;
        n++;
    }
    return n;
}

static unsigned char *put_varint(unsigned char *p, uint64_t v) {
    while (v >= 0x80) {
        *p++ = (unsigned char)(v | 0x80);
        v >>= 7;
    }
    *p++ = (unsigned char)v;
    return p;
}

static float load_f32(const char *p) {
    float f;
    memcpy(&f, p, sizeof f);
    return f;
}

static uint32_t load_bits(const char *p) {
    uint32_t u;
    memcpy(&u, p, sizeof u);
    return u;
}

static int host_little_endian(void) {
    const uint16_t one = 1;
    unsigned char b;
    memcpy(&b, &one, 1);
    return b == 1;
}

/* Is `format` (a buffer's struct format) the native type `code`? */
static int native_format(const char *format, char code) {
    if (format == NULL)
        return code == 'B';
    if (format[0] == '@' || format[0] == '=' || (format[0] == '<' && host_little_endian()))
        format++;
    return format[0] == code && format[1] == '\0';
}

static int check_float32(Py_buffer *view, int ndim, const char *name) {
    if (view->ndim != ndim || view->itemsize != 4 || !native_format(view->format, 'f')) {
        PyErr_Format(PyExc_TypeError, "%s must be a %d-dimensional native float32 array (got ndim %d, itemsize %zd, format %s)",
                     name, ndim, view->ndim, view->itemsize, view->format ? view->format : "B");
        return -1;
    }
    return 0;
}

/* The points of one frame, at q: every marker is written, the write position
 * advancing only past the visible ones (no branch, no second pass); returns
 * the number visible. Specialised by the compiler for the common layouts
 * (inlined with constant flags). */
static inline Py_ssize_t put_points(unsigned char *q, const char *frame, Py_ssize_t M, Py_ssize_t ps1, Py_ssize_t ps2,
                                    const char *rrow, Py_ssize_t rs1, const int have_res, const int xyz_adjacent) {
    unsigned char *const q0 = q;
    for (Py_ssize_t j = 0; j < M; j++) {
        const char *p = frame + j * ps1;
        float s = (float)(load_f32(p) + load_f32(p + ps2));
        s = (float)(s + load_f32(p + 2 * ps2));
        if (xyz_adjacent) {
            memcpy(q, p, 12);
        } else {
            put_u32(q, load_bits(p));
            put_u32(q + 4, load_bits(p + ps2));
            put_u32(q + 8, load_bits(p + 2 * ps2));
        }
        put_u32(q + 12, have_res ? load_bits(rrow + j * rs1) : NAN_BITS);
        put_u32(q + 16, (uint32_t)j);
        q += (size_t)POINT_STRIDE & ((size_t)0 - (size_t)(isfinite(s) != 0)); /* no branch: visibility is unpredictable */
    }
    return (q - q0) / POINT_STRIDE;
}

PyDoc_STRVAR(pack_chunk_doc,
"pack_chunk(out, points, residuals, ns, start, chunk_size, channel, constant) -> (nbytes, index, stop)\n"
"\n"
"Pack the Message records of the chunk that begins at frame `start` into `out`.\n"
"\n"
"out : writable contiguous bytes buffer, at least capacity(T - start, M, chunk_size,\n"
"len(constant)) bytes; points : (T, M, 3) native float32, any strides, M <= 65535;\n"
"residuals : (T, M) native float32 or None (NaN); ns : (T,) C-contiguous native int64 >= 0,\n"
"log and publish time; start : 0 <= start < T; chunk_size : the chunk closes after the\n"
"record that brings it to >= chunk_size bytes; channel : 0..65535; constant : bytes of\n"
"PointCloud fields 2-5. Returns nbytes (the chunk's records are out[:nbytes]), index (bytes,\n"
"one (log_time u64, offset u64) MessageIndex entry per record) and stop (the frame after\n"
"the chunk's last). The sequence number of frame i is i (mod 2**32).");

/* Bytes a chunk of records may need: every record is at most max_record
 * bytes (see pack_chunk's speculative write) and the chunk stops at the first
 * record end >= chunk_size. -1 on overflow. */
static Py_ssize_t capacity(Py_ssize_t frames, Py_ssize_t M, Py_ssize_t chunk_size, Py_ssize_t C) {
    if (frames < 0 || M < 0 || M > MAX_MARKERS || C < 0 || C > PY_SSIZE_T_MAX / 4)
        return -1;
    const Py_ssize_t max_record = MESSAGE_HEADER + 2 + STAMP_MAX + C + 1 + VARINT_MAX + M * POINT_STRIDE;
    if (chunk_size <= 0)
        return frames ? max_record : 0;
    Py_ssize_t cap = frames > PY_SSIZE_T_MAX / max_record ? PY_SSIZE_T_MAX : frames * max_record;
    if (chunk_size - 1 <= PY_SSIZE_T_MAX - max_record && chunk_size - 1 + max_record < cap)
        cap = chunk_size - 1 + max_record;
    return cap;
}

static PyObject *pack_chunk(PyObject *self, PyObject *args) {
    PyObject *points_obj, *residuals_obj, *ns_obj;
    Py_ssize_t start, chunk_size;
    int channel;
    Py_buffer outv, constant;
    Py_buffer pts = {0}, res = {0}, nsv = {0};
    int have_res = 0;
    PyObject *index = NULL, *result = NULL;
    (void)self;

    if (!PyArg_ParseTuple(args, "w*OOOnniy*:pack_chunk", &outv, &points_obj, &residuals_obj, &ns_obj, &start, &chunk_size, &channel,
                          &constant))
        return NULL;
    if (PyObject_GetBuffer(points_obj, &pts, PyBUF_RECORDS_RO) < 0)
        goto done;
    if (check_float32(&pts, 3, "points") < 0)
        goto done;
    const Py_ssize_t T = pts.shape[0], M = pts.shape[1];
    if (pts.shape[2] != 3) {
        PyErr_Format(PyExc_ValueError, "points must be (T, M, 3), got last dimension %zd", pts.shape[2]);
        goto done;
    }
    if (M > MAX_MARKERS) {
        PyErr_Format(PyExc_ValueError, "at most %d markers fit the uint16 marker field, got %zd", MAX_MARKERS, M);
        goto done;
    }
    if (residuals_obj != Py_None) {
        if (PyObject_GetBuffer(residuals_obj, &res, PyBUF_RECORDS_RO) < 0)
            goto done;
        have_res = 1;
        if (check_float32(&res, 2, "residuals") < 0)
            goto done;
        if (res.shape[0] != T || res.shape[1] != M) {
            PyErr_Format(PyExc_ValueError, "residuals must be (T, M) = (%zd, %zd), got (%zd, %zd)", T, M, res.shape[0], res.shape[1]);
            goto done;
        }
    }
    if (PyObject_GetBuffer(ns_obj, &nsv, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0)
        goto done;
    if (nsv.ndim != 1 || nsv.itemsize != 8 || !(native_format(nsv.format, 'q') || native_format(nsv.format, 'l'))) {
        PyErr_Format(PyExc_TypeError, "ns must be a 1-dimensional native int64 array (got ndim %d, itemsize %zd, format %s)",
                     nsv.ndim, nsv.itemsize, nsv.format ? nsv.format : "B");
        goto done;
    }
    if (nsv.shape[0] != T) {
        PyErr_Format(PyExc_ValueError, "ns must have T=%zd entries (points is (%zd, %zd, 3)), got %zd", T, T, M, nsv.shape[0]);
        goto done;
    }
    if (start < 0 || start >= T) {
        PyErr_Format(PyExc_ValueError, "start must be in [0, T=%zd), got %zd", T, start);
        goto done;
    }
    if (channel < 0 || channel > 0xFFFF) {
        PyErr_Format(PyExc_ValueError, "channel must be in [0, 65535], got %d", channel);
        goto done;
    }
    const Py_ssize_t C = constant.len;
    const Py_ssize_t need = capacity(T - start, M, chunk_size, C);
    if (need < 0 || outv.len < need) {
        PyErr_Format(PyExc_ValueError, "out must hold capacity(%zd, %zd, %zd, %zd) = %zd bytes, got %zd", T - start, M, chunk_size, C,
                     need, outv.len);
        goto done;
    }
    /* MessageIndex entries: each record is at least min_record bytes, and no
     * record starts at or past chunk_size. */
    const Py_ssize_t min_record = MESSAGE_HEADER + 2 + C;
    Py_ssize_t cap_frames = chunk_size <= 0 ? 1 : chunk_size / min_record + 1;
    if (cap_frames > T - start)
        cap_frames = T - start;
    index = PyBytes_FromStringAndSize(NULL, cap_frames * INDEX_ENTRY);
    if (index == NULL)
        goto done;

    const char *pbase = pts.buf;
    const Py_ssize_t ps0 = pts.strides[0], ps1 = pts.strides[1], ps2 = pts.strides[2];
    const char *rbase = have_res ? res.buf : NULL;
    const Py_ssize_t rs0 = have_res ? res.strides[0] : 0, rs1 = have_res ? res.strides[1] : 0;
    const int64_t *ns = nsv.buf;
    const unsigned char *cst = constant.buf;
    const int xyz_adjacent = ps2 == 4 && host_little_endian(); /* x, y, z bytes as they are */
    /* data key as if every marker were visible: the points are written there
     * first, and moved down when fewer were (a shorter or no key) */
    const size_t guess_key = M ? 1 + varint_len((uint64_t)M * POINT_STRIDE) : 0;
    unsigned char *out = outv.buf;
    unsigned char *idx = (unsigned char *)PyBytes_AS_STRING(index);
    const Py_ssize_t cap = outv.len;
    Py_ssize_t pos = 0, i = start, n = 0;
    int error = 0; /* 1: negative time, 2: capacity (an internal error) */

    Py_BEGIN_ALLOW_THREADS
    while (i < T) {
        const int64_t t = ns[i];
        if (t < 0) {
            error = 1;
            break;
        }
        const uint64_t seconds = (uint64_t)(t / NS_PER_S), nanos = (uint64_t)(t % NS_PER_S);
        const size_t stamp = (seconds ? 1 + varint_len(seconds) : 0) + (nanos ? 1 + varint_len(nanos) : 0);
        const size_t head = MESSAGE_HEADER + 2 + stamp + (size_t)C; /* record bytes before the data key */
        if (n >= cap_frames || (Py_ssize_t)(head + guess_key) + M * POINT_STRIDE > cap - pos) {
            error = 2;
            break;
        }
        unsigned char *const rec = out + pos;
        unsigned char *const guess = rec + head + guess_key;
        const char *frame = pbase + i * ps0;
        const char *rrow = have_res ? rbase + i * rs0 : NULL;
        Py_ssize_t k;
        if (xyz_adjacent && have_res && rs1 == 4)
            k = put_points(guess, frame, M, ps1, 4, rrow, 4, 1, 1);
        else if (xyz_adjacent && !have_res)
            k = put_points(guess, frame, M, ps1, 4, NULL, 0, 0, 1);
        else
            k = put_points(guess, frame, M, ps1, ps2, rrow, rs1, have_res, xyz_adjacent);
        const uint64_t D = (uint64_t)k * POINT_STRIDE;
        const size_t key = D ? 1 + varint_len(D) : 0;
        if (key != guess_key && D)
            memmove(rec + head + key, guess, (size_t)D);
        const size_t payload = 2 + stamp + (size_t)C + key + (size_t)D;

        put_u64(idx + n * INDEX_ENTRY, (uint64_t)t);
        put_u64(idx + n * INDEX_ENTRY + 8, (uint64_t)pos);
        unsigned char *q = rec;
        q[0] = OPCODE_MESSAGE;
        put_u64(q + 1, MESSAGE_FIXED + payload);
        put_u16(q + 9, (uint32_t)channel);
        put_u32(q + 11, (uint32_t)i);
        put_u64(q + 15, (uint64_t)t);
        put_u64(q + 23, (uint64_t)t);
        q += MESSAGE_HEADER;
        *q++ = KEY_TIMESTAMP;
        *q++ = (unsigned char)stamp;
        if (seconds) {
            *q++ = KEY_SECONDS;
            q = put_varint(q, seconds);
        }
        if (nanos) {
            *q++ = KEY_NANOS;
            q = put_varint(q, nanos);
        }
        memcpy(q, cst, (size_t)C);
        q += C;
        if (D) {
            *q++ = KEY_DATA;
            put_varint(q, D);
        }
        pos += (Py_ssize_t)(MESSAGE_HEADER + payload);
        n++;
        i++;
        if (pos >= chunk_size)
            break;
    }
    Py_END_ALLOW_THREADS

    if (error == 1) {
        PyErr_Format(PyExc_ValueError, "ns must be >= 0 (MCAP times are unsigned), got %lld at frame %zd", (long long)ns[i], i);
        goto done;
    }
    if (error == 2) {
        PyErr_SetString(PyExc_SystemError, "pack_chunk: capacity exceeded (internal error)");
        goto done;
    }
    if (_PyBytes_Resize(&index, n * INDEX_ENTRY) < 0)
        goto done;
    result = Py_BuildValue("(nOn)", pos, index, i);

done:
    Py_XDECREF(index);
    if (nsv.obj)
        PyBuffer_Release(&nsv);
    if (have_res)
        PyBuffer_Release(&res);
    if (pts.obj)
        PyBuffer_Release(&pts);
    PyBuffer_Release(&constant);
    PyBuffer_Release(&outv);
    return result;
}

PyDoc_STRVAR(capacity_doc,
"capacity(frames, markers, chunk_size, constant_len) -> int\n"
"\n"
"Bytes of `out` that pack_chunk needs for a chunk with `frames` frames left to pack.");

static PyObject *capacity_py(PyObject *self, PyObject *args) {
    Py_ssize_t frames, M, chunk_size, C;
    (void)self;
    if (!PyArg_ParseTuple(args, "nnnn:capacity", &frames, &M, &chunk_size, &C))
        return NULL;
    const Py_ssize_t cap = capacity(frames, M, chunk_size, C);
    if (cap < 0) {
        PyErr_Format(PyExc_ValueError, "capacity: need frames >= 0, 0 <= markers <= %d, constant_len >= 0", MAX_MARKERS);
        return NULL;
    }
    return PyLong_FromSsize_t(cap);
}

static PyMethodDef methods[] = {
    {"pack_chunk", pack_chunk, METH_VARARGS, pack_chunk_doc},
    {"capacity", capacity_py, METH_VARARGS, capacity_doc},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_mcap_kernel",
    "Optional C kernel of grabdata.io.mcap: one chunk's marker Message records in one pass.",
    -1, methods, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__mcap_kernel(void) { return PyModule_Create(&module); }
