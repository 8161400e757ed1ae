/*
 * FMI 2.0 Co-Simulation + Model Exchange glue for the helicopter plant (equations: model.c).
 *
 * The FMI-independent work (instance data, validation, the CS step, FMU states, directional
 * derivatives, the ME calls) is shared with the FMI 3.0 glue in fmi_common.c; this file maps the
 * FMI 2.0 API onto it: types, callbacks, the state machine of each call, and the calls that only
 * exist in FMI 2.0 (fmi2SetupExperiment, fmi2GetStatus, ...).
 *
 * - No global mutable state: everything lives in the instance (Hv2Instance); the FMU state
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
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"
#include "fmi_common.h"

/* the shared code returns fmi2Status values and takes fmi2ValueReference arrays */
typedef char hv_check_status_ok[(HVS_OK == (int)fmi2OK && HVS_WARNING == (int)fmi2Warning &&
                                 HVS_ERROR == (int)fmi2Error) ? 1 : -1];
typedef char hv_check_vr_size[sizeof(fmi2ValueReference) == sizeof(uint32_t) ? 1 : -1];
#define VRS(p) ((const uint32_t *)(const void *)(p))

#define HV_STATE_MAGIC 0x48565331u /* "HVS1" */

typedef struct {
    HvCommon c; /* first member: an Hv2Instance* is an HvCommon* */
    fmi2CallbackFunctions cb;
} Hv2Instance;

/* ------------------------------------------------------------------------------------------ */
/* logging */

static void emit2(HvCommon *c, int status, const char *category, const char *text) {
    Hv2Instance *S = (Hv2Instance *)c;
    char buf[2048];
    size_t i, j = 0;
    if (!S->cb.logger) return;
    /* the FMI 2.0 logger treats `message` as a printf format: escape '%' */
    for (i = 0; text[i] && j + 2 < sizeof(buf); i++) {
        if (text[i] == '%') buf[j++] = '%';
        buf[j++] = text[i];
    }
    buf[j] = '\0';
    S->cb.logger(S->cb.componentEnvironment, c->name, (fmi2Status)status, category, buf);
}

static const HvFlavour FLAVOUR2 = {"fmi2", "FMI 2.0", "Real", "StepComplete", HV_STATE_MAGIC, 0,
                                   emit2};

#define BEGIN(fn, allowed)                                      \
    HvCommon *S = (HvCommon *)c;                                \
    if (!S) return fmi2Error;                                   \
    if (hv_bad_state(S, fn, allowed)) return fmi2Error

#define ME_ONLY(fn) \
    if (hv_me_only(S, fn)) return fmi2Error
#define CS_ONLY(fn) \
    if (hv_cs_only(S, fn)) return fmi2Error

/* ------------------------------------------------------------------------------------------ */
/* instance life cycle */

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation,
                              const fmi2CallbackFunctions *functions, fmi2Boolean visible,
                              fmi2Boolean loggingOn) {
    Hv2Instance *S;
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
    S = (Hv2Instance *)calloc(1, sizeof(Hv2Instance));
    if (!S) return NULL;
    S->cb = *functions;
    if (!hv_setup(&S->c, &FLAVOUR2, instanceName, fmuType == fmi2ModelExchange, loggingOn)) {
        free(S);
        return NULL;
    }
    hv_log_event(&S->c, "fmi2Instantiate: %s instance created",
                 S->c.d.is_me ? "Model Exchange" : "Co-Simulation");
    return S;
}

void fmi2FreeInstance(fmi2Component c) {
    Hv2Instance *S = (Hv2Instance *)c;
    if (!S) return;
    hv_release(&S->c);
    free(S);
}

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories,
                               const fmi2String categories[]) {
    BEGIN("fmi2SetDebugLogging", ST_ANY);
    return (fmi2Status)hv_set_debug_logging(S, "fmi2SetDebugLogging", loggingOn, nCategories,
                                            categories);
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined,
                               fmi2Real tolerance, fmi2Real startTime,
                               fmi2Boolean stopTimeDefined, fmi2Real stopTime) {
    BEGIN("fmi2SetupExperiment", ST_INSTANTIATED);
    (void)toleranceDefined;
    (void)tolerance;
    return (fmi2Status)hv_set_experiment(S, "fmi2SetupExperiment", startTime, stopTimeDefined,
                                         stopTime);
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    BEGIN("fmi2EnterInitializationMode", ST_INSTANTIATED);
    return (fmi2Status)hv_enter_initialization_mode(S);
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    BEGIN("fmi2ExitInitializationMode", ST_INIT);
    return (fmi2Status)hv_exit_initialization_mode(S);
}

fmi2Status fmi2Terminate(fmi2Component c) {
    BEGIN("fmi2Terminate", ST_EVENT | ST_CONT | ST_STEP_COMPLETE | ST_STEP_FAILED);
    S->d.mode = ST_TERMINATED;
    return fmi2OK;
}

