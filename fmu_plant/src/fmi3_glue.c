/*
 * FMI 3.0 Co-Simulation + Model Exchange glue for the helicopter plant (equations: model.c).
 *
 * The FMI-independent work is shared with the FMI 2.0 glue in fmi_common.c (same validation,
 * same RK4 Co-Simulation step with sub-steps <= h_max, same FMU state layout, same central-
 * difference derivatives): both FMUs compute bit-identical results. This file maps the FMI 3.0
 * API onto it: types, the logMessage callback, the state machine of each call, and the calls
 * that are new in 3.0. Every function of fmi3Functions.h is exported; those of features this FMU
 * does not declare (Scheduled Execution, clocks, configuration mode, intermediate update, event
 * mode in Co-Simulation, per-element dependencies, other variable types) return fmi3Error with
 * a log message (or fmi3OK for an empty request of a variable type the model does not have).
 *
 * - Calls in a state the FMI 3.0 state machine does not allow return fmi3Error with a log
 *   message and leave the instance unchanged.
 * - Rejected arguments (non-finite inputs or parameters, a fixed parameter after
 *   initialisation, unknown value references, ...) return fmi3Error, are not applied, and leave
 *   the instance usable. A diverging integration returns fmi3Error, restores the state at the
 *   start of the step and puts the instance in the Error state (fmi3Reset / fmi3SetFMUState /
 *   free only).
 * - Errors and warnings are always logged (when a logMessage callback was given); debug
 *   messages only with loggingOn / fmi3SetDebugLogging.
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi3Functions.h"
#include "fmi_common.h"

typedef char hv_check_status_ok[(HVS_OK == (int)fmi3OK && HVS_WARNING == (int)fmi3Warning &&
                                 HVS_ERROR == (int)fmi3Error) ? 1 : -1];

#define HV_STATE_MAGIC3 0x48565333u /* "HVS3": FMU states of the 3.0 FMU (not of the 2.0 one) */

typedef struct {
    HvCommon c; /* first member: an Hv3Instance* is an HvCommon* */
    fmi3InstanceEnvironment env;
    fmi3LogMessageCallback log;
} Hv3Instance;

/* ------------------------------------------------------------------------------------------ */
/* logging: in FMI 3.0 the message is plain text (no printf format, no instance name) */

static void emit3(HvCommon *c, int status, const char *category, const char *text) {
    Hv3Instance *S = (Hv3Instance *)c;
    if (!S->log) return;
    S->log(S->env, (fmi3Status)status, category, text);
}

static const HvFlavour FLAVOUR3 = {"fmi3", "FMI 3.0", "Float64", "StepMode", HV_STATE_MAGIC3, 1,
                                   emit3};

#define BEGIN(fn, allowed)                                      \
    HvCommon *S = (HvCommon *)instance;                         \
    if (!S) return fmi3Error;                                   \
    if (hv_bad_state(S, fn, allowed)) return fmi3Error

#define ME_ONLY(fn) \
    if (hv_me_only(S, fn)) return fmi3Error
#define CS_ONLY(fn) \
    if (hv_cs_only(S, fn)) return fmi3Error

/* no array variables: every scalar variable has exactly one value */
static int check_n_values(HvCommon *c, const char *fn, size_t nvr, size_t nValues) {
    if (nValues != nvr)
        return hv_log_error(c, "%s: nValues = %lu but %lu value references (no array variables)",
                            fn, (unsigned long)nValues, (unsigned long)nvr);
    return HVS_OK;
}

static fmi3Status unsupported(HvCommon *c, const char *fn, const char *why) {
    return (fmi3Status)hv_log_error(c, "%s: not supported (%s)", fn, why);
}

/* ------------------------------------------------------------------------------------------ */
/* inquire version, logging */

const char *fmi3GetVersion(void) { return fmi3Version; }

fmi3Status fmi3SetDebugLogging(fmi3Instance instance, fmi3Boolean loggingOn, size_t nCategories,
                               const fmi3String categories[]) {
    BEGIN("fmi3SetDebugLogging", ST_ANY);
    return (fmi3Status)hv_set_debug_logging(S, "fmi3SetDebugLogging", loggingOn ? 1 : 0,
                                            nCategories, categories);
}

/* ------------------------------------------------------------------------------------------ */
/* instance life cycle */

