/* The compiled fast path of pbd's message codec (schemas/core.py defines the behaviour).

   encode(plan, msg) -> bytes | None and decode(plan, data) -> msg | None walk a "plan" (a tuple built by
   schemas.core._cplan from a message class's fields) and handle the common exact cases: exact int, float,
   bool, str, bytes, None, lists, str-keyed dicts, nested messages and C-contiguous numpy arrays of the
   field's dtype, all in msgpack's shortest encodings, exactly as msgpack-python packs them. Anything else
   (a value that needs a cast, a bad value, unusual wire bytes, an error of any kind) returns None, and the
   caller takes the Python path, which accepts, converts or rejects with the full error text. So this module
   never decides that a message is invalid; it only produces what the Python path would produce for the
   inputs it accepts. tests/test_codec_speed_parity.py checks that over random and broken messages.

   Plan layouts (tuples):
     message: (cls, mode, names, kinds, validate, tag, nletters)
       mode 0: object.__new__ + attribute stores; 1: cls(*values); 2: cls(**values)
       names: tuple of str; kinds: tuple of kind plans; validate: bool (call __validate__)
       tag: str ("pbd.Name/1") or None for nested messages; nletters: shape letters of the message
     kind: (K_INT,) (K_FLOAT,) (K_BOOL,) (K_STR,) (K_BYTES,) (K_OPT, kind) (K_LIST, kind) (K_DICT, kind)
           (K_MSG, message plan) (K_ARR, dtype str, dtype, itemsize, float kind, shape)
       float kind: 0 no finite check, 4 float32, 8 float64; shape: tuple of ints: n >= 0 fixed,
       -1 any, -2 - i shape letter i */

#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

enum { K_INT = 0, K_FLOAT, K_BOOL, K_STR, K_BYTES, K_OPT, K_LIST, K_DICT, K_MSG, K_ARR };
#define MAX_LETTERS 16
#define MAX_NDIM 8
#define MAX_FIELDS 64
#define MAX_DEPTH 32

static PyObject *g_object_new;  /* object.__new__ */
static PyObject *g_frombuffer;   /* numpy.frombuffer */
static PyObject *g_ndarray;      /* numpy.ndarray */
static PyObject *g_str_validate, *g_str_dtype, *g_str_reshape, *g_empty_tuple;

/* ------------------------------------------------------------------ writer */

/* Small messages are written on the stack and copied into a bytes object at the end; beyond that, the
   output is written straight into the bytes object that is returned (grown, then shrunk to size), so a MiB
   array is copied once, as in msgpack-python. */
typedef struct {
    char *p;
    Py_ssize_t len, cap;
    PyObject *big;  /* the bytes object written into, once the stack buffer is outgrown */
    char small[512];
} wbuf;

static int w_reserve(wbuf *w, Py_ssize_t extra) {
    if (w->len + extra <= w->cap) return 0;
    if (extra > PY_SSIZE_T_MAX / 2 - w->len) return -1;
    Py_ssize_t need = w->len + extra, cap = need + need / 4;
    if (cap < 2 * w->cap) cap = 2 * w->cap;
    if (w->big == NULL) {
        w->big = PyBytes_FromStringAndSize(NULL, cap);
        if (!w->big) return -1;
        memcpy(PyBytes_AS_STRING(w->big), w->small, w->len);
    } else if (_PyBytes_Resize(&w->big, cap) < 0) {
        return -1;  /* w->big is NULL now */
    }
    w->p = PyBytes_AS_STRING(w->big);
    w->cap = cap;
    return 0;
}

/* the bytes written (a new reference), or NULL; frees the buffer either way */
static PyObject *w_finish(wbuf *w, int ok) {
    if (!ok) {
        Py_CLEAR(w->big);
        return NULL;
    }
    if (w->big == NULL) return PyBytes_FromStringAndSize(w->small, w->len);
    PyObject *out = w->big;
    w->big = NULL;
    if (_PyBytes_Resize(&out, w->len) < 0) return NULL;
    return out;
}

static int w_put(wbuf *w, const void *src, Py_ssize_t n) {
    if (n == 0) return 0;  /* an empty array's buffer may be NULL */
    if (w_reserve(w, n)) return -1;
    memcpy(w->p + w->len, src, n);
    w->len += n;
    return 0;
}

static int w_byte(wbuf *w, unsigned char c) { return w_put(w, &c, 1); }

static int w_be(wbuf *w, unsigned char head, uint64_t v, int nbytes) {
    unsigned char b[9];
    b[0] = head;
    for (int i = 0; i < nbytes; i++) b[1 + i] = (unsigned char)(v >> (8 * (nbytes - 1 - i)));
    return w_put(w, b, 1 + nbytes);
}

