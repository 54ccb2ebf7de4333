/* Trajectory JSON bytes -> flat C arrays of doubles, in one pass and without a Python object per value.
 *
 * `parse(data: bytes) -> tuple | None` is the compiled first tier of `socnav_stream.features.fast`. It
 * accepts only a strict, canonical subset of what the msgspec tier accepts, with the same type rules
 * (numbers where numbers are required, the same literals, required keys, `label` in [0, 1], strict
 * integers in the grid), and returns None whenever it is not sure: a backslash or a control character in a
 * string, a duplicate key, `null` where a value is expected, a number that needs more than the exact fast
 * conversion and cannot be converted by Python's own routine, a polygon object, an empty sequence, nesting
 * deeper than MAX_DEPTH in an unknown key, trailing data. The caller then runs the msgspec tier, and past
 * it the pydantic models, so every error message is still the one the pydantic path gives.
 *
 * Input: a `bytes` object that is ASCII (the caller checks); CPython keeps a NUL after a bytes object's
 * data, and every loop below stops at a byte it does not expect, so that NUL ends any scan at the end.
 * Numbers: the JSON grammar is checked byte by byte; a value with at most 19 significant digits whose
 * mantissa is below 2^53 and whose decimal exponent is within 22 is one correctly rounded multiplication
 * or division of two exact doubles (Clinger's fast path), i.e. exactly what float() gives; anything else
 * goes through PyOS_string_to_double, the routine behind float(). An integer literal -0 is +0.0 (JSON's
 * -0 is the integer 0 for json.loads, and msgspec agrees).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <math.h>
#include <stdint.h>
#include <string.h>

#define MAX_DEPTH 64
#define MAX_NUMBER 320 /* longer number tokens defer (the caller already defers digit runs beyond int limits) */

typedef struct {
    double *v;
    Py_ssize_t n, cap;
} Buf;

typedef struct {
    const unsigned char *p;
    int nomem;
    Buf frames, people, objects, walls, n_people, n_objects;
    int circle; /* frame 0's robot shape is a circle */
    const unsigned char *ctx;
    Py_ssize_t ctx_len;
    int has_ctx;
    double label;
    int has_label;
} S;

#define DEFER (-1)
#define OK 0
#define TRY(x)                 \
    do {                       \
        if ((x) != OK)         \
            return DEFER;      \
    } while (0)

static const double POW10[23] = {1e0,  1e1,  1e2,  1e3,  1e4,  1e5,  1e6,  1e7,  1e8,  1e9,  1e10, 1e11,
                                 1e12, 1e13, 1e14, 1e15, 1e16, 1e17, 1e18, 1e19, 1e20, 1e21, 1e22};

static int push(S *s, Buf *b, double x) {
    if (b->n == b->cap) {
        Py_ssize_t cap = b->cap ? b->cap * 2 : 256;
        double *v = PyMem_Realloc(b->v, (size_t)cap * sizeof(double));
        if (v == NULL) {
            s->nomem = 1;
            return DEFER;
        }
        b->v = v;
        b->cap = cap;
    }
    b->v[b->n++] = x;
    return OK;
}

static void ws(S *s) {
    const unsigned char *p = s->p;
    while (*p == ' ' || *p == '\n' || *p == '\r' || *p == '\t')
        p++;
    s->p = p;
}

static int isdig(unsigned char c) { return c >= '0' && c <= '9'; }

static int hexval(unsigned char c) {
    if (c >= '0' && c <= '9')
        return c - '0';
    if (c >= 'a' && c <= 'f')
        return c - 'a' + 10;
    if (c >= 'A' && c <= 'F')
        return c - 'A' + 10;
    return -1;
}

/* A JSON string: (start, length) of its raw contents. escapes: whether backslash escapes may occur (they
 * are checked: one of \" \\ \/ \b \f \n \r \t, or \u with 4 hex digits that is not a surrogate); keys and
 * strings whose value is returned must have none, so that their raw bytes are their value. */
