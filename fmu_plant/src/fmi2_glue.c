/*
 * FMI 2.0 Co-Simulation + Model Exchange glue for the helicopter plant (equations: model.c).
 *
 * - No global mutable state: everything lives in the instance (HvInstance); the FMU state
 *   (fmi2GetFMUstate / serialize) is a plain copy of its HvData member.
 * - Calls in a state the FMI 2.0 state machine does not allow return fmi2Error with a log message
 *   and leave the instance unchanged.
 * - Rejected arguments (non-finite inputs or parameters, setting a fixed parameter after
 *   initialisation, unknown value references, ...) return fmi2Error, are not applied, and leave the
 *   instance usable. A diverging integration returns fmi2Error, restores the state at the start of
 *   the step and puts the instance in the Error state (fmi2Reset / fmi2SetFMUstate / free only).
 * - Error and warning messages are always sent to the logger; debug messages only with
 *   fmi2SetDebugLogging(on).
 */
#include <math.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"

#define HV_DEFINE_VARIABLE_TABLES
#include "model.h"

/* ------------------------------------------------------------------------------------------ */
/* states of the FMI 2.0 state machine (bit mask) */
enum {
    ST_INSTANTIATED = 1 << 0,
    ST_INIT = 1 << 1,
    ST_EVENT = 1 << 2,         /* ME */
    ST_CONT = 1 << 3,          /* ME */
    ST_STEP_COMPLETE = 1 << 4, /* CS */
    ST_STEP_FAILED = 1 << 5,   /* CS (not used: failures are fmi2Error) */
    ST_TERMINATED = 1 << 6,
    ST_ERROR = 1 << 7
};

#define ST_ANY_ME (ST_INSTANTIATED | ST_INIT | ST_EVENT | ST_CONT | ST_TERMINATED | ST_ERROR)
#define ST_ANY_CS (ST_INSTANTIATED | ST_INIT | ST_STEP_COMPLETE | ST_STEP_FAILED | ST_TERMINATED | ST_ERROR)
#define ST_ANY (ST_ANY_ME | ST_ANY_CS)
/* where fmi2Get* (and fmi2GetDirectionalDerivative) are allowed */
#define ST_GET (ST_INIT | ST_EVENT | ST_CONT | ST_STEP_COMPLETE | ST_STEP_FAILED | ST_TERMINATED | ST_ERROR)
/* where fmi2Set* is allowed at all (which variables: see set_real) */
#define ST_SET (ST_INSTANTIATED | ST_INIT | ST_EVENT | ST_CONT | ST_STEP_COMPLETE)
/* FMU state get/set/serialize */
#define ST_FMUSTATE ST_ANY

#define HV_STATE_MAGIC 0x48565331u /* "HVS1" */
#define HV_STATE_VERSION 1u

/* Everything that makes up the FMU state: POD only (memcpy-able, serialisable) */
typedef struct {
    uint32_t magic;
    uint32_t version;
    uint32_t size;
    int32_t is_me;
    double v[HV_N_REAL]; /* parameters, inputs (stored); outputs, derivatives (computed cache) */
    double xs[HV_N_STATES];
    double time;
    int32_t visible; /* latched at events (ME) / communication points (CS) */
    int32_t mode;
    int32_t dirty; /* v[outputs], v[derivatives] out of date */
    int32_t pad_;
} HvData;

typedef struct {
    HvData d;
    fmi2CallbackFunctions cb;
    char *name;
    int logging_on;
    char msg[1024];
} HvInstance;

/* ------------------------------------------------------------------------------------------ */
/* logging */

static void log_text(HvInstance *c, fmi2Status status, const char *category, const char *text) {
    char buf[2048];
    size_t i, j = 0;
    if (!c || !c->cb.logger) return;
    /* the FMI logger treats `message` as a printf format: escape '%' */
    for (i = 0; text[i] && j + 2 < sizeof(buf); i++) {
        if (text[i] == '%') buf[j++] = '%';
        buf[j++] = text[i];
    }
    buf[j] = '\0';
    c->cb.logger(c->cb.componentEnvironment, c->name, status, category, buf);
}

static fmi2Status log_error(HvInstance *c, const char *fmt, ...) {
    char buf[sizeof(c->msg)];
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(buf, sizeof(buf), fmt, ap); /* the arguments may point into c->msg */
    va_end(ap);
    memcpy(c->msg, buf, sizeof(buf));
    log_text(c, fmi2Error, "logStatusError", c->msg);
    return fmi2Error;
}

