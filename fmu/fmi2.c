/* FMI 2.0 co-simulation layer over an afmsim model (afm_fmu.h): the FMI state
 * machine, value-reference and type checks, logging, FMU states, and the resource
 * URI (file:///..., with or without the trailing slash, percent-encoded or not). */
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"
#include "afm_fmu.h"

typedef enum { M_INSTANTIATED, M_INIT, M_STEP, M_TERMINATED, M_ERROR } mode_t_;

typedef struct {
  afm_model* model;
  char* name;
  fmi2CallbackFunctions cb;
  int logging_on;
  mode_t_ mode;
  double start_time;
  int preset;  /* a state was set before initialization */
  afm_state* states;
} Instance;

static void model_log(void* env, int status, const char* category, const char* message) {
  Instance* in = (Instance*)env;
  if (!in->cb.logger) return;
  if (status == AFM_ERROR || in->logging_on)
    in->cb.logger(in->cb.componentEnvironment, in->name, (fmi2Status)status, category, "%s",
                  message);
}

static fmi2Status fail(Instance* in, const char* fmt, ...) {
  char buf[512];
  va_list ap;
  va_start(ap, fmt);
  vsnprintf(buf, sizeof(buf), fmt, ap);
  va_end(ap);
  if (in && in->cb.logger)
    in->cb.logger(in->cb.componentEnvironment, in->name, fmi2Error, "logStatusError", "%s", buf);
  return fmi2Error;
}

static const char* const kTypeNames[4] = {"Real", "Integer", "Boolean", "String"};

/* checks a get (set = 0) or set (set = 1) of vr as type t in the current mode */
static fmi2Status check(Instance* in, unsigned vr, afm_type t, int set) {
  char why[256];
  if (afm_check_access(vr, t, set, in->mode != M_INSTANTIATED && in->mode != M_INIT,
                       in->mode == M_TERMINATED || in->mode == M_ERROR, kTypeNames, why,
                       sizeof(why)))
    return fail(in, "%s", why);
  return fmi2OK;
}

#define INSTANCE(c)                   \
  Instance* in = (Instance*)(c);      \
  if (!in) return fmi2Error;

const char* fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char* fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories,
                               const fmi2String categories[]) {
  INSTANCE(c);
  (void)nCategories; (void)categories;
  in->logging_on = loggingOn;
  return fmi2OK;
}

static int hexval(char ch) {
  if (ch >= '0' && ch <= '9') return ch - '0';
  if (ch >= 'a' && ch <= 'f') return ch - 'a' + 10;
  if (ch >= 'A' && ch <= 'F') return ch - 'A' + 10;
  return -1;
}

/* file:///a/b, file:/a/b, file://localhost/a/b (percent-decoded) -> /a/b; NULL if not a
 * file URI */
static char* uri_to_path(const char* uri) {
  const char* p;
  if (!strncmp(uri, "file://localhost/", 17)) p = uri + 16;
  else if (!strncmp(uri, "file:///", 8)) p = uri + 7;
  else if (!strncmp(uri, "file:/", 6)) p = uri + 5;
  else if (uri[0] == '/') p = uri;  /* some importers pass a plain path */
  else return NULL;
  char* out = (char*)malloc(strlen(p) + 1);
  char* o = out;
  for (; *p; p++) {
    int h1, h2;
    if (*p == '%' && (h1 = hexval(p[1])) >= 0 && (h2 = hexval(p[2])) >= 0) {
      *o++ = (char)(16 * h1 + h2);
      p += 2;
    } else {
      *o++ = *p;
    }
  }
  *o = '\0';
  return out;
}

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation,
                              const fmi2CallbackFunctions* functions, fmi2Boolean visible,
                              fmi2Boolean loggingOn) {
  (void)visible;
  Instance tmp;
  memset(&tmp, 0, sizeof(tmp));
  if (functions) tmp.cb = *functions;
  tmp.name = (char*)(instanceName ? instanceName : "");
  tmp.logging_on = loggingOn;
  if (fmuType != fmi2CoSimulation) {
    fail(&tmp, "this FMU supports co-simulation only");
    return NULL;
  }
  if (fmuGUID && strcmp(fmuGUID, afm_model_token())) {
    fail(&tmp, "GUID %s does not match this binary's %s", fmuGUID, afm_model_token());
    return NULL;
  }
  char* dir = fmuResourceLocation ? uri_to_path(fmuResourceLocation) : NULL;
  if (!dir) {
    fail(&tmp, "resource location '%s' is not a file URI",
         fmuResourceLocation ? fmuResourceLocation : "(null)");
    return NULL;
  }
  Instance* in = (Instance*)calloc(1, sizeof(Instance));
  if (!in) {
    free(dir);
    return NULL;
  }
  *in = tmp;
  in->name = strdup(tmp.name);
  in->mode = M_INSTANTIATED;
  in->model = afm_model_new(dir, model_log, in);
  free(dir);
  if (!in->model) {
    free(in->name);
    free(in);
    return NULL;
  }
  return in;
}

