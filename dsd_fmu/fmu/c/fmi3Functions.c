/* FMI 3.0 API (model exchange and co-simulation) on top of instance.c; no physics here. */
#include <math.h>
#include <string.h>

#include "fmi3Functions.h"
#include "model.h"

#define COMP ((ModelInstance *)instance)
#define ENSURE() do { if (!instance) return fmi3Error; } while (0)

static void bridge(void *inst, Status status, const char *category, const char *message) {
    ModelInstance *comp = (ModelInstance *)inst;
    fmi3LogMessageCallback logger = (fmi3LogMessageCallback)comp->hostLogger;
    logger((fmi3InstanceEnvironment)comp->env, (fmi3Status)status, category, message);
}

static void logRaw(fmi3LogMessageCallback logger, fmi3InstanceEnvironment env,
                   const char *message) {
    if (logger) logger(env, fmi3Error, "logStatusError", message);
}

static fmi3Instance instantiate(fmi3String instanceName, fmi3String token, fmi3Boolean loggingOn,
                                fmi3InstanceEnvironment env, fmi3LogMessageCallback logger,
                                InterfaceType type) {
    if (!instanceName || !*instanceName) {
        logRaw(logger, env, "fmi3Instantiate: instanceName must be a non-empty string");
        return NULL;
    }
    if (!token || strcmp(token, INSTANTIATION_TOKEN) != 0) {
        logRaw(logger, env, "fmi3Instantiate: the instantiation token does not match this "
               "FMU's modelDescription.xml");
        return NULL;
    }
    ModelInstance *comp = createInstance(instanceName, type, env, (AnyFunction)logger, bridge,
                                         loggingOn, NULL, NULL);
    if (!comp) logRaw(logger, env, "fmi3Instantiate: out of memory");
    return comp;
}

const char *fmi3GetVersion(void) { return fmi3Version; }

fmi3Status fmi3SetDebugLogging(fmi3Instance instance, fmi3Boolean loggingOn,
                               size_t nCategories, const fmi3String categories[]) {
    ENSURE();
    return (fmi3Status)setDebugLogging(COMP, loggingOn, nCategories, categories);
}

fmi3Instance fmi3InstantiateModelExchange(fmi3String instanceName,
                                          fmi3String instantiationToken,
                                          fmi3String resourcePath, fmi3Boolean visible,
                                          fmi3Boolean loggingOn,
                                          fmi3InstanceEnvironment instanceEnvironment,
                                          fmi3LogMessageCallback logCallback) {
    (void)resourcePath; (void)visible;
    if (!HAS_MODEL_EXCHANGE) {
        logRaw(logCallback, instanceEnvironment, "fmi3InstantiateModelExchange: this FMU has "
               "no model-exchange interface");
        return NULL;
    }
    return instantiate(instanceName, instantiationToken, loggingOn, instanceEnvironment,
                       logCallback, ModelExchange);
}

fmi3Instance fmi3InstantiateCoSimulation(fmi3String instanceName,
                                         fmi3String instantiationToken,
                                         fmi3String resourcePath, fmi3Boolean visible,
                                         fmi3Boolean loggingOn, fmi3Boolean eventModeUsed,
                                         fmi3Boolean earlyReturnAllowed,
                                         const fmi3ValueReference requiredIntermediateVariables[],
                                         size_t nRequiredIntermediateVariables,
                                         fmi3InstanceEnvironment instanceEnvironment,
                                         fmi3LogMessageCallback logCallback,
                                         fmi3IntermediateUpdateCallback intermediateUpdate) {
    (void)resourcePath; (void)visible; (void)earlyReturnAllowed;
    (void)requiredIntermediateVariables; (void)intermediateUpdate;
    if (eventModeUsed) {
        logRaw(logCallback, instanceEnvironment, "fmi3InstantiateCoSimulation: event mode is "
               "not supported (hasEventMode = false); events are handled inside doStep");
        return NULL;
    }
    if (nRequiredIntermediateVariables > 0) {
        logRaw(logCallback, instanceEnvironment, "fmi3InstantiateCoSimulation: intermediate "
               "variable access is not provided");
        return NULL;
    }
    return instantiate(instanceName, instantiationToken, loggingOn, instanceEnvironment,
                       logCallback, CoSimulation);
}