static void log_event(HvInstance *c, const char *fmt, ...) {
    char buf[512];
    va_list ap;
    if (!c->logging_on) return;
    va_start(ap, fmt);
    vsnprintf(buf, sizeof(buf), fmt, ap);
    va_end(ap);
    log_text(c, fmi2OK, "logEvents", buf);
}

static const char *mode_name(int mode) {
    switch (mode) {
    case ST_INSTANTIATED: return "Instantiated";
    case ST_INIT: return "InitializationMode";
    case ST_EVENT: return "EventMode";
    case ST_CONT: return "ContinuousTimeMode";
    case ST_STEP_COMPLETE: return "StepComplete";
    case ST_STEP_FAILED: return "StepFailed";
    case ST_TERMINATED: return "Terminated";
    case ST_ERROR: return "Error";
    default: return "?";
    }
}

/* check the state machine; returns nonzero (and logs) if the call is not allowed */
static int bad_state(HvInstance *c, const char *fn, int allowed) {
    if (!(c->d.mode & allowed)) {
        log_error(c, "%s: illegal call in state %s (FMI 2.0 state machine)", fn,
                  mode_name(c->d.mode));
        return 1;
    }
    return 0;
}

#define BEGIN(fn, allowed)                                      \
    HvInstance *S = (HvInstance *)c;                            \
    if (!S) return fmi2Error;                                   \
    if (bad_state(S, fn, allowed)) return fmi2Error

#define ME_ONLY(fn)                                                                       \
    if (!S->d.is_me) return log_error(S, "%s: only for Model Exchange instances", fn)
#define CS_ONLY(fn)                                                                       \
    if (S->d.is_me) return log_error(S, "%s: only for Co-Simulation instances", fn)

/* ------------------------------------------------------------------------------------------ */
/* model evaluation */

static void reset_data(HvData *d, int is_me) {
    unsigned i;
    memset(d, 0, sizeof(*d));
    d->magic = HV_STATE_MAGIC;
    d->version = HV_STATE_VERSION;
    d->size = (uint32_t)sizeof(HvData);
    d->is_me = is_me;
    for (i = 0; i < HV_N_REAL; i++) d->v[i] = hv_real_start[i];
    hv_initial_state(d->v, d->xs);
    d->time = 0.0;
    d->mode = ST_INSTANTIATED;
    d->dirty = 1;
}

/* bring the computed variables up to date */
static void update(HvData *d) {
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

static int is_param(fmi2ValueReference vr) {
    /* parameters start at value reference 0 (checked by codegen) */
    return vr < HV_VR_FIRST_PARAM + HV_N_PARAM;
}
static int is_input(fmi2ValueReference vr) {
    return vr >= HV_VR_FIRST_INPUT && vr < HV_VR_FIRST_INPUT + HV_N_INPUT;
}

/* ------------------------------------------------------------------------------------------ */
/* instance life cycle */

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation,
                              const fmi2CallbackFunctions *functions, fmi2Boolean visible,
                              fmi2Boolean loggingOn) {
    HvInstance *S;
    size_t len;
    (void)fmuResourceLocation;
    (void)visible;
    if (!functions || !functions->logger) return NULL;
    if (!instanceName || !instanceName[0]) {
        functions->logger(functions->componentEnvironment, "?", fmi2Error, "logStatusError",
                          "fmi2Instantiate: missing instance name.");
        return NULL;
    }
    if (!fmuGUID || strcmp(fmuGUID, HV_GUID) != 0) {
        functions->logger(functions->componentEnvironment, instanceName, fmi2Error,
                          "logStatusError",
                          "fmi2Instantiate: wrong GUID (modelDescription.xml and binary differ).");
        return NULL;
    }
    if (fmuType != fmi2ModelExchange && fmuType != fmi2CoSimulation) {
        functions->logger(functions->componentEnvironment, instanceName, fmi2Error,
                          "logStatusError", "fmi2Instantiate: unknown fmuType.");
        return NULL;
    }
    /* canNotUseMemoryManagementFunctions="true": plain calloc/free */
    S = (HvInstance *)calloc(1, sizeof(HvInstance));
    if (!S) return NULL;
    len = strlen(instanceName);
    S->name = (char *)malloc(len + 1);
    if (!S->name) {
        free(S);
        return NULL;
    }
    memcpy(S->name, instanceName, len + 1);
    S->cb = *functions;
    S->logging_on = loggingOn ? 1 : 0;
    reset_data(&S->d, fmuType == fmi2ModelExchange);
    log_event(S, "fmi2Instantiate: %s instance created",
              S->d.is_me ? "Model Exchange" : "Co-Simulation");
    return S;
}

