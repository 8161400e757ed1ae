/*
 * FMI glue shared by the FMI 2.0 and FMI 3.0 interfaces (see fmi_common.h). Equations: model.c.
 *
 * - No global mutable state: everything lives in the instance; the FMU state (get / serialize) is
 *   a plain copy of its HvData member.
 * - Rejected arguments (non-finite inputs or parameters, setting a fixed parameter after
 *   initialisation, unknown value references, ...) return HVS_ERROR, are not applied, and leave
 *   the instance usable. A diverging integration returns HVS_ERROR, restores the state at the
 *   start of the step and puts the instance in the Error state (reset / set FMU state / free
 *   only).
 * - Error and warning messages are always sent to the logger; debug messages only with debug
 *   logging on.
 */
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

/* the start values and names (static tables of the generated header) are used only here */
#define HV_DEFINE_VARIABLE_TABLES
#include "fmi_common.h"

static const char *const state_names[HV_N_STATES] = {"x",  "y",  "z",  "vx", "vy", "vz", "qw",
                                                     "qx", "qy", "qz", "p",  "q",  "r"};

/* ------------------------------------------------------------------------------------------ */
/* logging */

void hv_log_text(HvCommon *c, int status, const char *category, const char *text) {
    if (!c || !c->fl || !c->fl->emit) return;
    c->fl->emit(c, status, category, text);
}

int hv_log_error(HvCommon *c, const char *fmt, ...) {
    char buf[sizeof(c->msg)];
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(buf, sizeof(buf), fmt, ap); /* the arguments may point into c->msg */
    va_end(ap);
    memcpy(c->msg, buf, sizeof(buf));
    hv_log_text(c, HVS_ERROR, "logStatusError", c->msg);
    return HVS_ERROR;
}

void hv_log_event(HvCommon *c, const char *fmt, ...) {
    char buf[512];
    va_list ap;
    if (!c->logging_on) return;
    va_start(ap, fmt);
    vsnprintf(buf, sizeof(buf), fmt, ap);
    va_end(ap);
    hv_log_text(c, HVS_OK, "logEvents", buf);
}

const char *hv_mode_name(const HvCommon *c, int mode) {
    switch (mode) {
    case ST_INSTANTIATED: return "Instantiated";
    case ST_INIT: return "InitializationMode";
    case ST_EVENT: return "EventMode";
    case ST_CONT: return "ContinuousTimeMode";
    case ST_STEP_COMPLETE: return c->fl->step_state;
    case ST_STEP_FAILED: return "StepFailed";
    case ST_TERMINATED: return "Terminated";
    case ST_ERROR: return "Error";
    default: return "?";
    }
}

int hv_bad_state(HvCommon *c, const char *fn, int allowed) {
    if (!(c->d.mode & allowed)) {
        hv_log_error(c, "%s: illegal call in state %s (%s state machine)", fn,
                     hv_mode_name(c, c->d.mode), c->fl->machine);
        return 1;
    }
    return 0;
}

int hv_me_only(HvCommon *c, const char *fn) {
    if (c->d.is_me) return 0;
    hv_log_error(c, "%s: only for Model Exchange instances", fn);
    return 1;
}

int hv_cs_only(HvCommon *c, const char *fn) {
    if (!c->d.is_me) return 0;
    hv_log_error(c, "%s: only for Co-Simulation instances", fn);
    return 1;
}

/* ------------------------------------------------------------------------------------------ */
/* life cycle */

int hv_setup(HvCommon *c, const HvFlavour *fl, const char *instance_name, int is_me, int logging_on) {
    size_t len = strlen(instance_name);
    c->fl = fl;
    c->name = (char *)malloc(len + 1);
    if (!c->name) return 0;
    memcpy(c->name, instance_name, len + 1);
    c->logging_on = logging_on ? 1 : 0;
    hv_reset_data(c, is_me);
    return 1;
}

