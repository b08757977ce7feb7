/* FMI plumbing shared by FMI 2.0 and 3.0 and by every model of the package: instances, state
 * machine, logging, checked access to variables by value reference, FMU state, model exchange,
 * directional derivatives (co-simulation: cosimulation.c).  No model here (see model.h). */
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "model.h"

/* Every variable's start value from the generated table (config.h); the model's
 * setStartValues() then sets what depends on it. */
static void tableStartValues(ModelInstance *comp) {
    for (int k = 0; k < N_VARIABLES; k++) {
        if (VARIABLES[k].type == T_REAL) {
            comp->d.R[k] = VARIABLES[k].start;
            comp->d.I[k] = 0;
        } else {
            comp->d.R[k] = 0.0;
            comp->d.I[k] = (int32_t)VARIABLES[k].start;
        }
    }
}

const char *const LOG_CATEGORY_NAMES[N_LOG_CATEGORIES] = {
    "logEvents", "logStatusWarning", "logStatusDiscard", "logStatusError", "logStatusFatal",
    "logAll"};

#define ALL_CATEGORIES ((1u << N_LOG_CATEGORIES) - 1u)
#define ERROR_CATEGORIES ((1u << LOG_STATUS_ERROR) | (1u << LOG_STATUS_FATAL))

static void *defaultAllocate(size_t n, size_t size) { return calloc(n, size); }

ModelInstance *createInstance(const char *name, InterfaceType type, void *env,
                              AnyFunction hostLogger,
                              LogBridge bridge, int loggingOn,
                              void *(*allocate)(size_t, size_t), void (*deallocate)(void *)) {
    if (!allocate || !deallocate) { allocate = defaultAllocate; deallocate = free; }
    ModelInstance *comp = (ModelInstance *)allocate(1, sizeof(ModelInstance));
    if (!comp) return NULL;
    memset(comp, 0, sizeof(*comp));
    const size_t len = strlen(name);
    comp->name = (char *)allocate(len + 1, 1);
    if (!comp->name) { deallocate(comp); return NULL; }
    memcpy(comp->name, name, len + 1);
    comp->type = type;
    comp->env = env;
    comp->hostLogger = hostLogger;
    comp->logBridge = bridge;
    comp->allocate = allocate;
    comp->deallocate = deallocate;
    /* Errors are always reported; the other categories when debug logging is on. */
    comp->logMask = loggingOn ? ALL_CATEGORIES : ERROR_CATEGORIES;
    tableStartValues(comp);
    setStartValues(comp);
    comp->state = Instantiated;
    return comp;
}

void freeInstance(ModelInstance *comp) {
    if (!comp) return;
    void (*deallocate)(void *) = comp->deallocate;
    deallocate(comp->name);
    deallocate(comp);
}

void logMessage(ModelInstance *comp, Status status, LogCategory cat, const char *fmt, ...) {
    if (!comp || !comp->logBridge || !comp->hostLogger) return;
    if (!(comp->logMask & (1u << cat)) && !(comp->logMask & (1u << LOG_ALL))) return;
    char buf[1024];
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(buf, sizeof buf, fmt, ap);
    va_end(ap);
    /* hosts may treat the message as a printf format: no '%' may reach them */
    for (char *p = buf; *p; p++)
        if (*p == '%') *p = ' ';
    comp->logBridge(comp, status, LOG_CATEGORY_NAMES[cat], buf);
}

Status fail(ModelInstance *comp, Status s) {
    if (s >= Error && comp) comp->state = ErrorState;
    return s;
}

int invalidState(ModelInstance *comp, const char *f, int allowed) {
    if (!comp) return 1;
    if (comp->state & allowed) return 0;
    logMessage(comp, Error, LOG_STATUS_ERROR, "%s must not be called in the current state (%s)",
               f, comp->state == ErrorState ? "after an error; call reset or freeInstance" :
               comp->state == Instantiated ? "instantiated" :
               comp->state == InitializationMode ? "initialization mode" :
               comp->state == EventMode ? "event mode" :
               comp->state == ContinuousTimeMode ? "continuous-time mode" :
               comp->state == StepMode ? "step mode" :
               comp->state == Terminated ? "terminated" : "unknown");
    comp->state = ErrorState;
    return 1;
}

