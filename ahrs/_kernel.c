/* The EKF's dense covariance arithmetic in C: the compiled twin of ahrs/kernel.py.
 *
 * ahrs/kernel.py holds the reference (numpy) implementation of each function here and
 * says what it computes; this file computes the same, in the same order of operations
 * where it matters (the Joseph update's symmetrisation, the temperature terms after the
 * attitude block), on C-contiguous float64 buffers, in place. The state layout (where
 * the attitude, gyro-bias, hard-iron and temperature-slope blocks start, and the state
 * size) is handed over once by set_layout() from ahrs.index.IDX: no index is written
 * here. tests/test_ahrs_kernel.py checks both implementations against each other.
 *
 * Built by the package's normal install (setup.py, an optional extension): where it
 * cannot be built, ahrs/kernel.py uses its numpy reference.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <string.h>

#define MAXDIM 32 /* the largest state the stack buffers hold */

static int g_dim = 0, g_att = 0, g_gyro = 0, g_hard = 0, g_soft = 0, g_dip = 0, g_tempco = 0;
static int g_sym6[6][2]; /* the (row, column) of D each soft-iron state is, calib.model.SYM6_INDEX */
static PyObject *g_singular = NULL; /* the exception class of a singular S (numpy's LinAlgError) */

/* A C-contiguous float64 buffer of exactly n elements (n < 0: any length, returned in *n_out). */
static int get_f64(PyObject *obj, Py_buffer *view, int writable, Py_ssize_t n, Py_ssize_t *n_out, const char *name)
{
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, view, flags) != 0) {
        PyErr_Format(PyExc_TypeError, "%s: a C-contiguous%s float64 array is needed", name,
                     writable ? " writable" : "");
        return -1;
    }
    if (view->itemsize != 8 || view->format == NULL || strcmp(view->format, "d") != 0) {
        PyBuffer_Release(view);
        PyErr_Format(PyExc_TypeError, "%s: float64 expected", name);
        return -1;
    }
    Py_ssize_t len = view->len / 8;
    if (n >= 0 && len != n) {
        PyBuffer_Release(view);
        PyErr_Format(PyExc_ValueError, "%s: %zd elements expected, got %zd", name, n, len);
        return -1;
    }
    if (n_out) *n_out = len;
    return 0;
}

/* In a function with ``Py_buffer b[]``, ``int held`` and a ``done:`` label that releases
 * b[0..held): take the next buffer or jump to done with the error set. */
#define TAKE(obj, wr, len, lenout, nm) \
    do { if (get_f64((obj), &b[held], (wr), (len), (lenout), (nm))) goto done; held++; } while (0)

static int layout_ready(void)
{
    if (g_dim <= 0) {
        PyErr_SetString(PyExc_RuntimeError, "ahrs._kernel: set_layout() was not called");
        return 0;
    }
    return 1;
}

static PyObject *set_layout(PyObject *self, PyObject *args)
{
    int dim, att, gyro, hard, soft, dip, tempco, p[12];
    PyObject *singular;
    if (!PyArg_ParseTuple(args, "iiiiiii(iiiiiiiiiiii)O", &dim, &att, &gyro, &hard, &soft, &dip, &tempco, &p[0], &p[1],
                          &p[2], &p[3], &p[4], &p[5], &p[6], &p[7], &p[8], &p[9], &p[10], &p[11], &singular))
        return NULL;
    if (!PyExceptionClass_Check(singular)) {
        PyErr_SetString(PyExc_TypeError, "the last argument must be an exception class");
        return NULL;
    }
    if (dim <= 0 || dim > MAXDIM) {
        PyErr_Format(PyExc_ValueError, "state size %d outside 1..%d", dim, MAXDIM);
        return NULL;
    }
    const int starts[6] = {att, gyro, hard, soft, dip, tempco}, sizes[6] = {3, 3, 3, 6, 1, 3};
    for (int i = 0; i < 6; i++) {
        if (starts[i] < 0 || starts[i] + sizes[i] > dim) {
            PyErr_Format(PyExc_ValueError, "a block of %d starting at %d does not fit a state of %d", sizes[i],
                         starts[i], dim);
            return NULL;
        }
    }
    for (int i = 0; i < 12; i++) {
        if (p[i] < 0 || p[i] > 2) {
            PyErr_SetString(PyExc_ValueError, "soft-iron entries index a 3x3 matrix");
            return NULL;
        }
    }
    g_dim = dim, g_att = att, g_gyro = gyro, g_hard = hard, g_soft = soft, g_dip = dip, g_tempco = tempco;
    for (int e = 0; e < 6; e++) g_sym6[e][0] = p[2 * e], g_sym6[e][1] = p[2 * e + 1];
    Py_INCREF(singular);
    Py_XSETREF(g_singular, singular);
    Py_RETURN_NONE;
}