static int string_(S *s, const unsigned char **start, Py_ssize_t *len, int escapes) {
    const unsigned char *p = s->p;
    if (*p != '"')
        return DEFER;
    const unsigned char *q = ++p;
    while (*p != '"') {
        if (*p < 0x20 || *p >= 0x80)
            return DEFER; /* includes the terminating NUL */
        if (*p == '\\') {
            if (!escapes)
                return DEFER;
            p++;
            if (*p == 'u') {
                int cp = 0;
                for (int i = 1; i <= 4; i++) {
                    int h = hexval(p[i]);
                    if (h < 0)
                        return DEFER;
                    cp = cp * 16 + h;
                }
                if (cp >= 0xD800 && cp <= 0xDFFF)
                    return DEFER; /* surrogates: json.loads and msgspec may disagree */
                p += 4;
            } else if (!strchr("\"\\/bfnrt", *p) || *p == '\0') {
                return DEFER;
            }
        }
        p++;
    }
    *start = q;
    *len = p - q;
    s->p = p + 1;
    return OK;
}

static int string(S *s, const unsigned char **start, Py_ssize_t *len) { return string_(s, start, len, 0); }

/* a string whose value is not needed: escapes allowed */
static int any_string(S *s) {
    const unsigned char *str;
    Py_ssize_t len;
    return string_(s, &str, &len, 1);
}

/* A JSON number -> double (as float() of the token); is_int: no fraction or exponent. */
static int number(S *s, double *out, int *is_int) {
    const unsigned char *p = s->p, *start = p;
    int neg = 0, nd = 0, lost = 0, e10 = 0;
    uint64_t m = 0;
    if (*p == '-') {
        neg = 1;
        p++;
    }
    if (*p == '0') {
        p++;
        if (isdig(*p))
            return DEFER; /* a leading zero is not JSON */
    } else if (*p >= '1' && *p <= '9') {
        while (isdig(*p)) {
            if (nd < 19) {
                m = m * 10 + (uint64_t)(*p - '0');
                nd++;
            } else {
                lost = 1;
                e10++;
            }
            p++;
        }
    } else {
        return DEFER;
    }
    *is_int = 1;
    if (*p == '.') {
        p++;
        if (!isdig(*p))
            return DEFER;
        *is_int = 0;
        while (isdig(*p)) {
            if (nd < 19) {
                unsigned d = (unsigned)(*p - '0');
                if (m || d)
                    nd++;
                m = m * 10 + d;
                e10--;
            } else if (*p != '0') {
                lost = 1;
            }
            p++;
        }
    }
    if (*p == 'e' || *p == 'E') {
        int esign = 1, e = 0;
        p++;
        *is_int = 0;
        if (*p == '+' || *p == '-') {
            esign = *p == '-' ? -1 : 1;
            p++;
        }
        if (!isdig(*p))
            return DEFER;
        while (isdig(*p)) {
            if (e < 100000)
                e = e * 10 + (*p - '0');
            p++;
        }
        e10 += esign * e;
    }
    Py_ssize_t len = p - start;
    if (len > MAX_NUMBER)
        return DEFER;
    double v;
    if (*is_int && m == 0 && !lost) {
        v = 0.0; /* -0 is the integer 0 */
    } else if (!lost && m <= ((uint64_t)1 << 53) && e10 >= -22 && e10 <= 22) {
        v = (double)m;
        v = e10 < 0 ? v / POW10[-e10] : v * POW10[e10];
        if (neg)
            v = -v;
    } else {
        char buf[MAX_NUMBER + 1];
        memcpy(buf, start, (size_t)len);
        buf[len] = '\0';
        char *end = NULL;
        v = PyOS_string_to_double(buf, &end, NULL);
        if (v == -1.0 && PyErr_Occurred()) {
            PyErr_Clear();
            return DEFER;
        }
        if (end != buf + len)
            return DEFER;
    }
    if (!isfinite(v))
        return DEFER; /* beyond the float range: an error for both other tiers */
    *out = v;
    s->p = p;
    return OK;
}

static int num(S *s, double *out) {
    int is_int;
    return number(s, out, &is_int);
}

/* Consume the literal `lit` if the input starts with it; byte by byte, so the scan stops at the first
 * difference (the trailing NUL at the latest) and never reads past the end, as memcmp may. */
static int literal(S *s, const char *lit) {
    const unsigned char *p = s->p;
    for (; *lit; lit++, p++)
        if (*p != (unsigned char)*lit)
            return 0;
    s->p = p;
    return 1;
}