int nullPointer(ModelInstance *comp, const char *f, const char *arg, const void *p) {
    if (p) return 0;
    logMessage(comp, Error, LOG_STATUS_ERROR, "%s: argument %s must not be NULL", f, arg);
    comp->state = ErrorState;
    return 1;
}

Status setDebugLogging(ModelInstance *comp, int loggingOn, size_t n, const char *const cats[]) {
    if (n > 0 && nullPointer(comp, "setDebugLogging", "categories", cats)) return Error;
    if (n == 0) {
        comp->logMask = loggingOn ? ALL_CATEGORIES : 0u;
        return OK;
    }
    for (size_t k = 0; k < n; k++) {
        int found = -1;
        for (int c = 0; c < N_LOG_CATEGORIES; c++)
            if (cats[k] && strcmp(cats[k], LOG_CATEGORY_NAMES[c]) == 0) found = c;
        if (found < 0) {
            logMessage(comp, Error, LOG_STATUS_ERROR,
                       "setDebugLogging: unknown log category '%s' (known: logEvents, "
                       "logStatusWarning, logStatusDiscard, logStatusError, logStatusFatal, "
                       "logAll)", cats[k] ? cats[k] : "(NULL)");
            return Error;   /* an unknown category does not break the instance */
        }
        if (loggingOn) comp->logMask |= 1u << found;
        else comp->logMask &= ~(1u << found);
    }
    return OK;
}

Status resetInstance(ModelInstance *comp) {
    comp->d.time = 0.0;
    comp->d.nSteps = 0;
    comp->d.nEvents = 0;
    comp->derivedValid = 0;
    tableStartValues(comp);
    setStartValues(comp);
    comp->state = Instantiated;
    return OK;
}

Status enterInitializationMode(ModelInstance *comp, double startTime) {
    if (!isfinite(startTime)) {
        logMessage(comp, Error, LOG_STATUS_ERROR, "startTime = %g must be finite", startTime);
        return fail(comp, Error);
    }
    comp->d.time = startTime;
    comp->state = InitializationMode;
    comp->dirty = 1;
    return OK;
}

Status exitInitializationMode(ModelInstance *comp) {
    Status s = checkParameters(comp);
    if (s >= Error) return fail(comp, s);
    initializeModes(comp);
    s = calculateValues(comp);
    if (s >= Error) return fail(comp, s);
    comp->state = comp->type == ModelExchange ? EventMode : StepMode;
    return OK;
}

/* ---- variables ---- */
#define GET_STATES (InitializationMode | EventMode | ContinuousTimeMode | StepMode | Terminated \
                    | ErrorState)

/* Recompute the outputs if needed; on failure the last valid values stay (never a NaN). */
static Status refresh(ModelInstance *comp) {
    if (!comp->dirty || comp->state == ErrorState) return OK;
    ModelData saved;
    memcpy(&saved, &comp->d, sizeof saved);
#if NX > 0
    if (comp->state == InitializationMode || comp->state == Instantiated) {
        /* before the modes are decided, the states follow their start parameters */
        applyStartStates(comp);
    }
#endif
    Status s = calculateValues(comp);
    if (s >= Error) memcpy(&comp->d, &saved, sizeof saved);
    return s;
}

static int checkVr(ModelInstance *comp, const char *f, unsigned int vr, VarType type) {
    if (vr >= N_VARIABLES) {
        logMessage(comp, Error, LOG_STATUS_ERROR, "%s: unknown value reference %u", f, vr);
        return 1;
    }
    if (VARIABLES[vr].type != type) {
        logMessage(comp, Error, LOG_STATUS_ERROR, "%s: variable '%s' (value reference %u) is "
                   "not of this type", f, VARIABLES[vr].name, vr);
        return 1;
    }
    return 0;
}