/* predict_cov(P, wdt, dt, dT, qd, k): see ahrs.kernel.predict_cov_py. */
static PyObject *predict_cov(PyObject *self, PyObject *args)
{
    PyObject *oP, *ow, *oq;
    double dt, dT, k;
    if (!PyArg_ParseTuple(args, "OOddOd", &oP, &ow, &dt, &dT, &oq, &k)) return NULL;
    if (!layout_ready()) return NULL;
    const int n = g_dim, a = g_att, g = g_gyro;
    Py_buffer bP, bw, bq;
    if (get_f64(oP, &bP, 1, (Py_ssize_t)n * n, NULL, "P")) return NULL;
    if (get_f64(ow, &bw, 0, 3, NULL, "wdt")) { PyBuffer_Release(&bP); return NULL; }
    if (get_f64(oq, &bq, 0, n, NULL, "qd")) { PyBuffer_Release(&bP); PyBuffer_Release(&bw); return NULL; }
    double *P = (double *)bP.buf;
    const double *w = (const double *)bw.buf, *qd = (const double *)bq.buf;
    /* Ftt = I - [w]x */
    const double F[3][3] = {{1.0, w[2], -w[1]}, {-w[2], 1.0, w[0]}, {w[1], -w[0], 1.0}};
    double A[3][MAXDIM], Aa[3][3];
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < n; j++)
            A[i][j] = (F[i][0] * P[(a + 0) * n + j] + F[i][1] * P[(a + 1) * n + j] + F[i][2] * P[(a + 2) * n + j])
                      - dt * P[(g + i) * n + j];
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++)
            Aa[i][j] = (A[i][a + 0] * F[j][0] + A[i][a + 1] * F[j][1] + A[i][a + 2] * F[j][2]) - dt * A[i][g + j];
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < n; j++) {
            P[(a + i) * n + j] = A[i][j];
            P[j * n + (a + i)] = A[i][j];
        }
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) P[(a + i) * n + (a + j)] = Aa[i][j];
    if (dT != 0.0) {
        const int h = g_hard, kk = g_tempco;
        for (int i = 0; i < 3; i++)
            for (int j = 0; j < n; j++) P[(h + i) * n + j] += dT * P[(kk + i) * n + j];
        for (int j = 0; j < n; j++)
            for (int i = 0; i < 3; i++) P[j * n + (h + i)] += dT * P[j * n + (kk + i)];
    }
    for (int i = 0; i < n; i++) P[i * n + i] += qd[i] * dt;
    if (k > 0.0 && dt > 0.0) {
        const double extra = (k * k) * (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]) / dt;
        for (int i = 0; i < 3; i++) P[(a + i) * n + (a + i)] += extra;
    }
    PyBuffer_Release(&bP), PyBuffer_Release(&bw), PyBuffer_Release(&bq);
    Py_RETURN_NONE;
}

