/* vision._window_moments: the tracker's per-window measurement in one call (vision/tracking.py).
 *
 * window_moments(grey, x0, y0, side, threshold_fraction)
 *     -> (peak, background, threshold, m00, m10, m01, ring_weight)
 *
 * On the (side, side) window of the grey uint8 image whose top-left pixel is (x0, y0) [px]:
 *   peak        the largest grey level (float);
 *   background  b, the mean grey level of the window's outer ring of 8 h pixels, h = (side - 1) / 2
 *               (the ring's integer sum over 8 h, one division: float);
 *   threshold   t = floor(b + threshold_fraction (peak - b) + 0.5) (int, the grey level);
 *   m00, m10, m01, ring_weight
 *               the sums of the weights w = max(I - t, 0) times 1, the column, the row (window
 *               coordinates [px]), and of the weights on the outer ring (floats holding exact
 *               integers: the sums are accumulated in integers).
 * These are the numbers DotTracker._measure computes with five OpenCV calls; this module
 * makes them in two passes over the pixels, without the per-call costs.  The threshold's
 * arithmetic is the same IEEE double operations in the same order as the Python path's
 * (built with -ffp-contract=off: no fused multiply-add), so both paths give the same bits
 * (tests/test_tracking.py checks it).
 *
 * Raises TypeError on wrong arguments and ValueError for an image that is not 2-D uint8 with
 * contiguous rows, a side outside [3, 255] or a window leaving the image.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

/* largest window side [px]: the column sums of weights (<= 255 per pixel) fit in uint16 */
#define MAX_SIDE 255

static PyObject *
window_moments(PyObject *module, PyObject *const *args, Py_ssize_t nargs)
{
    (void)module;
    if (nargs != 5) {
        PyErr_Format(PyExc_TypeError, "window_moments(grey, x0, y0, side, threshold_fraction) takes 5 arguments, got %zd",
                     nargs);
        return NULL;
    }
    const Py_ssize_t x0 = PyLong_AsSsize_t(args[1]);
    const Py_ssize_t y0 = PyLong_AsSsize_t(args[2]);
    const Py_ssize_t side = PyLong_AsSsize_t(args[3]);
    const double fraction = PyFloat_AsDouble(args[4]);
    if (PyErr_Occurred())
        return NULL;
    Py_buffer view;
    if (PyObject_GetBuffer(args[0], &view, PyBUF_STRIDES | PyBUF_FORMAT) < 0)
        return NULL;
    PyObject *result = NULL;
    if (view.ndim != 2 || view.itemsize != 1 || (view.format != NULL && strcmp(view.format, "B") != 0)
        || view.strides[1] != 1) {
        PyErr_SetString(PyExc_ValueError, "window_moments needs a 2-D uint8 image with contiguous rows");
        goto done;
    }
    if (side < 3 || side > MAX_SIDE || side % 2 == 0) {
        PyErr_Format(PyExc_ValueError, "window side %zd px: an odd number in [3, %d]", side, MAX_SIDE);
        goto done;
    }
    if (x0 < 0 || y0 < 0 || x0 + side > view.shape[1] || y0 + side > view.shape[0]) {
        PyErr_Format(PyExc_ValueError, "window [%zd, %zd) x [%zd, %zd) leaves the %zdx%zd image", x0, x0 + side, y0,
                     y0 + side, view.shape[1], view.shape[0]);
        goto done;
    }
    const Py_ssize_t stride = view.strides[0];
    const uint8_t *const origin = (const uint8_t *)view.buf + y0 * stride + x0;

    /* pass 1: peak (column maxima, then theirs) and the outer ring's sum */
    uint8_t column_max[MAX_SIDE] = {0};
    uint64_t ring_sum = 0;
    for (Py_ssize_t r = 0; r < side; r++) {
        const uint8_t *row = origin + r * stride;
        for (Py_ssize_t c = 0; c < side; c++)
            column_max[c] = row[c] > column_max[c] ? row[c] : column_max[c];
        if (r == 0 || r == side - 1) {
            unsigned sum = 0;
            for (Py_ssize_t c = 0; c < side; c++)
                sum += row[c];
            ring_sum += sum;
        } else {
            ring_sum += (unsigned)row[0] + row[side - 1];
        }
    }
    unsigned peak = 0;
    for (Py_ssize_t c = 0; c < side; c++)
        peak = column_max[c] > peak ? column_max[c] : peak;
    const Py_ssize_t h = (side - 1) / 2;
    const double peak_f = (double)peak;
    const double background = (double)ring_sum / (double)(8 * h);
    const long threshold = (long)floor(background + fraction * (peak_f - background) + 0.5);

    /* pass 2: weights w = max(I - t, 0), summed per column (and times the row) */
    int64_t m00 = 0, m10 = 0, m01 = 0, ring_weight = 0;
    if (threshold < 255) { /* t >= 255: no weight (t <= peak <= 255; t >= 0 as b >= 0) */
        const uint8_t t = threshold < 0 ? 0 : (uint8_t)threshold;
        uint16_t column_weight[MAX_SIDE] = {0};
        uint32_t column_row_weight[MAX_SIDE] = {0};
        for (Py_ssize_t r = 0; r < side; r++) {
            const uint8_t *row = origin + r * stride;
            const uint32_t rr = (uint32_t)r;
            for (Py_ssize_t c = 0; c < side; c++) {
                const uint8_t p = row[c], above = p > t ? p : t; /* max, then subtract: vectorised */
                const uint8_t w = (uint8_t)(above - t);
                column_weight[c] += w;
                column_row_weight[c] += (uint32_t)w * rr;
            }
            if (r == 0 || r == side - 1) {
                unsigned sum = 0;
                for (Py_ssize_t c = 0; c < side; c++) {
                    const uint8_t p = row[c], above = p > t ? p : t;
                    sum += (unsigned)(above - t);
                }
                ring_weight += sum;
            } else {
                const uint8_t a = row[0], b = row[side - 1];
                ring_weight += (a > t ? a - t : 0) + (b > t ? b - t : 0);
            }
        }
        for (Py_ssize_t c = 0; c < side; c++) {
            m00 += column_weight[c];
            m10 += (int64_t)column_weight[c] * c;
            m01 += column_row_weight[c];
        }
    }
    result = Py_BuildValue("(ddldddd)", peak_f, background, threshold, (double)m00, (double)m10, (double)m01,
                           (double)ring_weight);
done:
    PyBuffer_Release(&view);
    return result;
}

static PyMethodDef window_moments_methods[] = {
    {"window_moments", (PyCFunction)(void (*)(void))window_moments, METH_FASTCALL,
     "window_moments(grey, x0, y0, side, threshold_fraction) -> (peak, background, threshold, m00, m10, m01, "
     "ring_weight): the tracker's measurement of one window (see the module's source)."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef window_moments_module = {
    PyModuleDef_HEAD_INIT, "vision._window_moments",
    "The tracker's per-window measurement in compiled code (vision/tracking.py).", -1, window_moments_methods,
};

PyMODINIT_FUNC
PyInit__window_moments(void)
{
    return PyModule_Create(&window_moments_module);
}