void fmi2FreeInstance(fmi2Component c) {
    HvInstance *S = (HvInstance *)c;
    if (!S) return;
    free(S->name);
    free(S);
}

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories,
                               const fmi2String categories[]) {
    size_t i;
    BEGIN("fmi2SetDebugLogging", ST_ANY);
    for (i = 0; i < nCategories; i++) {
        if (!categories || !categories[i] ||
            (strcmp(categories[i], "logEvents") != 0 &&
             strcmp(categories[i], "logStatusWarning") != 0 &&
             strcmp(categories[i], "logStatusError") != 0)) {
            return log_error(S, "fmi2SetDebugLogging: unknown log category '%s'",
                             (categories && categories[i]) ? categories[i] : "(null)");
        }
    }
    S->logging_on = loggingOn ? 1 : 0;
    return fmi2OK;
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined,
                               fmi2Real tolerance, fmi2Real startTime,
                               fmi2Boolean stopTimeDefined, fmi2Real stopTime) {
    BEGIN("fmi2SetupExperiment", ST_INSTANTIATED);
    (void)toleranceDefined;
    (void)tolerance;
    if (!isfinite(startTime)) return log_error(S, "fmi2SetupExperiment: startTime is not finite");
    if (stopTimeDefined && !(stopTime >= startTime))
        return log_error(S, "fmi2SetupExperiment: stopTime %g < startTime %g", stopTime,
                         startTime);
    S->d.time = startTime;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    BEGIN("fmi2EnterInitializationMode", ST_INSTANTIATED);
    S->d.mode = ST_INIT;
    S->d.dirty = 1;
    log_event(S, "entered InitializationMode");
    return fmi2OK;
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    int rc;
    fmi2Status status = fmi2OK;
    BEGIN("fmi2ExitInitializationMode", ST_INIT);
    rc = hv_check_parameters(S->d.v, S->msg, sizeof(S->msg));
    if (rc == HV_ERROR) {
        log_text(S, fmi2Error, "logStatusError", S->msg);
        return fmi2Error; /* stays in InitializationMode: the parameters can be corrected */
    }
    if (rc == HV_WARNING) {
        log_text(S, fmi2Warning, "logStatusWarning", S->msg);
        status = fmi2Warning;
    }
    hv_initial_state(S->d.v, S->d.xs);
    if (hv_check_state(S->d.xs, S->msg, sizeof(S->msg)) != HV_OK) {
        return log_error(S, "initial state (x0..r0) rejected: %s", S->msg);
    }
    hv_compute(S->d.v, S->d.xs);
    S->d.dirty = 0;
    S->d.visible = hv_visible(S->d.v, S->d.xs);
    S->d.mode = S->d.is_me ? ST_EVENT : ST_STEP_COMPLETE;
    log_event(S, "left InitializationMode -> %s", mode_name(S->d.mode));
    return status;
}

fmi2Status fmi2Terminate(fmi2Component c) {
    BEGIN("fmi2Terminate", ST_EVENT | ST_CONT | ST_STEP_COMPLETE | ST_STEP_FAILED);
    S->d.mode = ST_TERMINATED;
    return fmi2OK;
}

fmi2Status fmi2Reset(fmi2Component c) {
    BEGIN("fmi2Reset", ST_ANY);
    reset_data(&S->d, S->d.is_me);
    log_event(S, "fmi2Reset");
    return fmi2OK;
}

/* ------------------------------------------------------------------------------------------ */
/* getters and setters */

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                       fmi2Real value[]) {
    size_t i;
    BEGIN("fmi2GetReal", ST_GET);
    if (nvr == 0) return fmi2OK;
    if (!vr || !value) return log_error(S, "fmi2GetReal: NULL argument");
    for (i = 0; i < nvr; i++) {
        if (vr[i] >= HV_N_REAL)
            return log_error(S, "fmi2GetReal: %u is not the value reference of a Real", vr[i]);
    }
    update(&S->d);
    for (i = 0; i < nvr; i++) value[i] = S->d.v[vr[i]];
    return fmi2OK;
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                       const fmi2Real value[]) {
    size_t i;
    int before_init;
    BEGIN("fmi2SetReal", ST_SET);
    if (nvr == 0) return fmi2OK;
    if (!vr || !value) return log_error(S, "fmi2SetReal: NULL argument");
    before_init = (S->d.mode & (ST_INSTANTIATED | ST_INIT)) != 0;
    /* validate everything first: a rejected call changes nothing */
    for (i = 0; i < nvr; i++) {
        if (vr[i] >= HV_N_REAL)
            return log_error(S, "fmi2SetReal: %u is not the value reference of a Real", vr[i]);
        if (is_param(vr[i])) {
            if (!before_init)
                return log_error(S,
                                 "fmi2SetReal: parameter %s is fixed: it cannot be set after "
                                 "fmi2ExitInitializationMode",
                                 hv_real_names[vr[i]]);
        } else if (!is_input(vr[i])) {
            return log_error(S, "fmi2SetReal: %s is not an input or a parameter (read only)",
                             hv_real_names[vr[i]]);
        }
        if (!isfinite(value[i]))
            return log_error(S, "fmi2SetReal: %s = %g rejected: not finite", hv_real_names[vr[i]],
                             value[i]);
    }
    for (i = 0; i < nvr; i++) S->d.v[vr[i]] = value[i];
    S->d.dirty = 1;
    return fmi2OK;
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          fmi2Integer value[]) {
    BEGIN("fmi2GetInteger", ST_GET);
    (void)value;
    if (nvr == 0) return fmi2OK;
    return log_error(S, "fmi2GetInteger: the model has no Integer variables (vr %u)",
                     vr ? vr[0] : 0u);
}

fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          const fmi2Integer value[]) {
    BEGIN("fmi2SetInteger", ST_SET);
    (void)value;
    if (nvr == 0) return fmi2OK;
    return log_error(S, "fmi2SetInteger: the model has no Integer variables (vr %u)",
                     vr ? vr[0] : 0u);
}

fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          fmi2Boolean value[]) {
    size_t i;
    BEGIN("fmi2GetBoolean", ST_GET);
    if (nvr == 0) return fmi2OK;
    if (!vr || !value) return log_error(S, "fmi2GetBoolean: NULL argument");
    for (i = 0; i < nvr; i++) {
        if (vr[i] != VR_visible)
            return log_error(S, "fmi2GetBoolean: %u is not the value reference of a Boolean",
                             vr[i]);
    }
    if (S->d.mode & ST_INIT) {
        /* initial unknown: computed from the parameters */
        update(&S->d);
        S->d.visible = hv_visible(S->d.v, S->d.xs);
    }
    for (i = 0; i < nvr; i++) value[i] = S->d.visible ? fmi2True : fmi2False;
    return fmi2OK;
}

fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          const fmi2Boolean value[]) {
    BEGIN("fmi2SetBoolean", ST_SET);
    (void)value;
    if (nvr == 0) return fmi2OK;
    if (vr && vr[0] == VR_visible)
        return log_error(S, "fmi2SetBoolean: %s is an output (read only)",
                         hv_boolean_names[VR_visible - HV_VR_FIRST_BOOLEAN]);
    return log_error(S, "fmi2SetBoolean: %u is not the value reference of a Boolean input",
                     vr ? vr[0] : 0u);
}

fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                         fmi2String value[]) {
    BEGIN("fmi2GetString", ST_GET);
    (void)value;
    if (nvr == 0) return fmi2OK;
    return log_error(S, "fmi2GetString: the model has no String variables (vr %u)",
                     vr ? vr[0] : 0u);
}

fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                         const fmi2String value[]) {
    BEGIN("fmi2SetString", ST_SET);
    (void)value;
    if (nvr == 0) return fmi2OK;
    return log_error(S, "fmi2SetString: the model has no String variables (vr %u)",
                     vr ? vr[0] : 0u);
}

