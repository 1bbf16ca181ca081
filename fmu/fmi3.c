/* FMI 3.0 co-simulation layer over an afmsim model (afm_fmu.h): the FMI state
 * machine, value-reference and type checks, logging, and FMU states. */
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi3Functions.h"
#include "afm_fmu.h"

typedef enum { M_INSTANTIATED, M_INIT, M_STEP, M_TERMINATED, M_ERROR } mode_t_;

typedef struct {
  afm_model* model;
  char* name;
  fmi3InstanceEnvironment env;
  fmi3LogMessageCallback log;
  int logging_on;
  mode_t_ mode;
  double start_time;
  int preset;  /* a state was set before initialization */
  afm_state* states;
} Instance;

static void model_log(void* env, int status, const char* category, const char* message) {
  Instance* in = (Instance*)env;
  if (!in->log) return;
  if (status == AFM_ERROR || in->logging_on)
    in->log(in->env, (fmi3Status)status, category, message);
}

static fmi3Status fail(Instance* in, const char* fmt, ...) {
  char buf[512];
  va_list ap;
  va_start(ap, fmt);
  vsnprintf(buf, sizeof(buf), fmt, ap);
  va_end(ap);
  if (in && in->log) in->log(in->env, fmi3Error, "logStatusError", buf);
  return fmi3Error;
}

static const char* const kTypeNames[4] = {"Float64", "Int32", "Boolean", "String"};

/* checks a get (set = 0) or set (set = 1) of vr as type t in the current mode */
static fmi3Status check(Instance* in, unsigned vr, afm_type t, int set) {
  char why[256];
  if (afm_check_access(vr, t, set, in->mode != M_INSTANTIATED && in->mode != M_INIT,
                       in->mode == M_TERMINATED || in->mode == M_ERROR, kTypeNames, why,
                       sizeof(why)))
    return fail(in, "%s", why);
  return fmi3OK;
}

#define INSTANCE(inst)                                     \
  Instance* in = (Instance*)(inst);                        \
  if (!in) return fmi3Error;

const char* fmi3GetVersion(void) { return fmi3Version; }

fmi3Status fmi3SetDebugLogging(fmi3Instance instance, fmi3Boolean loggingOn, size_t nCategories,
                               const fmi3String categories[]) {
  INSTANCE(instance);
  (void)nCategories; (void)categories;
  in->logging_on = loggingOn;
  return fmi3OK;
}

fmi3Instance fmi3InstantiateModelExchange(fmi3String instanceName, fmi3String token,
                                          fmi3String resourcePath, fmi3Boolean visible,
                                          fmi3Boolean loggingOn,
                                          fmi3InstanceEnvironment env,
                                          fmi3LogMessageCallback logMessage) {
  (void)instanceName; (void)token; (void)resourcePath; (void)visible; (void)loggingOn;
  if (logMessage) logMessage(env, fmi3Error, "logStatusError",
                             "this FMU supports co-simulation only");
  return NULL;
}

fmi3Instance fmi3InstantiateScheduledExecution(
    fmi3String instanceName, fmi3String token, fmi3String resourcePath, fmi3Boolean visible,
    fmi3Boolean loggingOn, fmi3InstanceEnvironment env, fmi3LogMessageCallback logMessage,
    fmi3ClockUpdateCallback clockUpdate, fmi3LockPreemptionCallback lockPreemption,
    fmi3UnlockPreemptionCallback unlockPreemption) {
  (void)instanceName; (void)token; (void)resourcePath; (void)visible; (void)loggingOn;
  (void)clockUpdate; (void)lockPreemption; (void)unlockPreemption;
  if (logMessage) logMessage(env, fmi3Error, "logStatusError",
                             "this FMU supports co-simulation only");
  return NULL;
}

