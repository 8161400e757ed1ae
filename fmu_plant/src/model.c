/*
 * Helicopter plant equations (paper eqs. 1-5). No FMI types here: see fmi2_glue.c.
 *
 *   (1) xi' = v                                    NED position
 *   (2) m v' = -u R e3 + m g e3                    NED velocity, thrust along -z body
 *   (3) R' = R sk(w)   as   q' = 1/2 q (x) (0, w)  unit quaternion body->NED
 *   (4) I w' = -w x I w - (c1 u + c2) e3 + P tau,  P = [[l1, 0, -l3], [0, l1, 0], [0, 0, l2]]
 *   (5) p_b = R^T (feat - xi), p_c = Rc^T (p_b - tc), depth = p_c,z,
 *       img = (a_u p_c,x / p_c,z + u0, a_v p_c,y / p_c,z + v0)
 *
 * Eq. 5 holds for each of the feature points k = 1..n_features (of a fixed maximum
 * HV_MAX_FEATURES; one function, camera_point + project, applied per point); the outputs of the
 * inactive points are 0.
 *
 * R is always built from the normalised quaternion, so outputs and derivatives are those of the
 * attitude q / |q| (an importer's integrator in Model Exchange need not keep |q| = 1).
 */
#include "model.h"

#include <math.h>
#include <stdio.h>

#define P(name) (v[VR_##name])

static void quat_to_R(const double *qin, double R[3][3]) {
    double n = sqrt(qin[0] * qin[0] + qin[1] * qin[1] + qin[2] * qin[2] + qin[3] * qin[3]);
    double w, x, y, z;
    if (!(n > 0.0)) n = 1.0; /* degenerate: hv_check_state rejects it before it matters */
    w = qin[0] / n;
    x = qin[1] / n;
    y = qin[2] / n;
    z = qin[3] / n;
    R[0][0] = 1.0 - 2.0 * (y * y + z * z);
    R[0][1] = 2.0 * (x * y - w * z);
    R[0][2] = 2.0 * (x * z + w * y);
    R[1][0] = 2.0 * (x * y + w * z);
    R[1][1] = 1.0 - 2.0 * (x * x + z * z);
    R[1][2] = 2.0 * (y * z - w * x);
    R[2][0] = 2.0 * (x * z - w * y);
    R[2][1] = 2.0 * (y * z + w * x);
    R[2][2] = 1.0 - 2.0 * (x * x + y * y);
}

void hv_euler_to_quat(double phi, double theta, double psi, double *q) {
    /* q = qz(psi) (x) qy(theta) (x) qx(phi) */
    double cr = cos(0.5 * phi), sr = sin(0.5 * phi);
    double cp = cos(0.5 * theta), sp = sin(0.5 * theta);
    double cy = cos(0.5 * psi), sy = sin(0.5 * psi);
    q[0] = cy * cp * cr + sy * sp * sr;
    q[1] = cy * cp * sr - sy * sp * cr;
    q[2] = cy * sp * cr + sy * cp * sr;
    q[3] = sy * cp * cr - cy * sp * sr;
}

void hv_quat_to_euler(const double *qin, double *e) {
    double n = sqrt(qin[0] * qin[0] + qin[1] * qin[1] + qin[2] * qin[2] + qin[3] * qin[3]);
    double w, x, y, z, s;
    if (!(n > 0.0)) n = 1.0;
    w = qin[0] / n;
    x = qin[1] / n;
    y = qin[2] / n;
    z = qin[3] / n;
    e[0] = atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y));
    s = 2.0 * (w * y - z * x);
    if (s > 1.0) s = 1.0;
    if (s < -1.0) s = -1.0;
    e[1] = asin(s);
    e[2] = atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z));
}

void hv_initial_state(const double *v, double *xs) {
    xs[HV_S_x] = P(x0);
    xs[HV_S_y] = P(y0);
    xs[HV_S_z] = P(z0);
    xs[HV_S_vx] = P(vx0);
    xs[HV_S_vy] = P(vy0);
    xs[HV_S_vz] = P(vz0);
    hv_euler_to_quat(P(phi0), P(theta0), P(psi0), &xs[HV_S_qw]);
    xs[HV_S_p] = P(p0);
    xs[HV_S_q] = P(q0);
    xs[HV_S_r] = P(r0);
}