/* msgpack-python's integer encodings (pack_template.h) */
static int w_int64(wbuf *w, long long d) {
    if (d < -(1LL << 5)) {
        if (d < -(1LL << 15)) {
            if (d < -(1LL << 31)) return w_be(w, 0xd3, (uint64_t)d, 8);
            return w_be(w, 0xd2, (uint64_t)(uint32_t)(int32_t)d, 4);
        }
        if (d < -(1 << 7)) return w_be(w, 0xd1, (uint64_t)(uint16_t)(int16_t)d, 2);
        return w_be(w, 0xd0, (uint64_t)(uint8_t)(int8_t)d, 1);
    }
    if (d < (1 << 7)) return w_byte(w, (unsigned char)(int8_t)d);
    if (d < (1LL << 16)) {
        if (d < (1 << 8)) return w_be(w, 0xcc, (uint64_t)d, 1);
        return w_be(w, 0xcd, (uint64_t)d, 2);
    }
    if (d < (1LL << 32)) return w_be(w, 0xce, (uint64_t)d, 4);
    return w_be(w, 0xcf, (uint64_t)d, 8);
}

static int w_uint64(wbuf *w, unsigned long long d) {
    if (d < (1ULL << 8)) {
        if (d < (1ULL << 7)) return w_byte(w, (unsigned char)d);
        return w_be(w, 0xcc, d, 1);
    }
    if (d < (1ULL << 16)) return w_be(w, 0xcd, d, 2);
    if (d < (1ULL << 32)) return w_be(w, 0xce, d, 4);
    return w_be(w, 0xcf, d, 8);
}

static int w_str(wbuf *w, const char *s, Py_ssize_t n) {
    int r;
    if (n < 32) r = w_byte(w, (unsigned char)(0xa0 | n));
    else if (n < 256) r = w_be(w, 0xd9, (uint64_t)n, 1);
    else if (n < 65536) r = w_be(w, 0xda, (uint64_t)n, 2);
    else if ((uint64_t)n <= 0xffffffffULL) r = w_be(w, 0xdb, (uint64_t)n, 4);
    else return -1;
    return r ? r : w_put(w, s, n);
}

static int w_bin(wbuf *w, const char *s, Py_ssize_t n) {
    int r;
    if (n < 256) r = w_be(w, 0xc4, (uint64_t)n, 1);
    else if (n < 65536) r = w_be(w, 0xc5, (uint64_t)n, 2);
    else if ((uint64_t)n <= 0xffffffffULL) r = w_be(w, 0xc6, (uint64_t)n, 4);
    else return -1;
    return r ? r : w_put(w, s, n);
}

static int w_container(wbuf *w, Py_ssize_t n, int map) {
    if (n < 16) return w_byte(w, (unsigned char)((map ? 0x80 : 0x90) | n));
    if (n < 65536) return w_be(w, map ? 0xde : 0xdc, (uint64_t)n, 2);
    if ((uint64_t)n <= 0xffffffffULL) return w_be(w, map ? 0xdf : 0xdd, (uint64_t)n, 4);
    return -1;
}

static int w_pystr(wbuf *w, PyObject *s) {
    Py_ssize_t n;
    const char *u = PyUnicode_AsUTF8AndSize(s, &n);
    if (!u) return -1;
    return w_str(w, u, n);
}

/* ------------------------------------------------------------------ shapes */

/* Check one array's shape against a plan shape, binding letters in dims (-1: unbound). The Python fast path
   does the same (a letter takes the first size it meets in the message). */
static int shape_ok(PyObject *plan_shape, const Py_ssize_t *shape, int ndim, Py_ssize_t *dims) {
    if (PyTuple_GET_SIZE(plan_shape) != ndim) return 0;
    Py_ssize_t bind[MAX_NDIM];
    int nbind = 0;
    for (int j = 0; j < ndim; j++) {
        long want = PyLong_AsLong(PyTuple_GET_ITEM(plan_shape, j));
        if (shape[j] < 0) return 0;
        if (want >= 0) {
            if (shape[j] != want) return 0;
        } else if (want <= -2) {
            int L = (int)(-2 - want);
            if (L >= MAX_LETTERS) return 0;
            Py_ssize_t have = dims[L];
            for (int b = 0; b < nbind; b++)  /* bound earlier in this same shape */
                if (bind[b] == L) have = dims[MAX_LETTERS + b];
            if (have >= 0) {
                if (shape[j] != have) return 0;
            } else {
                bind[nbind] = L;
                dims[MAX_LETTERS + nbind] = shape[j];
                nbind++;
            }
        }
    }
    for (int b = 0; b < nbind; b++) dims[bind[b]] = dims[MAX_LETTERS + b];
    return 1;
}