/* Object iteration: `{` ws, then for each member the key (k, kl) with the position at its value. */
#define OBJECT_BEGIN(s)                                    \
    if (*(s)->p != '{')                                    \
        return DEFER;                                      \
    (s)->p++;                                              \
    ws(s);                                                 \
    if (*(s)->p == '}') {                                  \
        (s)->p++;                                          \
    } else                                                 \
        for (;;) {                                         \
            const unsigned char *k;                        \
            Py_ssize_t kl;                                 \
            TRY(string((s), &k, &kl));                     \
            ws(s);                                         \
            if (*(s)->p != ':')                            \
                return DEFER;                              \
            (s)->p++;                                      \
            ws(s);

#define OBJECT_END(s)                                      \
    ws(s);                                                 \
    if (*(s)->p == ',') {                                  \
        (s)->p++;                                          \
        ws(s);                                             \
        continue;                                          \
    }                                                      \
    if (*(s)->p == '}') {                                  \
        (s)->p++;                                          \
        break;                                             \
    }                                                      \
    return DEFER;                                          \
    }

/* Array iteration: `[` ws, then the body once per element, positioned at it. */
#define ARRAY_BEGIN(s)                                     \
    if (*(s)->p != '[')                                    \
        return DEFER;                                      \
    (s)->p++;                                              \
    ws(s);                                                 \
    if (*(s)->p == ']') {                                  \
        (s)->p++;                                          \
    } else                                                 \
        for (;;) {

#define ARRAY_END(s)                                       \
    ws(s);                                                 \
    if (*(s)->p == ',') {                                  \
        (s)->p++;                                          \
        ws(s);                                             \
        continue;                                          \
    }                                                      \
    if (*(s)->p == ']') {                                  \
        (s)->p++;                                          \
        break;                                             \
    }                                                      \
    return DEFER;                                          \
    }

/* Any JSON value, checked and skipped (unknown keys, `goal.human`). */
static int skip(S *s, int depth) {
    double d;
    if (depth > MAX_DEPTH)
        return DEFER;
    switch (*s->p) {
    case '"':
        return any_string(s);
    case '{': {
        OBJECT_BEGIN(s)
        (void)k;
        (void)kl;
        TRY(skip(s, depth + 1));
        OBJECT_END(s)
        return OK;
    }
    case '[': {
        ARRAY_BEGIN(s)
        TRY(skip(s, depth + 1));
        ARRAY_END(s)
        return OK;
    }
    case 't':
        return literal(s, "true") ? OK : DEFER;
    case 'f':
        return literal(s, "false") ? OK : DEFER;
    case 'n':
        return literal(s, "null") ? OK : DEFER;
    default:
        return num(s, &d);
    }
}

static int null(S *s) { return literal(s, "null"); }

#define KEY(lit) (kl == (Py_ssize_t)(sizeof(lit) - 1) && memcmp(k, lit, sizeof(lit) - 1) == 0)
/* a known key seen twice defers (msgspec and json.loads keep the last; this tier does not bother) */
#define ONCE(bit)              \
    do {                       \
        if (seen & (bit))      \
            return DEFER;      \
        seen |= (bit);         \
    } while (0)

#define STR_IS(lit) (len == (Py_ssize_t)(sizeof(lit) - 1) && memcmp(str, lit, sizeof(lit) - 1) == 0)

/* A fixed-length array of numbers, e.g. a wall [x1, y1, x2, y2]; values pushed to `out` if given. */
static int tuple(S *s, int width, Buf *out) {
    int i = 0;
    double v;
    ARRAY_BEGIN(s)
    if (i == width)
        return DEFER;
    TRY(num(s, &v));
    if (out)
        TRY(push(s, out, v));
    i++;
    ARRAY_END(s)
    return i == width ? OK : DEFER;
}

/* null or a list of fixed-length number arrays (keypoints, polygon points) */
static int tuples_or_null(S *s, int width) {
    if (null(s))
        return OK;
    ARRAY_BEGIN(s)
    TRY(tuple(s, width, NULL));
    ARRAY_END(s)
    return OK;
}

