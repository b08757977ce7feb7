/* Shared declarations of the FMUs of this package: the instance, the state machine, logging.
 *
 * Reference-FMUs style: each model (the plant, the controller) is its own model.c and
 * generated config.h; instance.c, cosimulation.c, fmi2Functions.c and fmi3Functions.c are
 * shared, translate the FMI API onto the functions declared here and never mention a model.
 * config.h (generated from the model's Python variable table) provides the value references,
 * the table of variables, the numbers of states (NX), event indicators (NZ), knowns of
 * directional derivatives (N_KNOWNS), modes and internal values, and HAS_MODEL_EXCHANGE; a
 * model provides only the functions these say it has (see the end of this file).
 */
#ifndef DSD_MODEL_H
#define DSD_MODEL_H

/* No SLP vectorization (GCC >= 12 does it at -O2): it packs the two states of an RK4 stage
 * into one register, so the next stage's angle, known early, waits for this stage's
 * acceleration and the next kinematics (sin, cos) can no longer overlap with this stage's
 * dynamics: doStep takes 1.4x as long.  The results are the same either way. */
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC optimize("no-tree-slp-vectorize")
#endif

#include <stddef.h>
#include <stdint.h>

typedef enum { T_REAL, T_INTEGER } VarType;
typedef enum { C_INDEPENDENT, C_INPUT, C_OUTPUT, C_PARAMETER, C_LOCAL } Causality;
typedef enum { V_FIXED, V_TUNABLE, V_DISCRETE, V_CONTINUOUS } Variability;

typedef struct {
    const char *name;
    VarType type;
    Causality causality;
    Variability variability;
    double start, min, max;
    int has_bounds;
} VariableInfo;

#include "config.h"

#define N_DERIVED 32           /* room of ModelInstance.derived (doubles) */

/* Same numbering as fmi2Status and fmi3Status. */
typedef enum { OK = 0, Warning = 1, Discard = 2, Error = 3, Fatal = 4 } Status;

typedef enum { ModelExchange, CoSimulation } InterfaceType;

/* States of the FMI state machines (FMI 2.0 and 3.0 mapped onto one set). */
typedef enum {
    StartAndEnd        = 1 << 0,
    Instantiated       = 1 << 1,
    InitializationMode = 1 << 2,
    EventMode          = 1 << 3,
    ContinuousTimeMode = 1 << 4,
    StepMode           = 1 << 5,   /* FMI 2.0 stepComplete, FMI 3.0 Step Mode */
    Terminated         = 1 << 6,
    ErrorState         = 1 << 7
} ModelState;

/* Log categories, as declared in modelDescription.xml (same order). */
typedef enum {
    LOG_EVENTS = 0, LOG_STATUS_WARNING, LOG_STATUS_DISCARD, LOG_STATUS_ERROR,
    LOG_STATUS_FATAL, LOG_ALL, N_LOG_CATEGORIES
} LogCategory;
extern const char *const LOG_CATEGORY_NAMES[N_LOG_CATEGORIES];

/* Everything that an FMU state (get/set/serialize) saves: plain data, no pointers. */
typedef struct {
    double time;
    double R[N_VARIABLES];      /* Real values, indexed by value reference */
    int32_t I[N_VARIABLES];     /* Integer values, indexed by value reference */
    int32_t mode[N_MODES_ALLOC];  /* discrete modes of the model (meaning: its model.c) */
    double X[N_INTERNAL_ALLOC];   /* internal (hidden) values of the model */
    int initialized;            /* modes decided (exitInitializationMode done) */
    uint64_t nSteps;            /* number of doStep calls */
    uint64_t nEvents;           /* events handled (ME eventUpdate, CS located crossings) */
} ModelData;

/* The host's logger, stored as a generic function pointer (ISO C allows casts between
 * function pointer types, not to void *). */
typedef void (*AnyFunction)(void);

typedef void (*LogBridge)(void *instance, Status status, const char *category,
                          const char *message);

typedef struct {
    ModelData d;
    int state;                  /* one ModelState */
    InterfaceType type;
    char *name;
    void *env;                  /* component / instance environment of the host */
    AnyFunction hostLogger;     /* the host's callback, called through logBridge */
    LogBridge logBridge;
    unsigned logMask;           /* bit per LogCategory */
    void *(*allocate)(size_t, size_t);
    void (*deallocate)(void *);
    /* results of the last event update (ME) */
    int valuesOfContinuousStatesChanged;
    int nominalsOfContinuousStatesChanged;
    int dirty;                  /* outputs need recomputing */
    double communicationStepSize;   /* of the current doStep, for the event at its start */
    /* What the model derives from its parameters alone (its own layout, e.g. drive.h's
     * Drive), kept so that it is not recomputed at every derivative evaluation; the plumbing
     * clears derivedValid whenever a parameter may have changed (a set, an FMU state, a
     * reset).  Not part of the FMU state. */
    int derivedValid;
    double derived[N_DERIVED];
} ModelInstance;