fmi3Instance fmi3InstantiateScheduledExecution(
    fmi3String instanceName, fmi3String instantiationToken, fmi3String resourcePath,
    fmi3Boolean visible, fmi3Boolean loggingOn, fmi3InstanceEnvironment instanceEnvironment,
    fmi3LogMessageCallback logCallback, fmi3ClockUpdateCallback clockUpdate,
    fmi3LockPreemptionCallback lockPreemption, fmi3UnlockPreemptionCallback unlockPreemption) {
    (void)instanceName; (void)instantiationToken; (void)resourcePath; (void)visible;
    (void)loggingOn; (void)clockUpdate; (void)lockPreemption; (void)unlockPreemption;
    logRaw(logCallback, instanceEnvironment, "fmi3InstantiateScheduledExecution: this FMU "
           "provides model exchange and co-simulation only");
    return NULL;
}

void fmi3FreeInstance(fmi3Instance instance) { freeInstance(COMP); }

fmi3Status fmi3EnterInitializationMode(fmi3Instance instance, fmi3Boolean toleranceDefined,
                                       fmi3Float64 tolerance, fmi3Float64 startTime,
                                       fmi3Boolean stopTimeDefined, fmi3Float64 stopTime) {
    (void)toleranceDefined; (void)tolerance; (void)stopTimeDefined; (void)stopTime;
    ENSURE();
    if (invalidState(COMP, "fmi3EnterInitializationMode", Instantiated)) return fmi3Error;
    return (fmi3Status)enterInitializationMode(COMP, startTime);
}

fmi3Status fmi3ExitInitializationMode(fmi3Instance instance) {
    ENSURE();
    if (invalidState(COMP, "fmi3ExitInitializationMode", InitializationMode)) return fmi3Error;
    return (fmi3Status)exitInitializationMode(COMP);
}

fmi3Status fmi3EnterEventMode(fmi3Instance instance) {
    ENSURE();
    if (COMP->type == CoSimulation) {
        logMessage(COMP, Error, LOG_STATUS_ERROR, "fmi3EnterEventMode: co-simulation without "
                   "event mode (hasEventMode = false)");
        return (fmi3Status)fail(COMP, Error);
    }
    if (invalidState(COMP, "fmi3EnterEventMode", EventMode | ContinuousTimeMode))
        return fmi3Error;
    COMP->state = EventMode;
    return fmi3OK;
}

fmi3Status fmi3Terminate(fmi3Instance instance) {
    ENSURE();
    if (invalidState(COMP, "fmi3Terminate", EventMode | ContinuousTimeMode | StepMode))
        return fmi3Error;
    COMP->state = Terminated;
    return fmi3OK;
}

fmi3Status fmi3Reset(fmi3Instance instance) {
    ENSURE();
    return (fmi3Status)resetInstance(COMP);
}

fmi3Status fmi3GetFloat64(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                          fmi3Float64 values[], size_t nValues) {
    ENSURE();
    if (nValues != nvr) {
        logMessage(COMP, Error, LOG_STATUS_ERROR, "fmi3GetFloat64: nValues = %zu must equal "
                   "nValueReferences = %zu (all variables are scalars)", nValues, nvr);
        return (fmi3Status)fail(COMP, Error);
    }
    return (fmi3Status)getReal(COMP, vr, nvr, values);
}

fmi3Status fmi3SetFloat64(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                          const fmi3Float64 values[], size_t nValues) {
    ENSURE();
    if (nValues != nvr) {
        logMessage(COMP, Error, LOG_STATUS_ERROR, "fmi3SetFloat64: nValues = %zu must equal "
                   "nValueReferences = %zu (all variables are scalars)", nValues, nvr);
        return (fmi3Status)fail(COMP, Error);
    }
    return (fmi3Status)setReal(COMP, vr, nvr, values);
}

fmi3Status fmi3GetInt32(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                        fmi3Int32 values[], size_t nValues) {
    ENSURE();
    if (nValues != nvr) {
        logMessage(COMP, Error, LOG_STATUS_ERROR, "fmi3GetInt32: nValues = %zu must equal "
                   "nValueReferences = %zu", nValues, nvr);
        return (fmi3Status)fail(COMP, Error);
    }
    return (fmi3Status)getInteger(COMP, vr, nvr, values);
}

fmi3Status fmi3SetInt32(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                        const fmi3Int32 values[], size_t nValues) {
    ENSURE();
    if (nValues != nvr) {
        logMessage(COMP, Error, LOG_STATUS_ERROR, "fmi3SetInt32: nValues = %zu must equal "
                   "nValueReferences = %zu", nValues, nvr);
        return (fmi3Status)fail(COMP, Error);
    }
    return (fmi3Status)setInteger(COMP, vr, nvr, values);
}

