/*
 * grabdata.io._c3d_kernel: a C3D point block → metres, residuals, camera masks, in one pass.
 *
 * Why: on a small file (600 frames x 100 markers) the numpy conversion in
 * grabdata/io/c3d.py (`_native_words` + `_convert_chunk`) makes about eight
 * passes over the data and was ~40 % of `read_c3d`'s time. This does the same
 * arithmetic in one pass over memory straight from the file's bytes (any
 * processor byte order / float encoding; a few vectorised loops per run of
 * points held in the L1 cache), and gives the same bits — the numpy code stays the
 * reference it is tested against (tests/test_c3d_kernel.py):
 *
 *   - each point is 4 words (int16, or float32 when POINT:SCALE < 0) in the
 *     file's order: Intel little-endian IEEE, DEC little-endian 16-bit pairs of
 *     a VAX F-float (decoded exactly as c3d_params.decode_dec does), MIPS
 *     big-endian IEEE; frames are F words apart (analog words after the points);
 *   - the 4th word truncated toward zero to an int32 as numpy's astype("<i4")
 *     does (out of range: the caller passes what numpy gives for a huge
 *     positive value — 0x80000000 on x86-64 — as C leaves such a conversion
 *     undefined); negative = missing, and for float storage a non-finite word
 *     among the 4 is missing too;
 *   - coordinates: float32(word) * float32(coord_step); the residual:
 *     float32(word4 & 0xFF) * float32(residual_step); the camera mask: byte 1
 *     of the int32; missing: coordinates and residual the float32 NaN
 *     0x7fc00000 (numpy's np.nan cast to float32), camera mask 0;
 *   - float storage is converted in place: the 4 words of each point are
 *     overwritten with native float32 (the 4th scaled as the 3 coordinates,
 *     as numpy's in-place multiply leaves it; all 4 NaN when missing);
 *     int storage writes (T, M, 3) float32 points to a separate buffer.
 *
 * One call converts frames [start, stop) of the whole block, with the GIL
 * released, so the reader's threads can share a big file between them.
 * Built with -O3 -ffp-contract=off (no fused multiply-add: the same rounding
 * as numpy's separate multiply) and no fast-math.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <stdint.h>
#include <string.h>

/* Processor codes of the C3D parameter section (byte 4). */
#define PROC_INTEL 84
#define PROC_DEC 85
#define PROC_MIPS 86
/* The float32 exponent bits: all set = inf or NaN. */
#define EXP_MASK 0x7F800000u
/* numpy's float32 NaN (np.full(n, np.nan, np.float32)): what a missing value is. */
#define NAN_BITS 0x7FC00000u
/* VAX F-float → IEEE: the top 7 exponent bits, and one step of them (c3d_params.decode_dec). */
#define DEC_EXPONENT_TOP 0x7F000000u
#define DEC_EXPONENT_STEP 0x01000000u
/* The 4th word's int32: low byte = residual, byte 1 = camera mask. */
#define RESIDUAL_MASK 0xFF
#define CAMERA_SHIFT 8
/* A float32's sign bit, and the bits of 2**31 (the first float above int32's range). */
#define SIGN_BIT 0x80000000u
#define TWO_31_BITS 0x4F000000u

/* The loops are inlined into each instruction-set version of `run` below. */
#if defined(__GNUC__) || defined(__clang__)
#define KERNEL_INLINE static inline __attribute__((always_inline))
#else
#define KERNEL_INLINE static inline
#endif

typedef struct {
    int proc;            /* PROC_* */
    int is_float;        /* float32 words (else int16) */
    Py_ssize_t M;        /* points per frame */
    Py_ssize_t F;        /* words per frame (>= 4 M) */
    Py_ssize_t start;    /* first frame converted */
    Py_ssize_t stop;     /* one past the last */
    float coord_step;    /* metres per stored unit */
    float residual_step; /* metres per residual step */
    int32_t huge;        /* numpy's int32 of a float >= 2**31 */
    unsigned char *data; /* the block's bytes, T F words */
    float *points;       /* (T, M, 3) for int storage, else NULL */
    float *residuals;    /* (T, M) */
    uint8_t *cameras;    /* (T, M) */
} job_t;