void hv_release(HvCommon *c) {
    free(c->name);
    c->name = NULL;
}

void hv_reset_data(HvCommon *c, int is_me) {
    HvData *d = &c->d;
    unsigned i;
    memset(d, 0, sizeof(*d));
    d->magic = c->fl->state_magic;
    d->version = HV_STATE_VERSION;
    d->size = (uint32_t)sizeof(HvData);
    d->is_me = is_me;
    for (i = 0; i < HV_N_REAL; i++) d->v[i] = hv_real_start[i];
    hv_initial_state(d->v, d->xs);
    d->time = 0.0;
    d->mode = ST_INSTANTIATED;
    d->dirty = 1;
}

int hv_set_debug_logging(HvCommon *c, const char *fn, int on, size_t n, const char *const categories[]) {
    size_t i;
    for (i = 0; i < n; i++) {
        if (!categories || !categories[i] ||
            (strcmp(categories[i], "logEvents") != 0 &&
             strcmp(categories[i], "logStatusWarning") != 0 &&
             strcmp(categories[i], "logStatusError") != 0)) {
            return hv_log_error(c, "%s: unknown log category '%s'", fn,
                                (categories && categories[i]) ? categories[i] : "(null)");
        }
    }
    c->logging_on = on ? 1 : 0;
    return HVS_OK;
}

int hv_set_experiment(HvCommon *c, const char *fn, double start_time, int stop_time_defined,
                      double stop_time) {
    if (!isfinite(start_time)) return hv_log_error(c, "%s: startTime is not finite", fn);
    if (stop_time_defined && !(stop_time >= start_time))
        return hv_log_error(c, "%s: stopTime %g < startTime %g", fn, stop_time, start_time);
    c->d.time = start_time;
    return HVS_OK;
}

int hv_enter_initialization_mode(HvCommon *c) {
    c->d.mode = ST_INIT;
    c->d.dirty = 1;
    hv_log_event(c, "entered InitializationMode");
    return HVS_OK;
}

int hv_exit_initialization_mode(HvCommon *c) {
    int rc, status = HVS_OK;
    rc = hv_check_parameters(c->d.v, c->msg, sizeof(c->msg));
    if (rc == HV_ERROR) {
        hv_log_text(c, HVS_ERROR, "logStatusError", c->msg);
        return HVS_ERROR; /* stays in InitializationMode: the parameters can be corrected */
    }
    if (rc == HV_WARNING) {
        hv_log_text(c, HVS_WARNING, "logStatusWarning", c->msg);
        status = HVS_WARNING;
    }
    hv_initial_state(c->d.v, c->d.xs);
    if (hv_check_state(c->d.xs, c->msg, sizeof(c->msg)) != HV_OK) {
        return hv_log_error(c, "initial state (x0..r0) rejected: %s", c->msg);
    }
    hv_compute(c->d.v, c->d.xs);
    c->d.dirty = 0;
    hv_visibility(c->d.v, c->d.xs, c->d.visible);
    c->d.mode = c->d.is_me ? ST_EVENT : ST_STEP_COMPLETE;
    hv_log_event(c, "left InitializationMode -> %s", hv_mode_name(c, c->d.mode));
    return status;
}

/* ------------------------------------------------------------------------------------------ */
/* variables */

void hv_update(HvData *d) {
    if (d->mode & (ST_INSTANTIATED | ST_INIT)) {
        /* before the end of initialisation the state follows the parameters */
        hv_initial_state(d->v, d->xs);
        d->dirty = 1;
    }
    if (d->dirty) {
        hv_compute(d->v, d->xs);
        d->dirty = 0;
    }
}

int hv_is_param(uint32_t vr) {
    /* parameters start at value reference 0 (checked by codegen) */
    return vr < HV_VR_FIRST_PARAM + HV_N_PARAM;
}