void hv_derivatives(const double *v, const double *xs, double *dx) {
    double R[3][3];
    const double u = P(u);
    const double *q = &xs[HV_S_qw];
    const double p = xs[HV_S_p], qq = xs[HV_S_q], r = xs[HV_S_r];
    const double Ixx = P(Ixx), Iyy = P(Iyy), Izz = P(Izz);
    const double Iw0 = Ixx * p, Iw1 = Iyy * qq, Iw2 = Izz * r;
    const double tx = P(tau_x), ty = P(tau_y), tz = P(tau_z);
    double M0, M1, M2;

    quat_to_R(q, R);

    /* (1) */
    dx[HV_S_x] = xs[HV_S_vx];
    dx[HV_S_y] = xs[HV_S_vy];
    dx[HV_S_z] = xs[HV_S_vz];
    /* (2): v' = -(u/m) R e3 + g e3 ; R e3 = third column of R */
    dx[HV_S_vx] = -u / P(m) * R[0][2];
    dx[HV_S_vy] = -u / P(m) * R[1][2];
    dx[HV_S_vz] = -u / P(m) * R[2][2] + P(g);
    /* (3): q' = 1/2 q (x) (0, w) */
    dx[HV_S_qw] = -0.5 * (q[1] * p + q[2] * qq + q[3] * r);
    dx[HV_S_qx] = 0.5 * (q[0] * p + q[2] * r - q[3] * qq);
    dx[HV_S_qy] = 0.5 * (q[0] * qq - q[1] * r + q[3] * p);
    dx[HV_S_qz] = 0.5 * (q[0] * r + q[1] * qq - q[2] * p);
    /* (4): I w' = -w x (I w) - (c1 u + c2) e3 + P tau */
    M0 = -(qq * Iw2 - r * Iw1) + P(l1) * tx - P(l3) * tz;
    M1 = -(r * Iw0 - p * Iw2) + P(l1) * ty;
    M2 = -(p * Iw1 - qq * Iw0) - (P(c1) * u + P(c2)) + P(l2) * tz;
    dx[HV_S_p] = M0 / Ixx;
    dx[HV_S_q] = M1 / Iyy;
    dx[HV_S_r] = M2 / Izz;
}

/* the feature points: VRs of point k's position and outputs, k = 0..HV_MAX_FEATURES-1 (the
   0-based index of the point the names call k + 1: point 0 is feat_x/img_u/..., point 1 is
   feat_2_x/img_u_2/...) */
static const unsigned feat_pos_vr[HV_MAX_FEATURES][3] = HV_FEATURE_POS_VRS;
static const unsigned feat_out_vr[HV_MAX_FEATURES][3] = HV_FEATURE_OUT_VRS;

int hv_n_active(const double *v) {
    const double n = P(n_features);
    if (!(n >= 1.0)) return 1; /* also NaN; hv_check_parameters rejects such values */
    if (n >= (double)HV_MAX_FEATURES) return HV_MAX_FEATURES;
    return (int)n;
}

/* feature point k in camera coordinates (eq. 5); R = R(q) of the state (read only; not declared
   const: C99 does not convert double (*)[3] to const double (*)[3]) */
static void camera_point(const double *v, const double *xs, double R[3][3], int k,
                         double pc[3]) {
    const unsigned *f = feat_pos_vr[k];
    double d[3], pb[3];
    int i;
    d[0] = v[f[0]] - xs[HV_S_x];
    d[1] = v[f[1]] - xs[HV_S_y];
    d[2] = v[f[2]] - xs[HV_S_z];
    for (i = 0; i < 3; i++) { /* p_b = R^T d, then minus the camera position */
        pb[i] = R[0][i] * d[0] + R[1][i] * d[1] + R[2][i] * d[2];
    }
    pb[0] -= P(tc_x);
    pb[1] -= P(tc_y);
    pb[2] -= P(tc_z);
    /* p_c = Rc^T p_b ; Rc_ij = row i column j, so (Rc^T p_b)_k = sum_i Rc_ik p_b,i */
    pc[0] = P(Rc_11) * pb[0] + P(Rc_21) * pb[1] + P(Rc_31) * pb[2];
    pc[1] = P(Rc_12) * pb[0] + P(Rc_22) * pb[1] + P(Rc_32) * pb[2];
    pc[2] = P(Rc_13) * pb[0] + P(Rc_23) * pb[1] + P(Rc_33) * pb[2];
}

/* pixel and depth of a point p_c (eq. 5) into out = (img_u, img_v, depth) */
static void project(const double *v, const double pc[3], double out[3]) {
    out[2] = pc[2];
    if (pc[2] != 0.0) {
        out[0] = P(a_u) * pc[0] / pc[2] + P(u0);
        out[1] = P(a_v) * pc[1] / pc[2] + P(v0);
    } else {
        out[0] = 0.0;
        out[1] = 0.0;
    }
}

