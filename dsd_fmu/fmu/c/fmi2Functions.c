/* FMI 2.0 API (model exchange and co-simulation) on top of instance.c; no model here. */
#include <math.h>
#include <string.h>

#include "fmi2Functions.h"
#include "model.h"

#define COMP ((ModelInstance *)c)
/* NULL instead of an instance: an error, and nothing to log it with (the logger is in it) */
#define ENSURE() do { if (!c) return fmi2Error; } while (0)

static void bridge(void *instance, Status status, const char *category, const char *message) {
    ModelInstance *comp = (ModelInstance *)instance;
    fmi2CallbackLogger logger = (fmi2CallbackLogger)comp->hostLogger;
    logger((fmi2ComponentEnvironment)comp->env, comp->name, (fmi2Status)status, category,
           message);
}

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation,
                              const fmi2CallbackFunctions *functions, fmi2Boolean visible,
                              fmi2Boolean loggingOn) {
    (void)fmuResourceLocation; (void)visible;
    if (!functions) return NULL;
    fmi2CallbackLogger logger = functions->logger;
    const char *name = instanceName ? instanceName : "";
    if (!instanceName || !*instanceName) {
        if (logger) logger(functions->componentEnvironment, name, fmi2Error, "logStatusError",
                           "fmi2Instantiate: instanceName must be a non-empty string");
        return NULL;
    }
    if (!fmuGUID || strcmp(fmuGUID, INSTANTIATION_TOKEN) != 0) {
        if (logger) logger(functions->componentEnvironment, name, fmi2Error, "logStatusError",
                           "fmi2Instantiate: the GUID does not match this FMU's "
                           "modelDescription.xml");
        return NULL;
    }
    if ((fmuType == fmi2ModelExchange && !HAS_MODEL_EXCHANGE) ||
        (fmuType != fmi2ModelExchange && fmuType != fmi2CoSimulation)) {
        if (logger) logger(functions->componentEnvironment, name, fmi2Error, "logStatusError",
                           "fmi2Instantiate: unknown fmuType or an interface this FMU does "
                           "not have");
        return NULL;
    }
    ModelInstance *comp = createInstance(
        name, fmuType == fmi2ModelExchange ? ModelExchange : CoSimulation,
        functions->componentEnvironment, (AnyFunction)logger, bridge, loggingOn,
        functions->allocateMemory, functions->freeMemory);
    if (!comp && logger)
        logger(functions->componentEnvironment, name, fmi2Error, "logStatusError",
               "fmi2Instantiate: out of memory");
    return comp;
}

void fmi2FreeInstance(fmi2Component c) { freeInstance(COMP); }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories,
                               const fmi2String categories[]) {
    ENSURE();
    if (invalidState(COMP, "fmi2SetDebugLogging", ~0)) return fmi2Error;
    return (fmi2Status)setDebugLogging(COMP, loggingOn, nCategories, categories);
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined,
                               fmi2Real tolerance, fmi2Real startTime,
                               fmi2Boolean stopTimeDefined, fmi2Real stopTime) {
    (void)toleranceDefined; (void)tolerance; (void)stopTimeDefined; (void)stopTime;
    ENSURE();
    if (invalidState(COMP, "fmi2SetupExperiment", Instantiated)) return fmi2Error;
    if (!isfinite(startTime)) {
        logMessage(COMP, Error, LOG_STATUS_ERROR, "fmi2SetupExperiment: startTime = %g must be "
                   "finite", startTime);
        return (fmi2Status)fail(COMP, Error);
    }
    COMP->d.time = startTime;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    ENSURE();
    if (invalidState(COMP, "fmi2EnterInitializationMode", Instantiated)) return fmi2Error;
    return (fmi2Status)enterInitializationMode(COMP, COMP->d.time);
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    ENSURE();
    if (invalidState(COMP, "fmi2ExitInitializationMode", InitializationMode)) return fmi2Error;
    return (fmi2Status)exitInitializationMode(COMP);
}

fmi2Status fmi2Terminate(fmi2Component c) {
    ENSURE();
    if (invalidState(COMP, "fmi2Terminate", EventMode | ContinuousTimeMode | StepMode))
        return fmi2Error;
    COMP->state = Terminated;
    return fmi2OK;
}

fmi2Status fmi2Reset(fmi2Component c) {
    ENSURE();
    return (fmi2Status)resetInstance(COMP);
}

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                       fmi2Real value[]) {
    ENSURE();
    return (fmi2Status)getReal(COMP, vr, nvr, value);
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          fmi2Integer value[]) {
    ENSURE();
    return (fmi2Status)getInteger(COMP, vr, nvr, (int32_t *)value);
}

fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          fmi2Boolean value[]) {
    (void)vr; (void)value;
    ENSURE();
    return (fmi2Status)noVariablesOfType(COMP, "fmi2GetBoolean", nvr);
}

fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                         fmi2String value[]) {
    (void)vr; (void)value;
    ENSURE();
    return (fmi2Status)noVariablesOfType(COMP, "fmi2GetString", nvr);
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                       const fmi2Real value[]) {
    ENSURE();
    return (fmi2Status)setReal(COMP, vr, nvr, value);
}

fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          const fmi2Integer value[]) {
    ENSURE();
    return (fmi2Status)setInteger(COMP, vr, nvr, (const int32_t *)value);
}

fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          const fmi2Boolean value[]) {
    (void)vr; (void)value;
    ENSURE();
    return (fmi2Status)noVariablesOfType(COMP, "fmi2SetBoolean", nvr);
}

fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                         const fmi2String value[]) {
    (void)vr; (void)value;
    ENSURE();
    return (fmi2Status)noVariablesOfType(COMP, "fmi2SetString", nvr);
}

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    ENSURE();
    return (fmi2Status)getFMUState(COMP, FMUstate);
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate) {
    ENSURE();
    return (fmi2Status)setFMUState(COMP, FMUstate);
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    ENSURE();
    return (fmi2Status)freeFMUState(COMP, FMUstate);
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate FMUstate, size_t *size) {
    ENSURE();
    if (nullPointer(COMP, "fmi2SerializedFMUstateSize", "FMUstate", FMUstate) ||
        nullPointer(COMP, "fmi2SerializedFMUstateSize", "size", size)) return fmi2Error;
    *size = serializedSize();
    return fmi2OK;
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate FMUstate,
                                 fmi2Byte serializedState[], size_t size) {
    ENSURE();
    return (fmi2Status)serializeFMUState(COMP, FMUstate, (unsigned char *)serializedState, size);
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte serializedState[],
                                   size_t size, fmi2FMUstate *FMUstate) {
    ENSURE();
    return (fmi2Status)deserializeFMUState(COMP, (const unsigned char *)serializedState, size,
                                           FMUstate);
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[],
                                        size_t nUnknown, const fmi2ValueReference vKnown_ref[],
                                        size_t nKnown, const fmi2Real dvKnown[],
                                        fmi2Real dvUnknown[]) {
    ENSURE();
    return (fmi2Status)directionalDerivative(COMP, vUnknown_ref, nUnknown, vKnown_ref, nKnown,
                                             dvKnown, dvUnknown);
}

/* ---- model exchange ---- */
fmi2Status fmi2EnterEventMode(fmi2Component c) {
    ENSURE();
    if (invalidState(COMP, "fmi2EnterEventMode", EventMode | ContinuousTimeMode))
        return fmi2Error;
    COMP->state = EventMode;
    return fmi2OK;
}

fmi2Status fmi2NewDiscreteStates(fmi2Component c, fmi2EventInfo *eventInfo) {
    ENSURE();
    if (invalidState(COMP, "fmi2NewDiscreteStates", EventMode)) return fmi2Error;
    if (nullPointer(COMP, "fmi2NewDiscreteStates", "fmi2eventInfo", eventInfo)) return fmi2Error;
    Status s = eventUpdate(COMP);
    if (s >= Error) return (fmi2Status)fail(COMP, s);
    eventInfo->newDiscreteStatesNeeded = fmi2False;
    eventInfo->terminateSimulation = fmi2False;
    eventInfo->nominalsOfContinuousStatesChanged = COMP->nominalsOfContinuousStatesChanged;
    eventInfo->valuesOfContinuousStatesChanged = COMP->valuesOfContinuousStatesChanged;
    eventInfo->nextEventTimeDefined = fmi2False;
    eventInfo->nextEventTime = 0.0;
    return fmi2OK;
}

fmi2Status fmi2EnterContinuousTimeMode(fmi2Component c) {
    ENSURE();
    if (invalidState(COMP, "fmi2EnterContinuousTimeMode", EventMode)) return fmi2Error;
    COMP->state = ContinuousTimeMode;
    return fmi2OK;
}