int hv_is_input(uint32_t vr) {
    return vr >= HV_VR_FIRST_INPUT && vr < HV_VR_FIRST_INPUT + HV_N_INPUT;
}

int hv_state_index_of(uint32_t vr) {
    static const unsigned state_vr[HV_N_STATES] = HV_STATE_VRS;
    int i;
    for (i = 0; i < HV_N_STATES; i++)
        if (state_vr[i] == vr) return i;
    return -1;
}

/* FMI 3.0 only: the independent variable and the event indicators are Float64 variables too */
static int is_extra(const HvCommon *c, uint32_t vr) {
    return c->fl->extra_vars && vr >= HV_VR_FIRST_EXTRA && vr < HV_VR_FIRST_EXTRA + HV_N_EXTRA;
}

int hv_get_reals(HvCommon *c, const char *fn, const uint32_t vr[], size_t nvr, double value[]) {
    double z[HV_N_EVENT_INDICATORS];
    size_t i;
    int any_extra = 0;
    if (nvr == 0) return HVS_OK;
    if (!vr || !value) return hv_log_error(c, "%s: NULL argument", fn);
    for (i = 0; i < nvr; i++) {
        if (is_extra(c, vr[i])) {
            any_extra = 1;
        } else if (vr[i] >= HV_N_REAL) {
            return hv_log_error(c, "%s: %u is not the value reference of a %s", fn, (unsigned)vr[i],
                                c->fl->real_type);
        }
    }
    hv_update(&c->d);
    if (any_extra) hv_event_indicators(c->d.v, c->d.xs, z);
    for (i = 0; i < nvr; i++) {
        if (vr[i] < HV_N_REAL)
            value[i] = c->d.v[vr[i]];
        else if (vr[i] == HV_VR_TIME)
            value[i] = c->d.time;
        else
            value[i] = z[vr[i] - HV_VR_FIRST_INDICATOR];
    }
    return HVS_OK;
}

int hv_set_reals(HvCommon *c, const char *fn, const uint32_t vr[], size_t nvr, const double value[]) {
    size_t i;
    int before_init;
    if (nvr == 0) return HVS_OK;
    if (!vr || !value) return hv_log_error(c, "%s: NULL argument", fn);
    before_init = (c->d.mode & (ST_INSTANTIATED | ST_INIT)) != 0;
    /* validate everything first: a rejected call changes nothing */
    for (i = 0; i < nvr; i++) {
        if (is_extra(c, vr[i]))
            return hv_log_error(c, "%s: %s is %s (read only)", fn,
                                hv_extra_names[vr[i] - HV_VR_FIRST_EXTRA],
                                vr[i] == HV_VR_TIME ? "the independent variable"
                                                    : "an event indicator");
        if (vr[i] >= HV_N_REAL)
            return hv_log_error(c, "%s: %u is not the value reference of a %s", fn, (unsigned)vr[i],
                                c->fl->real_type);
        if (hv_is_param(vr[i])) {
            if (!before_init)
                return hv_log_error(c,
                                    "%s: parameter %s is fixed: it cannot be set after "
                                    "%sExitInitializationMode",
                                    fn, hv_real_names[vr[i]], c->fl->api);
        } else if (!hv_is_input(vr[i])) {
            return hv_log_error(c, "%s: %s is not an input or a parameter (read only)", fn,
                                hv_real_names[vr[i]]);
        }
        if (!isfinite(value[i]))
            return hv_log_error(c, "%s: %s = %g rejected: not finite", fn, hv_real_names[vr[i]],
                                value[i]);
    }
    for (i = 0; i < nvr; i++) c->d.v[vr[i]] = value[i];
    c->d.dirty = 1;
    return HVS_OK;
}

static int boolean_index(uint32_t vr) { /* point index of a visible flag's VR, or -1 */
    return (vr >= HV_VR_FIRST_BOOLEAN && vr < HV_VR_FIRST_BOOLEAN + HV_N_BOOLEAN)
               ? (int)(vr - HV_VR_FIRST_BOOLEAN)
               : -1;
}

