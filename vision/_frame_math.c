/* vision._frame_math: the closed-form pose and the moment features of a frame, compiled.
 *
 * The fast paths of vision.pose.pnp_depths and vision.features.moment_features, kept for the
 * figure they move: the tracked frame (image -> s, L, target 50 us) and through it image ->
 * command (docs/benchmarks.md).  Their portable paths are the library call cv2.solvePnP (IPPE)
 * and the numpy formula of vision.features; tests/test_pose.py and tests/test_frame_math.py
 * compare each fast path with its portable path.
 *
 *   ippe(x0, x1, x2, x3, y0, y1, y2, y3, width, height)
 *       IPPE (Collins & Bartoli 2014, "Infinitesimal Plane-Based Pose Estimation", IJCV
 *       109(3)) in closed form on the four normalised points of the target's rectangle (dots
 *       (-W, -H), (W, -H), (W, H), (-W, H) [m], W, H its half width and height) and its width
 *       and height [m]: (Z0..Z3 [m] along the measured rays, R row by row (9), t (3) [m],
 *       squared reprojection error [normalised units^2]) as 17 floats;
 *   moment_terms(xs, ys, zs, i, j, area_ref, depth_ref, exact)
 *       the moment features and their interaction matrix (vision/features.py's docstring) on N
 *       (3..64) points given as lists of floats: (s (6), L row by row (36), a, Z_bar [m],
 *       1 / Z_bar [1/m], mu20, mu02, mu11, mu30, mu03, mu21, mu12) as 52 floats.
 *
 * Each returns None where there is no solution (a degenerate view or point set): the caller
 * then runs the portable path, which raises the specific error with its data (or solves what
 * this code does not cover).  Arguments of the wrong type raise TypeError.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>

#define MAX_POINTS 64

/* 1 - |c|^2 of a unit column c computed in floats is exact to a few eps (2.2e-16) */
static const double ROUNDING_FLOOR = 8.0 * 2.220446049250313e-16;

typedef struct {
    double depths[4], R[9], t[3], squared;
} Pose;

/* rows of the rotation R_a taking the unit vector along (ax, ay, az) to the z axis (the rotation
 * about their common normal; the half turn about x when it points along -z) */
static void
rotate_to_z(double ax, double ay, double az, double r[9])
{
    const double norm = sqrt(ax * ax + ay * ay + az * az);
    ax = ax / norm;
    ay = ay / norm;
    az = az / norm;
    if (fabs(1.0 + az) < 1e-7) {
        const double half_turn[9] = {1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, -1.0};
        memcpy(r, half_turn, sizeof half_turn);
        return;
    }
    const double d = 1.0 / (1.0 + az);
    r[0] = 1.0 - ax * ax * d;
    r[1] = -ax * ay * d;
    r[2] = -ax;
    r[3] = -ax * ay * d;
    r[4] = 1.0 - ay * ay * d;
    r[5] = -ay;
    r[6] = ax;
    r[7] = ay;
    r[8] = 1.0 - (ax * ax + ay * ay) * d;
}

/* the two rotations (rows) of IPPE: the camera-from-plane rotations whose first two columns,
 * seen through the ray (p, q, 1), give the homography's Jacobian J at the plane's origin up to
 * the scale gamma; 0 when degenerate */