fmi2Status fmi2Reset(fmi2Component c) {
    BEGIN("fmi2Reset", ST_ANY);
    hv_reset_data(S, S->d.is_me);
    hv_log_event(S, "fmi2Reset");
    return fmi2OK;
}

/* ------------------------------------------------------------------------------------------ */
/* getters and setters */

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                       fmi2Real value[]) {
    BEGIN("fmi2GetReal", ST_GET);
    return (fmi2Status)hv_get_reals(S, "fmi2GetReal", VRS(vr), nvr, value);
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                       const fmi2Real value[]) {
    BEGIN("fmi2SetReal", ST_SET);
    return (fmi2Status)hv_set_reals(S, "fmi2SetReal", VRS(vr), nvr, value);
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          fmi2Integer value[]) {
    BEGIN("fmi2GetInteger", ST_GET);
    (void)value;
    return (fmi2Status)hv_no_variables(S, "fmi2GetInteger", "Integer", VRS(vr), nvr);
}

fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          const fmi2Integer value[]) {
    BEGIN("fmi2SetInteger", ST_SET);
    (void)value;
    return (fmi2Status)hv_no_variables(S, "fmi2SetInteger", "Integer", VRS(vr), nvr);
}

fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          fmi2Boolean value[]) {
    size_t i;
    BEGIN("fmi2GetBoolean", ST_GET);
    if (nvr == 0) return fmi2OK;
    if (!vr || !value) return (fmi2Status)hv_log_error(S, "fmi2GetBoolean: NULL argument");
    if (hv_check_booleans(S, "fmi2GetBoolean", VRS(vr), nvr) != HVS_OK) return fmi2Error;
    for (i = 0; i < nvr; i++) value[i] = hv_boolean_value(S, vr[i]) ? fmi2True : fmi2False;
    return fmi2OK;
}

fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          const fmi2Boolean value[]) {
    BEGIN("fmi2SetBoolean", ST_SET);
    (void)value;
    return (fmi2Status)hv_set_booleans(S, "fmi2SetBoolean", VRS(vr), nvr);
}

fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                         fmi2String value[]) {
    BEGIN("fmi2GetString", ST_GET);
    (void)value;
    return (fmi2Status)hv_no_variables(S, "fmi2GetString", "String", VRS(vr), nvr);
}

fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                         const fmi2String value[]) {
    BEGIN("fmi2SetString", ST_SET);
    (void)value;
    return (fmi2Status)hv_no_variables(S, "fmi2SetString", "String", VRS(vr), nvr);
}

/* ------------------------------------------------------------------------------------------ */
/* FMU state */

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    BEGIN("fmi2GetFMUstate", ST_FMUSTATE);
    return (fmi2Status)hv_get_fmu_state(S, "fmi2GetFMUstate", FMUstate);
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate) {
    BEGIN("fmi2SetFMUstate", ST_FMUSTATE);
    return (fmi2Status)hv_set_fmu_state(S, "fmi2SetFMUstate", FMUstate);
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    BEGIN("fmi2FreeFMUstate", ST_FMUSTATE);
    hv_free_fmu_state(FMUstate);
    return fmi2OK;
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate FMUstate, size_t *size) {
    BEGIN("fmi2SerializedFMUstateSize", ST_FMUSTATE);
    return (fmi2Status)hv_serialized_size(S, "fmi2SerializedFMUstateSize", FMUstate, size);
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate FMUstate,
                                 fmi2Byte serializedState[], size_t size) {
    BEGIN("fmi2SerializeFMUstate", ST_FMUSTATE);
    return (fmi2Status)hv_serialize(S, "fmi2SerializeFMUstate", FMUstate, serializedState, size);
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte serializedState[],
                                   size_t size, fmi2FMUstate *FMUstate) {
    BEGIN("fmi2DeSerializeFMUstate", ST_FMUSTATE);
    return (fmi2Status)hv_deserialize(S, "fmi2DeSerializeFMUstate", serializedState, size,
                                      FMUstate);
}