int hv_check_booleans(HvCommon *c, const char *fn, const uint32_t vr[], size_t nvr) {
    size_t i;
    for (i = 0; i < nvr; i++) {
        if (boolean_index(vr[i]) < 0)
            return hv_log_error(c, "%s: %u is not the value reference of a Boolean", fn,
                                (unsigned)vr[i]);
    }
    if (c->d.mode & ST_INIT) {
        /* initial unknowns: computed from the parameters */
        hv_update(&c->d);
        hv_visibility(c->d.v, c->d.xs, c->d.visible);
    }
    return HVS_OK;
}

int hv_boolean_value(const HvCommon *c, uint32_t vr) {
    return c->d.visible[boolean_index(vr)] ? 1 : 0;
}

int hv_set_booleans(HvCommon *c, const char *fn, const uint32_t vr[], size_t nvr) {
    if (nvr == 0) return HVS_OK;
    if (vr && boolean_index(vr[0]) >= 0)
        return hv_log_error(c, "%s: %s is an output (read only)", fn,
                            hv_boolean_names[boolean_index(vr[0])]);
    return hv_log_error(c, "%s: %u is not the value reference of a Boolean input", fn,
                        vr ? (unsigned)vr[0] : 0u);
}

int hv_no_variables(HvCommon *c, const char *fn, const char *type, const uint32_t vr[], size_t nvr) {
    if (nvr == 0) return HVS_OK;
    return hv_log_error(c, "%s: the model has no %s variables (vr %u)", fn, type,
                        vr ? (unsigned)vr[0] : 0u);
}

/* ------------------------------------------------------------------------------------------ */
/* FMU state */

int hv_get_fmu_state(HvCommon *c, const char *fn, void **state) {
    HvData *d;
    if (!state) return hv_log_error(c, "%s: NULL argument", fn);
    d = (HvData *)*state;
    if (!d) {
        d = (HvData *)malloc(sizeof(HvData));
        if (!d) return hv_log_error(c, "%s: out of memory", fn);
    } else if (d->magic != c->fl->state_magic) {
        return hv_log_error(c, "%s: the FMUstate to overwrite is not one of this FMU", fn);
    }
    *d = c->d;
    *state = d;
    return HVS_OK;
}

int hv_set_fmu_state(HvCommon *c, const char *fn, const void *state) {
    const HvData *d = (const HvData *)state;
    if (!d) return hv_log_error(c, "%s: NULL FMUstate", fn);
    if (d->magic != c->fl->state_magic || d->version != HV_STATE_VERSION ||
        d->size != sizeof(HvData))
        return hv_log_error(c, "%s: not an FMUstate of this FMU", fn);
    if (d->is_me != c->d.is_me)
        return hv_log_error(c, "%s: state of a %s instance given to a %s instance", fn,
                            d->is_me ? "Model Exchange" : "Co-Simulation",
                            c->d.is_me ? "Model Exchange" : "Co-Simulation");
    c->d = *d;
    return HVS_OK;
}

void hv_free_fmu_state(void **state) {
    if (!state) return;
    free(*state);
    *state = NULL;
}

int hv_serialized_size(HvCommon *c, const char *fn, const void *state, size_t *size) {
    if (!state || !size) return hv_log_error(c, "%s: NULL argument", fn);
    *size = sizeof(HvData);
    return HVS_OK;
}

int hv_serialize(HvCommon *c, const char *fn, const void *state, void *buf, size_t size) {
    const HvData *d = (const HvData *)state;
    if (!d || !buf) return hv_log_error(c, "%s: NULL argument", fn);
    if (d->magic != c->fl->state_magic) return hv_log_error(c, "%s: bad FMUstate", fn);
    if (size < sizeof(HvData))
        return hv_log_error(c, "%s: buffer of %lu bytes, %lu needed", fn, (unsigned long)size,
                            (unsigned long)sizeof(HvData));
    memcpy(buf, d, sizeof(HvData));
    return HVS_OK;
}

