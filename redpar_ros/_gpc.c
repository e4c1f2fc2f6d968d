/*
 * redpar_ros._gpc: GPC's small dense linear algebra, eq. (3)-(5) and (7), in C.
 *
 * An optional accelerator of redpar_ros/controllers/gpc.py, which keeps the
 * numpy code of each function as its reference (_discretize_taylor,
 * _Predictor.from_block / free_response, and the dual closed form of
 * GPC._closed_form / GPC.prepare). On 6 x 6 to 30 x 40 matrices numpy's
 * per-call overhead (~1 us a call, ~40 calls a GPC step) is most of the time;
 * here each function is one call. The results agree with numpy's to
 * round-off, not bit for bit: numpy's products go through BLAS, whose
 * summation order is its own (test/test_gpc_c.py compares the two paths,
 * and both with independent references: scipy.linalg.expm, the prediction
 * simulated step by step, and LAPACK's dposv).
 *
 * Arrays are float64 buffers (numpy arrays): inputs of any strides, outputs
 * C-contiguous and writable, every shape checked. Nothing is allocated on
 * the Python heap and no output is touched when an argument is refused.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <string.h>

/* Largest state dimension n (the robot's is 6) and matrix side (3N, 4N). */
#define MAX_N 16
#define MAX_SIDE 1024
/* Largest width of taylor's Y = [A_c dt, E dt]. */
#define MAX_W 64

typedef struct {
    Py_buffer view;
    Py_ssize_t rows, cols;
    int held;
} Mat;

static void
release(Mat *m)
{
    if (m->held) {
        PyBuffer_Release(&m->view);
        m->held = 0;
    }
}

/* Take obj as a float64 matrix (2-D; a 1-D array is one column when allow_vec).
 * rows/cols < 0: any. writable: a C-contiguous writable output. */
static int
get_mat(PyObject *obj, Mat *m, Py_ssize_t rows, Py_ssize_t cols, int writable, int allow_vec,
        const char *name)
{
    int flags = PyBUF_FORMAT | PyBUF_STRIDES | (writable ? PyBUF_WRITABLE : 0);
    m->held = 0;
    if (PyObject_GetBuffer(obj, &m->view, flags) < 0)
        return -1;
    m->held = 1;
    Py_buffer *v = &m->view;
    if (v->itemsize != 8 || v->format == NULL || strcmp(v->format, "d") != 0) {
        PyErr_Format(PyExc_TypeError, "%s must be a float64 array", name);
        goto fail;
    }
    if (v->ndim == 2) {
        m->rows = v->shape[0];
        m->cols = v->shape[1];
    } else if (v->ndim == 1 && allow_vec) {
        m->rows = v->shape[0];
        m->cols = 1;
    } else {
        PyErr_Format(PyExc_ValueError, "%s must be %s, got %d dimensions", name,
                     allow_vec ? "1- or 2-dimensional" : "2-dimensional", v->ndim);
        goto fail;
    }
    if ((rows >= 0 && m->rows != rows) || (cols >= 0 && m->cols != cols)) {
        PyErr_Format(PyExc_ValueError, "%s must be %zd x %zd, got %zd x %zd", name,
                     rows >= 0 ? rows : m->rows, cols >= 0 ? cols : m->cols, m->rows,
                     m->cols);
        goto fail;
    }
    if (m->rows > MAX_SIDE || m->cols > MAX_SIDE) {
        PyErr_Format(PyExc_ValueError, "%s is larger than %d x %d", name, MAX_SIDE, MAX_SIDE);
        goto fail;
    }
    if (writable && !PyBuffer_IsContiguous(v, 'C')) {
        PyErr_Format(PyExc_ValueError, "%s must be C-contiguous", name);
        goto fail;
    }
    return 0;
fail:
    release(m);
    return -1;
}

/* Entry (i, j) of an input of any strides. */
static inline double
at(const Mat *m, Py_ssize_t i, Py_ssize_t j)
{
    const Py_buffer *v = &m->view;
    const char *p = (const char *)v->buf + i * v->strides[0];
    if (v->ndim == 2)
        p += j * v->strides[1];
    return *(const double *)p;
}