/* innovation(P, H, Rd, PHT, S): see ahrs.kernel.innovation_py (PHT and S are outputs). */
static PyObject *innovation(PyObject *self, PyObject *args)
{
    PyObject *oP, *oH, *oR, *oPHT, *oS;
    if (!PyArg_ParseTuple(args, "OOOOO", &oP, &oH, &oR, &oPHT, &oS)) return NULL;
    if (!layout_ready()) return NULL;
    const int n = g_dim;
    Py_buffer bP, bH, bR, bPHT, bS;
    Py_ssize_t m;
    if (get_f64(oR, &bR, 0, -1, &m, "Rd")) return NULL;
    if (m < 1 || m > MAXDIM) { PyBuffer_Release(&bR); PyErr_SetString(PyExc_ValueError, "Rd: 1..32 rows"); return NULL; }
    if (get_f64(oP, &bP, 0, (Py_ssize_t)n * n, NULL, "P")) { PyBuffer_Release(&bR); return NULL; }
    if (get_f64(oH, &bH, 0, m * n, NULL, "H")) { PyBuffer_Release(&bR); PyBuffer_Release(&bP); return NULL; }
    if (get_f64(oPHT, &bPHT, 1, m * n, NULL, "PHT")) {
        PyBuffer_Release(&bR), PyBuffer_Release(&bP), PyBuffer_Release(&bH);
        return NULL;
    }
    if (get_f64(oS, &bS, 1, m * m, NULL, "S")) {
        PyBuffer_Release(&bR), PyBuffer_Release(&bP), PyBuffer_Release(&bH), PyBuffer_Release(&bPHT);
        return NULL;
    }
    const double *P = (const double *)bP.buf, *H = (const double *)bH.buf, *Rd = (const double *)bR.buf;
    double *PHT = (double *)bPHT.buf, *S = (double *)bS.buf;
    for (int i = 0; i < n; i++)
        for (int j = 0; j < m; j++) {
            double s = 0.0;
            for (int l = 0; l < n; l++) s += P[i * n + l] * H[j * n + l];
            PHT[i * m + j] = s;
        }
    for (int i = 0; i < m; i++)
        for (int j = 0; j < m; j++) {
            double s = 0.0;
            for (int l = 0; l < n; l++) s += H[i * n + l] * PHT[l * m + j];
            S[i * m + j] = s;
        }
    for (int i = 0; i < m; i++) S[i * m + i] += Rd[i];
    PyBuffer_Release(&bR), PyBuffer_Release(&bP), PyBuffer_Release(&bH), PyBuffer_Release(&bPHT), PyBuffer_Release(&bS);
    Py_RETURN_NONE;
}

/* The inverse of the m x m S by Gauss-Jordan elimination with partial pivoting; 0 when singular. */
static int invert(const double *S, int m, double *SI)
{
    double W[MAXDIM][2 * MAXDIM];
    for (int i = 0; i < m; i++)
        for (int j = 0; j < m; j++) {
            W[i][j] = S[i * m + j];
            W[i][m + j] = (i == j) ? 1.0 : 0.0;
        }
    for (int c = 0; c < m; c++) {
        int p = c;
        double best = fabs(W[c][c]);
        for (int r = c + 1; r < m; r++)
            if (fabs(W[r][c]) > best) best = fabs(W[r][c]), p = r;
        if (!(best > 0.0) || !isfinite(best)) return 0;
        if (p != c)
            for (int j = 0; j < 2 * m; j++) {
                double t = W[c][j];
                W[c][j] = W[p][j], W[p][j] = t;
            }
        const double inv = 1.0 / W[c][c];
        for (int j = 0; j < 2 * m; j++) W[c][j] *= inv;
        for (int r = 0; r < m; r++) {
            if (r == c) continue;
            const double f = W[r][c];
            if (f != 0.0)
                for (int j = 0; j < 2 * m; j++) W[r][j] -= f * W[c][j];
        }
    }
    for (int i = 0; i < m; i++)
        for (int j = 0; j < m; j++) SI[i * m + j] = W[i][m + j];
    return 1;
}