/* ------------------------------------------------------------------------------------------ */
/* FMU state */

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    HvData *d;
    BEGIN("fmi2GetFMUstate", ST_FMUSTATE);
    if (!FMUstate) return log_error(S, "fmi2GetFMUstate: NULL argument");
    d = (HvData *)*FMUstate;
    if (!d) {
        d = (HvData *)malloc(sizeof(HvData));
        if (!d) return log_error(S, "fmi2GetFMUstate: out of memory");
    } else if (d->magic != HV_STATE_MAGIC) {
        return log_error(S, "fmi2GetFMUstate: the FMUstate to overwrite is not one of this FMU");
    }
    *d = S->d;
    *FMUstate = d;
    return fmi2OK;
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate) {
    const HvData *d = (const HvData *)FMUstate;
    BEGIN("fmi2SetFMUstate", ST_FMUSTATE);
    if (!d) return log_error(S, "fmi2SetFMUstate: NULL FMUstate");
    if (d->magic != HV_STATE_MAGIC || d->version != HV_STATE_VERSION ||
        d->size != sizeof(HvData))
        return log_error(S, "fmi2SetFMUstate: not an FMUstate of this FMU");
    if (d->is_me != S->d.is_me)
        return log_error(S, "fmi2SetFMUstate: state of a %s instance given to a %s instance",
                         d->is_me ? "Model Exchange" : "Co-Simulation",
                         S->d.is_me ? "Model Exchange" : "Co-Simulation");
    S->d = *d;
    return fmi2OK;
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    BEGIN("fmi2FreeFMUstate", ST_FMUSTATE);
    if (!FMUstate) return fmi2OK;
    free(*FMUstate);
    *FMUstate = NULL;
    return fmi2OK;
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate FMUstate, size_t *size) {
    BEGIN("fmi2SerializedFMUstateSize", ST_FMUSTATE);
    if (!FMUstate || !size) return log_error(S, "fmi2SerializedFMUstateSize: NULL argument");
    *size = sizeof(HvData);
    return fmi2OK;
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate FMUstate,
                                 fmi2Byte serializedState[], size_t size) {
    const HvData *d = (const HvData *)FMUstate;
    BEGIN("fmi2SerializeFMUstate", ST_FMUSTATE);
    if (!d || !serializedState) return log_error(S, "fmi2SerializeFMUstate: NULL argument");
    if (d->magic != HV_STATE_MAGIC) return log_error(S, "fmi2SerializeFMUstate: bad FMUstate");
    if (size < sizeof(HvData))
        return log_error(S, "fmi2SerializeFMUstate: buffer of %lu bytes, %lu needed",
                         (unsigned long)size, (unsigned long)sizeof(HvData));
    memcpy(serializedState, d, sizeof(HvData));
    return fmi2OK;
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte serializedState[],
                                   size_t size, fmi2FMUstate *FMUstate) {
    HvData tmp, *d;
    BEGIN("fmi2DeSerializeFMUstate", ST_FMUSTATE);
    if (!serializedState || !FMUstate) return log_error(S, "fmi2DeSerializeFMUstate: NULL argument");
    if (size != sizeof(HvData))
        return log_error(S, "fmi2DeSerializeFMUstate: %lu bytes, expected %lu",
                         (unsigned long)size, (unsigned long)sizeof(HvData));
    memcpy(&tmp, serializedState, sizeof(HvData));
    if (tmp.magic != HV_STATE_MAGIC || tmp.version != HV_STATE_VERSION ||
        tmp.size != sizeof(HvData))
        return log_error(S, "fmi2DeSerializeFMUstate: not a serialized state of this FMU");
    if (!(tmp.mode & ST_ANY) || (tmp.mode & (tmp.mode - 1)))
        return log_error(S, "fmi2DeSerializeFMUstate: corrupt state (mode)");
    d = (HvData *)*FMUstate;
    if (!d) {
        d = (HvData *)malloc(sizeof(HvData));
        if (!d) return log_error(S, "fmi2DeSerializeFMUstate: out of memory");
    }
    *d = tmp;
    *FMUstate = d;
    return fmi2OK;
}

/* ------------------------------------------------------------------------------------------ */
/* directional derivatives
 *
 * Central differences in double precision, column by column over the knowns:
 *   dvUnknown = sum_j dvKnown[j] * (f(k + h_j e_j) - f(k - h_j e_j)) / (2 h_j),
 *   h_j = eps^(1/3) * max(1, |k_j|)  (eps^(1/3) ~ 6.1e-6).
 * Truncation error ~ h^2 |f'''| / 6 and rounding ~ eps |f| / h balance at h ~ eps^(1/3), giving a
 * relative accuracy ~ eps^(2/3) ~ 4e-11 for the smooth functions of this model (the only
 * non-smooth output, `visible`, is Boolean and not differentiated). Knowns: Real inputs and, in
 * ME, continuous states (their output VRs); CS/ME both supported. Unknowns: any Real output or
 * state derivative.
 */