Status getReal(ModelInstance *comp, const unsigned int vr[], size_t nvr, double v[]) {
    if (invalidState(comp, "getReal", GET_STATES)) return Error;
    if (nvr > 0 && (nullPointer(comp, "getReal", "vr", vr) ||
                    nullPointer(comp, "getReal", "value", v))) return Error;
    if (nvr == 0) return OK;
    Status s = refresh(comp);   /* in the error state: the last valid values, for diagnosis */
    if (s >= Error) return fail(comp, s);
    for (size_t k = 0; k < nvr; k++) {
        if (checkVr(comp, "getReal", vr[k], T_REAL)) return fail(comp, Error);
        v[k] = vr[k] == vr_time ? comp->d.time : comp->d.R[vr[k]];
    }
    return OK;
}

Status getInteger(ModelInstance *comp, const unsigned int vr[], size_t nvr, int32_t v[]) {
    if (invalidState(comp, "getInteger", GET_STATES)) return Error;
    if (nvr > 0 && (nullPointer(comp, "getInteger", "vr", vr) ||
                    nullPointer(comp, "getInteger", "value", v))) return Error;
    if (nvr == 0) return OK;
    Status s = refresh(comp);   /* in the error state: the last valid values, for diagnosis */
    if (s >= Error) return fail(comp, s);
    for (size_t k = 0; k < nvr; k++) {
        if (checkVr(comp, "getInteger", vr[k], T_INTEGER)) return fail(comp, Error);
        v[k] = comp->d.I[vr[k]];
    }
    return OK;
}

/* Which states allow setting a variable (FMI 2.0 table 3, FMI 3.0 state machine). */
static int settableIn(const ModelInstance *comp, unsigned int vr) {
    const VariableInfo *info = &VARIABLES[vr];
    if (info->causality == C_INPUT)
        return Instantiated | InitializationMode | EventMode | ContinuousTimeMode | StepMode;
    if (info->causality == C_PARAMETER) {
        if (info->variability == V_TUNABLE)
            return Instantiated | InitializationMode | EventMode | StepMode;
        return Instantiated | InitializationMode;
    }
    (void)comp;
    return 0;
}

static int checkSet(ModelInstance *comp, const char *f, unsigned int vr, double value) {
    const VariableInfo *info = &VARIABLES[vr];
    const int allowed = settableIn(comp, vr);
    if (!allowed) {
        logMessage(comp, Error, LOG_STATUS_ERROR, "%s: '%s' is not settable (causality %s)", f,
                   info->name, info->causality == C_OUTPUT ? "output" :
                   info->causality == C_LOCAL ? "local" : "independent");
        return 1;
    }
    if (!(comp->state & allowed)) {
        logMessage(comp, Error, LOG_STATUS_ERROR,
                   "%s: '%s' (%s) cannot be set in the current state", f, info->name,
                   info->variability == V_FIXED ? "fixed parameter: only before "
                   "exitInitializationMode" : "tunable parameter: not in continuous-time mode");
        return 1;
    }
    if (!isfinite(value)) {
        logMessage(comp, Error, LOG_STATUS_ERROR, "%s: '%s' = %g must be finite", f,
                   info->name, value);
        return 1;
    }
    if (info->has_bounds && (value < info->min || value > info->max)) {
        logMessage(comp, Error, LOG_STATUS_ERROR, "%s: '%s' = %.17g is out of range [%g, %g]", f,
                   info->name, value, info->min, info->max);
        return 1;
    }
    return 0;
}

Status setReal(ModelInstance *comp, const unsigned int vr[], size_t nvr, const double v[]) {
    if (invalidState(comp, "setReal", Instantiated | InitializationMode | EventMode |
                     ContinuousTimeMode | StepMode)) return Error;
    if (nvr > 0 && (nullPointer(comp, "setReal", "vr", vr) ||
                    nullPointer(comp, "setReal", "value", v))) return Error;
    /* check everything first: a rejected call changes nothing */
    for (size_t k = 0; k < nvr; k++) {
        if (checkVr(comp, "setReal", vr[k], T_REAL) || checkSet(comp, "setReal", vr[k], v[k]))
            return fail(comp, Error);
    }
    for (size_t k = 0; k < nvr; k++) comp->d.R[vr[k]] = v[k];
    if (nvr > 0) comp->dirty = 1, comp->derivedValid = 0;
    return OK;
}

