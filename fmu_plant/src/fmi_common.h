/*
 * FMI glue shared by fmi2_glue.c (FMI 2.0) and fmi3_glue.c (FMI 3.0): the instance data, the
 * state machine bookkeeping, logging, and every operation whose semantics are the same in both
 * standards (get/set of the Real/Float64 variables with their validation, initialisation, the
 * Co-Simulation step, FMU state handling, directional derivatives, the Model Exchange calls).
 *
 * No FMI header is included here: statuses are the common numeric values of fmi2Status and
 * fmi3Status (HVS_*, checked at compile time in each glue), value references are uint32_t, and
 * messages name the calling function (`fn`) and use the API prefix of the instance ("fmi2" or
 * "fmi3"), so the 2.0 FMU logs exactly what it logged before this code was shared.
 * The physics is in model.c; nothing here computes a model equation.
 */
#ifndef HV_FMI_COMMON_H
#define HV_FMI_COMMON_H

#include <stddef.h>
#include <stdint.h>

#include "model.h"

/* status codes = fmi2Status = fmi3Status numbering */
enum { HVS_OK = 0, HVS_WARNING = 1, HVS_DISCARD = 2, HVS_ERROR = 3, HVS_FATAL = 4 };

/* states of the FMI state machine (bit mask). ST_STEP_COMPLETE is FMI 2.0 "StepComplete" and
   FMI 3.0 "StepMode"; ST_STEP_FAILED is never entered (a failed step is an error). The values are
   part of the serialized FMU state: do not renumber. */
enum {
    ST_INSTANTIATED = 1 << 0,
    ST_INIT = 1 << 1,
    ST_EVENT = 1 << 2,         /* ME */
    ST_CONT = 1 << 3,          /* ME */
    ST_STEP_COMPLETE = 1 << 4, /* CS */
    ST_STEP_FAILED = 1 << 5,   /* CS (not used: failures are errors) */
    ST_TERMINATED = 1 << 6,
    ST_ERROR = 1 << 7
};

#define ST_ANY_ME (ST_INSTANTIATED | ST_INIT | ST_EVENT | ST_CONT | ST_TERMINATED | ST_ERROR)
#define ST_ANY_CS (ST_INSTANTIATED | ST_INIT | ST_STEP_COMPLETE | ST_STEP_FAILED | ST_TERMINATED | ST_ERROR)
#define ST_ANY (ST_ANY_ME | ST_ANY_CS)
/* where the getters (and the directional derivatives) are allowed */
#define ST_GET (ST_INIT | ST_EVENT | ST_CONT | ST_STEP_COMPLETE | ST_STEP_FAILED | ST_TERMINATED | ST_ERROR)
/* where the setters are allowed at all (which variables: see hv_set_reals) */
#define ST_SET (ST_INSTANTIATED | ST_INIT | ST_EVENT | ST_CONT | ST_STEP_COMPLETE)
/* FMU state get/set/serialize */
#define ST_FMUSTATE ST_ANY
/* ME: continuous states, derivatives, event indicators */
#define ST_ME_EVAL (ST_INIT | ST_EVENT | ST_CONT | ST_TERMINATED | ST_ERROR)

#define HV_STATE_VERSION 2u /* 2: one visible flag per feature point */

/* Everything that makes up the FMU state: POD only (memcpy-able, serialisable) */
typedef struct {
    uint32_t magic; /* HVS1 (FMI 2.0 FMU) or HVS3 (FMI 3.0 FMU): states do not cross FMUs */
    uint32_t version;
    uint32_t size;
    int32_t is_me;
    double v[HV_N_REAL]; /* parameters, inputs (stored); outputs, derivatives (computed cache) */
    double xs[HV_N_STATES];
    double time;
    int32_t visible[HV_MAX_FEATURES]; /* per feature point: latched at events (ME) /
                                         communication points (CS) */
    int32_t mode;
    int32_t dirty; /* v[outputs], v[derivatives] out of date */
} HvData;

typedef struct HvCommon HvCommon;

/* hands one message to the importer's logger (the glue knows the callback's type) */
typedef void (*hv_emit_fn)(HvCommon *c, int status, const char *category, const char *text);

/* What each FMI version's glue fills in once (static strings) */
typedef struct {
    const char *api;          /* "fmi2" / "fmi3": prefix of the function names in messages */
    const char *machine;      /* "FMI 2.0" / "FMI 3.0" */
    const char *real_type;    /* "Real" / "Float64" */
    const char *step_state;   /* "StepComplete" / "StepMode" */
    uint32_t state_magic;     /* HvData.magic of this FMU's states */
    int extra_vars;           /* FMI 3.0: time and the event-indicator variables are readable */
    hv_emit_fn emit;
} HvFlavour;

/* The FMI-independent part of an instance; each glue's instance type starts with it */
struct HvCommon {
    HvData d;
    const HvFlavour *fl;
    char *name;
    int logging_on;
    char msg[1024];
};