static inline double *
out_ptr(const Mat *m)
{
    return (double *)m->view.buf;
}

/* Copy an input into a dense row-major array. */
static void
copy_in(const Mat *m, double *dst)
{
    for (Py_ssize_t i = 0; i < m->rows; i++)
        for (Py_ssize_t j = 0; j < m->cols; j++)
            dst[i * m->cols + j] = at(m, i, j);
}

/* C (r x c) = A (r x k) B (k x c), all dense row-major, C distinct from A and B. */
static void
matmul(const double *A, const double *B, double *C, Py_ssize_t r, Py_ssize_t k, Py_ssize_t c)
{
    for (Py_ssize_t i = 0; i < r; i++) {
        double *ci = C + i * c;
        for (Py_ssize_t j = 0; j < c; j++)
            ci[j] = 0.0;
        for (Py_ssize_t l = 0; l < k; l++) {
            double a = A[i * k + l];
            const double *bl = B + l * c;
            for (Py_ssize_t j = 0; j < c; j++)
                ci[j] += a * bl[j];
        }
    }
}

/* sum_l a[l] b[l] for l < e, in four partial sums (a reduction in one sum runs at
 * the latency of an addition, four times slower). */
static inline double
dot(const double *a, const double *b, Py_ssize_t e)
{
    double s0 = 0.0, s1 = 0.0, s2 = 0.0, s3 = 0.0;
    Py_ssize_t l = 0;
    for (; l + 4 <= e; l += 4) {
        s0 += a[l] * b[l];
        s1 += a[l + 1] * b[l + 1];
        s2 += a[l + 2] * b[l + 2];
        s3 += a[l + 3] * b[l + 3];
    }
    for (; l < e; l++)
        s0 += a[l] * b[l];
    return (s0 + s1) + (s2 + s3);
}

/* ------------------------------------------------------------------ taylor */
PyDoc_STRVAR(taylor_doc,
"taylor(Y, p, out)\n\n"
"gpc._discretize_taylor: with Y = [A_c dt, E dt] (n, w) and X = Y[:, :n],\n"
"S = sum_{j=0..p} X^j/(j+1)! (Horner) and out (n, w) = S Y + [I, 0], that is\n"
"[Phi, Psi E] of eq. (3). p from 0 to 40.");

static PyObject *
gpc_taylor(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 3) {
        PyErr_SetString(PyExc_TypeError, "taylor(Y, p, out)");
        return NULL;
    }
    long p = PyLong_AsLong(args[1]);
    if (p == -1 && PyErr_Occurred())
        return NULL;
    if (p < 0 || p > 40) {
        PyErr_Format(PyExc_ValueError, "the order p must be in 0..40, got %ld", p);
        return NULL;
    }
    Mat Y, out;
    if (get_mat(args[0], &Y, -1, -1, 0, 0, "Y") < 0)
        return NULL;
    Py_ssize_t n = Y.rows, w = Y.cols;
    if (n < 1 || n > MAX_N || w < n || w > MAX_W) {
        release(&Y);
        PyErr_Format(PyExc_ValueError, "Y must be n x w with 1 <= n <= %d and n <= w <= %d, "
                     "got %zd x %zd", MAX_N, MAX_W, n, w);
        return NULL;
    }
    if (get_mat(args[2], &out, n, w, 1, 0, "out") < 0) {
        release(&Y);
        return NULL;
    }
    double Yd[MAX_N * MAX_W], X[MAX_N * MAX_N], S[MAX_N * MAX_N], T[MAX_N * MAX_N];
    copy_in(&Y, Yd);
    for (Py_ssize_t i = 0; i < n; i++)
        for (Py_ssize_t j = 0; j < n; j++)
            X[i * n + j] = Yd[i * w + j];
    /* Horner: S = c_p I; S = X S + c_j I for j = p-1 .. 0, c_j = 1/(j+1)! */
    double c = 1.0;
    for (long j = 2; j <= p + 1; j++)
        c /= (double)j;
    memset(S, 0, sizeof(double) * n * n);
    for (Py_ssize_t i = 0; i < n; i++)
        S[i * n + i] = c;
    for (long j = p - 1; j >= 0; j--) {
        c *= (double)(j + 2);                       /* 1/(j+1)! from 1/(j+2)! */
        matmul(X, S, T, n, n, n);
        for (Py_ssize_t i = 0; i < n; i++)
            T[i * n + i] += c;
        memcpy(S, T, sizeof(double) * n * n);
    }
    double *o = out_ptr(&out);
    matmul(S, Yd, o, n, n, w);
    for (Py_ssize_t i = 0; i < n; i++)
        o[i * w + i] += 1.0;
    release(&Y);
    release(&out);
    Py_RETURN_NONE;
}