int hv_deserialize(HvCommon *c, const char *fn, const void *buf, size_t size, void **state) {
    HvData tmp, *d;
    if (!buf || !state) return hv_log_error(c, "%s: NULL argument", fn);
    if (size != sizeof(HvData))
        return hv_log_error(c, "%s: %lu bytes, expected %lu", fn, (unsigned long)size,
                            (unsigned long)sizeof(HvData));
    memcpy(&tmp, buf, sizeof(HvData));
    if (tmp.magic != c->fl->state_magic || tmp.version != HV_STATE_VERSION ||
        tmp.size != sizeof(HvData))
        return hv_log_error(c, "%s: not a serialized state of this FMU", fn);
    if (!(tmp.mode & ST_ANY) || (tmp.mode & (tmp.mode - 1)))
        return hv_log_error(c, "%s: corrupt state (mode)", fn);
    d = (HvData *)*state;
    if (!d) {
        d = (HvData *)malloc(sizeof(HvData));
        if (!d) return hv_log_error(c, "%s: out of memory", fn);
    }
    *d = tmp;
    *state = d;
    return HVS_OK;
}

/* ------------------------------------------------------------------------------------------ */
/* directional and adjoint derivatives
 *
 * Central differences in double precision, column by column over the knowns:
 *   d unknown / d k_j = (f(k + h_j e_j) - f(k - h_j e_j)) / (2 h_j),
 *   h_j = eps^(1/3) * max(1, |k_j|)  (eps^(1/3) ~ 6.1e-6).
 * Truncation error ~ h^2 |f'''| / 6 and rounding ~ eps |f| / h balance at h ~ eps^(1/3), giving a
 * relative accuracy ~ eps^(2/3) ~ 4e-11 for the smooth functions of this model (the only
 * non-smooth outputs, `visible` and `visible_k`, are Boolean and not differentiated). Knowns: Real inputs and, in
 * ME, continuous states (their output VRs); CS/ME both supported. Unknowns: any Real output or
 * state derivative.
 */
/* validates the value references (and, for directional derivatives, the seed of each known, in
   the same pass: the first problem found is the one reported) */
static int check_unknowns_knowns(HvCommon *c, const char *fn, const uint32_t unknowns[],
                                 size_t n_unknown, const uint32_t knowns[], size_t n_known,
                                 const double known_seed[]) {
    size_t i, j;
    for (i = 0; i < n_unknown; i++) {
        uint32_t u = unknowns[i];
        if (u >= HV_N_REAL || u < HV_VR_FIRST_OUTPUT)
            return hv_log_error(c, "%s: unknown vr %u is not a Real output or state derivative", fn,
                                (unsigned)u);
    }
    for (j = 0; j < n_known; j++) {
        uint32_t k = knowns[j];
        if (!hv_is_input(k) && hv_state_index_of(k) < 0)
            return hv_log_error(c, "%s: known vr %u is not an input or a continuous state", fn,
                                (unsigned)k);
        if (known_seed && !isfinite(known_seed[j]))
            return hv_log_error(c, "%s: dvKnown[%lu] is not finite", fn, (unsigned long)j);
    }
    return HVS_OK;
}

/* f(k + h e) and f(k - h e) for the known k; returns the exact 2h */
static double perturbed_pair(const HvData *d, uint32_t k, HvData *plus, HvData *minus) {
    const double cbrt_eps = 6.0554544523933395e-06; /* DBL_EPSILON^(1/3) */
    int si = hv_state_index_of(k);
    double base, h;
    *plus = *d;
    *minus = *d;
    base = si >= 0 ? d->xs[si] : d->v[k];
    h = cbrt_eps * (fabs(base) > 1.0 ? fabs(base) : 1.0);
    if (si >= 0) {
        plus->xs[si] = base + h;
        minus->xs[si] = base - h;
    } else {
        plus->v[k] = base + h;
        minus->v[k] = base - h;
    }
    h = (si >= 0 ? plus->xs[si] - minus->xs[si] : plus->v[k] - minus->v[k]); /* exact 2h */
    hv_compute(plus->v, plus->xs);
    hv_compute(minus->v, minus->xs);
    return h;
}