/* shape: kind 0 circle, 1 rectangle, 2 polygon */
static int shape(S *s, int *kind, double *length, double *width) {
    unsigned seen = 0;
    OBJECT_BEGIN(s)
    if (KEY("type")) {
        const unsigned char *str;
        Py_ssize_t len;
        ONCE(1);
        TRY(string(s, &str, &len));
        if (STR_IS("circle"))
            *kind = 0;
        else if (STR_IS("rectangle"))
            *kind = 1;
        else if (STR_IS("polygon"))
            *kind = 2;
        else
            return DEFER; /* other spellings: the msgspec tier decides */
    } else if (KEY("width")) {
        ONCE(2);
        TRY(num(s, width));
    } else if (KEY("length")) {
        ONCE(4);
        TRY(num(s, length));
    } else if (KEY("points")) {
        ONCE(8);
        TRY(tuples_or_null(s, 2));
    } else {
        TRY(skip(s, 3));
    }
    OBJECT_END(s)
    return (seen & 7) == 7 ? OK : DEFER;
}

static int robot(S *s, double *row, int *kind) {
    unsigned seen = 0;
    double v;
    OBJECT_BEGIN(s)
    if (KEY("x")) {
        ONCE(1);
        TRY(num(s, &row[0]));
    } else if (KEY("y")) {
        ONCE(2);
        TRY(num(s, &row[1]));
    } else if (KEY("angle")) {
        ONCE(4);
        TRY(num(s, &row[2]));
    } else if (KEY("shape")) {
        ONCE(8);
        TRY(shape(s, kind, &row[3], &row[4]));
    } else if (KEY("speed_x")) {
        ONCE(16);
        TRY(num(s, &v));
    } else if (KEY("speed_y")) {
        ONCE(32);
        TRY(num(s, &v));
    } else if (KEY("speed_a")) {
        ONCE(64);
        TRY(num(s, &v));
    } else if (KEY("drive")) {
        ONCE(128);
        if (!null(s)) {
            const unsigned char *str;
            Py_ssize_t len;
            TRY(string(s, &str, &len));
            if (!(STR_IS("differential") || STR_IS("omnidirectional") || STR_IS("ackerman") ||
                  STR_IS("biomimetic")))
                return DEFER;
        }
    } else {
        TRY(skip(s, 3));
    }
    OBJECT_END(s)
    return (seen & 15) == 15 ? OK : DEFER;
}

static int goal(S *s, double *row) {
    unsigned seen = 0;
    OBJECT_BEGIN(s)
    if (KEY("x")) {
        ONCE(1);
        TRY(num(s, &row[0]));
    } else if (KEY("y")) {
        ONCE(2);
        TRY(num(s, &row[1]));
    } else if (KEY("angle")) {
        ONCE(4);
        TRY(num(s, &row[2]));
    } else if (KEY("pos_threshold")) {
        ONCE(8);
        TRY(num(s, &row[3])); /* null or missing: threshold aliases or an error, the msgspec tier decides */
    } else if (KEY("angle_threshold")) {
        ONCE(16);
        TRY(num(s, &row[4]));
    } else if (KEY("type")) {
        const unsigned char *str;
        Py_ssize_t len;
        ONCE(32);
        TRY(string(s, &str, &len));
        if (!(STR_IS("go-to") || STR_IS("guide-to") || STR_IS("follow") || STR_IS("interact-with")))
            return DEFER;
    } else if (KEY("human")) {
        ONCE(64);
        TRY(skip(s, 3));
    } else {
        TRY(skip(s, 3));
    }
    OBJECT_END(s)
    return (seen & 31) == 31 ? OK : DEFER;
}

static int person(S *s) {
    unsigned seen = 0;
    double row[4];
    OBJECT_BEGIN(s)
    if (KEY("id")) {
        ONCE(1);
        TRY(num(s, &row[0]));
    } else if (KEY("x")) {
        ONCE(2);
        TRY(num(s, &row[1]));
    } else if (KEY("y")) {
        ONCE(4);
        TRY(num(s, &row[2]));
    } else if (KEY("angle")) {
        ONCE(8);
        TRY(num(s, &row[3]));
    } else if (KEY("keypoints")) {
        ONCE(16);
        TRY(tuples_or_null(s, 3));
    } else {
        TRY(skip(s, 4));
    }
    OBJECT_END(s)
    if ((seen & 15) != 15)
        return DEFER;
    for (int i = 0; i < 4; i++)
        TRY(push(s, &s->people, row[i]));
    return OK;
}

