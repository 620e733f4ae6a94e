/* The ROS 2 sink's two messages in C: the compiled twin of service/ros2_msgs.py's
 * ImuPacker._pack_full and MagPacker._pack_full, for RecordEncoder's per-sample path.
 *
 * Each function copies a template (the whole message as ros2_msgs.py packs it with struct,
 * the per-sample fields zero: encapsulation, frame id and constant covariances in place)
 * and writes the sample's fields at their offsets, with the same floating-point operations
 * as the Python packer (the frame change NED/FRD -> ENU/FLU, the sigma's squares as
 * products, gyro minus bias), so the Imu bytes are the same to the bit
 * (tests/test_ros2_encoder.py). The MagneticField's M = C (H - b) is three dot products
 * summed left to right; numpy's BLAS may round the last bit differently.
 *
 * Built by the package's normal install (setup.py, an optional extension): where it cannot
 * be built, ros2_msgs.py packs with struct. Little-endian hosts only (CDR_LE): on another,
 * this module refuses to build and the struct path runs.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <string.h>

#if !PY_LITTLE_ENDIAN
#error "service._cdr writes little-endian doubles with memcpy: the struct path serves other hosts"
#endif

/* n float64 values of a C-contiguous buffer into out[]; -1 with TypeError otherwise. */
static int take(PyObject *obj, double *out, Py_ssize_t n, const char *name)
{
    Py_buffer v;
    if (PyObject_GetBuffer(obj, &v, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) != 0) {
        PyErr_Format(PyExc_TypeError, "%s: a C-contiguous float64 array is needed", name);
        return -1;
    }
    int ok = v.itemsize == 8 && v.format != NULL && strcmp(v.format, "d") == 0 && v.len == n * 8;
    if (ok)
        memcpy(out, v.buf, (size_t)n * 8);
    PyBuffer_Release(&v);
    if (!ok) {
        PyErr_Format(PyExc_TypeError, "%s: %zd float64 values expected", name, n);
        return -1;
    }
    return 0;
}

/* A new bytes object: the template with the stamp written after the encapsulation. */
static PyObject *start(PyObject *tmpl, Py_ssize_t need, PyObject *sec_o, PyObject *nsec_o, char **p)
{
    if (!PyBytes_Check(tmpl) || PyBytes_GET_SIZE(tmpl) < need) {
        PyErr_SetString(PyExc_ValueError, "template: bytes of the message's length expected");
        return NULL;
    }
    long sec = PyLong_AsLong(sec_o);
    if (sec == -1 && PyErr_Occurred())
        return NULL;
    unsigned long nsec = PyLong_AsUnsignedLong(nsec_o);
    if (nsec == (unsigned long)-1 && PyErr_Occurred())
        return NULL;
    if (sec < INT32_MIN || sec > INT32_MAX || nsec > UINT32_MAX) {
        PyErr_SetString(PyExc_OverflowError, "stamp out of the message's int32 / uint32 range");
        return NULL;
    }
    Py_ssize_t n = PyBytes_GET_SIZE(tmpl);
    PyObject *out = PyBytes_FromStringAndSize(NULL, n);
    if (out == NULL)
        return NULL;
    char *b = PyBytes_AS_STRING(out);
    memcpy(b, PyBytes_AS_STRING(tmpl), (size_t)n);
    int32_t s32 = (int32_t)sec;
    uint32_t n32 = (uint32_t)nsec;
    memcpy(b + 4, &s32, 4);
    memcpy(b + 8, &n32, 4);
    *p = b;
    return out;
}

static void put(char *b, Py_ssize_t off, double v) { memcpy(b + off, &v, 8); }

/* The argument count, and args[1]: where the first per-sample field starts (after the
 * encapsulation and the stamp); -1 with the error set otherwise. */