/*
 * visible <=> depth > 0 and 0 <= img_u < W and 0 <= img_v < H. For depth > 0 this is equivalent
 * to the signs of these functions, which are linear in p_c and so continuous in the state (usable
 * as Model Exchange event indicators, unlike img_u itself which blows up at depth = 0):
 *   z0 = p_c,z                         (> 0)
 *   z1 = a_u p_c,x + u0 p_c,z          (>= 0   <=> img_u >= 0)
 *   z2 = (W - u0) p_c,z - a_u p_c,x    (> 0    <=> img_u < W)
 *   z3 = a_v p_c,y + v0 p_c,z          (>= 0   <=> img_v >= 0)
 *   z4 = (H - v0) p_c,z - a_v p_c,y    (> 0    <=> img_v < H)
 * Each feature point k has these 5, at z[HV_N_EI_PER_FEATURE k ...]; an inactive point's are 0.
 */
static void indicators_from_pc(const double *v, const double pc[3], double *z) {
    z[0] = pc[2];
    z[1] = P(a_u) * pc[0] + P(u0) * pc[2];
    z[2] = (P(img_width) - P(u0)) * pc[2] - P(a_u) * pc[0];
    z[3] = P(a_v) * pc[1] + P(v0) * pc[2];
    z[4] = (P(img_height) - P(v0)) * pc[2] - P(a_v) * pc[1];
}

void hv_event_indicators(const double *v, const double *xs, double *z) {
    double R[3][3], pc[3];
    const int n = hv_n_active(v);
    int k, i;
    quat_to_R(&xs[HV_S_qw], R);
    for (k = 0; k < HV_MAX_FEATURES; k++) {
        double *zk = &z[HV_N_EI_PER_FEATURE * k];
        if (k < n) {
            camera_point(v, xs, R, k, pc);
            indicators_from_pc(v, pc, zk);
        } else {
            for (i = 0; i < HV_N_EI_PER_FEATURE; i++) zk[i] = 0.0;
        }
    }
}

void hv_visibility(const double *v, const double *xs, int32_t *vis) {
    double z[HV_N_EVENT_INDICATORS];
    const int n = hv_n_active(v);
    int k;
    hv_event_indicators(v, xs, z);
    for (k = 0; k < HV_MAX_FEATURES; k++) {
        const double *zk = &z[HV_N_EI_PER_FEATURE * k];
        vis[k] = k < n && zk[0] > 0.0 && zk[1] >= 0.0 && zk[2] > 0.0 && zk[3] >= 0.0 && zk[4] > 0.0;
    }
}

void hv_compute(double *v, const double *xs) {
    static const unsigned state_vr[HV_N_STATES] = HV_STATE_VRS;
    double dx[HV_N_STATES], e[3], R[3][3], pc[3], out[3];
    const int n = hv_n_active(v);
    int i, k;

    for (i = 0; i < HV_N_STATES; i++) v[state_vr[i]] = xs[i];
    hv_quat_to_euler(&xs[HV_S_qw], e);
    v[VR_phi] = e[0];
    v[VR_theta] = e[1];
    v[VR_psi] = e[2];

    /* eq. 5 for every active feature point; the inactive ones output 0 */
    quat_to_R(&xs[HV_S_qw], R);
    for (k = 0; k < HV_MAX_FEATURES; k++) {
        if (k < n) {
            camera_point(v, xs, R, k, pc);
            project(v, pc, out);
        } else {
            out[0] = out[1] = out[2] = 0.0;
        }
        for (i = 0; i < 3; i++) v[feat_out_vr[k][i]] = out[i];
    }

    hv_derivatives(v, xs, dx);
    for (i = 0; i < HV_N_STATES; i++) v[HV_VR_FIRST_DER + (unsigned)i] = dx[i];

    /* specific force in body axes: R^T (v' - g e3) = R^T (-(u/m) R e3) = -(u/m) e3 exactly */
    v[VR_acc_x] = 0.0;
    v[VR_acc_y] = 0.0;
    v[VR_acc_z] = -P(u) / P(m);
}