/* All n floats (fkind 4 or 8 bytes) finite: no element has an all-ones exponent (inf, NaN). Branch-free
   over blocks so the compiler vectorizes it (numpy's isfinite speed), stopping at the first bad block. */
#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__)
__attribute__((target_clones("avx2", "default")))  /* AVX2 where the CPU has it, chosen at load time */
#endif
static int all_finite(const char *p, Py_ssize_t n, int fkind) {
    const Py_ssize_t block = 4096;
#define FINITE_BLOCKS(T, EXP)                                   \
    for (Py_ssize_t i0 = 0; i0 < n; i0 += block) {              \
        Py_ssize_t i1 = i0 + block < n ? i0 + block : n;        \
        T bad = 0;                                              \
        for (Py_ssize_t i = i0; i < i1; i++) {                  \
            T u;                                                \
            memcpy(&u, p + sizeof(T) * i, sizeof(T));           \
            bad |= (u & (EXP)) == (EXP);                        \
        }                                                       \
        if (bad) return 0;                                      \
    }
    if (fkind == 8) {
        FINITE_BLOCKS(uint64_t, 0x7ff0000000000000ULL)
    } else if (fkind == 4) {
        FINITE_BLOCKS(uint32_t, 0x7f800000U)
    }
#undef FINITE_BLOCKS
    return 1;
}

/* ------------------------------------------------------------------ encode */

static int enc_msg(wbuf *w, PyObject *plan, PyObject *obj, int depth);

/* 0: written; 1: not handled here (take the Python path); -1 error (also the Python path) */
static int enc_value(wbuf *w, PyObject *kind, PyObject *v, Py_ssize_t *dims, int depth) {
    long k = PyLong_AsLong(PyTuple_GET_ITEM(kind, 0));
    switch (k) {
    case K_INT: {
        if (!PyLong_CheckExact(v)) return 1;
        int overflow = 0;
        long long d = PyLong_AsLongLongAndOverflow(v, &overflow);
        if (overflow > 0) {
            unsigned long long u = PyLong_AsUnsignedLongLong(v);
            if (u == (unsigned long long)-1 && PyErr_Occurred()) return -1;
            return w_uint64(w, u) ? -1 : 0;
        }
        if (overflow < 0 || (d == -1 && PyErr_Occurred())) return 1;
        return w_int64(w, d) ? -1 : 0;
    }
    case K_FLOAT: {
        if (!PyFloat_CheckExact(v)) return 1;
        double x = PyFloat_AS_DOUBLE(v);
        if (!isfinite(x)) return 1;
        uint64_t bits;
        memcpy(&bits, &x, 8);
        return w_be(w, 0xcb, bits, 8) ? -1 : 0;
    }
    case K_BOOL:
        if (v == Py_True) return w_byte(w, 0xc3) ? -1 : 0;
        if (v == Py_False) return w_byte(w, 0xc2) ? -1 : 0;
        return 1;
    case K_STR:
        if (!PyUnicode_CheckExact(v)) return 1;
        return w_pystr(w, v) ? -1 : 0;
    case K_BYTES:
        if (!PyBytes_CheckExact(v)) return 1;
        return w_bin(w, PyBytes_AS_STRING(v), PyBytes_GET_SIZE(v)) ? -1 : 0;
    case K_OPT:
        if (v == Py_None) return w_byte(w, 0xc0) ? -1 : 0;
        return enc_value(w, PyTuple_GET_ITEM(kind, 1), v, dims, depth);
    case K_LIST: {
        if (!PyList_CheckExact(v)) return 1;
        Py_ssize_t n = PyList_GET_SIZE(v);
        if (w_container(w, n, 0)) return -1;
        PyObject *inner = PyTuple_GET_ITEM(kind, 1);
        for (Py_ssize_t i = 0; i < n; i++) {
            if (PyList_GET_SIZE(v) != n) return 1;  /* changed under us */
            PyObject *x = PyList_GET_ITEM(v, i);
            Py_INCREF(x);
            int r = enc_value(w, inner, x, dims, depth);
            Py_DECREF(x);
            if (r) return r;
        }
        return 0;
    }
    case K_DICT: {
        if (!PyDict_CheckExact(v)) return 1;
        Py_ssize_t n = PyDict_GET_SIZE(v), pos = 0, seen = 0;
        if (w_container(w, n, 1)) return -1;
        PyObject *inner = PyTuple_GET_ITEM(kind, 1), *key, *x;
        while (PyDict_Next(v, &pos, &key, &x)) {
            if (!PyUnicode_CheckExact(key)) return 1;
            Py_INCREF(key);
            Py_INCREF(x);
            int r = w_pystr(w, key) ? -1 : enc_value(w, inner, x, dims, depth);
            Py_DECREF(key);
            Py_DECREF(x);
            if (r) return r;
            seen++;
        }
        return seen == n ? 0 : 1;
    }
    case K_MSG: {
        PyObject *sub = PyTuple_GET_ITEM(kind, 1);
        if ((PyObject *)Py_TYPE(v) != PyTuple_GET_ITEM(sub, 0)) return 1;
        return enc_msg(w, sub, v, depth + 1);
    }
    case K_ARR: {
        if ((PyObject *)Py_TYPE(v) != g_ndarray) return 1;
        PyObject *dt = PyObject_GetAttr(v, g_str_dtype);
        if (!dt) return -1;
        PyObject *want = PyTuple_GET_ITEM(kind, 2);
        int same = dt == want ? 1 : PyObject_RichCompareBool(dt, want, Py_EQ);
        Py_DECREF(dt);
        if (same != 1) return same < 0 ? -1 : 1;
        Py_buffer view;
        if (PyObject_GetBuffer(v, &view, PyBUF_C_CONTIGUOUS) < 0) {
            PyErr_Clear();
            return 1;  /* not C-contiguous (or no buffer): the Python path */
        }
        int r = 1;
        Py_ssize_t *shape = view.shape;  /* NULL only for 0-d, which no plan shape matches */
        int ndim = view.ndim;
        long fkind = PyLong_AsLong(PyTuple_GET_ITEM(kind, 4));
        if (ndim <= MAX_NDIM && shape_ok(PyTuple_GET_ITEM(kind, 5), shape, ndim, dims)
            && all_finite(view.buf, view.len / (fkind ? fkind : 1), (int)fkind)) {
            PyObject *dts = PyTuple_GET_ITEM(kind, 1);
            r = -1;
            if (!w_byte(w, 0x83) && !w_str(w, "d", 1) && !w_pystr(w, dts) && !w_str(w, "s", 1)
                && !w_container(w, ndim, 0)) {
                int bad = 0;
                for (int j = 0; j < ndim && !bad; j++) bad = w_int64(w, shape[j]);
                if (!bad && !w_str(w, "b", 1) && !w_bin(w, view.buf, view.len)) r = 0;
            }
        }
        PyBuffer_Release(&view);
        return r;
    }
    }
    return 1;
}