Status setInteger(ModelInstance *comp, const unsigned int vr[], size_t nvr, const int32_t v[]) {
    if (invalidState(comp, "setInteger", Instantiated | InitializationMode | EventMode |
                     ContinuousTimeMode | StepMode)) return Error;
    if (nvr > 0 && (nullPointer(comp, "setInteger", "vr", vr) ||
                    nullPointer(comp, "setInteger", "value", v))) return Error;
    for (size_t k = 0; k < nvr; k++) {
        if (checkVr(comp, "setInteger", vr[k], T_INTEGER) ||
            checkSet(comp, "setInteger", vr[k], (double)v[k]))
            return fail(comp, Error);
    }
    for (size_t k = 0; k < nvr; k++) comp->d.I[vr[k]] = v[k];
    if (nvr > 0) comp->dirty = 1, comp->derivedValid = 0;
    return OK;
}

Status noVariablesOfType(ModelInstance *comp, const char *f, size_t nvr) {
    if (nvr == 0) return OK;
    logMessage(comp, Error, LOG_STATUS_ERROR, "%s: the model has no variables of this type", f);
    return fail(comp, Error);
}

/* ---- FMU state: a copy of ModelData; serialized with a header that identifies the model ---- */
typedef struct {
    char magic[8];
    char token[64];
    uint32_t size;
    int32_t type;
} StateHeader;

#define STATE_STATES (InitializationMode | EventMode | ContinuousTimeMode | StepMode | \
                      Terminated | Instantiated)

Status getFMUState(ModelInstance *comp, void **state) {
    if (invalidState(comp, "getFMUState", STATE_STATES)) return Error;
    if (nullPointer(comp, "getFMUState", "FMUState", state)) return Error;
    if (*state == NULL) {
        *state = comp->allocate(1, sizeof(ModelData));
        if (!*state) {
            logMessage(comp, Error, LOG_STATUS_ERROR, "getFMUState: out of memory");
            return fail(comp, Error);
        }
    }
    memcpy(*state, &comp->d, sizeof(ModelData));
    return OK;
}

/* A state from outside (deserialized) must be one this model can be in. */
static int validData(const ModelData *d) {
    if (!isfinite(d->time)) return 0;
    if (!validModes(d)) return 0;
    for (int k = 0; k < N_INTERNAL; k++)
        if (!isfinite(d->X[k])) return 0;
    for (int k = 0; k < N_VARIABLES; k++) {
        const VariableInfo *info = &VARIABLES[k];
        const double v = info->type == T_REAL ? d->R[k] : (double)d->I[k];
        if (!isfinite(v)) return 0;
        if (info->has_bounds && (v < info->min || v > info->max)) return 0;
    }
    return 1;
}

Status setFMUState(ModelInstance *comp, void *state) {
    if (invalidState(comp, "setFMUState", STATE_STATES)) return Error;
    if (nullPointer(comp, "setFMUState", "FMUState", state)) return Error;
    memcpy(&comp->d, state, sizeof(ModelData));
    comp->dirty = 1;
    comp->derivedValid = 0;
    return OK;
}

Status freeFMUState(ModelInstance *comp, void **state) {
    if (nullPointer(comp, "freeFMUState", "FMUState", state)) return Error;
    if (*state) comp->deallocate(*state);
    *state = NULL;
    return OK;
}

size_t serializedSize(void) { return sizeof(StateHeader) + sizeof(ModelData); }

