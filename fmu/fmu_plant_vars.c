/* afmsim plant FMU: its variable table (the interface that afmsim.fmu writes into
 * modelDescription.xml, and that the FMI layers check calls against) and the getters
 * and setters by value reference. */
#include <math.h>
#include <pthread.h>
#include <stdio.h>
#include <string.h>

#include "fmu_plant.h"

#define TOKEN "{d1b7c2e4-5f3a-4c1e-9a6b-2f0e8c4a7b31}"

/* the independent variable and the inputs */
static const afm_var kInputs[] = {
  {VR_TIME, "time", AFM_FLOAT64, AFM_INDEPENDENT, "s", "simulation time"},
  {VR_Z, "z_command_m", AFM_FLOAT64, AFM_INPUT, "m",
   "z-stage position command (positive lifts the sample toward the tip)"},
  {VR_X, "x_command_m", AFM_FLOAT64, AFM_INPUT, "m", "x scanner position command"},
  {VR_Y, "y_command_m", AFM_FLOAT64, AFM_INPUT, "m", "y scanner position command"},
  {VR_DRIVE, "drive_amplitude_m", AFM_FLOAT64, AFM_INPUT, "m",
   "dither drive, as the free amplitude it gives at resonance (A = F Q / k)"},
};

/* the variable after the outputs (the plant core's measurement table, afm_plant.h) and
 * before the plugins' parameters (their tables) */
static const afm_var kStrings[] = {
  {VR_SAMPLE, "sample", AFM_STRING, AFM_PARAMETER, "",
   "sample: grating (the model's heightfield) or flat (its base plane, z = 0)"},
};
#define NINPUTS ((int)(sizeof(kInputs) / sizeof(kInputs[0])))
#define NSTRINGS ((int)(sizeof(kStrings) / sizeof(kStrings[0])))

static afm_var vars[NINPUTS + AFM_PLANT_NMEAS + NSTRINGS + AFM_NTABLE * AFM_TABLE_ROWS];
static int nvars;

/* The table, built once (pthread_once: instances may be made on several threads): the
 * inputs, the outputs (the plant core's measurement row), the sample, the plugins'
 * parameters (their tables). */
static void build_vars(void) {
  int n = NINPUTS;
  memcpy(vars, kInputs, sizeof(kInputs));
  for (int j = 0; j < AFM_PLANT_NMEAS; j++) {
    const afm_measurement_row* r = afmsim_measurement(j);
    vars[n++] = (afm_var){VR_STAGE_Z + (unsigned)j, r->name, AFM_FLOAT64, AFM_OUTPUT, r->unit,
                          r->doc};
  }
  memcpy(vars + n, kStrings, sizeof(kStrings));
  n += NSTRINGS;
  nvars = n + (afm_param_tables_fit() ? afm_param_vars(vars + n) : 0);
}

static pthread_once_t vars_once = PTHREAD_ONCE_INIT;



const char* const kAxes[3] = {"stage_z", "scanner_x", "scanner_y"};

const char* afm_model_identifier(void) { return "afmsim_plant"; }
const char* afm_model_token(void) { return TOKEN; }
const char* afm_model_description(void) {
  return "afmsim: tapping-mode AFM plant (piezo z-stage, x-y scanner, sample, cantilever, "
         "tip-sample forces) simulated with MuJoCo";
}
int afm_model_nvars(void) {
  pthread_once(&vars_once, build_vars);
  return nvars;
}

const afm_var* afm_model_vars(void) {
  pthread_once(&vars_once, build_vars);
  return vars;
}
int afm_model_variable_step(void) { return 1; }
void afm_model_default_experiment(double* start, double* stop, double* step) {
  *start = 0.0;
  *stop = 0.02;
  *step = 2e-4;
}

/* ---------------------------------------------------------------- variables */

/* the value of vr's parameter row of this kind, or NULL */
static afm_param_value* param(afm_model* p, unsigned vr, int kind) {
  int t, i;
  const afm_probe_param_row* r = afm_param_of(vr, &t, &i);
  return r && r->kind == kind ? &p->cur.par[t][i] : NULL;
}

int afm_model_get_float64(afm_model* p, unsigned vr, double* v) {
  const afm_param_value* par = param(p, vr, AFM_PARAM_NUMBER);
  if (vr == VR_TIME) {
    *v = p->initialized == 1 ? afm_model_time(p) : p->start_time;
  } else if (vr >= VR_Z && vr <= VR_DRIVE) {
    *v = p->cur.in[vr - VR_Z];
  } else if (par) {
    *v = par->num;
  } else if (vr >= VR_STAGE_Z && vr < VR_OUT_END) {
    if (p->initialized != 1 || !p->d) {
      *v = 0.0;  /* outputs are defined from the end of initialization */
      return AFM_OK;
    }
    const double* sd = p->d->sensordata;
    *v = sd[p->layout.meas[vr - VR_STAGE_Z]];
  } else {
    return AFM_ERROR;
  }
  return AFM_OK;
}