KERNEL_INLINE uint32_t load_u32(const unsigned char *p, int proc)
{
    if (proc == PROC_MIPS)
        return ((uint32_t)p[0] << 24) | ((uint32_t)p[1] << 16) | ((uint32_t)p[2] << 8) | (uint32_t)p[3];
    uint32_t w = (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);
    if (proc == PROC_DEC) {
        w = (w >> 16) | (w << 16);
        w -= DEC_EXPONENT_STEP & ((uint32_t)0 - (uint32_t)((w & DEC_EXPONENT_TOP) != 0)); /* no branch */
    }
    return w;
}

KERNEL_INLINE int32_t load_i16(const unsigned char *p, int proc)
{
    uint32_t u = proc == PROC_MIPS ? (((uint32_t)p[0] << 8) | p[1]) : ((uint32_t)p[0] | ((uint32_t)p[1] << 8));
    return (int32_t)u - (int32_t)((u & 0x8000u) << 1); /* two's complement, without implementation-defined casts */
}

KERNEL_INLINE float bits_to_float(uint32_t u)
{
    float f;
    memcpy(&f, &u, sizeof f);
    return f;
}

/* float32 → int32 toward zero as numpy's astype gives it: INT32_MIN below int32's range,
 * `huge` above it (what numpy gives there: 0x80000000 on x86-64). In integer operations
 * on the bits, with no undefined conversion and no branch, so that the loops using it
 * vectorise. (Non-finite values give `huge` or INT32_MIN by their sign: their points are
 * missing whatever this gives.) */
KERNEL_INLINE int32_t truncate_i32(uint32_t bits, int32_t huge)
{
    uint32_t in_range = (uint32_t)0 - (uint32_t)((bits & ~SIGN_BIT) < TWO_31_BITS); /* all ones: |v| < 2**31 */
    int32_t t = (int32_t)bits_to_float(bits & in_range); /* 0.0f when out of range */
    uint32_t positive = (uint32_t)0 - (uint32_t)((bits & SIGN_BIT) == 0);
    uint32_t beyond = ((uint32_t)huge & positive) | (SIGN_BIT & ~positive);
    uint32_t out = ((uint32_t)t & in_range) | (beyond & ~in_range);
    int32_t r;
    memcpy(&r, &out, sizeof r); /* the same bits as int32, without an implementation-defined cast */
    return r;
}

/* The residual and camera mask of a point from its 4th word's int32 (`ok`: present), else NaN / 0. */
KERNEL_INLINE void residual_camera(int32_t last, int ok, float rs, float *res, uint8_t *cam)
{
    float r = (float)(last & RESIDUAL_MASK) * rs;
    uint32_t keep = (uint32_t)0 - (uint32_t)ok, rb;
    memcpy(&rb, &r, sizeof rb);
    rb = (rb & keep) | (NAN_BITS & ~keep);
    memcpy(res, &rb, sizeof rb);
    *cam = (uint8_t)(((uint32_t)last >> CAMERA_SHIFT) & keep);
}

/*
 * The work is split in runs of RUN_POINTS points (~18 KiB with their
 * temporaries: they stay in the L1 cache) and, for each, simple loops the compiler vectorises, rather than one
 * loop doing everything per point (scalar: twice as slow):
 *   1. per word: not finite or finite (one byte each);
 *   2. per point: missing or not, residual, camera mask;
 *   3. per word: the coordinates (and the 4th word) scaled in place, or NaN
 *      where the point is missing (selects: a branch per point, mispredicted
 *      at each of the few scattered missing ones, cost more than the loop).
 * Words not in the machine's order (DEC, MIPS; Intel on a big-endian machine)
 * are first decoded in place, to native float32 bits.
 */
#define RUN_POINTS 512

static int host_is_little_endian(void)
{
    const uint16_t one = 1;
    unsigned char first;
    memcpy(&first, &one, 1);
    return first == 1;
}

KERNEL_INLINE void decode_in_place(unsigned char *p, Py_ssize_t words, int proc)
{
    for (Py_ssize_t w = 0; w < words; w++) {
        uint32_t u = load_u32(p + 4 * w, proc);
        memcpy(p + 4 * w, &u, sizeof u);
    }
}