static int state_index_of(fmi2ValueReference vr) {
    static const unsigned state_vr[HV_N_STATES] = HV_STATE_VRS;
    int i;
    for (i = 0; i < HV_N_STATES; i++)
        if (state_vr[i] == vr) return i;
    return -1;
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[],
                                        size_t nUnknown, const fmi2ValueReference vKnown_ref[],
                                        size_t nKnown, const fmi2Real dvKnown[],
                                        fmi2Real dvUnknown[]) {
    const double cbrt_eps = 6.0554544523933395e-06; /* DBL_EPSILON^(1/3) */
    HvData plus, minus;
    size_t i, j;
    BEGIN("fmi2GetDirectionalDerivative", ST_GET);
    if ((nUnknown && (!vUnknown_ref || !dvUnknown)) || (nKnown && (!vKnown_ref || !dvKnown)))
        return log_error(S, "fmi2GetDirectionalDerivative: NULL argument");
    for (i = 0; i < nUnknown; i++) {
        fmi2ValueReference u = vUnknown_ref[i];
        if (u >= HV_N_REAL || u < HV_VR_FIRST_OUTPUT)
            return log_error(S,
                             "fmi2GetDirectionalDerivative: unknown vr %u is not a Real output "
                             "or state derivative",
                             u);
    }
    for (j = 0; j < nKnown; j++) {
        fmi2ValueReference k = vKnown_ref[j];
        if (!is_input(k) && state_index_of(k) < 0)
            return log_error(S,
                             "fmi2GetDirectionalDerivative: known vr %u is not an input or a "
                             "continuous state",
                             k);
        if (!isfinite(dvKnown[j]))
            return log_error(S, "fmi2GetDirectionalDerivative: dvKnown[%lu] is not finite",
                             (unsigned long)j);
    }
    update(&S->d);
    for (i = 0; i < nUnknown; i++) dvUnknown[i] = 0.0;
    for (j = 0; j < nKnown; j++) {
        fmi2ValueReference k = vKnown_ref[j];
        int si = state_index_of(k);
        double base, h;
        if (dvKnown[j] == 0.0) continue;
        plus = S->d;
        minus = S->d;
        base = si >= 0 ? S->d.xs[si] : S->d.v[k];
        h = cbrt_eps * (fabs(base) > 1.0 ? fabs(base) : 1.0);
        if (si >= 0) {
            plus.xs[si] = base + h;
            minus.xs[si] = base - h;
        } else {
            plus.v[k] = base + h;
            minus.v[k] = base - h;
        }
        h = (si >= 0 ? plus.xs[si] - minus.xs[si] : plus.v[k] - minus.v[k]); /* exact 2h */
        hv_compute(plus.v, plus.xs);
        hv_compute(minus.v, minus.xs);
        for (i = 0; i < nUnknown; i++) {
            fmi2ValueReference u = vUnknown_ref[i];
            dvUnknown[i] += dvKnown[j] * (plus.v[u] - minus.v[u]) / h;
        }
    }
    return fmi2OK;
}

/* ------------------------------------------------------------------------------------------ */
/* Co-Simulation */

fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[],
                                       size_t nvr, const fmi2Integer order[],
                                       const fmi2Real value[]) {
    BEGIN("fmi2SetRealInputDerivatives", ST_INSTANTIATED | ST_INIT | ST_STEP_COMPLETE);
    (void)vr;
    (void)order;
    (void)value;
    CS_ONLY("fmi2SetRealInputDerivatives");
    if (nvr == 0) return fmi2OK;
    return log_error(S, "fmi2SetRealInputDerivatives: not supported (canInterpolateInputs=false)");
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[],
                                        size_t nvr, const fmi2Integer order[], fmi2Real value[]) {
    BEGIN("fmi2GetRealOutputDerivatives",
          ST_STEP_COMPLETE | ST_STEP_FAILED | ST_TERMINATED | ST_ERROR);
    (void)vr;
    (void)order;
    (void)value;
    CS_ONLY("fmi2GetRealOutputDerivatives");
    if (nvr == 0) return fmi2OK;
    return log_error(S, "fmi2GetRealOutputDerivatives: not supported (maxOutputDerivativeOrder=0)");
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint,
                      fmi2Real communicationStepSize, fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
    double tol;
    BEGIN("fmi2DoStep", ST_STEP_COMPLETE);
    (void)noSetFMUStatePriorToCurrentPoint;
    CS_ONLY("fmi2DoStep");
    if (!isfinite(currentCommunicationPoint) || !isfinite(communicationStepSize) ||
        communicationStepSize < 0.0)
        return log_error(S, "fmi2DoStep: invalid communication point %g or step size %g",
                         currentCommunicationPoint, communicationStepSize);
    tol = 1e-9 * (fabs(S->d.time) > 1.0 ? fabs(S->d.time) : 1.0);
    if (fabs(currentCommunicationPoint - S->d.time) > tol)
        return log_error(S, "fmi2DoStep: currentCommunicationPoint = %.17g but the FMU is at t = %.17g",
                         currentCommunicationPoint, S->d.time);
    if (hv_advance(S->d.v, S->d.xs, communicationStepSize, S->msg, sizeof(S->msg)) != HV_OK) {
        S->d.mode = ST_ERROR;
        S->d.dirty = 1;
        return log_error(S, "fmi2DoStep at t = %g: %s", S->d.time, S->msg);
    }
    S->d.time = currentCommunicationPoint + communicationStepSize;
    S->d.dirty = 1;
    S->d.visible = hv_visible(S->d.v, S->d.xs);
    return fmi2OK;
}