int hv_check_parameters(const double *v, char *msg, size_t n) {
    const double *Rc = &v[VR_Rc_11];
    double err = 0.0, det;
    int i, j, k;
    unsigned vr;

    for (vr = HV_VR_FIRST_PARAM; vr < HV_VR_FIRST_PARAM + HV_N_PARAM; vr++) {
        if (!isfinite(v[vr])) {
            /* the glue rejects non-finite values when they are set; belt and braces */
            snprintf(msg, n, "parameter #%u is not finite", vr);
            return HV_ERROR;
        }
    }
    if (!(P(m) > 0.0)) {
        snprintf(msg, n, "m = %g: the mass must be > 0", P(m));
        return HV_ERROR;
    }
    if (!(P(Ixx) > 0.0)) {
        snprintf(msg, n, "Ixx = %g: the inertia must be positive definite (Ixx > 0)", P(Ixx));
        return HV_ERROR;
    }
    if (!(P(Iyy) > 0.0)) {
        snprintf(msg, n, "Iyy = %g: the inertia must be positive definite (Iyy > 0)", P(Iyy));
        return HV_ERROR;
    }
    if (!(P(Izz) > 0.0)) {
        snprintf(msg, n, "Izz = %g: the inertia must be positive definite (Izz > 0)", P(Izz));
        return HV_ERROR;
    }
    if (!(P(h_max) > 0.0)) {
        snprintf(msg, n, "h_max = %g: the internal step must be > 0", P(h_max));
        return HV_ERROR;
    }
    if (!(P(a_u) > 0.0)) {
        snprintf(msg, n, "a_u = %g: the focal length in pixels must be > 0", P(a_u));
        return HV_ERROR;
    }
    if (!(P(a_v) > 0.0)) {
        snprintf(msg, n, "a_v = %g: the focal length in pixels must be > 0", P(a_v));
        return HV_ERROR;
    }
    if (!(P(img_width) > 0.0)) {
        snprintf(msg, n, "img_width = %g: must be > 0", P(img_width));
        return HV_ERROR;
    }
    if (!(P(img_height) > 0.0)) {
        snprintf(msg, n, "img_height = %g: must be > 0", P(img_height));
        return HV_ERROR;
    }
    if (!(P(n_features) >= 1.0 && P(n_features) <= (double)HV_MAX_FEATURES &&
          P(n_features) == floor(P(n_features)))) {
        snprintf(msg, n,
                 "n_features = %g: the number of active feature points must be an integer from 1 "
                 "to %d (the FMU's fixed maximum)",
                 P(n_features), HV_MAX_FEATURES);
        return HV_ERROR;
    }
    /* Rc orthonormal: max |Rc^T Rc - I| <= tol, and a proper rotation: |det Rc - 1| <= tol */
    for (i = 0; i < 3; i++) {
        for (j = 0; j < 3; j++) {
            double s = 0.0;
            for (k = 0; k < 3; k++) s += Rc[3 * k + i] * Rc[3 * k + j];
            s -= (i == j) ? 1.0 : 0.0;
            if (fabs(s) > err) err = fabs(s);
        }
    }
    if (err > HV_RC_TOL) {
        snprintf(msg, n,
                 "Rc (Rc_11..Rc_33) is not orthonormal: max |Rc^T Rc - I| = %.3g > %g "
                 "(Rc = [%g %g %g; %g %g %g; %g %g %g])",
                 err, HV_RC_TOL, Rc[0], Rc[1], Rc[2], Rc[3], Rc[4], Rc[5], Rc[6], Rc[7], Rc[8]);
        return HV_ERROR;
    }
    det = Rc[0] * (Rc[4] * Rc[8] - Rc[5] * Rc[7]) - Rc[1] * (Rc[3] * Rc[8] - Rc[5] * Rc[6]) +
          Rc[2] * (Rc[3] * Rc[7] - Rc[4] * Rc[6]);
    if (fabs(det - 1.0) > HV_RC_TOL) {
        snprintf(msg, n, "Rc (Rc_11..Rc_33) has det = %.6g: not a proper rotation (a reflection)",
                 det);
        return HV_ERROR;
    }
    /* a rigid body also satisfies the triangle inequalities of its principal moments */
    if (P(Ixx) + P(Iyy) < P(Izz) || P(Iyy) + P(Izz) < P(Ixx) || P(Izz) + P(Ixx) < P(Iyy)) {
        snprintf(msg, n,
                 "Ixx, Iyy, Izz = %g, %g, %g violate the triangle inequality of a rigid body "
                 "(simulated anyway)",
                 P(Ixx), P(Iyy), P(Izz));
        return HV_WARNING;
    }
    return HV_OK;
}