static void makeHeader(const ModelInstance *comp, StateHeader *h) {
    memset(h, 0, sizeof *h);
    memcpy(h->magic, "DSDFMU1", 8);
    strncpy(h->token, INSTANTIATION_TOKEN, sizeof h->token - 1);
    h->size = (uint32_t)sizeof(ModelData);
    h->type = (int32_t)comp->type;
}

Status serializeFMUState(ModelInstance *comp, void *state, unsigned char *buf, size_t size) {
    if (invalidState(comp, "serializeFMUState", STATE_STATES | ErrorState)) return Error;
    if (nullPointer(comp, "serializeFMUState", "FMUState", state) ||
        nullPointer(comp, "serializeFMUState", "serializedState", buf)) return Error;
    if (size < serializedSize()) {
        logMessage(comp, Error, LOG_STATUS_ERROR, "serializeFMUState: buffer of %zu bytes is "
                   "smaller than the %zu bytes needed", size, serializedSize());
        return fail(comp, Error);
    }
    StateHeader h;
    makeHeader(comp, &h);
    memcpy(buf, &h, sizeof h);
    memcpy(buf + sizeof h, state, sizeof(ModelData));
    return OK;
}

Status deserializeFMUState(ModelInstance *comp, const unsigned char *buf, size_t size,
                           void **state) {
    if (invalidState(comp, "deserializeFMUState", STATE_STATES)) return Error;
    if (nullPointer(comp, "deserializeFMUState", "serializedState", buf) ||
        nullPointer(comp, "deserializeFMUState", "FMUState", state)) return Error;
    StateHeader want, got;
    makeHeader(comp, &want);
    if (size != serializedSize()) {
        logMessage(comp, Error, LOG_STATUS_ERROR, "deserializeFMUState: %zu bytes given, a "
                   "state of this FMU has %zu", size, serializedSize());
        return fail(comp, Error);
    }
    memcpy(&got, buf, sizeof got);
    if (memcmp(&got, &want, sizeof got) != 0) {
        logMessage(comp, Error, LOG_STATUS_ERROR, "deserializeFMUState: the bytes are not a "
                   "state of this FMU (instantiation token or interface type differs)");
        return fail(comp, Error);
    }
    ModelData d;
    memcpy(&d, buf + sizeof got, sizeof d);
    if (!validData(&d)) {
        logMessage(comp, Error, LOG_STATUS_ERROR, "deserializeFMUState: the state holds "
                   "invalid values (non-finite, out of range or an unknown mode)");
        return fail(comp, Error);
    }
    int fresh = *state == NULL;
    if (fresh) {
        *state = comp->allocate(1, sizeof(ModelData));
        if (!*state) {
            logMessage(comp, Error, LOG_STATUS_ERROR, "deserializeFMUState: out of memory");
            return fail(comp, Error);
        }
    }
    memcpy(*state, &d, sizeof d);
    return OK;
}

/* ---- model exchange ---- */
Status setTime(ModelInstance *comp, double t) {
    if (invalidState(comp, "setTime", EventMode | ContinuousTimeMode)) return Error;
    if (!isfinite(t)) {
        logMessage(comp, Error, LOG_STATUS_ERROR, "setTime: time = %g must be finite", t);
        return fail(comp, Error);
    }
    comp->d.time = t;
    comp->dirty = 1;
    return OK;
}

static int checkNx(ModelInstance *comp, const char *f, size_t n, size_t want) {
    if (n == want) return 0;
    logMessage(comp, Error, LOG_STATUS_ERROR, "%s: expected %zu values, got %zu", f, want, n);
    comp->state = ErrorState;
    return 1;
}

Status setContinuousStates(ModelInstance *comp, const double x[], size_t nx) {
    if (invalidState(comp, "setContinuousStates", ContinuousTimeMode)) return Error;
    if (nullPointer(comp, "setContinuousStates", "x", x) ||
        checkNx(comp, "setContinuousStates", nx, NX)) return Error;
    for (int k = 0; k < NX; k++) {
        if (!isfinite(x[k])) {
            logMessage(comp, Error, LOG_STATUS_ERROR, "setContinuousStates: %s = %g must be "
                       "finite", VARIABLES[STATE_VRS[k]].name, x[k]);
            return fail(comp, Error);
        }
    }
    for (int k = 0; k < NX; k++) comp->d.R[STATE_VRS[k]] = x[k];
    comp->dirty = 1;
    return OK;
}