static fmi3Instance instantiate(const char *fn, fmi3String instanceName,
                                fmi3String instantiationToken, int is_me, fmi3Boolean loggingOn,
                                fmi3InstanceEnvironment env, fmi3LogMessageCallback logMessage) {
    Hv3Instance *S;
    char text[256];
    if (!instanceName || !instanceName[0]) {
        snprintf(text, sizeof(text), "%s: missing instance name.", fn);
        if (logMessage) logMessage(env, fmi3Error, "logStatusError", text);
        return NULL;
    }
    if (!instantiationToken || strcmp(instantiationToken, HV_INSTANTIATION_TOKEN) != 0) {
        snprintf(text, sizeof(text),
                 "%s: wrong instantiationToken (modelDescription.xml and binary differ).", fn);
        if (logMessage) logMessage(env, fmi3Error, "logStatusError", text);
        return NULL;
    }
    S = (Hv3Instance *)calloc(1, sizeof(Hv3Instance));
    if (!S) return NULL;
    S->env = env;
    S->log = logMessage;
    if (!hv_setup(&S->c, &FLAVOUR3, instanceName, is_me, loggingOn ? 1 : 0)) {
        free(S);
        return NULL;
    }
    hv_log_event(&S->c, "%s: %s instance '%s' created", fn,
                 is_me ? "Model Exchange" : "Co-Simulation", instanceName);
    return S;
}

fmi3Instance fmi3InstantiateModelExchange(fmi3String instanceName, fmi3String instantiationToken,
                                          fmi3String resourcePath, fmi3Boolean visible,
                                          fmi3Boolean loggingOn,
                                          fmi3InstanceEnvironment instanceEnvironment,
                                          fmi3LogMessageCallback logMessage) {
    (void)resourcePath;
    (void)visible;
    return instantiate("fmi3InstantiateModelExchange", instanceName, instantiationToken, 1,
                       loggingOn, instanceEnvironment, logMessage);
}

fmi3Instance fmi3InstantiateCoSimulation(fmi3String instanceName, fmi3String instantiationToken,
                                         fmi3String resourcePath, fmi3Boolean visible,
                                         fmi3Boolean loggingOn, fmi3Boolean eventModeUsed,
                                         fmi3Boolean earlyReturnAllowed,
                                         const fmi3ValueReference requiredIntermediateVariables[],
                                         size_t nRequiredIntermediateVariables,
                                         fmi3InstanceEnvironment instanceEnvironment,
                                         fmi3LogMessageCallback logMessage,
                                         fmi3IntermediateUpdateCallback intermediateUpdate) {
    (void)resourcePath;
    (void)visible;
    (void)earlyReturnAllowed; /* this FMU never returns early */
    (void)requiredIntermediateVariables;
    (void)intermediateUpdate; /* providesIntermediateUpdate = false: never called */
    if (eventModeUsed) {
        if (logMessage)
            logMessage(instanceEnvironment, fmi3Error, "logStatusError",
                       "fmi3InstantiateCoSimulation: eventModeUsed = true but the FMU declares "
                       "hasEventMode = false.");
        return NULL;
    }
    if (nRequiredIntermediateVariables > 0) {
        if (logMessage)
            logMessage(instanceEnvironment, fmi3Error, "logStatusError",
                       "fmi3InstantiateCoSimulation: intermediate variables requested but the "
                       "FMU declares providesIntermediateUpdate = false.");
        return NULL;
    }
    return instantiate("fmi3InstantiateCoSimulation", instanceName, instantiationToken, 0,
                       loggingOn, instanceEnvironment, logMessage);
}

fmi3Instance fmi3InstantiateScheduledExecution(fmi3String instanceName,
                                               fmi3String instantiationToken,
                                               fmi3String resourcePath, fmi3Boolean visible,
                                               fmi3Boolean loggingOn,
                                               fmi3InstanceEnvironment instanceEnvironment,
                                               fmi3LogMessageCallback logMessage,
                                               fmi3ClockUpdateCallback clockUpdate,
                                               fmi3LockPreemptionCallback lockPreemption,
                                               fmi3UnlockPreemptionCallback unlockPreemption) {
    (void)instanceName;
    (void)instantiationToken;
    (void)resourcePath;
    (void)visible;
    (void)loggingOn;
    (void)clockUpdate;
    (void)lockPreemption;
    (void)unlockPreemption;
    if (logMessage)
        logMessage(instanceEnvironment, fmi3Error, "logStatusError",
                   "fmi3InstantiateScheduledExecution: this FMU supports Model Exchange and "
                   "Co-Simulation only.");
    return NULL;
}

void fmi3FreeInstance(fmi3Instance instance) {
    Hv3Instance *S = (Hv3Instance *)instance;
    if (!S) return;
    hv_release(&S->c);
    free(S);
}