/* joseph_update(P, PHT, S, y, mask or None, tilt_rows, down or None, x, SI, K) -> nis:
 * see ahrs.kernel.joseph_update_py (x, SI, K are outputs; P is updated in place). */
static PyObject *joseph_update(PyObject *self, PyObject *args)
{
    PyObject *oP, *oPHT, *oS, *oy, *omask, *odown, *ox, *oSI, *oK;
    int tilt;
    if (!PyArg_ParseTuple(args, "OOOOOiOOOO", &oP, &oPHT, &oS, &oy, &omask, &tilt, &odown, &ox, &oSI, &oK))
        return NULL;
    if (!layout_ready()) return NULL;
    const int n = g_dim, a = g_att;
    Py_buffer b[10];
    int held = 0;
    Py_ssize_t m;
    PyObject *result = NULL;
    TAKE(oy, 0, -1, &m, "y");
    if (m < 1 || m > MAXDIM) { PyErr_SetString(PyExc_ValueError, "y: 1..32 rows"); goto done; }
    if (tilt < 0 || tilt > m) { PyErr_SetString(PyExc_ValueError, "tilt_rows outside 0..rows"); goto done; }
    const double *y = (const double *)b[held - 1].buf;
    TAKE(oP, 1, (Py_ssize_t)n * n, NULL, "P");
    double *P = (double *)b[held - 1].buf;
    TAKE(oPHT, 0, m * n, NULL, "PHT");
    const double *PHT = (const double *)b[held - 1].buf;
    TAKE(oS, 0, m * m, NULL, "S");
    const double *S = (const double *)b[held - 1].buf;
    const double *mask = NULL, *down = NULL;
    if (omask != Py_None) {
        TAKE(omask, 0, n, NULL, "mask");
        mask = (const double *)b[held - 1].buf;
    }
    if (tilt) {
        if (odown == Py_None) { PyErr_SetString(PyExc_ValueError, "tilt_rows needs down_body"); goto done; }
        TAKE(odown, 0, 3, NULL, "down_body");
        down = (const double *)b[held - 1].buf;
    }
    TAKE(ox, 1, n, NULL, "x");
    double *x = (double *)b[held - 1].buf;
    TAKE(oSI, 1, m * m, NULL, "SI");
    double *SI = (double *)b[held - 1].buf;
    TAKE(oK, 1, m * n, NULL, "K");
    double *K = (double *)b[held - 1].buf;
    if (!invert(S, (int)m, SI)) {
        PyErr_SetString(g_singular, "singular innovation covariance");
        goto done;
    }
    /* K = PHT SI, masked rows, the tilt-only columns' attitude gain projected off down */
    for (int i = 0; i < n; i++)
        for (int j = 0; j < m; j++) {
            double s = 0.0;
            for (int l = 0; l < m; l++) s += PHT[i * m + l] * SI[l * m + j];
            K[i * m + j] = s;
        }
    if (mask)
        for (int i = 0; i < n; i++)
            for (int j = 0; j < m; j++) K[i * m + j] *= mask[i];
    for (int j = 0; j < tilt; j++) {
        const double d = down[0] * K[(a + 0) * m + j] + down[1] * K[(a + 1) * m + j] + down[2] * K[(a + 2) * m + j];
        for (int i = 0; i < 3; i++) K[(a + i) * m + j] -= down[i] * d;
    }
    for (int i = 0; i < n; i++) {
        double s = 0.0;
        for (int j = 0; j < m; j++) s += K[i * m + j] * y[j];
        x[i] = s;
    }
    /* P - K PHT^T - PHT K^T + (K S) K^T, then symmetrised */
    double KPHt[MAXDIM][MAXDIM], KS[MAXDIM][MAXDIM], Pn[MAXDIM][MAXDIM];
    for (int i = 0; i < n; i++)
        for (int j = 0; j < n; j++) {
            double s = 0.0;
            for (int l = 0; l < m; l++) s += K[i * m + l] * PHT[j * m + l];
            KPHt[i][j] = s;
        }
    for (int i = 0; i < n; i++)
        for (int j = 0; j < m; j++) {
            double s = 0.0;
            for (int l = 0; l < m; l++) s += K[i * m + l] * S[l * m + j];
            KS[i][j] = s;
        }
    for (int i = 0; i < n; i++)
        for (int j = 0; j < n; j++) {
            double s = 0.0;
            for (int l = 0; l < m; l++) s += KS[i][l] * K[j * m + l];
            Pn[i][j] = ((P[i * n + j] - KPHt[i][j]) - KPHt[j][i]) + s;
        }
    for (int i = 0; i < n; i++)
        for (int j = 0; j < n; j++) P[i * n + j] = 0.5 * (Pn[i][j] + Pn[j][i]);
    {
        double nis = 0.0;
        for (int j = 0; j < m; j++) {
            double v = 0.0;
            for (int i = 0; i < m; i++) v += y[i] * SI[i * m + j];
            nis += v * y[j];
        }
        result = PyFloat_FromDouble(nis);
    }
done:
    for (int i = 0; i < held; i++) PyBuffer_Release(&b[i]);
    return result;
}