Status getContinuousStates(ModelInstance *comp, double x[], size_t nx) {
    if (invalidState(comp, "getContinuousStates", InitializationMode | EventMode |
                     ContinuousTimeMode | Terminated | ErrorState)) return Error;
    if (nullPointer(comp, "getContinuousStates", "x", x) ||
        checkNx(comp, "getContinuousStates", nx, NX)) return Error;
    for (int k = 0; k < NX; k++) x[k] = comp->d.R[STATE_VRS[k]];
    return OK;
}

Status getDerivativesChecked(ModelInstance *comp, double dx[], size_t nx) {
    if (invalidState(comp, "getDerivatives", InitializationMode | EventMode |
                     ContinuousTimeMode | Terminated | ErrorState)) return Error;
    if (nullPointer(comp, "getDerivatives", "derivatives", dx) ||
        checkNx(comp, "getDerivatives", nx, NX)) return Error;
#if NX > 0
    getDerivatives(comp, dx);
#endif
    for (int k = 0; k < NX; k++) {
        if (!isfinite(dx[k])) {
            logMessage(comp, Error, LOG_STATUS_ERROR, "getDerivatives: derivative %d is not "
                       "finite at t = %.17g", k, comp->d.time);
            return fail(comp, Error);
        }
    }
    return OK;
}

Status getEventIndicatorsChecked(ModelInstance *comp, double z[], size_t nz) {
    if (invalidState(comp, "getEventIndicators", InitializationMode | EventMode |
                     ContinuousTimeMode | Terminated | ErrorState)) return Error;
    if (nullPointer(comp, "getEventIndicators", "eventIndicators", z) ||
        checkNx(comp, "getEventIndicators", nz, NZ)) return Error;
#if NZ > 0
    getEventIndicators(comp, z);
#endif
    for (int k = 0; k < NZ; k++) {
        if (!isfinite(z[k])) {
            logMessage(comp, Error, LOG_STATUS_ERROR, "getEventIndicators: indicator %d is "
                       "not finite", k);
            return fail(comp, Error);
        }
    }
    return OK;
}

Status getNominals(ModelInstance *comp, double x[], size_t nx) {
    if (invalidState(comp, "getNominalsOfContinuousStates", Instantiated | InitializationMode
                     | EventMode | ContinuousTimeMode | Terminated | ErrorState)) return Error;
    if (nullPointer(comp, "getNominalsOfContinuousStates", "x_nominal", x) ||
        checkNx(comp, "getNominalsOfContinuousStates", nx, NX)) return Error;
    for (int k = 0; k < NX; k++) x[k] = STATE_NOMINALS[k];
    return OK;
}

/* The model's check after an integrator step (the caller checked the state). */
Status integratorStepCompleted(ModelInstance *comp) {
#if NX > 0
    const Status s = completedIntegratorStep(comp);
    if (s >= Error) return fail(comp, s);
    return s;
#else
    (void)comp;
    return OK;
#endif
}

/* ---- directional derivatives: 4th-order central differences, modes frozen ---- */
#if N_KNOWNS > 0
static int knownIndex(unsigned int vr) {
    for (int k = 0; k < N_KNOWNS; k++)
        if (KNOWN_VRS[k] == vr) return k;
    return -1;
}