static int
ippe_rotations(double j00, double j01, double j10, double j11, double p, double q, double rows_1[9], double rows_2[9])
{
    double a[9];
    rotate_to_z(p, q, 1.0, a);
    /* (r00, r10, r20), (r01, r11, r21), (r02, r12, r22) = R_a's rows: r = R_a^T */
    const double r00 = a[0], r10 = a[1], r20 = a[2], r01 = a[3], r11 = a[4], r21 = a[5], r02 = a[6], r12 = a[7],
                 r22 = a[8];
    const double b00 = r00 - p * r20, b01 = r01 - p * r21, b10 = r10 - q * r20, b11 = r11 - q * r21;
    const double inv_det = 1.0 / (b00 * b11 - b01 * b10);
    /* A = B^-1 J, and its largest singular value gamma */
    const double a00 = inv_det * (b11 * j00 - b01 * j10);
    const double a01 = inv_det * (b11 * j01 - b01 * j11);
    const double a10 = inv_det * (b00 * j10 - b10 * j00);
    const double a11 = inv_det * (b00 * j11 - b10 * j01);
    const double ata00 = a00 * a00 + a01 * a01, ata01 = a00 * a10 + a01 * a11, ata11 = a10 * a10 + a11 * a11;
    const double spread = ata00 - ata11;
    const double gamma = sqrt(0.5 * (ata00 + ata11 + sqrt(spread * spread + 4.0 * ata01 * ata01)));
    if (!(gamma > 1e-7))
        return 0;
    const double t00 = a00 / gamma, t01 = a01 / gamma, t10 = a10 / gamma, t11 = a11 / gamma;
    /* bottom row of the rotation: sqrt(1 - |column of R~|^2); a value under the rounding level of
     * that difference is rounding (a view parallel to the target: without this, sqrt(eps) tilts) */
    const double d0 = (1.0 - t00) * (1.0 + t00) - t10 * t10;
    const double d1 = (1.0 - t01) * (1.0 + t01) - t11 * t11;
    const double c0 = d0 > ROUNDING_FLOOR ? sqrt(d0) : 0.0;
    double c1 = d1 > ROUNDING_FLOOR ? sqrt(d1) : 0.0;
    if (-t00 * t01 - t10 * t11 < 0)
        c1 = -c1;
    const double cross = t00 * t11 - t01 * t10;
    const double k0 = c1 * t10 - c0 * t11, k1 = c0 * t01 - c1 * t00;
    /* R = R_v [[R~, k], [c, cross]] for (c, k) and (-c, -k): per row of R_v, the shared part u
     * and the part e whose sign differs */
    const double rv[3][3] = {{r00, r01, r02}, {r10, r11, r12}, {r20, r21, r22}};
    for (int row = 0; row < 3; row++) {
        const double ra = rv[row][0], rb = rv[row][1], rc = rv[row][2];
        const double u0 = t00 * ra + t10 * rb, u1 = t01 * ra + t11 * rb, u2 = k0 * ra + k1 * rb;
        const double e0 = c0 * rc, e1 = c1 * rc, e2 = cross * rc;
        rows_1[3 * row] = u0 + e0;
        rows_1[3 * row + 1] = u1 + e1;
        rows_1[3 * row + 2] = u2 + e2;
        rows_2[3 * row] = u0 - e0;
        rows_2[3 * row + 1] = u1 - e1;
        rows_2[3 * row + 2] = e2 - u2;
    }
    return 1;
}