/* n points of float words at p (contiguous), their residuals and camera masks. */
KERNEL_INLINE void convert_float_points(unsigned char *words, Py_ssize_t n, float *res, uint8_t *cam,
                                        const job_t *j, int proc, int native)
{
    const float cs = j->coord_step, rs = j->residual_step;
    const int32_t huge = j->huge;
    uint32_t keep[4 * RUN_POINTS]; /* per word: all ones where its point is present, 0 where missing */
    union { /* a byte per word, read 4 (a point) at a time */
        uint8_t word[4 * RUN_POINTS];
        uint32_t point[RUN_POINTS];
    } nonfinite;
    for (Py_ssize_t m0 = 0; m0 < n; m0 += RUN_POINTS) {
        const Py_ssize_t r = n - m0 < RUN_POINTS ? n - m0 : RUN_POINTS;
        unsigned char *p = words + 16 * m0;
        if (!native)
            decode_in_place(p, 4 * r, proc);
        uint32_t *u = (uint32_t *)(void *)p; /* 4-byte aligned: checked by the caller */
        for (Py_ssize_t w = 0; w < 4 * r; w++)
            nonfinite.word[w] = (uint8_t)((u[w] & EXP_MASK) == EXP_MASK);
        for (Py_ssize_t m = 0; m < r; m++) {
            int32_t last = truncate_i32(u[4 * m + 3], huge);
            int ok = (nonfinite.point[m] == 0) & (last >= 0);
            residual_camera(last, ok, rs, res + m0 + m, cam + m0 + m);
            uint32_t mask = (uint32_t)0 - (uint32_t)ok;
            keep[4 * m] = keep[4 * m + 1] = keep[4 * m + 2] = keep[4 * m + 3] = mask;
        }
        for (Py_ssize_t w = 0; w < 4 * r; w++) {
            float v = bits_to_float(u[w]) * cs;
            uint32_t bits;
            memcpy(&bits, &v, sizeof bits);
            u[w] = (bits & keep[w]) | (NAN_BITS & ~keep[w]);
        }
    }
}

/* n points of int16 words at p, to n (x, y, z) at pts, their residuals and camera masks. */
KERNEL_INLINE void convert_int_points(const unsigned char *words, Py_ssize_t n, float *pts, float *res,
                                      uint8_t *cam, const job_t *j, int proc)
{
    const float cs = j->coord_step, rs = j->residual_step;
    uint32_t keep[RUN_POINTS];
    int32_t w[4 * RUN_POINTS];
    for (Py_ssize_t m0 = 0; m0 < n; m0 += RUN_POINTS) {
        const Py_ssize_t r = n - m0 < RUN_POINTS ? n - m0 : RUN_POINTS;
        const unsigned char *p = words + 8 * m0;
        for (Py_ssize_t k = 0; k < 4 * r; k++)
            w[k] = load_i16(p + 2 * k, proc);
        for (Py_ssize_t m = 0; m < r; m++) {
            int32_t last = w[4 * m + 3];
            int ok = last >= 0;
            residual_camera(last, ok, rs, res + m0 + m, cam + m0 + m);
            keep[m] = (uint32_t)0 - (uint32_t)ok;
        }
        float *out = pts + 3 * m0;
        for (Py_ssize_t m = 0; m < r; m++)
            for (int k = 0; k < 3; k++) {
                float v = (float)w[4 * m + k] * cs;
                uint32_t bits;
                memcpy(&bits, &v, sizeof bits);
                bits = (bits & keep[m]) | (NAN_BITS & ~keep[m]);
                memcpy(out + 3 * m + k, &bits, sizeof bits);
            }
    }
}

/* Frames [start, stop): one run of points when frames hold no analog words, else one per frame. */
KERNEL_INLINE void convert_float_frames(const job_t *j, int proc)
{
    const Py_ssize_t M = j->M, frame_bytes = j->F * 4;
    const int native = proc == PROC_INTEL && host_is_little_endian();
    if (j->F == 4 * M) {
        const Py_ssize_t a = j->start * M;
        convert_float_points(j->data + a * 16, (j->stop - j->start) * M, j->residuals + a, j->cameras + a, j,
                             proc, native);
        return;
    }
    for (Py_ssize_t t = j->start; t < j->stop; t++)
        convert_float_points(j->data + t * frame_bytes, M, j->residuals + t * M, j->cameras + t * M, j, proc,
                             native);
}

KERNEL_INLINE void convert_int_frames(const job_t *j, int proc)
{
    const Py_ssize_t M = j->M, frame_bytes = j->F * 2;
    if (j->F == 4 * M) {
        const Py_ssize_t a = j->start * M;
        convert_int_points(j->data + a * 8, (j->stop - j->start) * M, j->points + 3 * a, j->residuals + a,
                           j->cameras + a, j, proc);
        return;
    }
    for (Py_ssize_t t = j->start; t < j->stop; t++)
        convert_int_points(j->data + t * frame_bytes, M, j->points + 3 * t * M, j->residuals + t * M,
                           j->cameras + t * M, j, proc);
}