Status directionalDerivative(ModelInstance *comp, const unsigned int unknowns[], size_t nU,
                             const unsigned int knowns[], size_t nK, const double seed[],
                             double sensitivity[]) {
    if (invalidState(comp, "getDirectionalDerivative", InitializationMode | EventMode |
                     ContinuousTimeMode | StepMode | Terminated)) return Error;
    if ((nU > 0 && (nullPointer(comp, "getDirectionalDerivative", "unknowns", unknowns) ||
                    nullPointer(comp, "getDirectionalDerivative", "sensitivity", sensitivity)))
        || (nK > 0 && (nullPointer(comp, "getDirectionalDerivative", "knowns", knowns) ||
                       nullPointer(comp, "getDirectionalDerivative", "seed", seed))))
        return Error;
    if (nU > N_VARIABLES || nK > N_KNOWNS) {
        logMessage(comp, Error, LOG_STATUS_ERROR, "getDirectionalDerivative: %zu unknowns and "
                   "%zu knowns given (at most %d and %d)", nU, nK, N_VARIABLES, N_KNOWNS);
        return fail(comp, Error);
    }
    for (size_t j = 0; j < nU; j++) {
        if (unknowns[j] >= N_VARIABLES || !isDifferentiableUnknown(unknowns[j])) {
            logMessage(comp, Error, LOG_STATUS_ERROR, "getDirectionalDerivative: value "
                       "reference %u is not a differentiable unknown (continuous outputs, "
                       "derivatives)", unknowns[j]);
            return fail(comp, Error);
        }
    }
    for (size_t k = 0; k < nK; k++) {
        if (knownIndex(knowns[k]) < 0) {
            logMessage(comp, Error, LOG_STATUS_ERROR, "getDirectionalDerivative: value "
                       "reference %u is not a known (" KNOWN_NAMES ")", knowns[k]);
            return fail(comp, Error);
        }
        if (!isfinite(seed[k])) {
            logMessage(comp, Error, LOG_STATUS_ERROR, "getDirectionalDerivative: seed %zu is "
                       "not finite", k);
            return fail(comp, Error);
        }
    }
    double base[N_KNOWNS_ALLOC];
    for (int k = 0; k < N_KNOWNS; k++) base[k] = comp->d.R[KNOWN_VRS[k]];
    double fm2[N_VARIABLES], fm1[N_VARIABLES], fp1[N_VARIABLES], fp2[N_VARIABLES];
    for (size_t j = 0; j < nU; j++) sensitivity[j] = 0.0;
    for (size_t k = 0; k < nK; k++) {
        if (seed[k] == 0.0) continue;
        const int ik = knownIndex(knowns[k]);
        const double h = 1e-4 * (fabs(base[ik]) > 1.0 ? fabs(base[ik]) : 1.0);
        double x[N_KNOWNS_ALLOC];
        memcpy(x, base, sizeof x);
        x[ik] = base[ik] - 2 * h; evaluateUnknowns(comp, x, unknowns, nU, fm2);
        x[ik] = base[ik] - h;     evaluateUnknowns(comp, x, unknowns, nU, fm1);
        x[ik] = base[ik] + h;     evaluateUnknowns(comp, x, unknowns, nU, fp1);
        x[ik] = base[ik] + 2 * h; evaluateUnknowns(comp, x, unknowns, nU, fp2);
        for (size_t j = 0; j < nU; j++) {
            const double d = (fm2[j] - 8.0 * fm1[j] + 8.0 * fp1[j] - fp2[j]) / (12.0 * h);
            sensitivity[j] += d * seed[k];
        }
    }
    for (size_t j = 0; j < nU; j++) {
        if (!isfinite(sensitivity[j])) {
            logMessage(comp, Error, LOG_STATUS_ERROR, "getDirectionalDerivative: the "
                       "derivative of '%s' is not finite here", VARIABLES[unknowns[j]].name);
            return fail(comp, Error);
        }
    }
    return OK;
}
#else
Status directionalDerivative(ModelInstance *comp, const unsigned int unknowns[], size_t nU,
                             const unsigned int knowns[], size_t nK, const double seed[],
                             double sensitivity[]) {
    (void)unknowns; (void)nU; (void)knowns; (void)nK; (void)seed; (void)sensitivity;
    logMessage(comp, Error, LOG_STATUS_ERROR, "getDirectionalDerivative: not provided by "
               "this model");
    return fail(comp, Error);
}
#endif