static int enc_msg(wbuf *w, PyObject *plan, PyObject *obj, int depth) {
    if (depth > MAX_DEPTH) return 1;
    PyObject *names = PyTuple_GET_ITEM(plan, 2), *kinds = PyTuple_GET_ITEM(plan, 3);
    PyObject *tag = PyTuple_GET_ITEM(plan, 5);
    Py_ssize_t n = PyTuple_GET_SIZE(names);
    Py_ssize_t dims[2 * MAX_LETTERS];
    for (int i = 0; i < 2 * MAX_LETTERS; i++) dims[i] = -1;
    if (w_container(w, n + (tag != Py_None), 1)) return -1;
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *name = PyTuple_GET_ITEM(names, i);
        PyObject *v = PyObject_GetAttr(obj, name);
        if (!v) return -1;
        int r = w_pystr(w, name) ? -1 : enc_value(w, PyTuple_GET_ITEM(kinds, i), v, dims, depth);
        Py_DECREF(v);
        if (r) return r;
    }
    if (PyTuple_GET_ITEM(plan, 4) == Py_True) {  /* __validate__: any complaint is the Python path's to raise */
        PyObject *err = PyObject_CallMethodNoArgs(obj, g_str_validate);
        if (!err) return -1;
        int bad = PyObject_IsTrue(err);
        Py_DECREF(err);
        if (bad) return bad < 0 ? -1 : 1;
    }
    if (tag != Py_None && (w_str(w, "_t", 2) || w_pystr(w, tag))) return -1;
    return 0;
}

static PyObject *c_encode(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 2 || !PyTuple_Check(args[0])) {
        PyErr_SetString(PyExc_TypeError, "encode(plan, msg)");
        return NULL;
    }
    PyObject *plan = args[0], *msg = args[1];
    if ((PyObject *)Py_TYPE(msg) != PyTuple_GET_ITEM(plan, 0)) Py_RETURN_NONE;
    wbuf w;
    w.p = w.small;
    w.len = 0;
    w.cap = sizeof(w.small);
    w.big = NULL;
    int r = enc_msg(&w, plan, msg, 0);
    PyObject *out = w_finish(&w, r == 0);
    if (out) return out;
    PyErr_Clear();
    Py_RETURN_NONE;
}

/* ------------------------------------------------------------------ decode */

typedef struct {
    const unsigned char *p;
    Py_ssize_t n, i;
} rbuf;

