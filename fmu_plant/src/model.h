/*
 * Helicopter plant: the equations only (paper eqs. 1-5), no FMI types.
 *
 * Every function works on the model's Real-variable array `v` (indexed by the generated value
 * references VR_*, see variables_gen.h: parameters, inputs, outputs, state derivatives) and on the
 * continuous-state vector `xs` (layout HV_S_*: position NED, velocity NED, quaternion body->NED
 * (w, x, y, z), body rates).
 */
#ifndef HV_MODEL_H
#define HV_MODEL_H

#include <stddef.h>
#include <stdint.h>

#include "variables_gen.h"

/* limits of a sane state: beyond them the integration is declared diverged */
#define HV_MAX_SPEED 1.0e4   /* m/s   */
#define HV_MAX_RATE 1.0e3    /* rad/s */
#define HV_MAX_POSITION 1.0e9 /* m   */

/* result codes of the checks */
#define HV_OK 0
#define HV_WARNING 1
#define HV_ERROR 2

/* tolerance of the camera-rotation checks ||Rc^T Rc - I||_max and |det Rc - 1| */
#define HV_RC_TOL 1.0e-6

/* xs <- initial state from the parameters x0..r0 (Euler ZYX -> quaternion) */
void hv_initial_state(const double *v, double *xs);

/* dx <- f(xs, inputs) (eqs. 1-4, quaternion kinematics for eq. 3) */
void hv_derivatives(const double *v, const double *xs, double *dx);

/* v[outputs] and v[derivatives] <- functions of xs and the inputs */
void hv_compute(double *v, const double *xs);

/* number of active feature points: n_features, clamped into 1..HV_MAX_FEATURES and truncated
   (hv_check_parameters rejects any other value at initialisation) */
int hv_n_active(const double *v);

/* event indicators for `visible`, `visible_2`, ... (continuous in the state, see model.c): z has
   HV_N_EVENT_INDICATORS elements, HV_N_EI_PER_FEATURE per feature point (0 for inactive ones) */
void hv_event_indicators(const double *v, const double *xs, double *z);

/* vis[k] <- visible (0/1) of feature point k (0-based; HV_MAX_FEATURES entries, 0 for the
   inactive points) as a function of the event indicators */
void hv_visibility(const double *v, const double *xs, int32_t *vis);

/* parameter validation: HV_OK, HV_WARNING or HV_ERROR, message names the variable(s) */
int hv_check_parameters(const double *v, char *msg, size_t n);

/* state validation: finite, |v| <= HV_MAX_SPEED, |w| <= HV_MAX_RATE, quaternion not degenerate */
int hv_check_state(const double *xs, char *msg, size_t n);

/* Advance xs by H seconds with the inputs held: ceil(H / h_max) equal RK4 sub-steps, the
   quaternion renormalised after each sub-step and the state checked after each. On HV_ERROR
   xs is left at the value it had before the call. */
int hv_advance(const double *v, double *xs, double H, char *msg, size_t n);

/* one classical RK4 step of length h (no renormalisation, no checks) */
void hv_rk4(const double *v, double *xs, double h);

/* ZYX Euler (phi, theta, psi) from a (not necessarily unit) quaternion */
void hv_quat_to_euler(const double *q, double *euler);

/* unit quaternion (w, x, y, z) from ZYX Euler angles */
void hv_euler_to_quat(double phi, double theta, double psi, double *q);

#endif