/* ----------------------------------------------------------------- predict */
PyDoc_STRVAR(predict_doc,
"predict(Phi, W, G, f, H=None)\n\n"
"gpc._Predictor.from_block and free_response, eq. (4)-(5): with Phi (n, n) and\n"
"W = [Gamma, c] (n, m + 1), and C the first n_out rows: G (n_out N, m N), block\n"
"(i, j) C Phi^(i-j) Gamma for i >= j, else 0; f (n_out N,), block i the sum of\n"
"C Phi^j c over j = 0..i; H (n_out N, n), block i C Phi^(i+1). N and n_out\n"
"from G's shape (its columns m N).");

static PyObject *
gpc_predict(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs < 4 || nargs > 5) {
        PyErr_SetString(PyExc_TypeError, "predict(Phi, W, G, f, H=None)");
        return NULL;
    }
    Mat Phi, W, G, f, H;
    int want_h = nargs == 5 && args[4] != Py_None;
    H.held = 0;
    if (get_mat(args[0], &Phi, -1, -1, 0, 0, "Phi") < 0)
        return NULL;
    Py_ssize_t n = Phi.rows;
    if (n < 1 || n > MAX_N || Phi.cols != n) {
        release(&Phi);
        PyErr_Format(PyExc_ValueError, "Phi must be square, at most %d x %d", MAX_N, MAX_N);
        return NULL;
    }
    if (get_mat(args[1], &W, n, -1, 0, 0, "W") < 0) {
        release(&Phi);
        return NULL;
    }
    Py_ssize_t m = W.cols - 1;
    if (m < 1 || W.cols > MAX_N) {
        PyErr_Format(PyExc_ValueError, "W must have 2 to %d columns", MAX_N);
        goto fail_w;
    }
    if (get_mat(args[2], &G, -1, -1, 1, 0, "G") < 0)
        goto fail_w;
    Py_ssize_t N = G.cols / m;
    Py_ssize_t n_out = N > 0 ? G.rows / N : 0;
    if (N < 1 || G.cols != m * N || n_out < 1 || n_out > n || G.rows != n_out * N) {
        PyErr_Format(PyExc_ValueError, "G must be (n_out N) x (m N) with m = %zd and "
                     "n_out <= %zd, got %zd x %zd", m, n, G.rows, G.cols);
        goto fail_g;
    }
    if (get_mat(args[3], &f, n_out * N, 1, 1, 1, "f") < 0)
        goto fail_g;
    if (want_h && get_mat(args[4], &H, n_out * N, n, 1, 0, "H") < 0)
        goto fail_f;
    double P[MAX_N * MAX_N], T[MAX_N * MAX_N], Tn[MAX_N * MAX_N], acc[MAX_N];
    Py_ssize_t w = m + 1, gc = G.cols;
    double *g = out_ptr(&G), *fo = out_ptr(&f);
    copy_in(&Phi, P);
    copy_in(&W, T);                                     /* T = Phi^j W, j = 0 */
    memset(g, 0, sizeof(double) * G.rows * gc);
    for (Py_ssize_t r = 0; r < n_out; r++)
        acc[r] = 0.0;
    for (Py_ssize_t j = 0; j < N; j++) {
        for (Py_ssize_t r = 0; r < n_out; r++) {
            const double *tr = T + r * w;
            for (Py_ssize_t i = j; i < N; i++) {       /* block (i, i - j) */
                double *gr = g + (i * n_out + r) * gc + (i - j) * m;
                for (Py_ssize_t b = 0; b < m; b++)
                    gr[b] = tr[b];
            }
            acc[r] += tr[m];
            fo[j * n_out + r] = acc[r];
        }
        if (j + 1 < N) {
            matmul(P, T, Tn, n, n, w);
            memcpy(T, Tn, sizeof(double) * n * w);
        }
    }
    if (want_h) {
        double *h = out_ptr(&H), Q[MAX_N * MAX_N], Qn[MAX_N * MAX_N];
        memcpy(Q, P, sizeof(double) * n * n);           /* Phi^(i+1), i = 0 */
        for (Py_ssize_t i = 0; i < N; i++) {
            memcpy(h + i * n_out * n, Q, sizeof(double) * n_out * n);
            if (i + 1 < N) {
                matmul(P, Q, Qn, n, n, n);
                memcpy(Q, Qn, sizeof(double) * n * n);
            }
        }
        release(&H);
    }
    release(&f);
    release(&G);
    release(&W);
    release(&Phi);
    Py_RETURN_NONE;