fmi3Status fmi3EnterInitializationMode(fmi3Instance instance, fmi3Boolean toleranceDefined,
                                       fmi3Float64 tolerance, fmi3Float64 startTime,
                                       fmi3Boolean stopTimeDefined, fmi3Float64 stopTime) {
    BEGIN("fmi3EnterInitializationMode", ST_INSTANTIATED);
    (void)toleranceDefined;
    (void)tolerance;
    if (hv_set_experiment(S, "fmi3EnterInitializationMode", startTime, stopTimeDefined ? 1 : 0,
                          stopTime) != HVS_OK)
        return fmi3Error; /* stays Instantiated */
    return (fmi3Status)hv_enter_initialization_mode(S);
}

fmi3Status fmi3ExitInitializationMode(fmi3Instance instance) {
    BEGIN("fmi3ExitInitializationMode", ST_INIT);
    /* ME -> EventMode; CS (no event mode) -> StepMode */
    return (fmi3Status)hv_exit_initialization_mode(S);
}

fmi3Status fmi3EnterEventMode(fmi3Instance instance) {
    BEGIN("fmi3EnterEventMode", ST_EVENT | ST_CONT);
    ME_ONLY("fmi3EnterEventMode");
    S->d.mode = ST_EVENT;
    return fmi3OK;
}

fmi3Status fmi3Terminate(fmi3Instance instance) {
    BEGIN("fmi3Terminate", ST_EVENT | ST_CONT | ST_STEP_COMPLETE | ST_STEP_FAILED);
    S->d.mode = ST_TERMINATED;
    return fmi3OK;
}

fmi3Status fmi3Reset(fmi3Instance instance) {
    BEGIN("fmi3Reset", ST_ANY);
    hv_reset_data(S, S->d.is_me);
    hv_log_event(S, "fmi3Reset");
    return fmi3OK;
}

/* ------------------------------------------------------------------------------------------ */
/* getters and setters: Float64 (the Reals of the 2.0 FMU, plus time and the event indicators)
   and Boolean (the visible flags); no variables of the other types */

fmi3Status fmi3GetFloat64(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                          size_t nValueReferences, fmi3Float64 values[], size_t nValues) {
    BEGIN("fmi3GetFloat64", ST_GET);
    if (check_n_values(S, "fmi3GetFloat64", nValueReferences, nValues) != HVS_OK) return fmi3Error;
    return (fmi3Status)hv_get_reals(S, "fmi3GetFloat64", valueReferences, nValueReferences, values);
}

fmi3Status fmi3SetFloat64(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                          size_t nValueReferences, const fmi3Float64 values[], size_t nValues) {
    BEGIN("fmi3SetFloat64", ST_SET);
    if (check_n_values(S, "fmi3SetFloat64", nValueReferences, nValues) != HVS_OK) return fmi3Error;
    return (fmi3Status)hv_set_reals(S, "fmi3SetFloat64", valueReferences, nValueReferences, values);
}

fmi3Status fmi3GetBoolean(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                          size_t nValueReferences, fmi3Boolean values[], size_t nValues) {
    size_t i;
    BEGIN("fmi3GetBoolean", ST_GET);
    if (check_n_values(S, "fmi3GetBoolean", nValueReferences, nValues) != HVS_OK) return fmi3Error;
    if (nValueReferences == 0) return fmi3OK;
    if (!valueReferences || !values)
        return (fmi3Status)hv_log_error(S, "fmi3GetBoolean: NULL argument");
    if (hv_check_booleans(S, "fmi3GetBoolean", valueReferences, nValueReferences) != HVS_OK)
        return fmi3Error;
    for (i = 0; i < nValueReferences; i++)
        values[i] = hv_boolean_value(S, valueReferences[i]) ? fmi3True : fmi3False;
    return fmi3OK;
}

fmi3Status fmi3SetBoolean(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                          size_t nValueReferences, const fmi3Boolean values[], size_t nValues) {
    BEGIN("fmi3SetBoolean", ST_SET);
    (void)values;
    if (check_n_values(S, "fmi3SetBoolean", nValueReferences, nValues) != HVS_OK) return fmi3Error;
    return (fmi3Status)hv_set_booleans(S, "fmi3SetBoolean", valueReferences, nValueReferences);
}