static int object(S *s) {
    unsigned seen = 0;
    double id, row[6];
    int kind = -1;
    OBJECT_BEGIN(s)
    if (KEY("id")) {
        ONCE(1);
        TRY(num(s, &id));
    } else if (KEY("type")) {
        ONCE(2);
        TRY(any_string(s));
    } else if (KEY("x")) {
        ONCE(4);
        TRY(num(s, &row[0]));
    } else if (KEY("y")) {
        ONCE(8);
        TRY(num(s, &row[1]));
    } else if (KEY("angle")) {
        ONCE(16);
        TRY(num(s, &row[2]));
    } else if (KEY("shape")) {
        ONCE(32);
        TRY(shape(s, &kind, &row[3], &row[4]));
    } else {
        TRY(skip(s, 4));
    }
    OBJECT_END(s)
    if ((seen & 63) != 63 || kind > 1)
        return DEFER; /* a polygon: the scorer rejects it with its own message */
    row[5] = (double)kind; /* CIRCLE = 0, RECTANGLE = 1 in features.arrays */
    for (int i = 0; i < 6; i++)
        TRY(push(s, &s->objects, row[i]));
    return OK;
}

static int frame(S *s, int first) {
    unsigned seen = 0;
    double row[11]; /* t, robot x y angle length width, goal x y angle pos_threshold angle_threshold */
    double np_ = 0, no = 0;
    int kind = -1;
    OBJECT_BEGIN(s)
    if (KEY("timestamp")) {
        ONCE(1);
        TRY(num(s, &row[0]));
    } else if (KEY("robot")) {
        ONCE(2);
        TRY(robot(s, &row[1], &kind));
    } else if (KEY("goal")) {
        ONCE(4);
        TRY(goal(s, &row[6]));
    } else if (KEY("people")) {
        ONCE(8);
        ARRAY_BEGIN(s)
        TRY(person(s));
        np_++;
        ARRAY_END(s)
    } else if (KEY("objects")) {
        ONCE(16);
        ARRAY_BEGIN(s)
        TRY(object(s));
        no++;
        ARRAY_END(s)
    } else {
        TRY(skip(s, 3));
    }
    OBJECT_END(s)
    if ((seen & 7) != 7)
        return DEFER;
    if (first)
        s->circle = kind == 0;
    for (int i = 0; i < 11; i++)
        TRY(push(s, &s->frames, row[i]));
    TRY(push(s, &s->n_people, np_));
    TRY(push(s, &s->n_objects, no));
    return OK;
}

static int int_value(S *s) {
    double v;
    int is_int;
    if (*s->p == '-' ? !isdig(s->p[1]) : !isdig(*s->p))
        return DEFER;
    const unsigned char *start = s->p;
    TRY(number(s, &v, &is_int));
    return is_int && s->p - start <= 18 ? OK : DEFER; /* strict, and well within int64 */
}

static int int_or_null(S *s) { return null(s) ? OK : int_value(s); }

static int num_or_null(S *s) {
    double v;
    return null(s) ? OK : num(s, &v);
}

static int grid(S *s) {
    unsigned seen = 0;
    if (null(s))
        return OK;
    OBJECT_BEGIN(s)
    if (KEY("width")) {
        ONCE(1);
        TRY(int_or_null(s));
    } else if (KEY("height")) {
        ONCE(2);
        TRY(int_or_null(s));
    } else if (KEY("cell_size")) {
        ONCE(4);
        TRY(num_or_null(s));
    } else if (KEY("x_orig")) {
        ONCE(8);
        TRY(num_or_null(s));
    } else if (KEY("y_orig")) {
        ONCE(16);
        TRY(num_or_null(s));
    } else if (KEY("angle_orig")) {
        ONCE(32);
        TRY(num_or_null(s));
    } else if (KEY("data")) {
        ONCE(64);
        if (!null(s)) {
            ARRAY_BEGIN(s)
            ARRAY_BEGIN(s)
            TRY(int_value(s));
            ARRAY_END(s)
            ARRAY_END(s)
        }
    } else if (KEY("origin")) {
        return DEFER; /* the old origin layout: reading.py maps it first */
    } else {
        TRY(skip(s, 2));
    }
    OBJECT_END(s)
    return OK;
}

static int str_or_null(S *s, const unsigned char **str, Py_ssize_t *len, int *has) {
    if (null(s)) {
        *has = 0;
        return OK;
    }
    *has = 1;
    return string(s, str, len);
}