fmi3Instance fmi3InstantiateCoSimulation(
    fmi3String instanceName, fmi3String token, fmi3String resourcePath, fmi3Boolean visible,
    fmi3Boolean loggingOn, fmi3Boolean eventModeUsed, fmi3Boolean earlyReturnAllowed,
    const fmi3ValueReference requiredIntermediateVariables[],
    size_t nRequiredIntermediateVariables, fmi3InstanceEnvironment env,
    fmi3LogMessageCallback logMessage, fmi3IntermediateUpdateCallback intermediateUpdate) {
  (void)visible; (void)earlyReturnAllowed; (void)requiredIntermediateVariables;
  (void)nRequiredIntermediateVariables; (void)intermediateUpdate;
  Instance tmp = {NULL, NULL, env, logMessage, loggingOn, M_INSTANTIATED, 0.0, 0, NULL};
  if (token && strcmp(token, afm_model_token())) {
    fail(&tmp, "instantiation token %s does not match this binary's %s", token,
         afm_model_token());
    return NULL;
  }
  if (eventModeUsed) {
    fail(&tmp, "this FMU has no event mode");
    return NULL;
  }
  if (!resourcePath) {
    fail(&tmp, "no resource path given");
    return NULL;
  }
  Instance* in = (Instance*)calloc(1, sizeof(Instance));
  if (!in) return NULL;
  *in = tmp;
  in->name = strdup(instanceName ? instanceName : "");
  in->model = afm_model_new(resourcePath, model_log, in);
  if (!in->model) {
    free(in->name);
    free(in);
    return NULL;
  }
  return in;
}

void fmi3FreeInstance(fmi3Instance instance) {
  Instance* in = (Instance*)instance;
  if (!in) return;
  afm_model_free(in->model);
  afm_state_free_all(&in->states);
  free(in->name);
  free(in);
}

fmi3Status fmi3EnterInitializationMode(fmi3Instance instance, fmi3Boolean toleranceDefined,
                                       fmi3Float64 tolerance, fmi3Float64 startTime,
                                       fmi3Boolean stopTimeDefined, fmi3Float64 stopTime) {
  INSTANCE(instance);
  (void)toleranceDefined; (void)tolerance; (void)stopTimeDefined; (void)stopTime;
  /* after a state set right after instantiation, initialization keeps that state */
  if (in->mode != M_INSTANTIATED && !(in->mode == M_STEP && in->preset))
    return fail(in, "EnterInitializationMode: not instantiated");
  in->start_time = startTime;
  in->mode = M_INIT;
  return fmi3OK;
}

fmi3Status fmi3ExitInitializationMode(fmi3Instance instance) {
  INSTANCE(instance);
  if (in->mode != M_INIT) return fail(in, "ExitInitializationMode: not in initialization mode");
  if (afm_model_initialize(in->model, in->start_time) != AFM_OK) {
    in->mode = M_ERROR;
    return fmi3Error;
  }
  in->mode = M_STEP;
  in->preset = 0;
  return fmi3OK;
}

fmi3Status fmi3EnterEventMode(fmi3Instance instance) {
  INSTANCE(instance);
  return fail(in, "this FMU has no event mode");
}

fmi3Status fmi3Terminate(fmi3Instance instance) {
  INSTANCE(instance);
  in->mode = M_TERMINATED;
  return fmi3OK;
}

fmi3Status fmi3Reset(fmi3Instance instance) {
  INSTANCE(instance);
  afm_model_reset(in->model);
  in->mode = M_INSTANTIATED;
  in->preset = 0;
  in->start_time = 0.0;
  return fmi3OK;
}

/* ---------------------------------------------------------------- values */

fmi3Status fmi3GetFloat64(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                          fmi3Float64 values[], size_t nValues) {
  INSTANCE(instance);
  if (nValues != nvr) return fail(in, "GetFloat64: %zu values for %zu variables", nValues, nvr);
  for (size_t i = 0; i < nvr; i++) {
    if (check(in, vr[i], AFM_FLOAT64, 0) != fmi3OK) return fmi3Error;
    if (afm_model_get_float64(in->model, vr[i], &values[i]) != AFM_OK) return fmi3Error;
  }
  return fmi3OK;
}

fmi3Status fmi3SetFloat64(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                          const fmi3Float64 values[], size_t nValues) {
  INSTANCE(instance);
  if (nValues != nvr) return fail(in, "SetFloat64: %zu values for %zu variables", nValues, nvr);
  for (size_t i = 0; i < nvr; i++) {
    if (check(in, vr[i], AFM_FLOAT64, 1) != fmi3OK) return fmi3Error;
    if (afm_model_set_float64(in->model, vr[i], values[i]) != AFM_OK) return fmi3Error;
  }
  return fmi3OK;
}