/* the variable types the model has no variable of */
#define NO_VARIABLES_GET(T, CT)                                                                \
    fmi3Status fmi3Get##T(fmi3Instance instance, const fmi3ValueReference valueReferences[],   \
                          size_t nValueReferences, CT values[], size_t nValues) {              \
        BEGIN("fmi3Get" #T, ST_GET);                                                           \
        (void)values;                                                                          \
        (void)nValues;                                                                         \
        return (fmi3Status)hv_no_variables(S, "fmi3Get" #T, #T, valueReferences,               \
                                           nValueReferences);                                  \
    }
#define NO_VARIABLES_SET(T, CT)                                                                \
    fmi3Status fmi3Set##T(fmi3Instance instance, const fmi3ValueReference valueReferences[],   \
                          size_t nValueReferences, const CT values[], size_t nValues) {        \
        BEGIN("fmi3Set" #T, ST_SET);                                                           \
        (void)values;                                                                          \
        (void)nValues;                                                                         \
        return (fmi3Status)hv_no_variables(S, "fmi3Set" #T, #T, valueReferences,               \
                                           nValueReferences);                                  \
    }

NO_VARIABLES_GET(Float32, fmi3Float32)
NO_VARIABLES_GET(Int8, fmi3Int8)
NO_VARIABLES_GET(UInt8, fmi3UInt8)
NO_VARIABLES_GET(Int16, fmi3Int16)
NO_VARIABLES_GET(UInt16, fmi3UInt16)
NO_VARIABLES_GET(Int32, fmi3Int32)
NO_VARIABLES_GET(UInt32, fmi3UInt32)
NO_VARIABLES_GET(Int64, fmi3Int64)
NO_VARIABLES_GET(UInt64, fmi3UInt64)
NO_VARIABLES_GET(String, fmi3String)
NO_VARIABLES_SET(Float32, fmi3Float32)
NO_VARIABLES_SET(Int8, fmi3Int8)
NO_VARIABLES_SET(UInt8, fmi3UInt8)
NO_VARIABLES_SET(Int16, fmi3Int16)
NO_VARIABLES_SET(UInt16, fmi3UInt16)
NO_VARIABLES_SET(Int32, fmi3Int32)
NO_VARIABLES_SET(UInt32, fmi3UInt32)
NO_VARIABLES_SET(Int64, fmi3Int64)
NO_VARIABLES_SET(UInt64, fmi3UInt64)
NO_VARIABLES_SET(String, fmi3String)

fmi3Status fmi3GetBinary(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                         size_t nValueReferences, size_t valueSizes[], fmi3Binary values[],
                         size_t nValues) {
    BEGIN("fmi3GetBinary", ST_GET);
    (void)valueSizes;
    (void)values;
    (void)nValues;
    return (fmi3Status)hv_no_variables(S, "fmi3GetBinary", "Binary", valueReferences,
                                       nValueReferences);
}

fmi3Status fmi3SetBinary(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                         size_t nValueReferences, const size_t valueSizes[],
                         const fmi3Binary values[], size_t nValues) {
    BEGIN("fmi3SetBinary", ST_SET);
    (void)valueSizes;
    (void)values;
    (void)nValues;
    return (fmi3Status)hv_no_variables(S, "fmi3SetBinary", "Binary", valueReferences,
                                       nValueReferences);
}

fmi3Status fmi3GetClock(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                        size_t nValueReferences, fmi3Clock values[]) {
    BEGIN("fmi3GetClock", ST_ANY);
    (void)values;
    return (fmi3Status)hv_no_variables(S, "fmi3GetClock", "Clock", valueReferences,
                                       nValueReferences);
}

fmi3Status fmi3SetClock(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                        size_t nValueReferences, const fmi3Clock values[]) {
    BEGIN("fmi3SetClock", ST_ANY);
    (void)values;
    return (fmi3Status)hv_no_variables(S, "fmi3SetClock", "Clock", valueReferences,
                                       nValueReferences);
}

/* ------------------------------------------------------------------------------------------ */
/* variable dependencies (providesPerElementDependencies = false: ModelStructure only) */

fmi3Status fmi3GetNumberOfVariableDependencies(fmi3Instance instance,
                                               fmi3ValueReference valueReference,
                                               size_t *nDependencies) {
    BEGIN("fmi3GetNumberOfVariableDependencies", ST_ANY);
    (void)valueReference;
    (void)nDependencies;
    return unsupported(S, "fmi3GetNumberOfVariableDependencies",
                       "providesPerElementDependencies = false; see ModelStructure");
}

fmi3Status fmi3GetVariableDependencies(fmi3Instance instance, fmi3ValueReference dependent,
                                       size_t elementIndicesOfDependent[],
                                       fmi3ValueReference independents[],
                                       size_t elementIndicesOfIndependents[],
                                       fmi3DependencyKind dependencyKinds[],
                                       size_t nDependencies) {
    BEGIN("fmi3GetVariableDependencies", ST_ANY);
    (void)dependent;
    (void)elementIndicesOfDependent;
    (void)independents;
    (void)elementIndicesOfIndependents;
    (void)dependencyKinds;
    (void)nDependencies;
    return unsupported(S, "fmi3GetVariableDependencies",
                       "providesPerElementDependencies = false; see ModelStructure");
}

/* ------------------------------------------------------------------------------------------ */
/* FMU state */

fmi3Status fmi3GetFMUState(fmi3Instance instance, fmi3FMUState *FMUState) {
    BEGIN("fmi3GetFMUState", ST_FMUSTATE);
    return (fmi3Status)hv_get_fmu_state(S, "fmi3GetFMUState", FMUState);
}

fmi3Status fmi3SetFMUState(fmi3Instance instance, fmi3FMUState FMUState) {
    BEGIN("fmi3SetFMUState", ST_FMUSTATE);
    return (fmi3Status)hv_set_fmu_state(S, "fmi3SetFMUState", FMUState);
}

fmi3Status fmi3FreeFMUState(fmi3Instance instance, fmi3FMUState *FMUState) {
    BEGIN("fmi3FreeFMUState", ST_FMUSTATE);
    hv_free_fmu_state(FMUState);
    return fmi3OK;
}

fmi3Status fmi3SerializedFMUStateSize(fmi3Instance instance, fmi3FMUState FMUState, size_t *size) {
    BEGIN("fmi3SerializedFMUStateSize", ST_FMUSTATE);
    return (fmi3Status)hv_serialized_size(S, "fmi3SerializedFMUStateSize", FMUState, size);
}

fmi3Status fmi3SerializeFMUState(fmi3Instance instance, fmi3FMUState FMUState,
                                 fmi3Byte serializedState[], size_t size) {
    BEGIN("fmi3SerializeFMUState", ST_FMUSTATE);
    return (fmi3Status)hv_serialize(S, "fmi3SerializeFMUState", FMUState, serializedState, size);
}

fmi3Status fmi3DeserializeFMUState(fmi3Instance instance, const fmi3Byte serializedState[],
                                   size_t size, fmi3FMUState *FMUState) {
    BEGIN("fmi3DeserializeFMUState", ST_FMUSTATE);
    return (fmi3Status)hv_deserialize(S, "fmi3DeserializeFMUState", serializedState, size,
                                      FMUState);
}

/* ------------------------------------------------------------------------------------------ */
/* directional and adjoint derivatives (central differences, see fmi_common.c); knowns: inputs
   and continuous states, unknowns: Float64 outputs and state derivatives */

fmi3Status fmi3GetDirectionalDerivative(fmi3Instance instance, const fmi3ValueReference unknowns[],
                                        size_t nUnknowns, const fmi3ValueReference knowns[],
                                        size_t nKnowns, const fmi3Float64 seed[], size_t nSeed,
                                        fmi3Float64 sensitivity[], size_t nSensitivity) {
    BEGIN("fmi3GetDirectionalDerivative", ST_GET);
    if (nSeed != nKnowns || nSensitivity != nUnknowns)
        return (fmi3Status)hv_log_error(
            S, "fmi3GetDirectionalDerivative: nSeed = %lu, nSensitivity = %lu for %lu knowns and "
               "%lu unknowns (no array variables)",
            (unsigned long)nSeed, (unsigned long)nSensitivity, (unsigned long)nKnowns,
            (unsigned long)nUnknowns);
    return (fmi3Status)hv_directional_derivative(S, "fmi3GetDirectionalDerivative", unknowns,
                                                 nUnknowns, knowns, nKnowns, seed, sensitivity);
}

fmi3Status fmi3GetAdjointDerivative(fmi3Instance instance, const fmi3ValueReference unknowns[],
                                    size_t nUnknowns, const fmi3ValueReference knowns[],
                                    size_t nKnowns, const fmi3Float64 seed[], size_t nSeed,
                                    fmi3Float64 sensitivity[], size_t nSensitivity) {
    BEGIN("fmi3GetAdjointDerivative", ST_GET);
    if (nSeed != nUnknowns || nSensitivity != nKnowns)
        return (fmi3Status)hv_log_error(
            S, "fmi3GetAdjointDerivative: nSeed = %lu, nSensitivity = %lu for %lu unknowns and "
               "%lu knowns (no array variables)",
            (unsigned long)nSeed, (unsigned long)nSensitivity, (unsigned long)nUnknowns,
            (unsigned long)nKnowns);
    return (fmi3Status)hv_adjoint_derivative(S, "fmi3GetAdjointDerivative", unknowns, nUnknowns,
                                             knowns, nKnowns, seed, sensitivity);
}

/* ------------------------------------------------------------------------------------------ */
/* configuration mode, clocks (none: no structural parameters, no clocks) */

fmi3Status fmi3EnterConfigurationMode(fmi3Instance instance) {
    BEGIN("fmi3EnterConfigurationMode", ST_ANY);
    return unsupported(S, "fmi3EnterConfigurationMode", "the model has no structural parameters");
}

fmi3Status fmi3ExitConfigurationMode(fmi3Instance instance) {
    BEGIN("fmi3ExitConfigurationMode", 0); /* ConfigurationMode is never entered */
    return fmi3Error;
}

#define NO_CLOCKS(fn) return unsupported(S, fn, "the model has no clocks")

fmi3Status fmi3GetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                  size_t nValueReferences, fmi3Float64 intervals[],
                                  fmi3IntervalQualifier qualifiers[]) {
    BEGIN("fmi3GetIntervalDecimal", ST_ANY);
    (void)valueReferences;
    (void)nValueReferences;
    (void)intervals;
    (void)qualifiers;
    NO_CLOCKS("fmi3GetIntervalDecimal");
}