/* One loop per processor and storage, each with its constants folded in. */
KERNEL_INLINE void run_loops(const job_t *j)
{
    if (j->is_float) {
        if (j->proc == PROC_INTEL)
            convert_float_frames(j, PROC_INTEL);
        else if (j->proc == PROC_DEC)
            convert_float_frames(j, PROC_DEC);
        else
            convert_float_frames(j, PROC_MIPS);
    } else {
        if (j->proc == PROC_MIPS)
            convert_int_frames(j, PROC_MIPS);
        else
            convert_int_frames(j, PROC_INTEL); /* DEC integers are little-endian, as Intel's */
    }
}

static void run_baseline(const job_t *j) { run_loops(j); }

/*
 * On x86 the same C is compiled for AVX2 and for AVX-512 too, and the widest
 * the processor runs is used: the loops take ~0.65x (AVX2) and ~0.45x
 * (AVX-512) of the baseline's time. The bits are the same: IEEE float32
 * multiplies and conversions whatever the vector width, and no FMA
 * (-ffp-contract=off forbids contracting the separate multiply and add).
 * `isa(name)` forces one version (the tests run every one the machine has).
 */
#if (defined(__GNUC__) || defined(__clang__)) && (defined(__x86_64__) || defined(__i386__))
#define HAVE_X86_VERSIONS 1
#define AVX512_TARGET "avx512f,avx512bw,avx512vl,avx512dq"
__attribute__((target("avx2"))) static void run_avx2(const job_t *j) { run_loops(j); }
__attribute__((target(AVX512_TARGET))) static void run_avx512(const job_t *j) { run_loops(j); }
#endif

typedef struct {
    const char *name;
    void (*fn)(const job_t *);
} version_t;

/* The versions this processor runs, widest first (the baseline last, always). */
static version_t versions[3];
static int n_versions;
static void (*run)(const job_t *) = run_baseline;
static const char *run_name = "baseline";

static void find_versions(void)
{
    n_versions = 0;
#ifdef HAVE_X86_VERSIONS
    __builtin_cpu_init();
    if (__builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512bw") &&
        __builtin_cpu_supports("avx512vl") && __builtin_cpu_supports("avx512dq"))
        versions[n_versions++] = (version_t){"avx512", run_avx512};
    if (__builtin_cpu_supports("avx2"))
        versions[n_versions++] = (version_t){"avx2", run_avx2};
#endif
    versions[n_versions++] = (version_t){"baseline", run_baseline};
    run = versions[0].fn;
    run_name = versions[0].name;
}

PyDoc_STRVAR(isa_doc,
"isa(name=None) -> str\n"
"\n"
"The instruction-set version convert_points uses ('avx512', 'avx2' or 'baseline');\n"
"isa(name) switches to that one ('best': the widest this processor runs; ValueError\n"
"where it does not run it). For the tests: every version gives the same bits.");

PyDoc_STRVAR(isas_doc, "isas() -> tuple of str: the versions this processor runs, widest first.");

static PyObject *isa(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    if (nargs > 1) {
        PyErr_Format(PyExc_TypeError, "isa takes at most 1 argument (%zd given)", nargs);
        return NULL;
    }
    if (nargs == 1 && args[0] != Py_None) {
        const char *name = PyUnicode_Check(args[0]) ? PyUnicode_AsUTF8(args[0]) : NULL;
        if (name == NULL) {
            if (!PyErr_Occurred())
                PyErr_SetString(PyExc_TypeError, "isa name must be a str");
            return NULL;
        }
        int k = strcmp(name, "best") == 0 ? 0 : -1;
        for (int i = 0; k < 0 && i < n_versions; i++)
            if (strcmp(name, versions[i].name) == 0)
                k = i;
        if (k < 0) {
            PyErr_Format(PyExc_ValueError, "isa %R is not one this processor runs (see isas())", args[0]);
            return NULL;
        }
        run = versions[k].fn;
        run_name = versions[k].name;
    }
    return PyUnicode_FromString(run_name);
}

static PyObject *isas(PyObject *self, PyObject *unused)
{
    (void)self;
    (void)unused;
    PyObject *out = PyTuple_New(n_versions);
    if (out == NULL)
        return NULL;
    for (int i = 0; i < n_versions; i++) {
        PyObject *name = PyUnicode_FromString(versions[i].name);
        if (name == NULL) {
            Py_DECREF(out);
            return NULL;
        }
        PyTuple_SET_ITEM(out, i, name);
    }
    return out;
}