fmi2Status fmi2CancelStep(fmi2Component c) {
    BEGIN("fmi2CancelStep", 0); /* only allowed in StepInProgress, which this FMU never enters */
    return fmi2Error;
}

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value) {
    BEGIN("fmi2GetStatus", ST_STEP_COMPLETE | ST_STEP_FAILED | ST_TERMINATED);
    (void)s;
    (void)value;
    CS_ONLY("fmi2GetStatus");
    return log_error(S, "fmi2GetStatus: only meaningful after fmi2DoStep returned fmi2Pending");
}

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value) {
    BEGIN("fmi2GetRealStatus", ST_STEP_COMPLETE | ST_STEP_FAILED | ST_TERMINATED | ST_ERROR);
    CS_ONLY("fmi2GetRealStatus");
    if (s == fmi2LastSuccessfulTime && value) {
        *value = S->d.time;
        return fmi2OK;
    }
    return log_error(S, "fmi2GetRealStatus: only fmi2LastSuccessfulTime is available");
}

fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value) {
    BEGIN("fmi2GetIntegerStatus", ST_STEP_COMPLETE | ST_STEP_FAILED | ST_TERMINATED);
    (void)s;
    (void)value;
    CS_ONLY("fmi2GetIntegerStatus");
    return log_error(S, "fmi2GetIntegerStatus: no integer status");
}

fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value) {
    BEGIN("fmi2GetBooleanStatus", ST_STEP_COMPLETE | ST_STEP_FAILED | ST_TERMINATED);
    CS_ONLY("fmi2GetBooleanStatus");
    if (s == fmi2Terminated && value) {
        *value = fmi2False;
        return fmi2OK;
    }
    return log_error(S, "fmi2GetBooleanStatus: only fmi2Terminated is available");
}

fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value) {
    BEGIN("fmi2GetStringStatus", ST_STEP_COMPLETE | ST_STEP_FAILED | ST_TERMINATED);
    (void)s;
    (void)value;
    CS_ONLY("fmi2GetStringStatus");
    return log_error(S, "fmi2GetStringStatus: no string status");
}

/* ------------------------------------------------------------------------------------------ */
/* Model Exchange */

fmi2Status fmi2EnterEventMode(fmi2Component c) {
    BEGIN("fmi2EnterEventMode", ST_EVENT | ST_CONT);
    ME_ONLY("fmi2EnterEventMode");
    S->d.mode = ST_EVENT;
    return fmi2OK;
}

fmi2Status fmi2NewDiscreteStates(fmi2Component c, fmi2EventInfo *eventInfo) {
    int vis;
    BEGIN("fmi2NewDiscreteStates", ST_EVENT);
    ME_ONLY("fmi2NewDiscreteStates");
    if (!eventInfo) return log_error(S, "fmi2NewDiscreteStates: NULL eventInfo");
    update(&S->d);
    vis = hv_visible(S->d.v, S->d.xs);
    if (vis != S->d.visible) log_event(S, "t = %g: visible -> %d", S->d.time, vis);
    S->d.visible = vis;
    eventInfo->newDiscreteStatesNeeded = fmi2False;
    eventInfo->terminateSimulation = fmi2False;
    eventInfo->nominalsOfContinuousStatesChanged = fmi2False;
    eventInfo->valuesOfContinuousStatesChanged = fmi2False;
    eventInfo->nextEventTimeDefined = fmi2False;
    eventInfo->nextEventTime = 0.0;
    return fmi2OK;
}

fmi2Status fmi2EnterContinuousTimeMode(fmi2Component c) {
    BEGIN("fmi2EnterContinuousTimeMode", ST_EVENT);
    ME_ONLY("fmi2EnterContinuousTimeMode");
    S->d.mode = ST_CONT;
    return fmi2OK;
}

fmi2Status fmi2CompletedIntegratorStep(fmi2Component c, fmi2Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi2Boolean *enterEventMode,
                                       fmi2Boolean *terminateSimulation) {
    BEGIN("fmi2CompletedIntegratorStep", ST_CONT);
    (void)noSetFMUStatePriorToCurrentPoint;
    ME_ONLY("fmi2CompletedIntegratorStep");
    if (!enterEventMode || !terminateSimulation)
        return log_error(S, "fmi2CompletedIntegratorStep: NULL argument");
    *enterEventMode = fmi2False;
    *terminateSimulation = fmi2False;
    if (hv_check_state(S->d.xs, S->msg, sizeof(S->msg)) != HV_OK) {
        S->d.mode = ST_ERROR;
        return log_error(S, "t = %g: %s", S->d.time, S->msg);
    }
    return fmi2OK;
}