fmi3Status fmi3GetIntervalFraction(fmi3Instance instance,
                                   const fmi3ValueReference valueReferences[],
                                   size_t nValueReferences, fmi3UInt64 counters[],
                                   fmi3UInt64 resolutions[], fmi3IntervalQualifier qualifiers[]) {
    BEGIN("fmi3GetIntervalFraction", ST_ANY);
    (void)valueReferences;
    (void)nValueReferences;
    (void)counters;
    (void)resolutions;
    (void)qualifiers;
    NO_CLOCKS("fmi3GetIntervalFraction");
}

fmi3Status fmi3GetShiftDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                               size_t nValueReferences, fmi3Float64 shifts[]) {
    BEGIN("fmi3GetShiftDecimal", ST_ANY);
    (void)valueReferences;
    (void)nValueReferences;
    (void)shifts;
    NO_CLOCKS("fmi3GetShiftDecimal");
}

fmi3Status fmi3GetShiftFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                size_t nValueReferences, fmi3UInt64 counters[],
                                fmi3UInt64 resolutions[]) {
    BEGIN("fmi3GetShiftFraction", ST_ANY);
    (void)valueReferences;
    (void)nValueReferences;
    (void)counters;
    (void)resolutions;
    NO_CLOCKS("fmi3GetShiftFraction");
}