/* IPPE on the four points (see ippe above); 0 where there is no solution */
static int
ippe_core(const double xs[4], const double ys[4], double width, double height, Pose *out)
{
    const double x0 = xs[0], x1 = xs[1], x2 = xs[2], x3 = xs[3], y0 = ys[0], y1 = ys[1], y2 = ys[2], y3 = ys[3];
    /* unit square (0,0), (1,0), (1,1), (0,1) -> the four points (Heckbert 1989):
     * H_sq = [[a, b, c], [d, e, f], [g, h, 1]] */
    const double sx = x0 - x1 + x2 - x3, sy = y0 - y1 + y2 - y3;
    const double dx1 = x1 - x2, dx2 = x3 - x2, dy1 = y1 - y2, dy2 = y3 - y2;
    const double den = dx1 * dy2 - dx2 * dy1;
    if (!(fabs(den) > 1e-15))
        return 0;
    const double g = (sx * dy2 - dx2 * sy) / den, h = (dx1 * sy - sx * dy1) / den;
    const double a = x1 - x0 + g * x1, b = x3 - x0 + h * x3, c = x0;
    const double d = y1 - y0 + g * y1, e = y3 - y0 + h * y3, f = y0;
    /* the target's plane (X, Y) [m] -> the square: u = X / width + 1/2, v = Y / height + 1/2 */
    const double iw = 1.0 / width, ih = 1.0 / height;
    const double w_centre = 0.5 * (g + h) + 1.0;
    if (!(w_centre > 0))
        return 0;
    const double k = 1.0 / w_centre;
    const double h00 = a * iw * k, h01 = b * ih * k, h02 = (0.5 * (a + b) + c) * k;
    const double h10 = d * iw * k, h11 = e * ih * k, h12 = (0.5 * (d + e) + f) * k;
    const double h20 = g * iw * k, h21 = h * ih * k;
    double rotations[2][9];
    if (!ippe_rotations(h00 - h20 * h02, h01 - h21 * h02, h10 - h20 * h12, h11 - h21 * h12, h02, h12, rotations[0],
                        rotations[1]))
        return 0;
    /* least-squares translation: the 3x3 normal equations of x_k (r3 . X_k + t_z) = r1 . X_k + t_x
     * (and y alike) over the points X_k = (X_k, Y_k, 0); their matrix [[n, 0, -sum x], [0, n,
     * -sum y], [-sum x, -sum y, sum q]] (q = x^2 + y^2) does not depend on R, their right-hand
     * side b = (r20 xX + r21 xY, r20 yX + r21 yY, r00 xX + r01 xY + r10 yX + r11 yY - r20 qX -
     * r21 qY) with xX = sum x_k X_k and so on (sum X_k = sum Y_k = 0) */
    const double W = 0.5 * width, H = 0.5 * height;
    const double q0 = x0 * x0 + y0 * y0, q1 = x1 * x1 + y1 * y1, q2 = x2 * x2 + y2 * y2, q3 = x3 * x3 + y3 * y3;
    const double xX = W * (x1 + x2 - x0 - x3), xY = H * (x2 + x3 - x0 - x1);
    const double yX = W * (y1 + y2 - y0 - y3), yY = H * (y2 + y3 - y0 - y1);
    const double qX = W * (q1 + q2 - q0 - q3), qY = H * (q2 + q3 - q0 - q1);
    const double s02 = -(x0 + x1 + x2 + x3), s12 = -(y0 + y1 + y2 + y3), s22 = q0 + q1 + q2 + q3;
    const double inv_det = 1.0 / (16.0 * s22 - 4.0 * s12 * s12 - 4.0 * s02 * s02);
    const double c00 = inv_det * (4.0 * s22 - s12 * s12), c01 = inv_det * s02 * s12, c02 = -4.0 * inv_det * s02;
    const double c11 = inv_det * (4.0 * s22 - s02 * s02), c12 = -4.0 * inv_det * s12, c22 = 16.0 * inv_det;
    int best = -1;
    double best_squared = 0.0, best_t[3] = {0.0, 0.0, 0.0};
    for (int n = 0; n < 2; n++) {
        const double *R = rotations[n];
        const double r00 = R[0], r01 = R[1], r10 = R[3], r11 = R[4], r20 = R[6], r21 = R[7];
        const double b0 = r20 * xX + r21 * xY, b1 = r20 * yX + r21 * yY;
        const double b2 = r00 * xX + r01 * xY + r10 * yX + r11 * yY - r20 * qX - r21 * qY;
        const double tx = c00 * b0 + c01 * b1 + c02 * b2;
        const double ty = c01 * b0 + c11 * b1 + c12 * b2;
        const double tz = c02 * b0 + c12 * b1 + c22 * b2;
        /* the dots in the camera frame, t -+ W r1 -+ H r2 in the model's order: their depths, and
         * the squared reprojection error when all are in front of the camera */
        const double az = W * r20, bz = H * r21;
        const double z0 = tz - az - bz, z1 = tz + az - bz, z2 = tz + az + bz, z3 = tz - az + bz;
        if (!(z0 > 0 && z1 > 0 && z2 > 0 && z3 > 0))
            continue;
        const double ax = W * r00, bx = H * r01, ay = W * r10, by = H * r11;
        const double e0 = (tx - ax - bx) / z0 - x0, e1 = (tx + ax - bx) / z1 - x1, e2 = (tx + ax + bx) / z2 - x2,
                     e3 = (tx - ax + bx) / z3 - x3;
        const double f0 = (ty - ay - by) / z0 - y0, f1 = (ty + ay - by) / z1 - y1, f2 = (ty + ay + by) / z2 - y2,
                     f3 = (ty - ay + by) / z3 - y3;
        const double squared = e0 * e0 + f0 * f0 + e1 * e1 + f1 * f1 + e2 * e2 + f2 * f2 + e3 * e3 + f3 * f3;
        if (best < 0 || squared < best_squared) {
            best = n;
            best_squared = squared;
            best_t[0] = tx;
            best_t[1] = ty;
            best_t[2] = tz;
        }
    }
    if (best < 0)
        return 0;
    /* depths where the measured rays meet the target plane n . P = n . t (n = R's third column) */
    const double *R = rotations[best];
    const double nx = R[2], ny = R[5], nz = R[8];
    const double dd = nx * best_t[0] + ny * best_t[1] + nz * best_t[2];
    const double depths[4] = {dd / (nx * x0 + ny * y0 + nz), dd / (nx * x1 + ny * y1 + nz),
                              dd / (nx * x2 + ny * y2 + nz), dd / (nx * x3 + ny * y3 + nz)};
    double sum = 0.0;
    for (int n = 0; n < 4; n++)
        sum += depths[n];
    if (!isfinite(sum + best_squared))
        return 0;
    double smallest = depths[0];
    for (int n = 1; n < 4; n++)
        smallest = depths[n] < smallest ? depths[n] : smallest;
    if (dd <= 0 || smallest <= 0)
        return 0;
    memcpy(out->depths, depths, sizeof depths);
    memcpy(out->R, R, sizeof out->R);
    memcpy(out->t, best_t, sizeof best_t);
    out->squared = best_squared;
    return 1;
}