/* ------------------------------------------------------------------------------------------ */
/* directional derivatives (central differences: see fmi_common.c) */

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[],
                                        size_t nUnknown, const fmi2ValueReference vKnown_ref[],
                                        size_t nKnown, const fmi2Real dvKnown[],
                                        fmi2Real dvUnknown[]) {
    BEGIN("fmi2GetDirectionalDerivative", ST_GET);
    return (fmi2Status)hv_directional_derivative(S, "fmi2GetDirectionalDerivative",
                                                 VRS(vUnknown_ref), nUnknown, VRS(vKnown_ref),
                                                 nKnown, dvKnown, dvUnknown);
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
    return (fmi2Status)hv_log_error(
        S, "fmi2SetRealInputDerivatives: not supported (canInterpolateInputs=false)");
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
    return (fmi2Status)hv_log_error(
        S, "fmi2GetRealOutputDerivatives: not supported (maxOutputDerivativeOrder=0)");
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint,
                      fmi2Real communicationStepSize, fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
    BEGIN("fmi2DoStep", ST_STEP_COMPLETE);
    (void)noSetFMUStatePriorToCurrentPoint;
    CS_ONLY("fmi2DoStep");
    return (fmi2Status)hv_do_step(S, "fmi2DoStep", currentCommunicationPoint,
                                  communicationStepSize);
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
    return (fmi2Status)hv_log_error(
        S, "fmi2GetStatus: only meaningful after fmi2DoStep returned fmi2Pending");
}

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value) {
    BEGIN("fmi2GetRealStatus", ST_STEP_COMPLETE | ST_STEP_FAILED | ST_TERMINATED | ST_ERROR);
    CS_ONLY("fmi2GetRealStatus");
    if (s == fmi2LastSuccessfulTime && value) {
        *value = S->d.time;
        return fmi2OK;
    }
    return (fmi2Status)hv_log_error(S, "fmi2GetRealStatus: only fmi2LastSuccessfulTime is available");
}

fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value) {
    BEGIN("fmi2GetIntegerStatus", ST_STEP_COMPLETE | ST_STEP_FAILED | ST_TERMINATED);
    (void)s;
    (void)value;
    CS_ONLY("fmi2GetIntegerStatus");
    return (fmi2Status)hv_log_error(S, "fmi2GetIntegerStatus: no integer status");
}

fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value) {
    BEGIN("fmi2GetBooleanStatus", ST_STEP_COMPLETE | ST_STEP_FAILED | ST_TERMINATED);
    CS_ONLY("fmi2GetBooleanStatus");
    if (s == fmi2Terminated && value) {
        *value = fmi2False;
        return fmi2OK;
    }
    return (fmi2Status)hv_log_error(S, "fmi2GetBooleanStatus: only fmi2Terminated is available");
}

fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value) {
    BEGIN("fmi2GetStringStatus", ST_STEP_COMPLETE | ST_STEP_FAILED | ST_TERMINATED);
    (void)s;
    (void)value;
    CS_ONLY("fmi2GetStringStatus");
    return (fmi2Status)hv_log_error(S, "fmi2GetStringStatus: no string status");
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
    BEGIN("fmi2NewDiscreteStates", ST_EVENT);
    ME_ONLY("fmi2NewDiscreteStates");
    if (!eventInfo) return (fmi2Status)hv_log_error(S, "fmi2NewDiscreteStates: NULL eventInfo");
    hv_update_discrete_states(S);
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
        return (fmi2Status)hv_log_error(S, "fmi2CompletedIntegratorStep: NULL argument");
    *enterEventMode = fmi2False;
    *terminateSimulation = fmi2False;
    return (fmi2Status)hv_completed_integrator_step(S);
}

fmi2Status fmi2SetTime(fmi2Component c, fmi2Real time) {
    BEGIN("fmi2SetTime", ST_EVENT | ST_CONT);
    ME_ONLY("fmi2SetTime");
    return (fmi2Status)hv_set_time(S, "fmi2SetTime", time);
}

fmi2Status fmi2SetContinuousStates(fmi2Component c, const fmi2Real x[], size_t nx) {
    BEGIN("fmi2SetContinuousStates", ST_CONT);
    ME_ONLY("fmi2SetContinuousStates");
    return (fmi2Status)hv_set_continuous_states(S, "fmi2SetContinuousStates", x, nx);
}

fmi2Status fmi2GetContinuousStates(fmi2Component c, fmi2Real x[], size_t nx) {
    BEGIN("fmi2GetContinuousStates", ST_ME_EVAL);
    ME_ONLY("fmi2GetContinuousStates");
    return (fmi2Status)hv_get_continuous_states(S, "fmi2GetContinuousStates", x, nx);
}

fmi2Status fmi2GetDerivatives(fmi2Component c, fmi2Real derivatives[], size_t nx) {
    BEGIN("fmi2GetDerivatives", ST_ME_EVAL);
    ME_ONLY("fmi2GetDerivatives");
    return (fmi2Status)hv_get_derivatives(S, "fmi2GetDerivatives", derivatives, nx);
}

fmi2Status fmi2GetEventIndicators(fmi2Component c, fmi2Real eventIndicators[], size_t ni) {
    BEGIN("fmi2GetEventIndicators", ST_ME_EVAL);
    ME_ONLY("fmi2GetEventIndicators");
    return (fmi2Status)hv_get_event_indicators(S, "fmi2GetEventIndicators", eventIndicators, ni);
}

fmi2Status fmi2GetNominalsOfContinuousStates(fmi2Component c, fmi2Real x_nominal[], size_t nx) {
    BEGIN("fmi2GetNominalsOfContinuousStates", ST_INSTANTIATED | ST_ME_EVAL);
    ME_ONLY("fmi2GetNominalsOfContinuousStates");
    return (fmi2Status)hv_get_nominals(S, "fmi2GetNominalsOfContinuousStates", x_nominal, nx);
}