fmi3Status fmi3GetInt32(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                        fmi3Int32 values[], size_t nValues) {
  INSTANCE(instance);
  if (nValues != nvr) return fail(in, "GetInt32: %zu values for %zu variables", nValues, nvr);
  for (size_t i = 0; i < nvr; i++) {
    int x;
    if (check(in, vr[i], AFM_INT32, 0) != fmi3OK) return fmi3Error;
    if (afm_model_get_int32(in->model, vr[i], &x) != AFM_OK) return fmi3Error;
    values[i] = x;
  }
  return fmi3OK;
}

fmi3Status fmi3SetInt32(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                        const fmi3Int32 values[], size_t nValues) {
  INSTANCE(instance);
  if (nValues != nvr) return fail(in, "SetInt32: %zu values for %zu variables", nValues, nvr);
  for (size_t i = 0; i < nvr; i++) {
    if (check(in, vr[i], AFM_INT32, 1) != fmi3OK) return fmi3Error;
    if (afm_model_set_int32(in->model, vr[i], values[i]) != AFM_OK) return fmi3Error;
  }
  return fmi3OK;
}

fmi3Status fmi3GetBoolean(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                          fmi3Boolean values[], size_t nValues) {
  INSTANCE(instance);
  if (nValues != nvr) return fail(in, "GetBoolean: %zu values for %zu variables", nValues, nvr);
  for (size_t i = 0; i < nvr; i++) {
    int x;
    if (check(in, vr[i], AFM_BOOLEAN, 0) != fmi3OK) return fmi3Error;
    if (afm_model_get_boolean(in->model, vr[i], &x) != AFM_OK) return fmi3Error;
    values[i] = x ? fmi3True : fmi3False;
  }
  return fmi3OK;
}

fmi3Status fmi3SetBoolean(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                          const fmi3Boolean values[], size_t nValues) {
  INSTANCE(instance);
  if (nValues != nvr) return fail(in, "SetBoolean: %zu values for %zu variables", nValues, nvr);
  for (size_t i = 0; i < nvr; i++) {
    if (check(in, vr[i], AFM_BOOLEAN, 1) != fmi3OK) return fmi3Error;
    if (afm_model_set_boolean(in->model, vr[i], values[i] ? 1 : 0) != AFM_OK) return fmi3Error;
  }
  return fmi3OK;
}

fmi3Status fmi3GetString(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                         fmi3String values[], size_t nValues) {
  INSTANCE(instance);
  if (nValues != nvr) return fail(in, "GetString: %zu values for %zu variables", nValues, nvr);
  for (size_t i = 0; i < nvr; i++) {
    if (check(in, vr[i], AFM_STRING, 0) != fmi3OK) return fmi3Error;
    if (afm_model_get_string(in->model, vr[i], &values[i]) != AFM_OK) return fmi3Error;
  }
  return fmi3OK;
}

fmi3Status fmi3SetString(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                         const fmi3String values[], size_t nValues) {
  INSTANCE(instance);
  if (nValues != nvr) return fail(in, "SetString: %zu values for %zu variables", nValues, nvr);
  for (size_t i = 0; i < nvr; i++) {
    if (check(in, vr[i], AFM_STRING, 1) != fmi3OK) return fmi3Error;
    if (afm_model_set_string(in->model, vr[i], values[i]) != AFM_OK) return fmi3Error;
  }
  return fmi3OK;
}