/* mag_rows(mag, Rt, D, b, strength, dip, tilt_coupling, H, y): see ahrs.kernel.mag_rows_py
 * (H: the 3 x dim rows, written whole; y: the 3 innovations). */
static PyObject *mag_rows(PyObject *self, PyObject *args)
{
    PyObject *omag, *oRt, *oD, *ob, *oH, *oy;
    double F, dip;
    int tilt;
    if (!PyArg_ParseTuple(args, "OOOOddpOO", &omag, &oRt, &oD, &ob, &F, &dip, &tilt, &oH, &oy)) return NULL;
    if (!layout_ready()) return NULL;
    const int n = g_dim;
    Py_buffer b[6];
    int held = 0;
    PyObject *result = NULL;
    TAKE(omag, 0, 3, NULL, "mag");
    TAKE(oRt, 0, 9, NULL, "Rt");
    TAKE(oD, 0, 9, NULL, "D");
    TAKE(ob, 0, 3, NULL, "b");
    TAKE(oH, 1, 3 * n, NULL, "H");
    TAKE(oy, 1, 3, NULL, "y");
    {
        const double *mag = (const double *)b[0].buf, *Rt = (const double *)b[1].buf, *D = (const double *)b[2].buf,
                     *hb = (const double *)b[3].buf;
        double *H = (double *)b[4].buf, *y = (double *)b[5].buf;
        const double sd = sin(dip), cd = cos(dip);
        const double mw0 = F * cd, mw2 = F * sd, dw0 = -F * sd, dw2 = F * cd;
        double mb[3], vd[3], Ha[3][3];
        for (int i = 0; i < 3; i++) {
            mb[i] = Rt[i * 3 + 0] * mw0 + Rt[i * 3 + 2] * mw2;
            vd[i] = Rt[i * 3 + 0] * dw0 + Rt[i * 3 + 2] * dw2;
        }
        const double Sk[3][3] = {{0.0, -mb[2], mb[1]}, {mb[2], 0.0, -mb[0]}, {-mb[1], mb[0], 0.0}};
        for (int i = 0; i < 3; i++)
            for (int j = 0; j < 3; j++)
                Ha[i][j] = D[i * 3 + 0] * Sk[0][j] + D[i * 3 + 1] * Sk[1][j] + D[i * 3 + 2] * Sk[2][j];
        if (!tilt) {
            const double d0 = Rt[2], d1 = Rt[5], d2 = Rt[8]; /* the world vertical in the body, Rt[:, 2] */
            for (int i = 0; i < 3; i++) {
                const double h = Ha[i][0] * d0 + Ha[i][1] * d1 + Ha[i][2] * d2;
                Ha[i][0] = h * d0, Ha[i][1] = h * d1, Ha[i][2] = h * d2;
            }
        }
        for (int i = 0; i < 3; i++) {
            double *row = H + i * n;
            for (int j = 0; j < 3; j++) {
                row[g_att + j] = Ha[i][j];
                row[g_hard + j] = (i == j) ? 1.0 : 0.0;
            }
            for (int e = 0; e < 6; e++) {
                const int r = g_sym6[e][0], c = g_sym6[e][1];
                row[g_soft + e] = (i == r) ? mb[c] : (i == c) ? mb[r] : 0.0;
            }
            row[g_dip] = D[i * 3 + 0] * vd[0] + D[i * 3 + 1] * vd[1] + D[i * 3 + 2] * vd[2];
            y[i] = mag[i] - ((D[i * 3 + 0] * mb[0] + D[i * 3 + 1] * mb[1] + D[i * 3 + 2] * mb[2]) + hb[i]);
        }
        Py_INCREF(Py_None);
        result = Py_None;
    }
done:
    for (int i = 0; i < held; i++) PyBuffer_Release(&b[i]);
    return result;
}