fail_f:
    release(&f);
fail_g:
    release(&G);
fail_w:
    release(&W);
    release(&Phi);
    return NULL;
}

/* -------------------------------------------------------------------- dual */
PyDoc_STRVAR(dual_doc,
"dual(G, lam, R, GZ) -> int\n\n"
"The dual form of eq. (7) (GPC._closed_form, GPC.prepare): K = G G^T + lam I\n"
"(r x r, G r x c), its Cholesky factor, Z = K^-1 R for R (r, k) (or (r,)),\n"
"written over R, and GZ (c, k) (or (c,)) = G^T Z. Returns 0, or i > 0 when\n"
"K is not positive definite at pivot i (as LAPACK's dposv); then R and GZ are\n"
"left as they were. G's rows are taken up to their last non-zero entry (G of\n"
"eq. (5) is block lower triangular).");

static PyObject *
gpc_dual(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 4) {
        PyErr_SetString(PyExc_TypeError, "dual(G, lam, R, GZ)");
        return NULL;
    }
    double lam = PyFloat_AsDouble(args[1]);
    if (lam == -1.0 && PyErr_Occurred())
        return NULL;
    if (!isfinite(lam) || lam < 0.0) {
        PyErr_Format(PyExc_ValueError, "lam must be finite and >= 0, got %R", args[1]);
        return NULL;
    }
    Mat G, R, GZ;
    if (get_mat(args[0], &G, -1, -1, 0, 0, "G") < 0)
        return NULL;
    Py_ssize_t r = G.rows, c = G.cols;
    if (r < 1 || c < 1 || r > 256 || c > 256) {
        PyErr_SetString(PyExc_ValueError, "G must be at most 256 x 256");
        goto fail_g;
    }
    if (get_mat(args[2], &R, r, -1, 1, 1, "R") < 0)
        goto fail_g;
    Py_ssize_t k = R.cols;
    if (k > 32) {
        PyErr_SetString(PyExc_ValueError, "R may have at most 32 columns");
        goto fail_r;
    }
    if (get_mat(args[3], &GZ, c, k, 1, 1, "GZ") < 0)
        goto fail_r;
    if (R.view.ndim != GZ.view.ndim) {
        PyErr_SetString(PyExc_ValueError, "R and GZ must both be 1- or both 2-dimensional");
        goto fail_gz;
    }
    double *Gd = PyMem_Malloc(sizeof(double) * (r * c + r * r + r * k));
    if (Gd == NULL) {
        PyErr_NoMemory();
        goto fail_gz;
    }
    double *L = Gd + r * c, *Z = L + r * r;
    Py_ssize_t last[256];
    copy_in(&G, Gd);
    for (Py_ssize_t i = 0; i < r; i++) {
        Py_ssize_t e = c;
        while (e > 0 && Gd[i * c + e - 1] == 0.0)
            e--;
        last[i] = e;                                    /* row i's entries: 0 .. e-1 */
    }
    /* The lower triangle of K = G G^T + lam I, then its Cholesky factor in place. */
    for (Py_ssize_t i = 0; i < r; i++) {
        const double *gi = Gd + i * c;
        for (Py_ssize_t j = 0; j <= i; j++) {
            const double *gj = Gd + j * c;
            Py_ssize_t e = last[i] < last[j] ? last[i] : last[j];
            L[i * r + j] = dot(gi, gj, e);
        }
        L[i * r + i] += lam;
    }
    Py_ssize_t fail = 0;
    for (Py_ssize_t j = 0; j < r && !fail; j++) {
        double d = L[j * r + j] - dot(L + j * r, L + j * r, j);
        if (!(d > 0.0) || !isfinite(d)) {
            fail = j + 1;
            break;
        }
        d = sqrt(d);
        L[j * r + j] = d;
        for (Py_ssize_t i = j + 1; i < r; i++) {
            L[i * r + j] = (L[i * r + j] - dot(L + i * r, L + j * r, j)) / d;
        }
    }
    if (!fail) {
        copy_in(&R, Z);
        for (Py_ssize_t i = 0; i < r; i++) {          /* L y = R */
            double *zi = Z + i * k;
            for (Py_ssize_t l = 0; l < i; l++) {
                double a = L[i * r + l];
                const double *zl = Z + l * k;
                for (Py_ssize_t q = 0; q < k; q++)
                    zi[q] -= a * zl[q];
            }
            for (Py_ssize_t q = 0; q < k; q++)
                zi[q] /= L[i * r + i];
        }
        for (Py_ssize_t i = r - 1; i >= 0; i--) {     /* L^T Z = y */
            double *zi = Z + i * k;
            for (Py_ssize_t l = i + 1; l < r; l++) {
                double a = L[l * r + i];
                const double *zl = Z + l * k;
                for (Py_ssize_t q = 0; q < k; q++)
                    zi[q] -= a * zl[q];
            }
            for (Py_ssize_t q = 0; q < k; q++)
                zi[q] /= L[i * r + i];
        }
        double *gz = out_ptr(&GZ);
        memset(gz, 0, sizeof(double) * c * k);
        for (Py_ssize_t i = 0; i < r; i++) {          /* GZ = G^T Z, row i of G at a time */
            const double *gi = Gd + i * c, *zi = Z + i * k;
            for (Py_ssize_t l = 0; l < last[i]; l++) {
                double a = gi[l];
                double *gzl = gz + l * k;
                for (Py_ssize_t q = 0; q < k; q++)
                    gzl[q] += a * zi[q];
            }
        }
        memcpy(out_ptr(&R), Z, sizeof(double) * r * k);
    }
    PyMem_Free(Gd);
    release(&GZ);
    release(&R);
    release(&G);
    return PyLong_FromSsize_t(fail);