/* types this FMU has no variables of */
#define NO_VARS(fn, T, C)                                                                  \
  fmi3Status fn(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,       \
                C T values[], size_t nValues) {                                          \
    INSTANCE(instance);                                                                  \
    (void)vr; (void)values; (void)nValues;                                               \
    return nvr ? fail(in, #fn ": this FMU has no variables of this type") : fmi3OK;      \
  }
NO_VARS(fmi3GetFloat32, fmi3Float32, )
NO_VARS(fmi3GetInt8, fmi3Int8, )
NO_VARS(fmi3GetUInt8, fmi3UInt8, )
NO_VARS(fmi3GetInt16, fmi3Int16, )
NO_VARS(fmi3GetUInt16, fmi3UInt16, )
NO_VARS(fmi3GetUInt32, fmi3UInt32, )
NO_VARS(fmi3GetInt64, fmi3Int64, )
NO_VARS(fmi3GetUInt64, fmi3UInt64, )
NO_VARS(fmi3SetFloat32, fmi3Float32, const)
NO_VARS(fmi3SetInt8, fmi3Int8, const)
NO_VARS(fmi3SetUInt8, fmi3UInt8, const)
NO_VARS(fmi3SetInt16, fmi3Int16, const)
NO_VARS(fmi3SetUInt16, fmi3UInt16, const)
NO_VARS(fmi3SetUInt32, fmi3UInt32, const)
NO_VARS(fmi3SetInt64, fmi3Int64, const)
NO_VARS(fmi3SetUInt64, fmi3UInt64, const)

fmi3Status fmi3GetBinary(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                         size_t valueSizes[], fmi3Binary values[], size_t nValues) {
  INSTANCE(instance);
  (void)vr; (void)valueSizes; (void)values; (void)nValues;
  return nvr ? fail(in, "GetBinary: this FMU has no Binary variables") : fmi3OK;
}

fmi3Status fmi3SetBinary(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                         const size_t valueSizes[], const fmi3Binary values[], size_t nValues) {
  INSTANCE(instance);
  (void)vr; (void)valueSizes; (void)values; (void)nValues;
  return nvr ? fail(in, "SetBinary: this FMU has no Binary variables") : fmi3OK;
}

fmi3Status fmi3GetClock(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                        fmi3Clock values[]) {
  INSTANCE(instance);
  (void)vr; (void)values;
  return nvr ? fail(in, "GetClock: this FMU has no clocks") : fmi3OK;
}

fmi3Status fmi3SetClock(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                        const fmi3Clock values[]) {
  INSTANCE(instance);
  (void)vr; (void)values;
  return nvr ? fail(in, "SetClock: this FMU has no clocks") : fmi3OK;
}

fmi3Status fmi3GetNumberOfVariableDependencies(fmi3Instance instance, fmi3ValueReference vr,
                                               size_t* n) {
  INSTANCE(instance);
  (void)vr; (void)n;
  return fail(in, "variable dependencies are not provided");
}

fmi3Status fmi3GetVariableDependencies(fmi3Instance instance, fmi3ValueReference dependent,
                                       size_t elementIndicesOfDependent[],
                                       fmi3ValueReference independents[],
                                       size_t elementIndicesOfIndependents[],
                                       fmi3DependencyKind dependencyKinds[],
                                       size_t nDependencies) {
  INSTANCE(instance);
  (void)dependent; (void)elementIndicesOfDependent; (void)independents;
  (void)elementIndicesOfIndependents; (void)dependencyKinds; (void)nDependencies;
  return fail(in, "variable dependencies are not provided");
}

/* ---------------------------------------------------------------- FMU state */

#define STATES(in) {(in)->model, &(in)->states, model_log, (in)}
#define STATUS(rc) ((rc) == AFM_OK ? fmi3OK : fmi3Error)

fmi3Status fmi3GetFMUState(fmi3Instance instance, fmi3FMUState* FMUState) {
  INSTANCE(instance);
  const afm_states st = STATES(in);
  return STATUS(afm_states_get(&st, FMUState, in->mode == M_ERROR, "GetFMUState"));
}

/* allowed after an Error too (FMI 3.0, fmi3Error: "it is possible to restore a previously
 * retrieved FMU state by calling fmi3SetFMUState"); the instance then steps again */
fmi3Status fmi3SetFMUState(fmi3Instance instance, fmi3FMUState FMUState) {
  INSTANCE(instance);
  const afm_states st = STATES(in);
  const int before = in->mode == M_INSTANTIATED || in->mode == M_INIT;
  if (afm_states_set(&st, FMUState, "SetFMUState") != AFM_OK) return fmi3Error;
  if (before) in->preset = 1;
  in->mode = M_STEP;
  return fmi3OK;
}

fmi3Status fmi3FreeFMUState(fmi3Instance instance, fmi3FMUState* FMUState) {
  INSTANCE(instance);
  const afm_states st = STATES(in);
  return STATUS(afm_states_free(&st, FMUState, "FreeFMUState"));
}

fmi3Status fmi3SerializedFMUStateSize(fmi3Instance instance, fmi3FMUState FMUState,
                                      size_t* size) {
  INSTANCE(instance);
  const afm_states st = STATES(in);
  return STATUS(afm_states_size(&st, FMUState, size, "SerializedFMUStateSize"));
}

fmi3Status fmi3SerializeFMUState(fmi3Instance instance, fmi3FMUState FMUState,
                                 fmi3Byte serializedState[], size_t size) {
  INSTANCE(instance);
  const afm_states st = STATES(in);
  return STATUS(afm_states_serialize(&st, FMUState, serializedState, size,
                                     "SerializeFMUState"));
}

fmi3Status fmi3DeserializeFMUState(fmi3Instance instance, const fmi3Byte serializedState[],
                                   size_t size, fmi3FMUState* FMUState) {
  INSTANCE(instance);
  const afm_states st = STATES(in);
  return STATUS(afm_states_deserialize(&st, serializedState, size, FMUState, 0,
                                       "DeserializeFMUState"));
}

/* ---------------------------------------------------------------- unsupported */

#define UNSUPPORTED(msg) { INSTANCE(instance); return fail(in, msg); }

fmi3Status fmi3GetDirectionalDerivative(fmi3Instance instance, const fmi3ValueReference u[],
                                        size_t nu, const fmi3ValueReference k[], size_t nk,
                                        const fmi3Float64 seed[], size_t ns,
                                        fmi3Float64 sens[], size_t nsens)
UNSUPPORTED("directional derivatives are not provided")
fmi3Status fmi3GetAdjointDerivative(fmi3Instance instance, const fmi3ValueReference u[],
                                    size_t nu, const fmi3ValueReference k[], size_t nk,
                                    const fmi3Float64 seed[], size_t ns, fmi3Float64 sens[],
                                    size_t nsens)
UNSUPPORTED("adjoint derivatives are not provided")
fmi3Status fmi3EnterConfigurationMode(fmi3Instance instance)
UNSUPPORTED("there are no structural parameters")
fmi3Status fmi3ExitConfigurationMode(fmi3Instance instance)
UNSUPPORTED("there are no structural parameters")
fmi3Status fmi3GetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference vr[],
                                  size_t nvr, fmi3Float64 intervals[],
                                  fmi3IntervalQualifier qualifiers[])