/* the moment features on n checked points; out: s (6), L (36) = G @ [L_x; L_y] with G =
 * ds/d(x_1..N, y_1..N) (G itself is not formed), a, z_bar, inv_z_bar, the seven centred moments
 * (52 numbers); exact 0: L_x, L_y with the one depth Z_bar (the paper's method, before
 * vision.features' paper rows); 0 where a feature is undefined (DegenerateFeatures) */
static int
moment_core(Py_ssize_t n, const double *xs, const double *ys, const double *zs, Py_ssize_t i, Py_ssize_t j,
            double area_ref, double depth_ref, int exact, double out[52])
{
    double sum_x = 0.0, sum_y = 0.0;
    for (Py_ssize_t k = 0; k < n; k++)
        sum_x += xs[k];
    for (Py_ssize_t k = 0; k < n; k++)
        sum_y += ys[k];
    const double nd = (double)n;
    const double xg = sum_x / nd, yg = sum_y / nd;
    double mu20 = 0.0, mu02 = 0.0, mu11 = 0.0, mu30 = 0.0, mu03 = 0.0, mu21 = 0.0, mu12 = 0.0;
    for (Py_ssize_t k = 0; k < n; k++) {
        const double u = xs[k] - xg, v = ys[k] - yg;
        const double u2 = u * u, v2 = v * v;
        mu20 += u2;
        mu02 += v2;
        mu11 += u * v;
        mu30 += u2 * u;
        mu03 += v2 * v;
        mu21 += u2 * v;
        mu12 += u * v2;
    }
    const double a = mu20 + mu02;
    double largest = fabs(xs[0]);
    for (Py_ssize_t k = 0; k < n; k++)
        largest = fabs(xs[k]) > largest ? fabs(xs[k]) : largest;
    for (Py_ssize_t k = 0; k < n; k++)
        largest = fabs(ys[k]) > largest ? fabs(ys[k]) : largest;
    double scale2 = largest * largest;
    scale2 = 1e-300 > scale2 ? 1e-300 : scale2;
    if (!(a > 1e-18 * scale2))
        return 0;
    const double dx = xs[j] - xs[i], dy = ys[j] - ys[i];
    const double l2 = dx * dx + dy * dy;
    if (!(l2 > 0))
        return 0;
    const double alpha = atan2(dy, dx);
    const double a_n = depth_ref * sqrt(area_ref / a);
    const double c1 = mu20 - mu02, s1 = 2.0 * mu11;
    const double c2 = mu03 - 3.0 * mu21, s2 = mu30 - 3.0 * mu12;
    const double c3 = c1 * c1 - s1 * s1, s3 = 2.0 * c1 * s1;
    const double I1 = c1 * c1 + s1 * s1, I3 = a;
    if (!(I1 > 1e-12 * a * a))
        return 0;
    const double K = I1 * pow(I3, 1.5);
    const double sx = (c2 * c3 + s2 * s3) / K;
    const double sy = (s2 * c3 - c2 * s3) / K;

    /* partial derivatives of s_x (d*x) and s_y (d*y) w.r.t. (c1, s1, c2, s2, I3) */
    const double inv_n = 1.0 / nd;
    const double inv_k = 1.0 / K;
    const double dx1 = (2 * c1 * c2 + 2 * s1 * s2) * inv_k - sx * 2 * c1 / I1;
    const double dx2 = (-2 * s1 * c2 + 2 * c1 * s2) * inv_k - sx * 2 * s1 / I1;
    const double dx3 = c3 * inv_k, dx4 = s3 * inv_k, dx5 = -1.5 * sx / I3;
    const double dy1 = (2 * c1 * s2 - 2 * s1 * c2) * inv_k - sy * 2 * c1 / I1;
    const double dy2 = (-2 * s1 * s2 - 2 * c1 * c2) * inv_k - sy * 2 * s1 / I1;
    const double dy3 = -s3 * inv_k, dy4 = c3 * inv_k, dy5 = -1.5 * sy / I3;
    /* per point k, with q = p_x2 - p_y2 and r = p_xy (p_x2 = x~^2 - mu20 / N, p_y2, p_xy alike;
     * sum x~ = sum y~ = 0), the partials of (c1, s1, c2, s2, I3) are (2 x~, 2 y~, -6 r, 3 q, 2 x~)
     * w.r.t. x_k and (-2 y~, 2 x~, -3 q, -6 r, 2 y~) w.r.t. y_k; their combinations: */
    const double ax1 = 2.0 * (dx1 + dx5), ax2 = 2.0 * dx2, ax3 = -6.0 * dx3, ax4 = 3.0 * dx4;
    const double bx1 = 2.0 * (dx5 - dx1), bx3 = -3.0 * dx3, bx4 = -6.0 * dx4;
    const double ay1 = 2.0 * (dy1 + dy5), ay2 = 2.0 * dy2, ay3 = -6.0 * dy3, ay4 = 3.0 * dy4;
    const double by1 = 2.0 * (dy5 - dy1), by3 = -3.0 * dy3, by4 = -6.0 * dy4;
    const double m20 = mu20 * inv_n, m02 = mu02 * inv_n, m11 = mu11 * inv_n;
    const double k_an = -a_n / a; /* d a_n = -(a_n / 2a) d a, d a / d x_k = 2 x~_k */
    double inv_zs[MAX_POINTS];
    double sum_iz = 0.0;
    for (Py_ssize_t k = 0; k < n; k++) {
        inv_zs[k] = 1.0 / zs[k];
        sum_iz += inv_zs[k];
    }
    const double inv_z_bar = sum_iz / nd;
    const double z_bar = 1.0 / inv_z_bar;
    if (!exact)
        for (Py_ssize_t k = 0; k < n; k++)
            inv_zs[k] = inv_z_bar;
    /* L row by row without forming G: the row of a feature f whose gradient is (a_k, b_k) =
     * (df/dx_k, df/dy_k) is sum_k a_k L_x,k + b_k L_y,k, with L_x,k = (-iz, 0, x iz, x y,
     * -(1 + x^2), y) and L_y,k = (0, -iz, y iz, 1 + y^2, -x y, -x), iz = 1/Z_k:
     * (-sum a iz, -sum b iz, sum (a x + b y) iz, sum a x y + b (1 + y^2), -sum a (1 + x^2) + b x y,
     * sum a y - b x).  x_g, y_g: a = 1/N, b = 0 (and the reverse); alpha: only the diagonal's
     * ends; a_n: (a, b) = k_an (x~, y~), k_an factored out.  The last column is y_g, -x_g, -1
     * and 0 for a_n exactly (sum x~ = sum y~ = 0: the area does not change under a rotation
     * about the optical axis, alpha turns with it); s_x and s_y turn with it too: summed. */
    double s_iz = 0.0, s_xiz = 0.0, s_yiz = 0.0, s_xy = 0.0, s_xx = 0.0, s_yy = 0.0;
    double n0 = 0.0, n1 = 0.0, n2 = 0.0, n3 = 0.0, n4 = 0.0;
    double x0 = 0.0, x1 = 0.0, x2 = 0.0, x3 = 0.0, x4 = 0.0, x5 = 0.0;
    double y0 = 0.0, y1 = 0.0, y2 = 0.0, y3 = 0.0, y4 = 0.0, y5 = 0.0;
    for (Py_ssize_t k = 0; k < n; k++) {
        const double x = xs[k], y = ys[k], iz = inv_zs[k];
        const double u = x - xg, v = y - yg;
        const double q = (u * u - m20) - (v * v - m02);
        const double r = u * v - m11;
        const double xiz = x * iz, yiz = y * iz, xy = x * y, xx = x * x, yy = y * y;
        const double px = 1.0 + xx, py = 1.0 + yy;
        s_iz += iz;
        s_xiz += xiz;
        s_yiz += yiz;
        s_xy += xy;
        s_xx += xx;
        s_yy += yy;
        n0 += u * iz;
        n1 += v * iz;
        n2 += u * xiz + v * yiz;
        n3 += u * xy + v * py;
        n4 += u * px + v * xy;
        /* (a, b) of s_x (xa, xb) and of s_y (ya, yb), then their rows column by column */
        const double xa = ax1 * u + ax2 * v + ax3 * r + ax4 * q, xb = bx1 * v + ax2 * u + bx3 * q + bx4 * r;
        const double ya = ay1 * u + ay2 * v + ay3 * r + ay4 * q, yb = by1 * v + ay2 * u + by3 * q + by4 * r;
        x0 = x0 + xa * iz;
        y0 = y0 + ya * iz;
        x1 = x1 + xb * iz;
        y1 = y1 + yb * iz;
        x2 = x2 + (xa * xiz + xb * yiz);
        y2 = y2 + (ya * xiz + yb * yiz);
        x3 = x3 + (xa * xy + xb * py);
        y3 = y3 + (ya * xy + yb * py);
        x4 = x4 + (xa * px + xb * xy);
        y4 = y4 + (ya * px + yb * xy);
        x5 = x5 + (xa * y - xb * x);
        y5 = y5 + (ya * y - yb * x);
    }
    /* alpha: d alpha / d(x_i, y_i) = (dy, -dx) / l2 = -d alpha / d(x_j, y_j) */
    const double ga = dy / l2, gb = dx / l2;
    const double iz_i = inv_zs[i], iz_j = inv_zs[j];
    const double x_i = xs[i], y_i = ys[i], x_j = xs[j], y_j = ys[j];
    const double d_iz = iz_i - iz_j, d_xy = x_i * y_i - x_j * y_j;
    const double values[52] = {
        xg, yg, alpha, a_n, sx, sy,
        -s_iz * inv_n, 0.0, s_xiz * inv_n, s_xy * inv_n, -(nd + s_xx) * inv_n, yg,
        0.0, -s_iz * inv_n, s_yiz * inv_n, (nd + s_yy) * inv_n, -s_xy * inv_n, -xg,
        -ga * d_iz, gb * d_iz, ga * (x_i * iz_i - x_j * iz_j) - gb * (y_i * iz_i - y_j * iz_j),
        ga * d_xy - gb * (y_i * y_i - y_j * y_j), gb * d_xy - ga * (x_i * x_i - x_j * x_j), -1.0,
        -k_an * n0, -k_an * n1, k_an * n2, k_an * n3, -k_an * n4, 0.0,
        -x0, -x1, x2, x3, -x4, x5,
        -y0, -y1, y2, y3, -y4, y5,
        a, z_bar, inv_z_bar, mu20, mu02, mu11, mu30, mu03, mu21, mu12,
    };
    memcpy(out, values, sizeof values);
    return 1;
}