static int root(S *s) {
    unsigned seen = 0;
    ws(s);
    OBJECT_BEGIN(s)
    if (KEY("sequence")) {
        int first = 1;
        ONCE(1);
        ARRAY_BEGIN(s)
        TRY(frame(s, first));
        first = 0;
        ARRAY_END(s)
    } else if (KEY("walls")) {
        ONCE(2);
        ARRAY_BEGIN(s)
        TRY(tuple(s, 4, &s->walls));
        ARRAY_END(s)
    } else if (KEY("grid")) {
        ONCE(4);
        TRY(grid(s));
    } else if (KEY("context_description")) {
        ONCE(8);
        TRY(str_or_null(s, &s->ctx, &s->ctx_len, &s->has_ctx));
    } else if (KEY("label")) {
        ONCE(16);
        if (null(s)) {
            s->has_label = 0;
        } else {
            TRY(num(s, &s->label));
            if (!(s->label >= 0.0 && s->label <= 1.0))
                return DEFER;
            s->has_label = 1;
        }
    } else if (KEY("metadata") || KEY("area_semantics")) {
        if (KEY("metadata"))
            ONCE(32);
        else
            ONCE(64);
        if (!null(s))
            TRY(any_string(s));
    } else {
        TRY(skip(s, 1));
    }
    OBJECT_END(s)
    ws(s);
    if (*s->p != '\0')
        return DEFER; /* trailing data (or a NUL byte inside the input) */
    if ((seen & 3) != 3 || s->frames.n == 0)
        return DEFER; /* no sequence, an empty one, or no walls (reading.py supplies them) */
    return OK;
}

static PyObject *as_bytes(Buf *b) { /* a bytearray: numpy views of it are writable */
    return PyByteArray_FromStringAndSize((const char *)b->v, b->n * (Py_ssize_t)sizeof(double));
}

static void release(S *s) {
    PyMem_Free(s->frames.v);
    PyMem_Free(s->people.v);
    PyMem_Free(s->objects.v);
    PyMem_Free(s->walls.v);
    PyMem_Free(s->n_people.v);
    PyMem_Free(s->n_objects.v);
}

static PyObject *parse(PyObject *self, PyObject *arg) {
    (void)self;
    if (!PyBytes_Check(arg)) {
        PyErr_SetString(PyExc_TypeError, "parse() takes bytes");
        return NULL;
    }
    S s;
    memset(&s, 0, sizeof s);
    s.p = (const unsigned char *)PyBytes_AS_STRING(arg);
    /* an embedded NUL ends the scan early and fails the trailing-data check */
    int rc = root(&s);
    if (s.p != (const unsigned char *)PyBytes_AS_STRING(arg) + PyBytes_GET_SIZE(arg))
        rc = DEFER;
    if (s.nomem) {
        release(&s);
        return PyErr_NoMemory();
    }
    if (rc != OK) {
        release(&s);
        Py_RETURN_NONE;
    }
    PyObject *ctx = s.has_ctx ? PyUnicode_FromStringAndSize((const char *)s.ctx, s.ctx_len) : Py_NewRef(Py_None);
    PyObject *label = s.has_label ? PyFloat_FromDouble(s.label) : Py_NewRef(Py_None);
    PyObject *out = NULL;
    if (ctx && label)
        out = Py_BuildValue("(NNNNNNOOO)", as_bytes(&s.frames), as_bytes(&s.people), as_bytes(&s.n_people),
                            as_bytes(&s.objects), as_bytes(&s.n_objects), as_bytes(&s.walls),
                            s.circle ? Py_True : Py_False, ctx, label);
    Py_XDECREF(ctx);
    Py_XDECREF(label);
    release(&s);
    return out;
}

static PyMethodDef METHODS[] = {
    {"parse", parse, METH_O,
     "parse(data: bytes) -> (frames, people, people_counts, objects, object_counts, walls, robot_circle, "
     "context_description, label) as bytearrays of float64 (frames: 11 per frame; people: id, x, y, angle; "
     "objects: x, y, angle, length, width, kind; walls: 4 each; counts: one per frame), or None to defer "
     "to the msgspec tier."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef MODULE = {PyModuleDef_HEAD_INIT, "_reader",
                                    "Compiled first tier of socnav_stream.features.fast (trajectory JSON -> arrays).",
                                    -1, METHODS, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__reader(void) { return PyModule_Create(&MODULE); }