UNSUPPORTED("this FMU has no clocks")
fmi3Status fmi3GetIntervalFraction(fmi3Instance instance, const fmi3ValueReference vr[],
                                   size_t nvr, fmi3UInt64 counters[], fmi3UInt64 resolutions[],
                                   fmi3IntervalQualifier qualifiers[])
UNSUPPORTED("this FMU has no clocks")
fmi3Status fmi3GetShiftDecimal(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                               fmi3Float64 shifts[])
UNSUPPORTED("this FMU has no clocks")
fmi3Status fmi3GetShiftFraction(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                                fmi3UInt64 counters[], fmi3UInt64 resolutions[])
UNSUPPORTED("this FMU has no clocks")
fmi3Status fmi3SetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference vr[],
                                  size_t nvr, const fmi3Float64 intervals[])
UNSUPPORTED("this FMU has no clocks")
fmi3Status fmi3SetIntervalFraction(fmi3Instance instance, const fmi3ValueReference vr[],
                                   size_t nvr, const fmi3UInt64 counters[],
                                   const fmi3UInt64 resolutions[])
UNSUPPORTED("this FMU has no clocks")
fmi3Status fmi3SetShiftDecimal(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                               const fmi3Float64 shifts[])
UNSUPPORTED("this FMU has no clocks")
fmi3Status fmi3SetShiftFraction(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                                const fmi3UInt64 counters[], const fmi3UInt64 resolutions[])
UNSUPPORTED("this FMU has no clocks")
fmi3Status fmi3EvaluateDiscreteStates(fmi3Instance instance)
UNSUPPORTED("this FMU has no event mode")
fmi3Status fmi3UpdateDiscreteStates(fmi3Instance instance, fmi3Boolean* a, fmi3Boolean* b,
                                    fmi3Boolean* c, fmi3Boolean* d, fmi3Boolean* e,
                                    fmi3Float64* f)