/* ---- instance.c: plumbing shared by FMI 2.0 and 3.0 ---- */
ModelInstance *createInstance(const char *name, InterfaceType type, void *env,
                              AnyFunction hostLogger,
                              LogBridge bridge, int loggingOn,
                              void *(*allocate)(size_t, size_t), void (*deallocate)(void *));
void freeInstance(ModelInstance *comp);
void logMessage(ModelInstance *comp, Status status, LogCategory cat, const char *fmt, ...)
#if defined(__GNUC__)
    __attribute__((format(printf, 4, 5)))
#endif
    ;
int invalidState(ModelInstance *comp, const char *f, int allowed);
int nullPointer(ModelInstance *comp, const char *f, const char *arg, const void *p);
Status setDebugLogging(ModelInstance *comp, int loggingOn, size_t n, const char *const cats[]);
Status fail(ModelInstance *comp, Status s);
Status resetInstance(ModelInstance *comp);
Status enterInitializationMode(ModelInstance *comp, double startTime);
Status exitInitializationMode(ModelInstance *comp);
Status getReal(ModelInstance *comp, const unsigned int vr[], size_t nvr, double v[]);
Status setReal(ModelInstance *comp, const unsigned int vr[], size_t nvr, const double v[]);
Status getInteger(ModelInstance *comp, const unsigned int vr[], size_t nvr, int32_t v[]);
Status setInteger(ModelInstance *comp, const unsigned int vr[], size_t nvr, const int32_t v[]);
Status noVariablesOfType(ModelInstance *comp, const char *f, size_t nvr);
Status getFMUState(ModelInstance *comp, void **state);
Status setFMUState(ModelInstance *comp, void *state);
Status freeFMUState(ModelInstance *comp, void **state);
size_t serializedSize(void);
Status serializeFMUState(ModelInstance *comp, void *state, unsigned char *buf, size_t size);
Status deserializeFMUState(ModelInstance *comp, const unsigned char *buf, size_t size,
                           void **state);
Status setTime(ModelInstance *comp, double t);
Status setContinuousStates(ModelInstance *comp, const double x[], size_t nx);
Status getContinuousStates(ModelInstance *comp, double x[], size_t nx);
Status getDerivativesChecked(ModelInstance *comp, double dx[], size_t nx);
Status getEventIndicatorsChecked(ModelInstance *comp, double z[], size_t nz);
Status getNominals(ModelInstance *comp, double x[], size_t nx);
Status integratorStepCompleted(ModelInstance *comp);  /* the model's check, ME and CS */
Status directionalDerivative(ModelInstance *comp, const unsigned int unknowns[], size_t nU,
                             const unsigned int knowns[], size_t nK, const double seed[],
                             double sensitivity[]);

/* ---- cosimulation.c: doStep, the stepping shared by every model ---- */
Status doStepChecked(ModelInstance *comp, double t, double h);

/* ---- model.c: the model (one per FMU) ---- */
void setStartValues(ModelInstance *comp);
Status checkParameters(ModelInstance *comp);
void initializeModes(ModelInstance *comp);     /* exitInitializationMode: decide the modes */
Status calculateValues(ModelInstance *comp);   /* outputs (and locals) from the states */
int validModes(const ModelData *d);            /* a deserialized state's modes are possible */
/* The discrete update at an event: in model exchange when the host asks, in co-simulation
 * at every communication point (the inputs may have jumped there) and at every located
 * zero crossing of an event indicator. */
Status eventUpdate(ModelInstance *comp);
#if NX > 0
void applyStartStates(ModelInstance *comp);   /* before initialization: states = start values */
void getDerivatives(ModelInstance *comp, double dx[]);
/* After an integrator step (ME: fmi*CompletedIntegratorStep; CS: the end of a doStep): an error if
 * the states left the model's domain though finite. */
Status completedIntegratorStep(ModelInstance *comp);
#endif
#if NZ > 0
void getEventIndicators(ModelInstance *comp, double z[]);
#endif
#if N_KNOWNS > 0
int isDifferentiableUnknown(unsigned int vr);
Status evaluateUnknowns(ModelInstance *comp, const double known[], const unsigned int vr[],
                        size_t n, double out[]);
#endif

#endif