fmi2Status fmi2CompletedIntegratorStep(fmi2Component c,
                                       fmi2Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi2Boolean *enterEventMode,
                                       fmi2Boolean *terminateSimulation) {
    (void)noSetFMUStatePriorToCurrentPoint;
    ENSURE();
    if (invalidState(COMP, "fmi2CompletedIntegratorStep", ContinuousTimeMode)) return fmi2Error;
    if (nullPointer(COMP, "fmi2CompletedIntegratorStep", "enterEventMode", enterEventMode) ||
        nullPointer(COMP, "fmi2CompletedIntegratorStep", "terminateSimulation",
                    terminateSimulation)) return fmi2Error;
    *enterEventMode = fmi2False;
    *terminateSimulation = fmi2False;
    return (fmi2Status)integratorStepCompleted(COMP);
}

fmi2Status fmi2SetTime(fmi2Component c, fmi2Real time) {
    ENSURE();
    return (fmi2Status)setTime(COMP, time);
}

fmi2Status fmi2SetContinuousStates(fmi2Component c, const fmi2Real x[], size_t nx) {
    ENSURE();
    return (fmi2Status)setContinuousStates(COMP, x, nx);
}

fmi2Status fmi2GetDerivatives(fmi2Component c, fmi2Real derivatives[], size_t nx) {
    ENSURE();
    return (fmi2Status)getDerivativesChecked(COMP, derivatives, nx);
}

fmi2Status fmi2GetEventIndicators(fmi2Component c, fmi2Real eventIndicators[], size_t ni) {
    ENSURE();
    return (fmi2Status)getEventIndicatorsChecked(COMP, eventIndicators, ni);
}

fmi2Status fmi2GetContinuousStates(fmi2Component c, fmi2Real x[], size_t nx) {
    ENSURE();
    return (fmi2Status)getContinuousStates(COMP, x, nx);
}

fmi2Status fmi2GetNominalsOfContinuousStates(fmi2Component c, fmi2Real x_nominal[], size_t nx) {
    ENSURE();
    return (fmi2Status)getNominals(COMP, x_nominal, nx);
}

/* ---- co-simulation ---- */
fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[],
                                       size_t nvr, const fmi2Integer order[],
                                       const fmi2Real value[]) {
    (void)vr; (void)order; (void)value;
    ENSURE();
    if (nvr == 0) return fmi2OK;
    logMessage(COMP, Error, LOG_STATUS_ERROR, "fmi2SetRealInputDerivatives: inputs are held "
               "constant over a step (canInterpolateInputs = false)");
    return (fmi2Status)fail(COMP, Error);
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[],
                                        size_t nvr, const fmi2Integer order[],
                                        fmi2Real value[]) {
    (void)vr; (void)order; (void)value;
    ENSURE();
    if (nvr == 0) return fmi2OK;
    logMessage(COMP, Error, LOG_STATUS_ERROR, "fmi2GetRealOutputDerivatives: not provided "
               "(maxOutputDerivativeOrder = 0)");
    return (fmi2Status)fail(COMP, Error);
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint,
                      fmi2Real communicationStepSize,
                      fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
    (void)noSetFMUStatePriorToCurrentPoint;
    ENSURE();
    return (fmi2Status)doStepChecked(COMP, currentCommunicationPoint, communicationStepSize);
}

fmi2Status fmi2CancelStep(fmi2Component c) {
    ENSURE();
    logMessage(COMP, Error, LOG_STATUS_ERROR, "fmi2CancelStep: doStep never returns "
               "fmi2Pending, there is nothing to cancel");
    return (fmi2Status)fail(COMP, Error);
}

static fmi2Status noStatus(fmi2Component c, const char *f, const void *value) {
    if (nullPointer(COMP, f, "value", value)) return fmi2Error;
    logMessage(COMP, Error, LOG_STATUS_ERROR, "%s: this status kind is not provided (doStep is "
               "synchronous)", f);
    return fmi2Discard;
}

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value) {
    ENSURE();
    if (s == fmi2DoStepStatus && value) { *value = fmi2OK; return fmi2OK; }
    return noStatus(c, "fmi2GetStatus", value);
}

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value) {
    ENSURE();
    if (s == fmi2LastSuccessfulTime && value) { *value = COMP->d.time; return fmi2OK; }
    return noStatus(c, "fmi2GetRealStatus", value);
}

fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value) {
    (void)s;
    ENSURE();
    return noStatus(c, "fmi2GetIntegerStatus", value);
}

fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value) {
    ENSURE();
    if (s == fmi2Terminated && value) { *value = fmi2False; return fmi2OK; }
    return noStatus(c, "fmi2GetBooleanStatus", value);
}

fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value) {
    (void)s;
    ENSURE();
    return noStatus(c, "fmi2GetStringStatus", value);
}