/* --- logging and state machine -------------------------------------------------------------- */
void hv_log_text(HvCommon *c, int status, const char *category, const char *text);
/* formats into c->msg, logs it as an error, returns HVS_ERROR */
int hv_log_error(HvCommon *c, const char *fmt, ...)
#if defined(__GNUC__)
    __attribute__((format(printf, 2, 3)))
#endif
    ;
/* debug message (only with logging on) */
void hv_log_event(HvCommon *c, const char *fmt, ...)
#if defined(__GNUC__)
    __attribute__((format(printf, 2, 3)))
#endif
    ;
const char *hv_mode_name(const HvCommon *c, int mode);
/* nonzero (and logged) if `fn` is not allowed in the current state */
int hv_bad_state(HvCommon *c, const char *fn, int allowed);
/* nonzero (and logged) if the instance is not of the required kind */
int hv_me_only(HvCommon *c, const char *fn);
int hv_cs_only(HvCommon *c, const char *fn);

/* --- life cycle ------------------------------------------------------------------------------- */
/* c is zeroed memory inside the glue's instance; copies the name. 0 on out of memory */
int hv_setup(HvCommon *c, const HvFlavour *fl, const char *instance_name, int is_me, int logging_on);
void hv_release(HvCommon *c); /* frees what hv_setup allocated (not c itself) */
void hv_reset_data(HvCommon *c, int is_me);
int hv_set_debug_logging(HvCommon *c, const char *fn, int on, size_t n, const char *const categories[]);
/* start time (and stop time) of the experiment: validated, not applied on error */
int hv_set_experiment(HvCommon *c, const char *fn, double start_time, int stop_time_defined,
                      double stop_time);
int hv_enter_initialization_mode(HvCommon *c);
/* checks the parameters and the initial state; -> ST_EVENT (ME) / ST_STEP_COMPLETE (CS) */
int hv_exit_initialization_mode(HvCommon *c);

/* --- variables --------------------------------------------------------------------------------- */
void hv_update(HvData *d); /* bring the computed variables up to date */
int hv_is_param(uint32_t vr);
int hv_is_input(uint32_t vr);
int hv_state_index_of(uint32_t vr);
int hv_get_reals(HvCommon *c, const char *fn, const uint32_t vr[], size_t nvr, double value[]);
int hv_set_reals(HvCommon *c, const char *fn, const uint32_t vr[], size_t nvr, const double value[]);
/* validates the Boolean value references (the visible flags `visible`, `visible_2`, ...; in
   InitializationMode it also computes them) */
int hv_check_booleans(HvCommon *c, const char *fn, const uint32_t vr[], size_t nvr);
/* the current value (0/1) of a visible flag; vr validated by hv_check_booleans */
int hv_boolean_value(const HvCommon *c, uint32_t vr);
int hv_set_booleans(HvCommon *c, const char *fn, const uint32_t vr[], size_t nvr);
/* a call for a type the model has no variable of: OK for nvr == 0, else an error */
int hv_no_variables(HvCommon *c, const char *fn, const char *type, const uint32_t vr[], size_t nvr);

/* --- FMU state ----------------------------------------------------------------------------------- */
int hv_get_fmu_state(HvCommon *c, const char *fn, void **state);
int hv_set_fmu_state(HvCommon *c, const char *fn, const void *state);
void hv_free_fmu_state(void **state);
int hv_serialized_size(HvCommon *c, const char *fn, const void *state, size_t *size);
int hv_serialize(HvCommon *c, const char *fn, const void *state, void *buf, size_t size);
int hv_deserialize(HvCommon *c, const char *fn, const void *buf, size_t size, void **state);

/* --- derivatives (central differences, see fmi_common.c) ---------------------------------------- */
int hv_directional_derivative(HvCommon *c, const char *fn, const uint32_t unknowns[], size_t n_unknown,
                              const uint32_t knowns[], size_t n_known, const double seed[],
                              double sensitivity[]);
/* sensitivity[j] = sum_i seed[i] d unknown_i / d known_j (seed has n_unknown, sensitivity n_known) */
int hv_adjoint_derivative(HvCommon *c, const char *fn, const uint32_t unknowns[], size_t n_unknown,
                          const uint32_t knowns[], size_t n_known, const double seed[],
                          double sensitivity[]);

/* --- Co-Simulation ------------------------------------------------------------------------------- */
int hv_do_step(HvCommon *c, const char *fn, double t, double h);

/* --- Model Exchange ------------------------------------------------------------------------------ */
void hv_update_discrete_states(HvCommon *c); /* re-latches the visible flags (event mode) */
int hv_completed_integrator_step(HvCommon *c);
int hv_set_time(HvCommon *c, const char *fn, double t);
int hv_set_continuous_states(HvCommon *c, const char *fn, const double x[], size_t nx);
int hv_get_continuous_states(HvCommon *c, const char *fn, double x[], size_t nx);
int hv_get_derivatives(HvCommon *c, const char *fn, double dx[], size_t nx);
int hv_get_event_indicators(HvCommon *c, const char *fn, double z[], size_t nz);
int hv_get_nominals(HvCommon *c, const char *fn, double x_nominal[], size_t nx);

#endif