UNSUPPORTED("this FMU has no event mode")
fmi3Status fmi3EnterContinuousTimeMode(fmi3Instance instance)
UNSUPPORTED("this FMU supports co-simulation only")
fmi3Status fmi3CompletedIntegratorStep(fmi3Instance instance, fmi3Boolean a, fmi3Boolean* b,
                                       fmi3Boolean* c)
UNSUPPORTED("this FMU supports co-simulation only")
fmi3Status fmi3SetTime(fmi3Instance instance, fmi3Float64 time)
UNSUPPORTED("this FMU supports co-simulation only")
fmi3Status fmi3SetContinuousStates(fmi3Instance instance, const fmi3Float64 x[], size_t n)
UNSUPPORTED("this FMU supports co-simulation only")
fmi3Status fmi3GetContinuousStateDerivatives(fmi3Instance instance, fmi3Float64 dx[], size_t n)
UNSUPPORTED("this FMU supports co-simulation only")
fmi3Status fmi3GetEventIndicators(fmi3Instance instance, fmi3Float64 z[], size_t n)
UNSUPPORTED("this FMU supports co-simulation only")
fmi3Status fmi3GetContinuousStates(fmi3Instance instance, fmi3Float64 x[], size_t n)
UNSUPPORTED("this FMU supports co-simulation only")
fmi3Status fmi3GetNominalsOfContinuousStates(fmi3Instance instance, fmi3Float64 x[], size_t n)
UNSUPPORTED("this FMU supports co-simulation only")
fmi3Status fmi3GetNumberOfEventIndicators(fmi3Instance instance, size_t* n)
UNSUPPORTED("this FMU supports co-simulation only")
fmi3Status fmi3GetNumberOfContinuousStates(fmi3Instance instance, size_t* n)
UNSUPPORTED("this FMU supports co-simulation only")
fmi3Status fmi3EnterStepMode(fmi3Instance instance)
UNSUPPORTED("this FMU has no event mode")
fmi3Status fmi3GetOutputDerivatives(fmi3Instance instance, const fmi3ValueReference vr[],
                                    size_t nvr, const fmi3Int32 orders[], fmi3Float64 values[],
                                    size_t nValues)
UNSUPPORTED("output derivatives are not provided")
fmi3Status fmi3ActivateModelPartition(fmi3Instance instance, fmi3ValueReference clockReference,
                                      fmi3Float64 activationTime)
UNSUPPORTED("this FMU supports co-simulation only")

/* ---------------------------------------------------------------- stepping */

fmi3Status fmi3DoStep(fmi3Instance instance, fmi3Float64 currentCommunicationPoint,
                      fmi3Float64 communicationStepSize,
                      fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                      fmi3Boolean* eventHandlingNeeded, fmi3Boolean* terminateSimulation,
                      fmi3Boolean* earlyReturn, fmi3Float64* lastSuccessfulTime) {
  INSTANCE(instance);
  (void)noSetFMUStatePriorToCurrentPoint;
  if (eventHandlingNeeded) *eventHandlingNeeded = fmi3False;
  if (terminateSimulation) *terminateSimulation = fmi3False;
  if (earlyReturn) *earlyReturn = fmi3False;
  if (lastSuccessfulTime) *lastSuccessfulTime = afm_model_time(in->model);
  if (in->mode != M_STEP) return fail(in, "DoStep: not in step mode");
  /* a refused step leaves the instance as it was; a failure inside the model stops it:
   * the error state, left by restoring a state retrieved before, or by a reset */
  if (afm_model_step(in->model, currentCommunicationPoint, communicationStepSize) != AFM_OK) {
    if (afm_model_failed(in->model)) in->mode = M_ERROR;
    return fmi3Error;
  }
  if (lastSuccessfulTime) *lastSuccessfulTime = afm_model_time(in->model);
  return fmi3OK;
}