static PyObject *
float_tuple(const double *values, Py_ssize_t count)
{
    PyObject *tuple = PyTuple_New(count);
    if (tuple == NULL)
        return NULL;
    for (Py_ssize_t k = 0; k < count; k++) {
        PyObject *item = PyFloat_FromDouble(values[k]);
        if (item == NULL) {
            Py_DECREF(tuple);
            return NULL;
        }
        PyTuple_SET_ITEM(tuple, k, item);
    }
    return tuple;
}

/* the first count arguments as doubles; 0 with TypeError set otherwise */
static int
doubles(PyObject *const *args, Py_ssize_t count, double *out)
{
    for (Py_ssize_t k = 0; k < count; k++) {
        out[k] = PyFloat_AsDouble(args[k]);
        if (out[k] == -1.0 && PyErr_Occurred())
            return 0;
    }
    return 1;
}

static PyObject *
ippe(PyObject *module, PyObject *const *args, Py_ssize_t nargs)
{
    (void)module;
    double v[10];
    if (nargs != 10) {
        PyErr_Format(PyExc_TypeError, "ippe(x0, x1, x2, x3, y0, y1, y2, y3, width, height) takes 10 arguments, got %zd",
                     nargs);
        return NULL;
    }
    if (!doubles(args, 10, v))
        return NULL;
    Pose pose;
    if (!ippe_core(v, v + 4, v[8], v[9], &pose))
        Py_RETURN_NONE;
    double flat[17];
    memcpy(flat, pose.depths, sizeof pose.depths);
    memcpy(flat + 4, pose.R, sizeof pose.R);
    memcpy(flat + 13, pose.t, sizeof pose.t);
    flat[16] = pose.squared;
    return float_tuple(flat, 17);
}