static int r_need(rbuf *r, Py_ssize_t k) { return r->n - r->i >= k; }

static uint64_t r_be(rbuf *r, int k) {
    uint64_t v = 0;
    for (int j = 0; j < k; j++) v = (v << 8) | r->p[r->i + j];
    r->i += k;
    return v;
}

/* a str header; returns the length (>= 0) or -1 if the next item is not a str */
static Py_ssize_t r_strhead(rbuf *r) {
    if (!r_need(r, 1)) return -1;
    unsigned char c = r->p[r->i];
    Py_ssize_t n;
    if ((c & 0xe0) == 0xa0) { r->i++; n = c & 0x1f; }
    else if (c == 0xd9 && r_need(r, 2)) { r->i++; n = (Py_ssize_t)r_be(r, 1); }
    else if (c == 0xda && r_need(r, 3)) { r->i++; n = (Py_ssize_t)r_be(r, 2); }
    else if (c == 0xdb && r_need(r, 5)) { r->i++; n = (Py_ssize_t)r_be(r, 4); }
    else return -1;
    return r_need(r, n) ? n : -1;
}

static Py_ssize_t r_binhead(rbuf *r) {
    if (!r_need(r, 1)) return -1;
    unsigned char c = r->p[r->i];
    Py_ssize_t n;
    if (c == 0xc4 && r_need(r, 2)) { r->i++; n = (Py_ssize_t)r_be(r, 1); }
    else if (c == 0xc5 && r_need(r, 3)) { r->i++; n = (Py_ssize_t)r_be(r, 2); }
    else if (c == 0xc6 && r_need(r, 5)) { r->i++; n = (Py_ssize_t)r_be(r, 4); }
    else return -1;
    return r_need(r, n) ? n : -1;
}

static Py_ssize_t r_containerhead(rbuf *r, int map) {
    if (!r_need(r, 1)) return -1;
    unsigned char c = r->p[r->i];
    if ((c & 0xf0) == (map ? 0x80 : 0x90)) { r->i++; return c & 0x0f; }
    if (c == (map ? 0xde : 0xdc) && r_need(r, 3)) { r->i++; return (Py_ssize_t)r_be(r, 2); }
    if (c == (map ? 0xdf : 0xdd) && r_need(r, 5)) { r->i++; return (Py_ssize_t)r_be(r, 4); }
    return -1;
}

/* an integer: 1 and *out set (a new reference), or 0 if the next item is not an integer */
static int r_int(rbuf *r, PyObject **out, long long *val) {
    if (!r_need(r, 1)) return 0;
    unsigned char c = r->p[r->i];
    long long d;
    if (c <= 0x7f) { r->i++; d = c; }
    else if (c >= 0xe0) { r->i++; d = (int8_t)c; }
    else if (c == 0xcc && r_need(r, 2)) { r->i++; d = (long long)r_be(r, 1); }
    else if (c == 0xcd && r_need(r, 3)) { r->i++; d = (long long)r_be(r, 2); }
    else if (c == 0xce && r_need(r, 5)) { r->i++; d = (long long)r_be(r, 4); }
    else if (c == 0xcf && r_need(r, 9)) {
        r->i++;
        uint64_t u = r_be(r, 8);
        if (val) { if (u > (uint64_t)LLONG_MAX) return 0; *val = (long long)u; }
        if (out && !(*out = PyLong_FromUnsignedLongLong(u))) return -1;
        return 1;
    }
    else if (c == 0xd0 && r_need(r, 2)) { r->i++; d = (int8_t)r_be(r, 1); }
    else if (c == 0xd1 && r_need(r, 3)) { r->i++; d = (int16_t)r_be(r, 2); }
    else if (c == 0xd2 && r_need(r, 5)) { r->i++; d = (int32_t)r_be(r, 4); }
    else if (c == 0xd3 && r_need(r, 9)) { r->i++; d = (int64_t)r_be(r, 8); }
    else return 0;
    if (val) *val = d;
    if (out && !(*out = PyLong_FromLongLong(d))) return -1;
    return 1;
}

static PyObject *dec_msg(rbuf *r, PyObject *plan, int depth);

#define NOT_HANDLED ((PyObject *)1)  /* "take the Python path" (no exception set) */

