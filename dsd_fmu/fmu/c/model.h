/* Shared declarations of the FMUs of this package: the instance, the state machine, logging.
 *
 * Reference-FMUs style: each model (the plant, the controller) is its own model.c and
 * generated config.h; instance.c, fmi2Functions.c and fmi3Functions.c are shared, translate
 * the FMI API onto the functions declared here and never mention a model.  config.h
 * (generated from the model's Python variable table) provides the value references, the
 * table of variables, the numbers of states, event indicators, modes and internal values.
 */
#ifndef DSD_MODEL_H
#define DSD_MODEL_H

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
Status doStepChecked(ModelInstance *comp, double t, double h);
Status directionalDerivative(ModelInstance *comp, const unsigned int unknowns[], size_t nU,
                             const unsigned int knowns[], size_t nK, const double seed[],
                             double sensitivity[]);

/* ---- model.c: the model (one per FMU) ---- */
void setStartValues(ModelInstance *comp);
Status checkParameters(ModelInstance *comp);
Status calculateValues(ModelInstance *comp);
void initializeModes(ModelInstance *comp);
void getDerivatives(ModelInstance *comp, double dx[]);
void getEventIndicators(ModelInstance *comp, double z[]);
Status eventUpdate(ModelInstance *comp);
Status doStep(ModelInstance *comp, double h);
int isDifferentiableUnknown(unsigned int vr);
Status evaluateUnknowns(ModelInstance *comp, const double known[], const unsigned int vr[],
                        size_t n, double out[]);
void applyStartStates(ModelInstance *comp);   /* before initialization: states = start values */
int validModes(const ModelData *d);            /* a deserialized state's modes are possible */

#endif