int hv_directional_derivative(HvCommon *c, const char *fn, const uint32_t unknowns[], size_t n_unknown,
                              const uint32_t knowns[], size_t n_known, const double seed[],
                              double sensitivity[]) {
    HvData plus, minus;
    size_t i, j;
    if ((n_unknown && (!unknowns || !sensitivity)) || (n_known && (!knowns || !seed)))
        return hv_log_error(c, "%s: NULL argument", fn);
    if (check_unknowns_knowns(c, fn, unknowns, n_unknown, knowns, n_known, seed) != HVS_OK)
        return HVS_ERROR;
    hv_update(&c->d);
    for (i = 0; i < n_unknown; i++) sensitivity[i] = 0.0;
    for (j = 0; j < n_known; j++) {
        double h;
        if (seed[j] == 0.0) continue;
        h = perturbed_pair(&c->d, knowns[j], &plus, &minus);
        for (i = 0; i < n_unknown; i++) {
            uint32_t u = unknowns[i];
            sensitivity[i] += seed[j] * (plus.v[u] - minus.v[u]) / h;
        }
    }
    return HVS_OK;
}

int hv_adjoint_derivative(HvCommon *c, const char *fn, const uint32_t unknowns[], size_t n_unknown,
                          const uint32_t knowns[], size_t n_known, const double seed[],
                          double sensitivity[]) {
    HvData plus, minus;
    size_t i, j;
    if ((n_unknown && (!unknowns || !seed)) || (n_known && (!knowns || !sensitivity)))
        return hv_log_error(c, "%s: NULL argument", fn);
    if (check_unknowns_knowns(c, fn, unknowns, n_unknown, knowns, n_known, NULL) != HVS_OK)
        return HVS_ERROR;
    for (i = 0; i < n_unknown; i++) {
        if (!isfinite(seed[i]))
            return hv_log_error(c, "%s: seed[%lu] is not finite", fn, (unsigned long)i);
    }
    hv_update(&c->d);
    for (j = 0; j < n_known; j++) {
        double h = perturbed_pair(&c->d, knowns[j], &plus, &minus);
        sensitivity[j] = 0.0;
        for (i = 0; i < n_unknown; i++) {
            uint32_t u = unknowns[i];
            if (seed[i] != 0.0) sensitivity[j] += seed[i] * ((plus.v[u] - minus.v[u]) / h);
        }
    }
    return HVS_OK;
}

/* ------------------------------------------------------------------------------------------ */
/* Co-Simulation */

int hv_do_step(HvCommon *c, const char *fn, double t, double h) {
    double tol;
    if (!isfinite(t) || !isfinite(h) || h < 0.0)
        return hv_log_error(c, "%s: invalid communication point %g or step size %g", fn, t, h);
    tol = 1e-9 * (fabs(c->d.time) > 1.0 ? fabs(c->d.time) : 1.0);
    if (fabs(t - c->d.time) > tol)
        return hv_log_error(c, "%s: currentCommunicationPoint = %.17g but the FMU is at t = %.17g",
                            fn, t, c->d.time);
    if (hv_advance(c->d.v, c->d.xs, h, c->msg, sizeof(c->msg)) != HV_OK) {
        c->d.mode = ST_ERROR;
        c->d.dirty = 1;
        return hv_log_error(c, "%s at t = %g: %s", fn, c->d.time, c->msg);
    }
    c->d.time = t + h;
    c->d.dirty = 1;
    hv_visibility(c->d.v, c->d.xs, c->d.visible);
    return HVS_OK;
}