int afm_model_range(afm_model* p, unsigned vr, double* lo, double* hi) {
  if (vr >= VR_Z && vr <= VR_Y) {
    *lo = p->lo[vr - VR_Z];
    *hi = p->hi[vr - VR_Z];
    return 0;
  }
  return -1;
}

int afm_model_set_float64(afm_model* p, unsigned vr, double v) {
  const char* name = afm_var_name(vr);
  if (!isfinite(v)) {
    logf_(p, AFM_ERROR, "%s = %g is not finite", name, v);
    return AFM_ERROR;
  }
  if (vr >= VR_Z && vr <= VR_Y) {
    int a = (int)(vr - VR_Z);
    if (!(v >= p->lo[a] && v <= p->hi[a])) {
      logf_(p, AFM_ERROR, "%s = %.17g m is beyond the %s travel [%g, %g] m", name, v, kAxes[a],
            p->lo[a], p->hi[a]);
      return AFM_ERROR;
    }
    p->cur.in[a] = v;
    return AFM_OK;
  }
  if (vr == VR_DRIVE) {
    if (v < 0) {
      logf_(p, AFM_ERROR, "drive_amplitude_m = %g m must be >= 0", v);
      return AFM_ERROR;
    }
    p->cur.in[3] = v;
    return AFM_OK;
  }
  afm_param_value* par = param(p, vr, AFM_PARAM_NUMBER);
  if (!par) return AFM_ERROR;
  par->num = v;  /* the plugin checks the physical ranges when the plant is built */
  return AFM_OK;
}

int afm_model_get_int32(afm_model* p, unsigned vr, int* v) {
  const afm_param_value* par = param(p, vr, AFM_PARAM_INTEGER);
  if (!par) return AFM_ERROR;
  *v = (int)par->num;
  return AFM_OK;
}

int afm_model_set_int32(afm_model* p, unsigned vr, int v) {
  afm_param_value* par = param(p, vr, AFM_PARAM_INTEGER);
  if (!par) return AFM_ERROR;
  par->num = v;  /* the plugin checks the range when the plant is built */
  return AFM_OK;
}

int afm_model_get_boolean(afm_model* p, unsigned vr, int* v) {
  (void)p; (void)vr; (void)v;
  return AFM_ERROR;
}

int afm_model_set_boolean(afm_model* p, unsigned vr, int v) {
  (void)p; (void)vr; (void)v;
  return AFM_ERROR;
}

int afm_model_get_string(afm_model* p, unsigned vr, const char** v) {
  const afm_param_value* par = param(p, vr, AFM_PARAM_CHOICE);
  if (vr == VR_SAMPLE) *v = p->cur.sample;
  else if (par) *v = par->text;
  else return AFM_ERROR;
  return AFM_OK;
}

/* whether v is one of the choices of the probe's parameter row r (afm_probe_params.h);
 * where not, says which they are */
static int is_choice(afm_model* p, const afm_probe_param_row* r, const char* v) {
  char options[256] = "";
  size_t n = strlen(v), used = 0;
  for (const char* c = r->choices; *c;) {
    size_t len = strcspn(c, " ");
    if (len == n && !strncmp(c, v, n)) return 1;
    used += (size_t)snprintf(options + used, sizeof(options) - used, "%s%.*s",
                             used ? ", " : "", (int)len, c);
    if (used >= sizeof(options)) used = sizeof(options) - 1;
    for (c += len; *c == ' '; c++) {}
  }
  logf_(p, AFM_ERROR, "%s = '%s' is not one of %s", r->name, v, options);
  return 0;
}

int afm_model_set_string(afm_model* p, unsigned vr, const char* v) {
  if (!v) v = "";
  int t, i;
  const afm_probe_param_row* r = afm_param_of(vr, &t, &i);
  if (r && r->kind == AFM_PARAM_CHOICE) {
    if (!is_choice(p, r, v)) return AFM_ERROR;
    snprintf(p->cur.par[t][i].text, AFM_CHOICE_LEN, "%s", v);  /* a choice is shorter */
  } else if (vr == VR_SAMPLE) {
    if (strcmp(v, "grating") && strcmp(v, "flat")) {
      logf_(p, AFM_ERROR, "sample = '%s' is not one of grating, flat", v);
      return AFM_ERROR;
    }
    snprintf(p->cur.sample, sizeof(p->cur.sample), "%s", v);
  } else {
    return AFM_ERROR;
  }
  return AFM_OK;
}