/* Types this model has no variable of: only the empty call succeeds. */
#define NO_GETTER(NAME, T) \
    fmi3Status fmi3Get##NAME(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr, \
                             T values[], size_t nValues) { \
        (void)vr; (void)values; (void)nValues; ENSURE(); \
        return (fmi3Status)noVariablesOfType(COMP, "fmi3Get" #NAME, nvr); }
#define NO_SETTER(NAME, T) \
    fmi3Status fmi3Set##NAME(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr, \
                             const T values[], size_t nValues) { \
        (void)vr; (void)values; (void)nValues; ENSURE(); \
        return (fmi3Status)noVariablesOfType(COMP, "fmi3Set" #NAME, nvr); }

NO_GETTER(Float32, fmi3Float32) NO_SETTER(Float32, fmi3Float32)
NO_GETTER(Int8, fmi3Int8) NO_SETTER(Int8, fmi3Int8)
NO_GETTER(UInt8, fmi3UInt8) NO_SETTER(UInt8, fmi3UInt8)
NO_GETTER(Int16, fmi3Int16) NO_SETTER(Int16, fmi3Int16)
NO_GETTER(UInt16, fmi3UInt16) NO_SETTER(UInt16, fmi3UInt16)
NO_GETTER(UInt32, fmi3UInt32) NO_SETTER(UInt32, fmi3UInt32)
NO_GETTER(Int64, fmi3Int64) NO_SETTER(Int64, fmi3Int64)
NO_GETTER(UInt64, fmi3UInt64) NO_SETTER(UInt64, fmi3UInt64)
NO_GETTER(Boolean, fmi3Boolean) NO_SETTER(Boolean, fmi3Boolean)
NO_GETTER(String, fmi3String) NO_SETTER(String, fmi3String)

fmi3Status fmi3GetBinary(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                         size_t valueSizes[], fmi3Binary values[], size_t nValues) {
    (void)vr; (void)valueSizes; (void)values; (void)nValues;
    ENSURE();
    return (fmi3Status)noVariablesOfType(COMP, "fmi3GetBinary", nvr);
}

fmi3Status fmi3SetBinary(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                         const size_t valueSizes[], const fmi3Binary values[], size_t nValues) {
    (void)vr; (void)valueSizes; (void)values; (void)nValues;
    ENSURE();
    return (fmi3Status)noVariablesOfType(COMP, "fmi3SetBinary", nvr);
}

fmi3Status fmi3GetClock(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                        fmi3Clock values[]) {
    (void)vr; (void)values;
    ENSURE();
    return (fmi3Status)noVariablesOfType(COMP, "fmi3GetClock", nvr);
}

fmi3Status fmi3SetClock(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                        const fmi3Clock values[]) {
    (void)vr; (void)values;
    ENSURE();
    return (fmi3Status)noVariablesOfType(COMP, "fmi3SetClock", nvr);
}

static fmi3Status notProvided(fmi3Instance instance, const char *f, const char *why) {
    ENSURE();
    logMessage(COMP, Error, LOG_STATUS_ERROR, "%s: not provided (%s)", f, why);
    return (fmi3Status)fail(COMP, Error);
}

fmi3Status fmi3GetNumberOfVariableDependencies(fmi3Instance instance,
                                               fmi3ValueReference valueReference,
                                               size_t *nDependencies) {
    (void)valueReference; (void)nDependencies;
    return notProvided(instance, "fmi3GetNumberOfVariableDependencies",
                       "the modelDescription.xml lists no dependencies");
}

fmi3Status fmi3GetVariableDependencies(fmi3Instance instance, fmi3ValueReference dependent,
                                       size_t elementIndicesOfDependent[],
                                       fmi3ValueReference independents[],
                                       size_t elementIndicesOfIndependents[],
                                       fmi3DependencyKind dependencyKinds[],
                                       size_t nDependencies) {
    (void)dependent; (void)elementIndicesOfDependent; (void)independents;
    (void)elementIndicesOfIndependents; (void)dependencyKinds; (void)nDependencies;
    return notProvided(instance, "fmi3GetVariableDependencies",
                       "the modelDescription.xml lists no dependencies");
}

fmi3Status fmi3GetFMUState(fmi3Instance instance, fmi3FMUState *FMUState) {
    ENSURE();
    return (fmi3Status)getFMUState(COMP, FMUState);
}

fmi3Status fmi3SetFMUState(fmi3Instance instance, fmi3FMUState FMUState) {
    ENSURE();
    return (fmi3Status)setFMUState(COMP, FMUState);
}

fmi3Status fmi3FreeFMUState(fmi3Instance instance, fmi3FMUState *FMUState) {
    ENSURE();
    return (fmi3Status)freeFMUState(COMP, FMUState);
}

fmi3Status fmi3SerializedFMUStateSize(fmi3Instance instance, fmi3FMUState FMUState,
                                      size_t *size) {
    ENSURE();
    if (nullPointer(COMP, "fmi3SerializedFMUStateSize", "FMUState", FMUState) ||
        nullPointer(COMP, "fmi3SerializedFMUStateSize", "size", size)) return fmi3Error;
    *size = serializedSize();
    return fmi3OK;
}

fmi3Status fmi3SerializeFMUState(fmi3Instance instance, fmi3FMUState FMUState,
                                 fmi3Byte serializedState[], size_t size) {
    ENSURE();
    return (fmi3Status)serializeFMUState(COMP, FMUState, serializedState, size);
}

fmi3Status fmi3DeserializeFMUState(fmi3Instance instance, const fmi3Byte serializedState[],
                                   size_t size, fmi3FMUState *FMUState) {
    ENSURE();
    return (fmi3Status)deserializeFMUState(COMP, serializedState, size, FMUState);
}

fmi3Status fmi3GetDirectionalDerivative(fmi3Instance instance,
                                        const fmi3ValueReference unknowns[], size_t nUnknowns,
                                        const fmi3ValueReference knowns[], size_t nKnowns,
                                        const fmi3Float64 seed[], size_t nSeed,
                                        fmi3Float64 sensitivity[], size_t nSensitivity) {
    ENSURE();
    if (nSeed != nKnowns || nSensitivity != nUnknowns) {
        logMessage(COMP, Error, LOG_STATUS_ERROR, "fmi3GetDirectionalDerivative: nSeed = %zu "
                   "and nSensitivity = %zu must equal nKnowns = %zu and nUnknowns = %zu",
                   nSeed, nSensitivity, nKnowns, nUnknowns);
        return (fmi3Status)fail(COMP, Error);
    }
    return (fmi3Status)directionalDerivative(COMP, unknowns, nUnknowns, knowns, nKnowns, seed,
                                             sensitivity);
}

fmi3Status fmi3GetAdjointDerivative(fmi3Instance instance, const fmi3ValueReference unknowns[],
                                    size_t nUnknowns, const fmi3ValueReference knowns[],
                                    size_t nKnowns, const fmi3Float64 seed[], size_t nSeed,
                                    fmi3Float64 sensitivity[], size_t nSensitivity) {
    (void)unknowns; (void)nUnknowns; (void)knowns; (void)nKnowns; (void)seed; (void)nSeed;
    (void)sensitivity; (void)nSensitivity;
    return notProvided(instance, "fmi3GetAdjointDerivative",
                       "providesAdjointDerivatives = false");
}

fmi3Status fmi3EnterConfigurationMode(fmi3Instance instance) {
    return notProvided(instance, "fmi3EnterConfigurationMode", "no structural parameters");
}

fmi3Status fmi3ExitConfigurationMode(fmi3Instance instance) {
    return notProvided(instance, "fmi3ExitConfigurationMode", "no structural parameters");
}

fmi3Status fmi3GetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference vr[],
                                  size_t nvr, fmi3Float64 intervals[],
                                  fmi3IntervalQualifier qualifiers[]) {
    (void)vr; (void)nvr; (void)intervals; (void)qualifiers;
    return notProvided(instance, "fmi3GetIntervalDecimal", "no clocks");
}

fmi3Status fmi3GetIntervalFraction(fmi3Instance instance, const fmi3ValueReference vr[],
                                   size_t nvr, fmi3UInt64 counters[], fmi3UInt64 resolutions[],
                                   fmi3IntervalQualifier qualifiers[]) {
    (void)vr; (void)nvr; (void)counters; (void)resolutions; (void)qualifiers;
    return notProvided(instance, "fmi3GetIntervalFraction", "no clocks");
}

fmi3Status fmi3GetShiftDecimal(fmi3Instance instance, const fmi3ValueReference vr[],
                               size_t nvr, fmi3Float64 shifts[]) {
    (void)vr; (void)nvr; (void)shifts;
    return notProvided(instance, "fmi3GetShiftDecimal", "no clocks");
}

fmi3Status fmi3GetShiftFraction(fmi3Instance instance, const fmi3ValueReference vr[],
                                size_t nvr, fmi3UInt64 counters[], fmi3UInt64 resolutions[]) {
    (void)vr; (void)nvr; (void)counters; (void)resolutions;
    return notProvided(instance, "fmi3GetShiftFraction", "no clocks");
}

fmi3Status fmi3SetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference vr[],
                                  size_t nvr, const fmi3Float64 intervals[]) {
    (void)vr; (void)nvr; (void)intervals;
    return notProvided(instance, "fmi3SetIntervalDecimal", "no clocks");
}

fmi3Status fmi3SetIntervalFraction(fmi3Instance instance, const fmi3ValueReference vr[],
                                   size_t nvr, const fmi3UInt64 counters[],
                                   const fmi3UInt64 resolutions[]) {
    (void)vr; (void)nvr; (void)counters; (void)resolutions;
    return notProvided(instance, "fmi3SetIntervalFraction", "no clocks");
}

fmi3Status fmi3SetShiftDecimal(fmi3Instance instance, const fmi3ValueReference vr[],
                               size_t nvr, const fmi3Float64 shifts[]) {
    (void)vr; (void)nvr; (void)shifts;
    return notProvided(instance, "fmi3SetShiftDecimal", "no clocks");
}

fmi3Status fmi3SetShiftFraction(fmi3Instance instance, const fmi3ValueReference vr[],
                                size_t nvr, const fmi3UInt64 counters[],
                                const fmi3UInt64 resolutions[]) {
    (void)vr; (void)nvr; (void)counters; (void)resolutions;
    return notProvided(instance, "fmi3SetShiftFraction", "no clocks");
}

fmi3Status fmi3EvaluateDiscreteStates(fmi3Instance instance) {
    ENSURE();
    return fmi3OK;   /* no clocked discrete states */
}

fmi3Status fmi3UpdateDiscreteStates(fmi3Instance instance, fmi3Boolean *discreteStatesNeedUpdate,
                                    fmi3Boolean *terminateSimulation,
                                    fmi3Boolean *nominalsOfContinuousStatesChanged,
                                    fmi3Boolean *valuesOfContinuousStatesChanged,
                                    fmi3Boolean *nextEventTimeDefined,
                                    fmi3Float64 *nextEventTime) {
    ENSURE();
    if (invalidState(COMP, "fmi3UpdateDiscreteStates", EventMode)) return fmi3Error;
    Status s = eventUpdate(COMP);
    if (s >= Error) return (fmi3Status)fail(COMP, s);
    /* the host may pass NULL for results it does not need (FMI 3.0 allows this) */
    if (discreteStatesNeedUpdate) *discreteStatesNeedUpdate = fmi3False;
    if (terminateSimulation) *terminateSimulation = fmi3False;
    if (nominalsOfContinuousStatesChanged)
        *nominalsOfContinuousStatesChanged = COMP->nominalsOfContinuousStatesChanged;
    if (valuesOfContinuousStatesChanged)
        *valuesOfContinuousStatesChanged = COMP->valuesOfContinuousStatesChanged;
    if (nextEventTimeDefined) *nextEventTimeDefined = fmi3False;
    if (nextEventTime) *nextEventTime = 0.0;
    return fmi3OK;
}

fmi3Status fmi3EnterContinuousTimeMode(fmi3Instance instance) {
    ENSURE();
    if (invalidState(COMP, "fmi3EnterContinuousTimeMode", EventMode)) return fmi3Error;
    COMP->state = ContinuousTimeMode;
    return fmi3OK;
}

fmi3Status fmi3CompletedIntegratorStep(fmi3Instance instance,
                                       fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi3Boolean *enterEventMode,
                                       fmi3Boolean *terminateSimulation) {
    (void)noSetFMUStatePriorToCurrentPoint;
    ENSURE();
    if (invalidState(COMP, "fmi3CompletedIntegratorStep", ContinuousTimeMode)) return fmi3Error;
    if (nullPointer(COMP, "fmi3CompletedIntegratorStep", "enterEventMode", enterEventMode) ||
        nullPointer(COMP, "fmi3CompletedIntegratorStep", "terminateSimulation",
                    terminateSimulation)) return fmi3Error;
    *enterEventMode = fmi3False;
    *terminateSimulation = fmi3False;
    return (fmi3Status)integratorStepCompleted(COMP);
}

fmi3Status fmi3SetTime(fmi3Instance instance, fmi3Float64 time) {
    ENSURE();
    return (fmi3Status)setTime(COMP, time);
}

fmi3Status fmi3SetContinuousStates(fmi3Instance instance, const fmi3Float64 x[], size_t nx) {
    ENSURE();
    return (fmi3Status)setContinuousStates(COMP, x, nx);
}

fmi3Status fmi3GetContinuousStateDerivatives(fmi3Instance instance, fmi3Float64 derivatives[],
                                             size_t nx) {
    ENSURE();
    return (fmi3Status)getDerivativesChecked(COMP, derivatives, nx);
}

fmi3Status fmi3GetEventIndicators(fmi3Instance instance, fmi3Float64 eventIndicators[],
                                  size_t nz) {
    ENSURE();
    return (fmi3Status)getEventIndicatorsChecked(COMP, eventIndicators, nz);
}

fmi3Status fmi3GetContinuousStates(fmi3Instance instance, fmi3Float64 x[], size_t nx) {
    ENSURE();
    return (fmi3Status)getContinuousStates(COMP, x, nx);
}

fmi3Status fmi3GetNominalsOfContinuousStates(fmi3Instance instance, fmi3Float64 nominals[],
                                             size_t nx) {
    ENSURE();
    return (fmi3Status)getNominals(COMP, nominals, nx);
}

fmi3Status fmi3GetNumberOfEventIndicators(fmi3Instance instance, size_t *nEventIndicators) {
    ENSURE();
    if (nullPointer(COMP, "fmi3GetNumberOfEventIndicators", "nEventIndicators",
                    nEventIndicators)) return fmi3Error;
    *nEventIndicators = NZ;
    return fmi3OK;
}

fmi3Status fmi3GetNumberOfContinuousStates(fmi3Instance instance, size_t *nContinuousStates) {
    ENSURE();
    if (nullPointer(COMP, "fmi3GetNumberOfContinuousStates", "nContinuousStates",
                    nContinuousStates)) return fmi3Error;
    *nContinuousStates = NX;
    return fmi3OK;
}

fmi3Status fmi3EnterStepMode(fmi3Instance instance) {
    return notProvided(instance, "fmi3EnterStepMode", "hasEventMode = false");
}

fmi3Status fmi3GetOutputDerivatives(fmi3Instance instance, const fmi3ValueReference vr[],
                                    size_t nvr, const fmi3Int32 orders[], fmi3Float64 values[],
                                    size_t nValues) {
    (void)vr; (void)orders; (void)values; (void)nValues;
    ENSURE();
    if (nvr == 0) return fmi3OK;
    return notProvided(instance, "fmi3GetOutputDerivatives", "maxOutputDerivativeOrder = 0");
}

fmi3Status fmi3DoStep(fmi3Instance instance, fmi3Float64 currentCommunicationPoint,
                      fmi3Float64 communicationStepSize,
                      fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                      fmi3Boolean *eventHandlingNeeded, fmi3Boolean *terminateSimulation,
                      fmi3Boolean *earlyReturn, fmi3Float64 *lastSuccessfulTime) {
    (void)noSetFMUStatePriorToCurrentPoint;
    ENSURE();
    if (nullPointer(COMP, "fmi3DoStep", "eventHandlingNeeded", eventHandlingNeeded) ||
        nullPointer(COMP, "fmi3DoStep", "terminateSimulation", terminateSimulation) ||
        nullPointer(COMP, "fmi3DoStep", "earlyReturn", earlyReturn) ||
        nullPointer(COMP, "fmi3DoStep", "lastSuccessfulTime", lastSuccessfulTime))
        return fmi3Error;
    Status s = doStepChecked(COMP, currentCommunicationPoint, communicationStepSize);
    *eventHandlingNeeded = fmi3False;
    *terminateSimulation = fmi3False;
    *earlyReturn = fmi3False;
    *lastSuccessfulTime = COMP->d.time;
    return (fmi3Status)s;
}

fmi3Status fmi3ActivateModelPartition(fmi3Instance instance, fmi3ValueReference clockReference,
                                      fmi3Float64 activationTime) {
    (void)clockReference; (void)activationTime;
    return notProvided(instance, "fmi3ActivateModelPartition", "no scheduled execution");
}