int hv_check_state(const double *xs, char *msg, size_t n) {
    static const char *const names[HV_N_STATES] = {"x",  "y",  "z",  "vx", "vy", "vz", "qw",
                                                   "qx", "qy", "qz", "p",  "q",  "r"};
    double sp, w, qn;
    int i;
    for (i = 0; i < HV_N_STATES; i++) {
        if (!isfinite(xs[i])) {
            snprintf(msg, n, "state diverged: %s = %g is not finite", names[i], xs[i]);
            return HV_ERROR;
        }
    }
    for (i = HV_S_x; i <= HV_S_z; i++) {
        if (fabs(xs[i]) > HV_MAX_POSITION) {
            snprintf(msg, n, "state diverged: |%s| = %g m > %g m", names[i], fabs(xs[i]),
                     HV_MAX_POSITION);
            return HV_ERROR;
        }
    }
    sp = sqrt(xs[HV_S_vx] * xs[HV_S_vx] + xs[HV_S_vy] * xs[HV_S_vy] + xs[HV_S_vz] * xs[HV_S_vz]);
    if (sp > HV_MAX_SPEED) {
        snprintf(msg, n, "state diverged: speed |(vx, vy, vz)| = %g m/s > %g m/s", sp,
                 HV_MAX_SPEED);
        return HV_ERROR;
    }
    w = sqrt(xs[HV_S_p] * xs[HV_S_p] + xs[HV_S_q] * xs[HV_S_q] + xs[HV_S_r] * xs[HV_S_r]);
    if (w > HV_MAX_RATE) {
        snprintf(msg, n, "state diverged: body rate |(p, q, r)| = %g rad/s > %g rad/s", w,
                 HV_MAX_RATE);
        return HV_ERROR;
    }
    qn = sqrt(xs[HV_S_qw] * xs[HV_S_qw] + xs[HV_S_qx] * xs[HV_S_qx] + xs[HV_S_qy] * xs[HV_S_qy] +
              xs[HV_S_qz] * xs[HV_S_qz]);
    if (!(qn > 1e-3)) {
        snprintf(msg, n, "attitude quaternion (qw, qx, qy, qz) degenerate: |q| = %g", qn);
        return HV_ERROR;
    }
    return HV_OK;
}

void hv_rk4(const double *v, double *xs, double h) {
    double k1[HV_N_STATES], k2[HV_N_STATES], k3[HV_N_STATES], k4[HV_N_STATES], t[HV_N_STATES];
    int i;
    hv_derivatives(v, xs, k1);
    for (i = 0; i < HV_N_STATES; i++) t[i] = xs[i] + 0.5 * h * k1[i];
    hv_derivatives(v, t, k2);
    for (i = 0; i < HV_N_STATES; i++) t[i] = xs[i] + 0.5 * h * k2[i];
    hv_derivatives(v, t, k3);
    for (i = 0; i < HV_N_STATES; i++) t[i] = xs[i] + h * k3[i];
    hv_derivatives(v, t, k4);
    for (i = 0; i < HV_N_STATES; i++) xs[i] += h / 6.0 * (k1[i] + 2.0 * (k2[i] + k3[i]) + k4[i]);
}

static void normalise_quaternion(double *xs) {
    double *q = &xs[HV_S_qw];
    double n = sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
    if (n > 0.0 && isfinite(n)) {
        q[0] /= n;
        q[1] /= n;
        q[2] /= n;
        q[3] /= n;
    }
}

int hv_advance(const double *v, double *xs, double H, char *msg, size_t n) {
    double backup[HV_N_STATES], ratio, h;
    long k, nsub;
    int i, rc;

    if (!(H > 0.0)) return HV_OK; /* H == 0: nothing to integrate (H < 0 rejected by the glue) */
    ratio = H / P(h_max);
    if (!(ratio <= 1e9)) {
        snprintf(msg, n, "communication step %g s / h_max %g s needs more than 1e9 sub-steps", H,
                 P(h_max));
        return HV_ERROR;
    }
    /* ceil with a relative slack so that e.g. 0.002 / 0.0005 is 4 sub-steps, not 5 */
    nsub = (long)ceil(ratio * (1.0 - 1e-12));
    if (nsub < 1) nsub = 1;
    h = H / (double)nsub;
    for (i = 0; i < HV_N_STATES; i++) backup[i] = xs[i];
    for (k = 0; k < nsub; k++) {
        hv_rk4(v, xs, h);
        normalise_quaternion(xs);
        rc = hv_check_state(xs, msg, n);
        if (rc != HV_OK) {
            for (i = 0; i < HV_N_STATES; i++) xs[i] = backup[i];
            return HV_ERROR;
        }
    }
    return HV_OK;
}