/* accel_rows(accel, Rt, gravity, H, y): see ahrs.kernel.accel_rows_py. */
static PyObject *accel_rows(PyObject *self, PyObject *args)
{
    PyObject *oa, *oRt, *oH, *oy;
    double g;
    if (!PyArg_ParseTuple(args, "OOdOO", &oa, &oRt, &g, &oH, &oy)) return NULL;
    if (!layout_ready()) return NULL;
    const int n = g_dim;
    Py_buffer b[4];
    int held = 0;
    PyObject *result = NULL;
    TAKE(oa, 0, 3, NULL, "accel");
    TAKE(oRt, 0, 9, NULL, "Rt");
    TAKE(oH, 1, 3 * n, NULL, "H");
    TAKE(oy, 1, 3, NULL, "y");
    {
        const double *acc = (const double *)b[0].buf, *Rt = (const double *)b[1].buf;
        double *H = (double *)b[2].buf, *y = (double *)b[3].buf;
        const double h[3] = {Rt[2] * (-g), Rt[5] * (-g), Rt[8] * (-g)};
        const double Sk[3][3] = {{0.0, -h[2], h[1]}, {h[2], 0.0, -h[0]}, {-h[1], h[0], 0.0}};
        for (int i = 0; i < 3; i++) {
            for (int j = 0; j < 3; j++) H[i * n + g_att + j] = Sk[i][j];
            y[i] = acc[i] - h[i];
        }
        Py_INCREF(Py_None);
        result = Py_None;
    }
done:
    for (int i = 0; i < held; i++) PyBuffer_Release(&b[i]);
    return result;
}

static PyMethodDef methods[] = {
    {"set_layout", set_layout, METH_VARARGS,
     "set_layout(dim, attitude, gyro_bias, hard_iron, soft_iron, field_dip, hard_iron_tempco, sym6_pairs, singular_error)"},
    {"mag_rows", mag_rows, METH_VARARGS, "mag_rows(mag, Rt, D, b, strength, dip, tilt_coupling, H, y): see ahrs.kernel"},
    {"accel_rows", accel_rows, METH_VARARGS, "accel_rows(accel, Rt, gravity, H, y): see ahrs.kernel"},
    {"predict_cov", predict_cov, METH_VARARGS, "predict_cov(P, wdt, dt, dT, qd, k): see ahrs.kernel"},
    {"innovation", innovation, METH_VARARGS, "innovation(P, H, Rd, PHT, S): see ahrs.kernel"},
    {"joseph_update", joseph_update, METH_VARARGS,
     "joseph_update(P, PHT, S, y, mask, tilt_rows, down, x, SI, K) -> nis: see ahrs.kernel"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_kernel", "The EKF's covariance arithmetic in C (ahrs/kernel.py).", -1, methods};

PyMODINIT_FUNC PyInit__kernel(void) { return PyModule_Create(&module); }