/* A C-contiguous buffer of `nbytes` bytes holding items of `format` (NULL: any 1-byte items). */
static int get_buffer(PyObject *obj, Py_buffer *view, const char *name, int writable, const char *format,
                      Py_ssize_t itemsize, Py_ssize_t nbytes)
{
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, view, flags) < 0) {
        /* the exporter's reason ("not C-contiguous", "read-only" …), prefixed with which argument */
#if PY_VERSION_HEX >= 0x030C0000
        PyObject *why = PyErr_GetRaisedException();
#else
        PyObject *type, *why, *tb;
        PyErr_Fetch(&type, &why, &tb);
        PyErr_NormalizeException(&type, &why, &tb);
        Py_XDECREF(type);
        Py_XDECREF(tb);
#endif
        PyErr_Format(PyExc_ValueError, "%s must be a C-contiguous%s buffer (%S)", name,
                     writable ? ", writable" : "", why ? why : Py_None);
        Py_XDECREF(why);
        return -1;
    }
    const char *fmt = view->format ? view->format : "B";
    int ok;
    if (format == NULL)
        ok = view->itemsize == 1 && (strcmp(fmt, "B") == 0 || strcmp(fmt, "b") == 0 || strcmp(fmt, "c") == 0);
    else
        ok = view->itemsize == itemsize && (strcmp(fmt, format) == 0 || (fmt[0] == '=' && strcmp(fmt + 1, format) == 0));
    if (!ok) {
        PyErr_Format(PyExc_TypeError, "%s must hold %s items, not format '%s' of %zd bytes", name,
                     format ? format : "1-byte", fmt, view->itemsize);
        PyBuffer_Release(view);
        return -1;
    }
    if (nbytes >= 0 && view->len != nbytes) {
        PyErr_Format(PyExc_ValueError, "%s holds %zd bytes, %zd expected", name, view->len, nbytes);
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

/* a * b, or -1 when it does not fit a Py_ssize_t (a, b >= 0). */
static Py_ssize_t mul_size(Py_ssize_t a, Py_ssize_t b)
{
    if (a != 0 && b > PY_SSIZE_T_MAX / a)
        return -1;
    return a * b;
}

PyDoc_STRVAR(convert_points_doc,
"convert_points(data, points, residuals, cameras, M, F, start, stop, processor, is_float,\n"
"               coord_step, residual_step, huge) -> None\n"
"\n"
"Convert frames [start, stop) of a C3D point block in one pass (GIL released).\n"
"\n"
"data: the block's T*F words in the file's byte order (C-contiguous bytes;\n"
"writable for float storage, converted in place to native float32 metres);\n"
"points: None for float storage, else a writable float32 (T, M, 3) buffer;\n"
"residuals: writable float32 (T, M); cameras: writable uint8 (T, M);\n"
"M points of 4 words at the start of each F-word frame; processor: 84 Intel,\n"
"85 DEC, 86 MIPS; coord_step, residual_step: metres per unit (rounded to float32);\n"
"huge: numpy's int32 of a float32 >= 2**31 (the 4th word's out-of-range value).");

static PyObject *convert_points(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    if (nargs != 13) {
        PyErr_Format(PyExc_TypeError, "convert_points takes 13 arguments (%zd given)", nargs);
        return NULL;
    }
    job_t j;
    memset(&j, 0, sizeof j);
    Py_ssize_t ints[4];
    for (int k = 0; k < 4; k++) {
        ints[k] = PyNumber_AsSsize_t(args[4 + k], PyExc_OverflowError);
        if (ints[k] == -1 && PyErr_Occurred())
            return NULL;
    }
    j.M = ints[0];
    j.F = ints[1];
    j.start = ints[2];
    j.stop = ints[3];
    long proc = PyLong_AsLong(args[8]);
    if (proc == -1 && PyErr_Occurred())
        return NULL;
    int is_float = PyObject_IsTrue(args[9]);
    if (is_float < 0)
        return NULL;
    double cs = PyFloat_AsDouble(args[10]);
    if (cs == -1.0 && PyErr_Occurred())
        return NULL;
    double rs = PyFloat_AsDouble(args[11]);
    if (rs == -1.0 && PyErr_Occurred())
        return NULL;
    long huge = PyLong_AsLong(args[12]);
    if (huge == -1 && PyErr_Occurred())
        return NULL;
    if (proc != PROC_INTEL && proc != PROC_DEC && proc != PROC_MIPS) {
        PyErr_Format(PyExc_ValueError, "processor must be 84 (Intel), 85 (DEC) or 86 (MIPS), not %ld", proc);
        return NULL;
    }
    if (huge < INT32_MIN || huge > INT32_MAX) {
        PyErr_Format(PyExc_ValueError, "huge must be an int32, not %ld", huge);
        return NULL;
    }
    Py_ssize_t word = is_float ? 4 : 2;
    Py_ssize_t M4 = mul_size(j.M, 4);
    if (j.M < 0 || M4 < 0 || j.F < 1 || j.F < M4) {
        PyErr_Format(PyExc_ValueError, "need 0 <= 4*M <= F and F >= 1 (M=%zd, F=%zd)", j.M, j.F);
        return NULL;
    }
    Py_ssize_t frame_bytes = mul_size(j.F, word);
    if (frame_bytes < 0) {
        PyErr_SetString(PyExc_OverflowError, "F words per frame overflow");
        return NULL;
    }
    j.proc = (int)proc;
    j.is_float = is_float;
    j.coord_step = (float)cs;
    j.residual_step = (float)rs;
    j.huge = (int32_t)huge;

    Py_buffer data, pts = {0}, res, cam;
    if (get_buffer(args[0], &data, "data", is_float, NULL, 1, -1) < 0)
        return NULL;
    PyObject *ret = NULL;
    int have_pts = 0, have_res = 0, have_cam = 0;
    if (data.len % frame_bytes != 0) {
        PyErr_Format(PyExc_ValueError, "data holds %zd bytes, not a whole number of %zd-byte frames",
                     data.len, frame_bytes);
        goto done;
    }
    Py_ssize_t T = data.len / frame_bytes;
    if (j.start < 0 || j.stop < j.start || j.stop > T) {
        PyErr_Format(PyExc_ValueError, "need 0 <= start <= stop <= T (start=%zd, stop=%zd, T=%zd)", j.start,
                     j.stop, T);
        goto done;
    }
    /* T*M*4 <= T*F*word = data.len: these products cannot overflow. */
    Py_ssize_t TM = T * j.M;
    if (is_float) {
        if (args[1] != Py_None) {
            PyErr_SetString(PyExc_ValueError, "points must be None for float storage (converted in data)");
            goto done;
        }
    } else {
        Py_ssize_t pts_bytes = mul_size(TM, 12);
        if (pts_bytes < 0) {
            PyErr_SetString(PyExc_OverflowError, "T*M*3 points overflow");
            goto done;
        }
        if (get_buffer(args[1], &pts, "points", 1, "f", 4, pts_bytes) < 0)
            goto done;
        have_pts = 1;
    }
    if (get_buffer(args[2], &res, "residuals", 1, "f", 4, TM * 4) < 0)
        goto done;
    have_res = 1;
    if (get_buffer(args[3], &cam, "cameras", 1, NULL, 1, TM) < 0)
        goto done;
    have_cam = 1;
    if (((uintptr_t)data.buf % 4 && is_float) || (have_pts && (uintptr_t)pts.buf % 4) || (uintptr_t)res.buf % 4) {
        PyErr_SetString(PyExc_ValueError, "data (float storage), points and residuals must be 4-byte aligned");
        goto done;
    }
    j.data = (unsigned char *)data.buf;
    j.points = have_pts ? (float *)pts.buf : NULL;
    j.residuals = (float *)res.buf;
    j.cameras = (uint8_t *)cam.buf;
    if (j.M > 0 && j.stop > j.start) {
        Py_BEGIN_ALLOW_THREADS
        run(&j);
        Py_END_ALLOW_THREADS
    }
    ret = Py_None;
    Py_INCREF(ret);
done:
    if (have_cam)
        PyBuffer_Release(&cam);
    if (have_res)
        PyBuffer_Release(&res);
    if (have_pts)
        PyBuffer_Release(&pts);
    PyBuffer_Release(&data);
    return ret;
}

static PyMethodDef methods[] = {
    {"convert_points", (PyCFunction)(void (*)(void))convert_points, METH_FASTCALL, convert_points_doc},
    {"isa", (PyCFunction)(void (*)(void))isa, METH_FASTCALL, isa_doc},
    {"isas", isas, METH_NOARGS, isas_doc},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_c3d_kernel",
    "C3D point block conversion in one pass (the numpy path in grabdata.io.c3d is the reference).", -1, methods,
    NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__c3d_kernel(void)
{
    find_versions();
    return PyModule_Create(&module);
}