/* a new reference, NOT_HANDLED, or NULL with an exception (also the Python path) */
static PyObject *dec_value(rbuf *r, PyObject *kind, Py_ssize_t *dims, int depth) {
    long k = PyLong_AsLong(PyTuple_GET_ITEM(kind, 0));
    if (!r_need(r, 1)) return NOT_HANDLED;
    unsigned char c = r->p[r->i];
    switch (k) {
    case K_INT: {
        PyObject *o = NULL;
        int got = r_int(r, &o, NULL);
        return got == 1 ? o : (got < 0 ? NULL : NOT_HANDLED);
    }
    case K_FLOAT: {
        double x;
        if (c == 0xcb && r_need(r, 9)) {
            r->i++;
            uint64_t b = r_be(r, 8);
            memcpy(&x, &b, 8);
        } else if (c == 0xca && r_need(r, 5)) {
            r->i++;
            uint32_t b = (uint32_t)r_be(r, 4);
            float f;
            memcpy(&f, &b, 4);
            x = f;
        } else return NOT_HANDLED;
        if (!isfinite(x)) return NOT_HANDLED;
        return PyFloat_FromDouble(x);
    }
    case K_BOOL:
        if (c == 0xc3) { r->i++; Py_RETURN_TRUE; }
        if (c == 0xc2) { r->i++; Py_RETURN_FALSE; }
        return NOT_HANDLED;
    case K_STR: {
        Py_ssize_t n = r_strhead(r);
        if (n < 0) return NOT_HANDLED;
        PyObject *s = PyUnicode_DecodeUTF8((const char *)r->p + r->i, n, NULL);
        r->i += n;
        return s;
    }
    case K_BYTES: {
        Py_ssize_t n = r_binhead(r);
        if (n < 0) return NOT_HANDLED;
        PyObject *b = PyBytes_FromStringAndSize((const char *)r->p + r->i, n);
        r->i += n;
        return b;
    }
    case K_OPT:
        if (c == 0xc0) { r->i++; Py_RETURN_NONE; }
        return dec_value(r, PyTuple_GET_ITEM(kind, 1), dims, depth);
    case K_LIST: {
        Py_ssize_t n = r_containerhead(r, 0);
        if (n < 0 || !r_need(r, n)) return NOT_HANDLED;  /* each element takes at least a byte */
        PyObject *list = PyList_New(n), *inner = PyTuple_GET_ITEM(kind, 1);
        if (!list) return NULL;
        for (Py_ssize_t i = 0; i < n; i++) {
            PyObject *x = dec_value(r, inner, dims, depth);
            if (x == NULL || x == NOT_HANDLED) { Py_DECREF(list); return x; }
            PyList_SET_ITEM(list, i, x);
        }
        return list;
    }
    case K_DICT: {
        Py_ssize_t n = r_containerhead(r, 1);
        if (n < 0 || !r_need(r, 2 * n)) return NOT_HANDLED;
        PyObject *d = PyDict_New(), *inner = PyTuple_GET_ITEM(kind, 1);
        if (!d) return NULL;
        for (Py_ssize_t i = 0; i < n; i++) {
            Py_ssize_t kn = r_strhead(r);
            if (kn < 0) { Py_DECREF(d); return NOT_HANDLED; }
            PyObject *key = PyUnicode_DecodeUTF8((const char *)r->p + r->i, kn, NULL);
            r->i += kn;
            if (!key) { Py_DECREF(d); return NULL; }
            if (PyDict_Contains(d, key)) { Py_DECREF(key); Py_DECREF(d); return NOT_HANDLED; }  /* duplicate */
            PyObject *x = dec_value(r, inner, dims, depth);
            if (x == NULL || x == NOT_HANDLED) { Py_DECREF(key); Py_DECREF(d); return x; }
            int bad = PyDict_SetItem(d, key, x);
            Py_DECREF(key);
            Py_DECREF(x);
            if (bad) { Py_DECREF(d); return NULL; }
        }
        return d;
    }
    case K_MSG:
        if ((c & 0xf0) != 0x80 && c != 0xde && c != 0xdf) return NOT_HANDLED;
        return dec_msg(r, PyTuple_GET_ITEM(kind, 1), depth + 1);
    case K_ARR: {
        /* {"d": dtype str, "s": [ints], "b": bin}, keys in any order, each once */
        if (r_containerhead(r, 1) != 3) return NOT_HANDLED;
        PyObject *plan_shape = PyTuple_GET_ITEM(kind, 5);
        int ndim = (int)PyTuple_GET_SIZE(plan_shape);
        if (ndim > MAX_NDIM) return NOT_HANDLED;
        Py_ssize_t shape[MAX_NDIM];
        const char *data = NULL;
        Py_ssize_t nbytes = -1;
        int got_d = 0, got_s = 0;
        Py_ssize_t dlen;
        const char *dts = PyUnicode_AsUTF8AndSize(PyTuple_GET_ITEM(kind, 1), &dlen);
        if (!dts) return NULL;
        for (int e = 0; e < 3; e++) {
            Py_ssize_t kn = r_strhead(r);
            if (kn != 1) return NOT_HANDLED;
            char key = (char)r->p[r->i];
            r->i += 1;
            if (key == 'd' && !got_d) {
                Py_ssize_t n = r_strhead(r);
                if (n != dlen || memcmp(r->p + r->i, dts, n)) return NOT_HANDLED;
                r->i += n;
                got_d = 1;
            } else if (key == 's' && !got_s) {
                if (r_containerhead(r, 0) != ndim) return NOT_HANDLED;
                for (int j = 0; j < ndim; j++) {
                    long long s;
                    if (r_int(r, NULL, &s) != 1 || s < 0 || s > PY_SSIZE_T_MAX) return NOT_HANDLED;
                    shape[j] = (Py_ssize_t)s;
                }
                got_s = 1;
            } else if (key == 'b' && nbytes < 0) {
                nbytes = r_binhead(r);
                if (nbytes < 0) return NOT_HANDLED;
                data = (const char *)r->p + r->i;
                r->i += nbytes;
            } else return NOT_HANDLED;
        }
        Py_ssize_t itemsize = PyLong_AsSsize_t(PyTuple_GET_ITEM(kind, 3));
        long fkind = PyLong_AsLong(PyTuple_GET_ITEM(kind, 4));
        Py_ssize_t count = 1;
        for (int j = 0; j < ndim; j++) {
            if (shape[j] && count > PY_SSIZE_T_MAX / shape[j]) return NOT_HANDLED;
            count *= shape[j];
        }
        if (count > PY_SSIZE_T_MAX / itemsize || count * itemsize != nbytes) return NOT_HANDLED;
        if (!shape_ok(plan_shape, shape, ndim, dims)) return NOT_HANDLED;
        PyObject *b = PyBytes_FromStringAndSize(data, nbytes);  /* copy first: the check then reads it in cache */
        if (!b) return NULL;
        if (!all_finite(PyBytes_AS_STRING(b), count, (int)fkind)) {
            Py_DECREF(b);
            return NOT_HANDLED;
        }
        PyObject *a = PyObject_CallFunctionObjArgs(g_frombuffer, b, PyTuple_GET_ITEM(kind, 2), NULL);
        Py_DECREF(b);
        if (!a || ndim == 1) return a;
        PyObject *st = PyTuple_New(ndim);
        if (!st) { Py_DECREF(a); return NULL; }
        for (int j = 0; j < ndim; j++) {
            PyObject *x = PyLong_FromSsize_t(shape[j]);
            if (!x) { Py_DECREF(st); Py_DECREF(a); return NULL; }
            PyTuple_SET_ITEM(st, j, x);
        }
        PyObject *out = PyObject_CallMethodOneArg(a, g_str_reshape, st);
        Py_DECREF(st);
        Py_DECREF(a);
        return out;
    }
    }
    return NOT_HANDLED;
}