fmi3Status fmi3SetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                  size_t nValueReferences, const fmi3Float64 intervals[]) {
    BEGIN("fmi3SetIntervalDecimal", ST_ANY);
    (void)valueReferences;
    (void)nValueReferences;
    (void)intervals;
    NO_CLOCKS("fmi3SetIntervalDecimal");
}

fmi3Status fmi3SetIntervalFraction(fmi3Instance instance,
                                   const fmi3ValueReference valueReferences[],
                                   size_t nValueReferences, const fmi3UInt64 counters[],
                                   const fmi3UInt64 resolutions[]) {
    BEGIN("fmi3SetIntervalFraction", ST_ANY);
    (void)valueReferences;
    (void)nValueReferences;
    (void)counters;
    (void)resolutions;
    NO_CLOCKS("fmi3SetIntervalFraction");
}

fmi3Status fmi3SetShiftDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                               size_t nValueReferences, const fmi3Float64 shifts[]) {
    BEGIN("fmi3SetShiftDecimal", ST_ANY);
    (void)valueReferences;
    (void)nValueReferences;
    (void)shifts;
    NO_CLOCKS("fmi3SetShiftDecimal");
}

fmi3Status fmi3SetShiftFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                size_t nValueReferences, const fmi3UInt64 counters[],
                                const fmi3UInt64 resolutions[]) {
    BEGIN("fmi3SetShiftFraction", ST_ANY);
    (void)valueReferences;
    (void)nValueReferences;
    (void)counters;
    (void)resolutions;
    NO_CLOCKS("fmi3SetShiftFraction");
}