/* ------------------------------------------------------------------------------------------ */
/* Model Exchange */

void hv_update_discrete_states(HvCommon *c) {
    int32_t vis[HV_MAX_FEATURES];
    int k;
    hv_update(&c->d);
    hv_visibility(c->d.v, c->d.xs, vis);
    for (k = 0; k < HV_MAX_FEATURES; k++) {
        if (vis[k] != c->d.visible[k])
            hv_log_event(c, "t = %g: %s -> %d", c->d.time, hv_boolean_names[k], (int)vis[k]);
        c->d.visible[k] = vis[k];
    }
}

int hv_completed_integrator_step(HvCommon *c) {
    if (hv_check_state(c->d.xs, c->msg, sizeof(c->msg)) != HV_OK) {
        c->d.mode = ST_ERROR;
        return hv_log_error(c, "t = %g: %s", c->d.time, c->msg);
    }
    return HVS_OK;
}

int hv_set_time(HvCommon *c, const char *fn, double t) {
    if (!isfinite(t)) return hv_log_error(c, "%s: time is not finite", fn);
    c->d.time = t;
    return HVS_OK;
}

static int check_nx(HvCommon *c, const char *fn, const void *x, size_t nx, size_t expected) {
    if (nx != expected)
        return hv_log_error(c, "%s: %s = %lu, expected %d", fn,
                            expected == HV_N_STATES ? "nx" : "ni", (unsigned long)nx, (int)expected);
    if (!x) return hv_log_error(c, "%s: NULL argument", fn);
    return HVS_OK;
}

int hv_set_continuous_states(HvCommon *c, const char *fn, const double x[], size_t nx) {
    size_t i;
    if (check_nx(c, fn, x, nx, HV_N_STATES) != HVS_OK) return HVS_ERROR;
    for (i = 0; i < nx; i++)
        if (!isfinite(x[i]))
            return hv_log_error(c, "%s: state %s = %g is not finite", fn, state_names[i], x[i]);
    memcpy(c->d.xs, x, sizeof(c->d.xs));
    c->d.dirty = 1;
    return HVS_OK;
}

int hv_get_continuous_states(HvCommon *c, const char *fn, double x[], size_t nx) {
    if (check_nx(c, fn, x, nx, HV_N_STATES) != HVS_OK) return HVS_ERROR;
    hv_update(&c->d);
    memcpy(x, c->d.xs, sizeof(c->d.xs));
    return HVS_OK;
}

int hv_get_derivatives(HvCommon *c, const char *fn, double dx[], size_t nx) {
    size_t i;
    if (check_nx(c, fn, dx, nx, HV_N_STATES) != HVS_OK) return HVS_ERROR;
    hv_update(&c->d);
    for (i = 0; i < nx; i++) {
        dx[i] = c->d.v[HV_VR_FIRST_DER + i];
        if (!isfinite(dx[i]))
            return hv_log_error(c, "%s: %s is not finite at t = %g", fn,
                                hv_real_names[HV_VR_FIRST_DER + i], c->d.time);
    }
    return HVS_OK;
}

int hv_get_event_indicators(HvCommon *c, const char *fn, double z[], size_t nz) {
    if (check_nx(c, fn, z, nz, HV_N_EVENT_INDICATORS) != HVS_OK) return HVS_ERROR;
    hv_update(&c->d);
    hv_event_indicators(c->d.v, c->d.xs, z);
    return HVS_OK;
}

int hv_get_nominals(HvCommon *c, const char *fn, double x_nominal[], size_t nx) {
    size_t i;
    if (check_nx(c, fn, x_nominal, nx, HV_N_STATES) != HVS_OK) return HVS_ERROR;
    for (i = 0; i < nx; i++) x_nominal[i] = 1.0;
    return HVS_OK;
}