fmi2Status fmi2SetTime(fmi2Component c, fmi2Real time) {
    BEGIN("fmi2SetTime", ST_EVENT | ST_CONT);
    ME_ONLY("fmi2SetTime");
    if (!isfinite(time)) return log_error(S, "fmi2SetTime: time is not finite");
    S->d.time = time;
    return fmi2OK;
}

fmi2Status fmi2SetContinuousStates(fmi2Component c, const fmi2Real x[], size_t nx) {
    static const char *const names[HV_N_STATES] = {"x",  "y",  "z",  "vx", "vy", "vz", "qw",
                                                   "qx", "qy", "qz", "p",  "q",  "r"};
    size_t i;
    BEGIN("fmi2SetContinuousStates", ST_CONT);
    ME_ONLY("fmi2SetContinuousStates");
    if (nx != HV_N_STATES) return log_error(S, "fmi2SetContinuousStates: nx = %lu, expected %d",
                                            (unsigned long)nx, HV_N_STATES);
    if (!x) return log_error(S, "fmi2SetContinuousStates: NULL argument");
    for (i = 0; i < nx; i++)
        if (!isfinite(x[i]))
            return log_error(S, "fmi2SetContinuousStates: state %s = %g is not finite", names[i],
                             x[i]);
    memcpy(S->d.xs, x, sizeof(S->d.xs));
    S->d.dirty = 1;
    return fmi2OK;
}

fmi2Status fmi2GetContinuousStates(fmi2Component c, fmi2Real x[], size_t nx) {
    BEGIN("fmi2GetContinuousStates", ST_INIT | ST_EVENT | ST_CONT | ST_TERMINATED | ST_ERROR);
    ME_ONLY("fmi2GetContinuousStates");
    if (nx != HV_N_STATES) return log_error(S, "fmi2GetContinuousStates: nx = %lu, expected %d",
                                            (unsigned long)nx, HV_N_STATES);
    if (!x) return log_error(S, "fmi2GetContinuousStates: NULL argument");
    update(&S->d);
    memcpy(x, S->d.xs, sizeof(S->d.xs));
    return fmi2OK;
}

fmi2Status fmi2GetDerivatives(fmi2Component c, fmi2Real derivatives[], size_t nx) {
    size_t i;
    BEGIN("fmi2GetDerivatives", ST_INIT | ST_EVENT | ST_CONT | ST_TERMINATED | ST_ERROR);
    ME_ONLY("fmi2GetDerivatives");
    if (nx != HV_N_STATES) return log_error(S, "fmi2GetDerivatives: nx = %lu, expected %d",
                                            (unsigned long)nx, HV_N_STATES);
    if (!derivatives) return log_error(S, "fmi2GetDerivatives: NULL argument");
    update(&S->d);
    for (i = 0; i < nx; i++) {
        derivatives[i] = S->d.v[HV_VR_FIRST_DER + i];
        if (!isfinite(derivatives[i]))
            return log_error(S, "fmi2GetDerivatives: %s is not finite at t = %g",
                             hv_real_names[HV_VR_FIRST_DER + i], S->d.time);
    }
    return fmi2OK;
}

fmi2Status fmi2GetEventIndicators(fmi2Component c, fmi2Real eventIndicators[], size_t ni) {
    BEGIN("fmi2GetEventIndicators", ST_INIT | ST_EVENT | ST_CONT | ST_TERMINATED | ST_ERROR);
    ME_ONLY("fmi2GetEventIndicators");
    if (ni != HV_N_EVENT_INDICATORS)
        return log_error(S, "fmi2GetEventIndicators: ni = %lu, expected %d", (unsigned long)ni,
                         HV_N_EVENT_INDICATORS);
    if (!eventIndicators) return log_error(S, "fmi2GetEventIndicators: NULL argument");
    update(&S->d);
    hv_event_indicators(S->d.v, S->d.xs, eventIndicators);
    return fmi2OK;
}

fmi2Status fmi2GetNominalsOfContinuousStates(fmi2Component c, fmi2Real x_nominal[], size_t nx) {
    size_t i;
    BEGIN("fmi2GetNominalsOfContinuousStates", ST_INSTANTIATED | ST_INIT | ST_EVENT | ST_CONT | ST_TERMINATED | ST_ERROR);
    ME_ONLY("fmi2GetNominalsOfContinuousStates");
    if (nx != HV_N_STATES) return log_error(S, "fmi2GetNominalsOfContinuousStates: nx = %lu, expected %d",
                                            (unsigned long)nx, HV_N_STATES);
    if (!x_nominal) return log_error(S, "fmi2GetNominalsOfContinuousStates: NULL argument");
    for (i = 0; i < nx; i++) x_nominal[i] = 1.0;
    return fmi2OK;
}