static PyObject *dec_msg(rbuf *r, PyObject *plan, int depth) {
    if (depth > MAX_DEPTH) return NOT_HANDLED;
    Py_ssize_t count = r_containerhead(r, 1);
    PyObject *names = PyTuple_GET_ITEM(plan, 2), *kinds = PyTuple_GET_ITEM(plan, 3);
    PyObject *tag = PyTuple_GET_ITEM(plan, 5);
    Py_ssize_t n = PyTuple_GET_SIZE(names);
    if (n > MAX_FIELDS || count != n + (tag != Py_None)) return NOT_HANDLED;
    PyObject *vals[MAX_FIELDS];
    memset(vals, 0, sizeof(vals));
    PyObject *res = NOT_HANDLED;
    int got_tag = 0;
    Py_ssize_t dims[2 * MAX_LETTERS];
    for (int i = 0; i < 2 * MAX_LETTERS; i++) dims[i] = -1;
    for (Py_ssize_t e = 0; e < count; e++) {
        Py_ssize_t kn = r_strhead(r);
        if (kn < 0) goto done;
        const char *key = (const char *)r->p + r->i;
        r->i += kn;
        if (tag != Py_None && kn == 2 && key[0] == '_' && key[1] == 't') {
            Py_ssize_t tn, vn = r_strhead(r);
            const char *t = PyUnicode_AsUTF8AndSize(tag, &tn);
            if (!t) { res = NULL; goto done; }
            if (got_tag || vn != tn || memcmp(r->p + r->i, t, tn)) goto done;
            r->i += vn;
            got_tag = 1;
            continue;
        }
        Py_ssize_t f = -1;
        for (Py_ssize_t i = 0; i < n; i++) {  /* fields are few; usually the next one matches */
            Py_ssize_t j = (e + i) % n, len;
            const char *nm = PyUnicode_AsUTF8AndSize(PyTuple_GET_ITEM(names, j), &len);
            if (nm && len == kn && !memcmp(nm, key, kn)) { f = j; break; }
        }
        if (f < 0 || vals[f]) goto done;  /* unknown or repeated key */
        PyObject *v = dec_value(r, PyTuple_GET_ITEM(kinds, f), dims, depth);
        if (v == NULL || v == NOT_HANDLED) { res = v; goto done; }
        vals[f] = v;
    }
    if (tag != Py_None && !got_tag) goto done;
    long mode = PyLong_AsLong(PyTuple_GET_ITEM(plan, 1));
    PyObject *cls = PyTuple_GET_ITEM(plan, 0), *obj = NULL;
    if (mode == 0) {
        obj = PyObject_CallOneArg(g_object_new, cls);
        for (Py_ssize_t i = 0; obj && i < n; i++)
            if (PyObject_SetAttr(obj, PyTuple_GET_ITEM(names, i), vals[i])) Py_CLEAR(obj);
    } else if (mode == 1) {
        obj = PyObject_Vectorcall(cls, vals, (size_t)n, NULL);
    } else {
        PyObject *kw = PyDict_New();
        for (Py_ssize_t i = 0; kw && i < n; i++)
            if (PyDict_SetItem(kw, PyTuple_GET_ITEM(names, i), vals[i])) Py_CLEAR(kw);
        if (kw) obj = PyObject_Call(cls, g_empty_tuple, kw);
        Py_XDECREF(kw);
    }
    if (!obj) { res = NULL; goto done; }
    if (PyTuple_GET_ITEM(plan, 4) == Py_True) {
        PyObject *err = PyObject_CallMethodNoArgs(obj, g_str_validate);
        int bad = err ? PyObject_IsTrue(err) : -1;
        Py_XDECREF(err);
        if (bad) { Py_DECREF(obj); res = bad < 0 ? NULL : NOT_HANDLED; goto done; }
    }
    res = obj;
done:
    for (Py_ssize_t i = 0; i < n; i++) Py_XDECREF(vals[i]);
    return res;
}