void fmi2FreeInstance(fmi2Component c) {
  Instance* in = (Instance*)c;
  if (!in) return;
  afm_model_free(in->model);
  afm_state_free_all(&in->states);
  free(in->name);
  free(in);
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined,
                               fmi2Real tolerance, fmi2Real startTime,
                               fmi2Boolean stopTimeDefined, fmi2Real stopTime) {
  INSTANCE(c);
  (void)toleranceDefined; (void)tolerance; (void)stopTimeDefined; (void)stopTime;
  if (in->mode != M_INSTANTIATED && !(in->mode == M_STEP && in->preset))
    return fail(in, "SetupExperiment: not instantiated");
  in->start_time = startTime;
  return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
  INSTANCE(c);
  /* after a state set right after instantiation, initialization keeps that state */
  if (in->mode != M_INSTANTIATED && !(in->mode == M_STEP && in->preset))
    return fail(in, "EnterInitializationMode: not instantiated");
  in->mode = M_INIT;
  return fmi2OK;
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
  INSTANCE(c);
  if (in->mode != M_INIT) return fail(in, "ExitInitializationMode: not in initialization mode");
  if (afm_model_initialize(in->model, in->start_time) != AFM_OK) {
    in->mode = M_ERROR;
    return fmi2Error;
  }
  in->mode = M_STEP;
  in->preset = 0;
  return fmi2OK;
}

fmi2Status fmi2Terminate(fmi2Component c) {
  INSTANCE(c);
  in->mode = M_TERMINATED;
  return fmi2OK;
}

fmi2Status fmi2Reset(fmi2Component c) {
  INSTANCE(c);
  afm_model_reset(in->model);
  in->mode = M_INSTANTIATED;
  in->preset = 0;
  in->start_time = 0.0;
  return fmi2OK;
}

/* ---------------------------------------------------------------- values */

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                       fmi2Real value[]) {
  INSTANCE(c);
  for (size_t i = 0; i < nvr; i++) {
    if (check(in, vr[i], AFM_FLOAT64, 0) != fmi2OK) return fmi2Error;
    if (afm_model_get_float64(in->model, vr[i], &value[i]) != AFM_OK) return fmi2Error;
  }
  return fmi2OK;
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                       const fmi2Real value[]) {
  INSTANCE(c);
  for (size_t i = 0; i < nvr; i++) {
    if (check(in, vr[i], AFM_FLOAT64, 1) != fmi2OK) return fmi2Error;
    if (afm_model_set_float64(in->model, vr[i], value[i]) != AFM_OK) return fmi2Error;
  }
  return fmi2OK;
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          fmi2Integer value[]) {
  INSTANCE(c);
  for (size_t i = 0; i < nvr; i++) {
    int x;
    if (check(in, vr[i], AFM_INT32, 0) != fmi2OK) return fmi2Error;
    if (afm_model_get_int32(in->model, vr[i], &x) != AFM_OK) return fmi2Error;
    value[i] = x;
  }
  return fmi2OK;
}

fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          const fmi2Integer value[]) {
  INSTANCE(c);
  for (size_t i = 0; i < nvr; i++) {
    if (check(in, vr[i], AFM_INT32, 1) != fmi2OK) return fmi2Error;
    if (afm_model_set_int32(in->model, vr[i], value[i]) != AFM_OK) return fmi2Error;
  }
  return fmi2OK;
}

fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          fmi2Boolean value[]) {
  INSTANCE(c);
  for (size_t i = 0; i < nvr; i++) {
    int x;
    if (check(in, vr[i], AFM_BOOLEAN, 0) != fmi2OK) return fmi2Error;
    if (afm_model_get_boolean(in->model, vr[i], &x) != AFM_OK) return fmi2Error;
    value[i] = x ? fmi2True : fmi2False;
  }
  return fmi2OK;
}

fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          const fmi2Boolean value[]) {
  INSTANCE(c);
  for (size_t i = 0; i < nvr; i++) {
    if (check(in, vr[i], AFM_BOOLEAN, 1) != fmi2OK) return fmi2Error;
    if (afm_model_set_boolean(in->model, vr[i], value[i] ? 1 : 0) != AFM_OK) return fmi2Error;
  }
  return fmi2OK;
}

fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                         fmi2String value[]) {
  INSTANCE(c);
  for (size_t i = 0; i < nvr; i++) {
    if (check(in, vr[i], AFM_STRING, 0) != fmi2OK) return fmi2Error;
    if (afm_model_get_string(in->model, vr[i], &value[i]) != AFM_OK) return fmi2Error;
  }
  return fmi2OK;
}

fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                         const fmi2String value[]) {
  INSTANCE(c);
  for (size_t i = 0; i < nvr; i++) {
    if (check(in, vr[i], AFM_STRING, 1) != fmi2OK) return fmi2Error;
    if (afm_model_set_string(in->model, vr[i], value[i]) != AFM_OK) return fmi2Error;
  }
  return fmi2OK;
}

/* ---------------------------------------------------------------- FMU state */

#define STATES(in) {(in)->model, &(in)->states, model_log, (in)}
#define STATUS(rc) ((rc) == AFM_OK ? fmi2OK : fmi2Error)

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate* FMUstate) {
  INSTANCE(c);
  const afm_states st = STATES(in);
  return STATUS(afm_states_get(&st, FMUstate, in->mode == M_ERROR, "GetFMUstate"));
}

/* allowed after an Error too (FMI 2.0, 2.1.3: "it can be tried to restart the simulation
 * from a formerly stored FMU state by calling fmi2SetFMUstate"); the instance then steps
 * again */
fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate) {
  INSTANCE(c);
  const afm_states st = STATES(in);
  const int before = in->mode == M_INSTANTIATED || in->mode == M_INIT;
  if (afm_states_set(&st, FMUstate, "SetFMUstate") != AFM_OK) return fmi2Error;
  if (before) in->preset = 1;
  in->mode = M_STEP;
  return fmi2OK;
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate* FMUstate) {
  INSTANCE(c);
  const afm_states st = STATES(in);
  return STATUS(afm_states_free(&st, FMUstate, "FreeFMUstate"));
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate FMUstate, size_t* size) {
  INSTANCE(c);
  const afm_states st = STATES(in);
  return STATUS(afm_states_size(&st, FMUstate, size, "SerializedFMUstateSize"));
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate FMUstate, fmi2Byte serialized[],
                                 size_t size) {
  INSTANCE(c);
  const afm_states st = STATES(in);
  return STATUS(afm_states_serialize(&st, FMUstate, serialized, size, "SerializeFMUstate"));
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte serialized[], size_t size,
                                   fmi2FMUstate* FMUstate) {
  INSTANCE(c);
  const afm_states st = STATES(in);
  return STATUS(afm_states_deserialize(&st, serialized, size, FMUstate, 1,
                                       "DeSerializeFMUstate"));
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference u[],
                                        size_t nu, const fmi2ValueReference z[], size_t nz,
                                        const fmi2Real dv[], fmi2Real dz[]) {
  INSTANCE(c);
  return fail(in, "directional derivatives are not provided");
}

/* ---------------------------------------------------------------- co-simulation */

fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[],
                                       size_t nvr, const fmi2Integer order[],
                                       const fmi2Real value[]) {
  INSTANCE(c);
  return fail(in, "input derivatives are not supported");
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[],
                                        size_t nvr, const fmi2Integer order[],
                                        fmi2Real value[]) {
  INSTANCE(c);
  return fail(in, "output derivatives are not provided");
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint,
                      fmi2Real communicationStepSize,
                      fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
  INSTANCE(c);
  (void)noSetFMUStatePriorToCurrentPoint;
  if (in->mode != M_STEP) return fail(in, "DoStep: not in step mode");
  /* a refused step leaves the instance as it was; a failure inside the model stops it:
   * the error state, left by restoring a state retrieved before, or by a reset */
  if (afm_model_step(in->model, currentCommunicationPoint, communicationStepSize) != AFM_OK) {
    if (afm_model_failed(in->model)) in->mode = M_ERROR;
    return fmi2Error;
  }
  return fmi2OK;
}

fmi2Status fmi2CancelStep(fmi2Component c) {
  INSTANCE(c);
  return fail(in, "steps complete synchronously: there is nothing to cancel");
}

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status* value) {
  INSTANCE(c);
  return fail(in, "GetStatus: steps complete synchronously");
}

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real* value) {
  INSTANCE(c);
  if (s == fmi2LastSuccessfulTime) {
    *value = afm_model_time(in->model);
    return fmi2OK;
  }
  return fail(in, "GetRealStatus: only fmi2LastSuccessfulTime is provided");
}

fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer* value) {
  INSTANCE(c);
  return fail(in, "GetIntegerStatus: not provided");
}

fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean* value) {
  INSTANCE(c);
  if (s == fmi2Terminated) {
    *value = fmi2False;
    return fmi2OK;
  }
  return fail(in, "GetBooleanStatus: only fmi2Terminated is provided");
}

fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String* value) {
  INSTANCE(c);
  return fail(in, "GetStringStatus: not provided");
}