fmi3Status fmi3EvaluateDiscreteStates(fmi3Instance instance) {
    BEGIN("fmi3EvaluateDiscreteStates", ST_ANY);
    return unsupported(S, "fmi3EvaluateDiscreteStates", "providesEvaluateDiscreteStates = false");
}

fmi3Status fmi3UpdateDiscreteStates(fmi3Instance instance, fmi3Boolean *discreteStatesNeedUpdate,
                                    fmi3Boolean *terminateSimulation,
                                    fmi3Boolean *nominalsOfContinuousStatesChanged,
                                    fmi3Boolean *valuesOfContinuousStatesChanged,
                                    fmi3Boolean *nextEventTimeDefined,
                                    fmi3Float64 *nextEventTime) {
    BEGIN("fmi3UpdateDiscreteStates", ST_EVENT);
    ME_ONLY("fmi3UpdateDiscreteStates");
    if (!discreteStatesNeedUpdate || !terminateSimulation || !nominalsOfContinuousStatesChanged ||
        !valuesOfContinuousStatesChanged || !nextEventTimeDefined || !nextEventTime)
        return (fmi3Status)hv_log_error(S, "fmi3UpdateDiscreteStates: NULL argument");
    hv_update_discrete_states(S);
    *discreteStatesNeedUpdate = fmi3False;
    *terminateSimulation = fmi3False;
    *nominalsOfContinuousStatesChanged = fmi3False;
    *valuesOfContinuousStatesChanged = fmi3False;
    *nextEventTimeDefined = fmi3False;
    *nextEventTime = 0.0;
    return fmi3OK;
}

/* ------------------------------------------------------------------------------------------ */
/* Model Exchange */

fmi3Status fmi3EnterContinuousTimeMode(fmi3Instance instance) {
    BEGIN("fmi3EnterContinuousTimeMode", ST_EVENT);
    ME_ONLY("fmi3EnterContinuousTimeMode");
    S->d.mode = ST_CONT;
    return fmi3OK;
}

fmi3Status fmi3CompletedIntegratorStep(fmi3Instance instance,
                                       fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi3Boolean *enterEventMode,
                                       fmi3Boolean *terminateSimulation) {
    BEGIN("fmi3CompletedIntegratorStep", ST_CONT);
    (void)noSetFMUStatePriorToCurrentPoint;
    ME_ONLY("fmi3CompletedIntegratorStep");
    if (!enterEventMode || !terminateSimulation)
        return (fmi3Status)hv_log_error(S, "fmi3CompletedIntegratorStep: NULL argument");
    *enterEventMode = fmi3False;
    *terminateSimulation = fmi3False;
    return (fmi3Status)hv_completed_integrator_step(S);
}

fmi3Status fmi3SetTime(fmi3Instance instance, fmi3Float64 time) {
    BEGIN("fmi3SetTime", ST_EVENT | ST_CONT);
    ME_ONLY("fmi3SetTime");
    return (fmi3Status)hv_set_time(S, "fmi3SetTime", time);
}

fmi3Status fmi3SetContinuousStates(fmi3Instance instance, const fmi3Float64 continuousStates[],
                                   size_t nContinuousStates) {
    BEGIN("fmi3SetContinuousStates", ST_CONT);
    ME_ONLY("fmi3SetContinuousStates");
    return (fmi3Status)hv_set_continuous_states(S, "fmi3SetContinuousStates", continuousStates,
                                                nContinuousStates);
}

fmi3Status fmi3GetContinuousStateDerivatives(fmi3Instance instance, fmi3Float64 derivatives[],
                                             size_t nContinuousStates) {
    BEGIN("fmi3GetContinuousStateDerivatives", ST_ME_EVAL);
    ME_ONLY("fmi3GetContinuousStateDerivatives");
    return (fmi3Status)hv_get_derivatives(S, "fmi3GetContinuousStateDerivatives", derivatives,
                                          nContinuousStates);
}

fmi3Status fmi3GetEventIndicators(fmi3Instance instance, fmi3Float64 eventIndicators[],
                                  size_t nEventIndicators) {
    BEGIN("fmi3GetEventIndicators", ST_ME_EVAL);
    ME_ONLY("fmi3GetEventIndicators");
    return (fmi3Status)hv_get_event_indicators(S, "fmi3GetEventIndicators", eventIndicators,
                                               nEventIndicators);
}

fmi3Status fmi3GetContinuousStates(fmi3Instance instance, fmi3Float64 continuousStates[],
                                   size_t nContinuousStates) {
    BEGIN("fmi3GetContinuousStates", ST_ME_EVAL);
    ME_ONLY("fmi3GetContinuousStates");
    return (fmi3Status)hv_get_continuous_states(S, "fmi3GetContinuousStates", continuousStates,
                                                nContinuousStates);
}