static PyObject *c_decode(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 2 || !PyTuple_Check(args[0])) {
        PyErr_SetString(PyExc_TypeError, "decode(plan, data)");
        return NULL;
    }
    Py_buffer view;
    if (PyObject_GetBuffer(args[1], &view, PyBUF_SIMPLE) < 0) {
        PyErr_Clear();
        Py_RETURN_NONE;
    }
    rbuf r = {(const unsigned char *)view.buf, view.len, 0};
    PyObject *obj = NULL;
    if (r_need(&r, 1)) {
        unsigned char c = r.p[0];
        if ((c & 0xf0) == 0x80 || c == 0xde || c == 0xdf) obj = dec_msg(&r, args[0], 0);
        else obj = NOT_HANDLED;
    } else obj = NOT_HANDLED;
    if (obj != NULL && obj != NOT_HANDLED && r.i != r.n) {  /* trailing bytes: msgpack's ExtraData */
        Py_DECREF(obj);
        obj = NOT_HANDLED;
    }
    PyBuffer_Release(&view);
    if (obj == NULL) PyErr_Clear();
    if (obj == NULL || obj == NOT_HANDLED) Py_RETURN_NONE;
    return obj;
}

/* ------------------------------------------------------------------ module */

static PyMethodDef methods[] = {
    {"encode", (PyCFunction)(void (*)(void))c_encode, METH_FASTCALL,
     "encode(plan, msg) -> bytes, or None: take the Python path"},
    {"decode", (PyCFunction)(void (*)(void))c_decode, METH_FASTCALL,
     "decode(plan, data) -> message, or None: take the Python path"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef moddef = {PyModuleDef_HEAD_INIT, "schemas._ccodec", NULL, -1, methods};

PyMODINIT_FUNC PyInit__ccodec(void) {
    PyObject *m = PyModule_Create(&moddef);
    if (!m) return NULL;
    PyObject *np = PyImport_ImportModule("numpy");
    if (!np) return NULL;
    g_frombuffer = PyObject_GetAttrString(np, "frombuffer");
    g_ndarray = PyObject_GetAttrString(np, "ndarray");
    Py_DECREF(np);
    g_object_new = PyObject_GetAttrString((PyObject *)&PyBaseObject_Type, "__new__");
    g_str_validate = PyUnicode_InternFromString("__validate__");
    g_str_dtype = PyUnicode_InternFromString("dtype");
    g_str_reshape = PyUnicode_InternFromString("reshape");
    g_empty_tuple = PyTuple_New(0);
    if (!g_frombuffer || !g_ndarray || !g_object_new || !g_str_validate || !g_str_dtype || !g_str_reshape
        || !g_empty_tuple)
        return NULL;
    return m;
}