/* a list or tuple of n floats into out; -1 with TypeError set when it is not one */
static Py_ssize_t
float_sequence(PyObject *seq, double *out, Py_ssize_t max_count)
{
    if (!PyList_Check(seq) && !PyTuple_Check(seq)) {
        PyErr_SetString(PyExc_TypeError, "moment_terms needs lists or tuples of floats");
        return -1;
    }
    const Py_ssize_t n = PySequence_Fast_GET_SIZE(seq);
    if (n > max_count)
        return n;
    PyObject **items = PySequence_Fast_ITEMS(seq);
    for (Py_ssize_t k = 0; k < n; k++) {
        out[k] = PyFloat_AsDouble(items[k]);
        if (out[k] == -1.0 && PyErr_Occurred())
            return -1;
    }
    return n;
}

static PyObject *
moment_terms(PyObject *module, PyObject *const *args, Py_ssize_t nargs)
{
    (void)module;
    if (nargs != 8) {
        PyErr_Format(PyExc_TypeError, "moment_terms(xs, ys, zs, i, j, area_ref, depth_ref, exact) takes 8 arguments, "
                     "got %zd", nargs);
        return NULL;
    }
    double xs[MAX_POINTS], ys[MAX_POINTS], zs[MAX_POINTS];
    const Py_ssize_t n = float_sequence(args[0], xs, MAX_POINTS);
    if (n < 0)
        return NULL;
    if (float_sequence(args[1], ys, MAX_POINTS) != n || float_sequence(args[2], zs, MAX_POINTS) != n) {
        if (!PyErr_Occurred())
            PyErr_SetString(PyExc_TypeError, "moment_terms needs xs, ys and zs of one length");
        return NULL;
    }
    const Py_ssize_t i = PyLong_AsSsize_t(args[3]), j = PyLong_AsSsize_t(args[4]);
    double refs[2];
    if ((i == -1 || j == -1) && PyErr_Occurred())
        return NULL;
    if (!doubles(args + 5, 2, refs))
        return NULL;
    const int exact = PyObject_IsTrue(args[7]);
    if (exact < 0)
        return NULL;
    if (n < 3 || n > MAX_POINTS || i < 0 || j < 0 || i >= n || j >= n)
        Py_RETURN_NONE; /* outside what this code covers: the portable path */
    double out[52];
    if (!moment_core(n, xs, ys, zs, i, j, refs[0], refs[1], exact, out))
        Py_RETURN_NONE;
    return float_tuple(out, 52);
}

static PyMethodDef frame_math_methods[] = {
    {"ippe", (PyCFunction)(void (*)(void))ippe, METH_FASTCALL,
     "ippe(x0, x1, x2, x3, y0, y1, y2, y3, width, height) -> 17 floats (depths, R rows, t, squared error) or None"},
    {"moment_terms", (PyCFunction)(void (*)(void))moment_terms, METH_FASTCALL,
     "moment_terms(xs, ys, zs, i, j, area_ref, depth_ref, exact) -> 52 floats (s, L, a, Z_bar, 1/Z_bar, mu) or None"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef frame_math_module = {
    PyModuleDef_HEAD_INIT, "vision._frame_math",
    "The closed-form pose and the moment features of a frame, compiled (see the source's header).", -1,
    frame_math_methods,
};

PyMODINIT_FUNC
PyInit__frame_math(void)
{
    return PyModule_Create(&frame_math_module);
}