fail_gz:
    release(&GZ);
fail_r:
    release(&R);
fail_g:
    release(&G);
    return NULL;
}

/* --------------------------------------------------------------- prepared */
PyDoc_STRVAR(prepared_doc,
"prepared(X, Xp, dp, dv, U0, M, lo_tol, hi_tol, lo, hi, lim) -> (u, saturated, z0) or None\n\n"
"GPC._prepared_step's arithmetic: z0 = X - Xp (6,), None unless |z0[:3]| <= dp and\n"
"|z0[3:]| <= dv (NaN: None); U = U0 - M z0 (M (c, 6)); None when U leaves\n"
"[lo_tol, hi_tol] (c,) anywhere; u = U[:m] clipped to [lo[:m], hi[:m]], m = len(lim),\n"
"None when not finite; saturated: any |u_i| >= lim_i. u and z0 as lists of floats.");

static PyObject *
gpc_prepared(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 11) {
        PyErr_SetString(PyExc_TypeError,
                        "prepared(X, Xp, dp, dv, U0, M, lo_tol, hi_tol, lo, hi, lim)");
        return NULL;
    }
    double dp = PyFloat_AsDouble(args[2]), dv = PyFloat_AsDouble(args[3]);
    if ((dp == -1.0 || dv == -1.0) && PyErr_Occurred())
        return NULL;
    Mat X, Xp, U0, M, lot, hit, lo, hi, lim;
    Mat *all[9] = {&X, &Xp, &U0, &M, &lot, &hit, &lo, &hi, &lim};
    for (int i = 0; i < 9; i++)
        all[i]->held = 0;
    PyObject *result = NULL;
    if (get_mat(args[0], &X, 6, 1, 0, 1, "X") < 0 || get_mat(args[1], &Xp, 6, 1, 0, 1, "Xp") < 0
        || get_mat(args[4], &U0, -1, 1, 0, 1, "U0") < 0)
        goto done;
    Py_ssize_t c = U0.rows;
    if (get_mat(args[5], &M, c, 6, 0, 0, "M") < 0
        || get_mat(args[6], &lot, c, 1, 0, 1, "lo_tol") < 0
        || get_mat(args[7], &hit, c, 1, 0, 1, "hi_tol") < 0
        || get_mat(args[10], &lim, -1, 1, 0, 1, "lim") < 0)
        goto done;
    Py_ssize_t m = lim.rows;
    if (m < 1 || m > c || m > MAX_N) {
        PyErr_Format(PyExc_ValueError, "lim must have 1 to %zd entries", c < MAX_N ? c : MAX_N);
        goto done;
    }
    if (get_mat(args[8], &lo, c, 1, 0, 1, "lo") < 0 || get_mat(args[9], &hi, c, 1, 0, 1, "hi") < 0)
        goto done;
    double z[6], u[MAX_N];
    for (int i = 0; i < 6; i++) {
        z[i] = at(&X, i, 0) - at(&Xp, i, 0);
        if (!(fabs(z[i]) <= (i < 3 ? dp : dv))) {
            result = Py_None;
            goto done;
        }
    }
    for (Py_ssize_t i = 0; i < c; i++) {
        double v = at(&U0, i, 0);
        for (int j = 0; j < 6; j++)
            v -= at(&M, i, j) * z[j];
        if (v < at(&lot, i, 0) || v > at(&hit, i, 0)) {
            result = Py_None;                           /* the QP: the full step */
            goto done;
        }
        if (i < m) {
            double l = at(&lo, i, 0), h = at(&hi, i, 0);
            v = v < l ? l : v;                          /* as np.maximum, np.minimum */
            v = v > h ? h : v;
            if (!isfinite(v)) {
                result = Py_None;
                goto done;
            }
            u[i] = v;
        }
    }
    int sat = 0;
    for (Py_ssize_t i = 0; i < m; i++)
        sat |= fabs(u[i]) >= at(&lim, i, 0);
    PyObject *ul = PyList_New(m), *zl = PyList_New(6);
    if (ul == NULL || zl == NULL) {
        Py_XDECREF(ul);
        Py_XDECREF(zl);
        goto done;
    }
    for (Py_ssize_t i = 0; i < m + 6; i++) {
        PyObject *v = PyFloat_FromDouble(i < m ? u[i] : z[i - m]);
        if (v == NULL) {
            Py_DECREF(ul);
            Py_DECREF(zl);
            goto done;
        }
        if (i < m)
            PyList_SET_ITEM(ul, i, v);
        else
            PyList_SET_ITEM(zl, i - m, v);
    }
    result = Py_BuildValue("(NON)", ul, sat ? Py_True : Py_False, zl);
done:
    for (int i = 0; i < 9; i++)
        release(all[i]);
    if (result == Py_None)
        Py_INCREF(result);
    return result;
}

static PyMethodDef gpc_methods[] = {
    {"taylor", (PyCFunction)(void (*)(void))gpc_taylor, METH_FASTCALL, taylor_doc},
    {"predict", (PyCFunction)(void (*)(void))gpc_predict, METH_FASTCALL, predict_doc},
    {"dual", (PyCFunction)(void (*)(void))gpc_dual, METH_FASTCALL, dual_doc},
    {"prepared", (PyCFunction)(void (*)(void))gpc_prepared, METH_FASTCALL, prepared_doc},
    {NULL, NULL, 0, NULL}
};

static struct PyModuleDef gpc_module = {
    PyModuleDef_HEAD_INIT, "_gpc",
    "GPC's small dense linear algebra in C (optional; agrees with the numpy path to "
    "round-off).",
    -1, gpc_methods, NULL, NULL, NULL, NULL
};

PyMODINIT_FUNC
PyInit__gpc(void)
{
    return PyModule_Create(&gpc_module);
}