static int head(PyObject *const *args, Py_ssize_t nargs, Py_ssize_t want, const char *name, Py_ssize_t *off)
{
    if (nargs != want) {
        PyErr_Format(PyExc_TypeError, "%s() takes %zd arguments", name, want);
        return -1;
    }
    *off = PyLong_AsSsize_t(args[1]);
    if (*off == -1 && PyErr_Occurred())
        return -1;
    if (*off < 12) {
        PyErr_Format(PyExc_ValueError, "%s(): the fields' offset %zd is inside the header and stamp", name, *off);
        return -1;
    }
    return 0;
}

/* imu(template, qoff, sec, nsec, q_wxyz, sigma_ned_deg, gyro, bias, accel) -> bytes */
static PyObject *imu(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Py_ssize_t qoff;
    if (head(args, nargs, 9, "imu", &qoff))
        return NULL;
    double q[4], sig[3], g[3], bias[3], a[3];
    if (take(args[4], q, 4, "q_wxyz") || take(args[5], sig, 3, "sigma_ned_deg") || take(args[6], g, 3, "gyro") ||
        take(args[7], bias, 3, "bias") || take(args[8], a, 3, "accel"))
        return NULL;
    char *b;
    PyObject *out = start(args[0], qoff + 296, args[2], args[3], &b);
    if (out == NULL)
        return NULL;
    const double S = 1.0 / sqrt(2.0), RAD = M_PI / 180.0;
    double w = q[0], x = q[1], y = q[2], z = q[3];
    double qw = (w + z) * S, qx = (x + y) * S, qy = (x - y) * S, qz = (w - z) * S;
    if (qw < 0.0) {
        qw = -qw; qx = -qx; qy = -qy; qz = -qz;
    }
    Py_ssize_t o = qoff;
    put(b, o, qx); put(b, o + 8, qy); put(b, o + 16, qz); put(b, o + 24, qw);
    /* the orientation covariance's diagonal, about east, north, down */
    double se = sig[1] * RAD, sn = sig[0] * RAD, sd = sig[2] * RAD;
    put(b, o + 32, se * se); put(b, o + 64, sn * sn); put(b, o + 96, sd * sd);
    double gx = g[0] - bias[0], gy = g[1] - bias[1], gz = g[2] - bias[2];
    put(b, o + 104, gx); put(b, o + 112, -gy); put(b, o + 120, -gz);
    put(b, o + 200, a[0]); put(b, o + 208, -a[1]); put(b, o + 216, -a[2]);
    return out;
}

/* mag(template, off, sec, nsec, C, H, b) -> bytes: M = C (H - b), FLU, tesla */
static PyObject *mag(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Py_ssize_t off;
    if (head(args, nargs, 7, "mag", &off))
        return NULL;
    double C[9], H[3], hb[3];
    if (take(args[4], C, 9, "C") || take(args[5], H, 3, "H") || take(args[6], hb, 3, "b"))
        return NULL;
    char *b;
    PyObject *out = start(args[0], off + 24, args[2], args[3], &b);
    if (out == NULL)
        return NULL;
    double d0 = H[0] - hb[0], d1 = H[1] - hb[1], d2 = H[2] - hb[2];
    double mx = C[0] * d0 + C[1] * d1 + C[2] * d2;
    double my = C[3] * d0 + C[4] * d1 + C[5] * d2;
    double mz = C[6] * d0 + C[7] * d1 + C[8] * d2;
    put(b, off, mx * 1e-6); put(b, off + 8, -my * 1e-6); put(b, off + 16, -mz * 1e-6);
    return out;
}

static PyMethodDef methods[] = {
    {"imu", (PyCFunction)(void (*)(void))imu, METH_FASTCALL,
     "imu(template, qoff, sec, nsec, q_wxyz, sigma_ned_deg, gyro, bias, accel) -> bytes: see service.ros2_msgs"},
    {"mag", (PyCFunction)(void (*)(void))mag, METH_FASTCALL,
     "mag(template, off, sec, nsec, C, H, b) -> bytes: see service.ros2_msgs"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_cdr", "The ROS 2 sink's messages in C (service/ros2_msgs.py).", -1, methods};

PyMODINIT_FUNC PyInit__cdr(void) { return PyModule_Create(&module); }