fmi3Status fmi3GetNominalsOfContinuousStates(fmi3Instance instance, fmi3Float64 nominals[],
                                             size_t nContinuousStates) {
    BEGIN("fmi3GetNominalsOfContinuousStates", ST_INSTANTIATED | ST_ME_EVAL);
    ME_ONLY("fmi3GetNominalsOfContinuousStates");
    return (fmi3Status)hv_get_nominals(S, "fmi3GetNominalsOfContinuousStates", nominals,
                                       nContinuousStates);
}

fmi3Status fmi3GetNumberOfEventIndicators(fmi3Instance instance, size_t *nEventIndicators) {
    BEGIN("fmi3GetNumberOfEventIndicators", ST_ANY);
    ME_ONLY("fmi3GetNumberOfEventIndicators");
    if (!nEventIndicators)
        return (fmi3Status)hv_log_error(S, "fmi3GetNumberOfEventIndicators: NULL argument");
    *nEventIndicators = HV_N_EVENT_INDICATORS;
    return fmi3OK;
}

fmi3Status fmi3GetNumberOfContinuousStates(fmi3Instance instance, size_t *nContinuousStates) {
    BEGIN("fmi3GetNumberOfContinuousStates", ST_ANY);
    ME_ONLY("fmi3GetNumberOfContinuousStates");
    if (!nContinuousStates)
        return (fmi3Status)hv_log_error(S, "fmi3GetNumberOfContinuousStates: NULL argument");
    *nContinuousStates = HV_N_STATES;
    return fmi3OK;
}

/* ------------------------------------------------------------------------------------------ */
/* Co-Simulation */

fmi3Status fmi3EnterStepMode(fmi3Instance instance) {
    /* only from EventMode, which a Co-Simulation instance of this FMU (hasEventMode = false)
       never enters: ExitInitializationMode goes to StepMode directly */
    BEGIN("fmi3EnterStepMode", ST_EVENT);
    CS_ONLY("fmi3EnterStepMode");
    return fmi3Error;
}

fmi3Status fmi3GetOutputDerivatives(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                    size_t nValueReferences, const fmi3Int32 orders[],
                                    fmi3Float64 values[], size_t nValues) {
    BEGIN("fmi3GetOutputDerivatives", ST_STEP_COMPLETE | ST_STEP_FAILED | ST_TERMINATED | ST_ERROR);
    (void)valueReferences;
    (void)orders;
    (void)values;
    (void)nValues;
    CS_ONLY("fmi3GetOutputDerivatives");
    if (nValueReferences == 0) return fmi3OK;
    return unsupported(S, "fmi3GetOutputDerivatives", "maxOutputDerivativeOrder = 0");
}

fmi3Status fmi3DoStep(fmi3Instance instance, fmi3Float64 currentCommunicationPoint,
                      fmi3Float64 communicationStepSize,
                      fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                      fmi3Boolean *eventHandlingNeeded, fmi3Boolean *terminateSimulation,
                      fmi3Boolean *earlyReturn, fmi3Float64 *lastSuccessfulTime) {
    int status;
    BEGIN("fmi3DoStep", ST_STEP_COMPLETE);
    (void)noSetFMUStatePriorToCurrentPoint;
    CS_ONLY("fmi3DoStep");
    if (!eventHandlingNeeded || !terminateSimulation || !earlyReturn || !lastSuccessfulTime)
        return (fmi3Status)hv_log_error(S, "fmi3DoStep: NULL argument");
    *eventHandlingNeeded = fmi3False;
    *terminateSimulation = fmi3False;
    *earlyReturn = fmi3False;
    status = hv_do_step(S, "fmi3DoStep", currentCommunicationPoint, communicationStepSize);
    *lastSuccessfulTime = S->d.time; /* unchanged (the step's start) if the step failed */
    return (fmi3Status)status;
}

/* ------------------------------------------------------------------------------------------ */
/* Scheduled Execution (not supported: fmi3InstantiateScheduledExecution returns NULL) */

fmi3Status fmi3ActivateModelPartition(fmi3Instance instance, fmi3ValueReference clockReference,
                                      fmi3Float64 activationTime) {
    BEGIN("fmi3ActivateModelPartition", 0); /* no state of ME / CS allows it */
    (void)clockReference;
    (void)activationTime;
    return fmi3Error;
}
