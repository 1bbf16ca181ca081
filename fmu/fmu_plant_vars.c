/* afmsim plant FMU: its variable table (the interface that afmsim.fmu writes into
 * modelDescription.xml, and that the FMI layers check calls against) and the getters
 * and setters by value reference. */
#include <math.h>
#include <stdio.h>
#include <string.h>

#include "fmu_plant.h"
#include "afm_probe_params.h"

#define TOKEN "{d1b7c2e4-5f3a-4c1e-9a6b-2f0e8c4a7b31}"

static const afm_var kVars[] = {
  {VR_TIME, "time", AFM_FLOAT64, AFM_INDEPENDENT, "s", "simulation time"},
  {VR_Z, "z_command_m", AFM_FLOAT64, AFM_INPUT, "m",
   "z-stage position command (positive lifts the sample toward the tip)"},
  {VR_X, "x_command_m", AFM_FLOAT64, AFM_INPUT, "m", "x scanner position command"},
  {VR_Y, "y_command_m", AFM_FLOAT64, AFM_INPUT, "m", "y scanner position command"},
  {VR_DRIVE, "drive_amplitude_m", AFM_FLOAT64, AFM_INPUT, "m",
   "dither drive, as the free amplitude it gives at resonance (A = F Q / k)"},
  {VR_STAGE_Z, "stage_z_m", AFM_FLOAT64, AFM_OUTPUT, "m", "z-stage position (its sensor)"},
  {VR_XPOS, "x_m", AFM_FLOAT64, AFM_OUTPUT, "m", "x scanner position (its sensor)"},
  {VR_YPOS, "y_m", AFM_FLOAT64, AFM_OUTPUT, "m", "y scanner position (its sensor)"},
  {VR_AMP, "amplitude_m", AFM_FLOAT64, AFM_OUTPUT, "m", "lock-in amplitude of the deflection"},
  {VR_PHASE, "phase_rad", AFM_FLOAT64, AFM_OUTPUT, "rad", "lock-in phase (drive to deflection)"},
  {VR_RMS, "rms_amplitude_m", AFM_FLOAT64, AFM_OUTPUT, "m", "RMS-to-DC amplitude"},
  {VR_DEFL, "deflection_m", AFM_FLOAT64, AFM_OUTPUT, "m", "instantaneous cantilever deflection"},
  {VR_VEL, "tip_velocity_m_s", AFM_FLOAT64, AFM_OUTPUT, "m/s", "tip velocity"},
  {VR_GAP, "gap_m", AFM_FLOAT64, AFM_OUTPUT, "m", "tip-sample gap"},
  {VR_FORCE, "force_n", AFM_FLOAT64, AFM_OUTPUT, "N",
   "instantaneous tip-sample force (positive repulsive)"},
  {VR_MEAN_F, "mean_force_n", AFM_FLOAT64, AFM_OUTPUT, "N",
   "mean tip-sample force over the last statistics period"},
  {VR_PEAK_F, "peak_force_n", AFM_FLOAT64, AFM_OUTPUT, "N",
   "peak tip-sample force over the last statistics period"},
  {VR_MIN_GAP, "min_gap_m", AFM_FLOAT64, AFM_OUTPUT, "m",
   "minimum gap over the last statistics period"},
  {VR_INDENT, "peak_indentation_m", AFM_FLOAT64, AFM_OUTPUT, "m",
   "peak indentation over the last statistics period"},
  {VR_EDIS, "dissipated_energy_j", AFM_FLOAT64, AFM_OUTPUT, "J",
   "tip-sample energy dissipated per drive cycle over the last statistics period"},
  {VR_SURFACE, "surface_height_m", AFM_FLOAT64, AFM_OUTPUT, "m",
   "height of the (tip-dilated) sample surface under the tip"},
  {VR_PAR0 + 0, "f0_hz", AFM_FLOAT64, AFM_PARAMETER, "Hz", "cantilever first resonance"},
  {VR_PAR0 + 1, "k_n_per_m", AFM_FLOAT64, AFM_PARAMETER, "N/m", "cantilever stiffness"},
  {VR_PAR0 + 2, "q", AFM_FLOAT64, AFM_PARAMETER, "", "cantilever quality factor"},
  {VR_PAR0 + 3, "tip_radius_m", AFM_FLOAT64, AFM_PARAMETER, "m",
   "tip radius R (the apex sphere)"},
  {VR_PAR0 + 4, "tip_youngs_modulus_pa", AFM_FLOAT64, AFM_PARAMETER, "Pa",
   "tip Young's modulus"},
  {VR_PAR0 + 5, "tip_poisson_ratio", AFM_FLOAT64, AFM_PARAMETER, "", "tip Poisson ratio"},
  {VR_PAR0 + 6, "sample_youngs_modulus_pa", AFM_FLOAT64, AFM_PARAMETER, "Pa",
   "sample Young's modulus"},
  {VR_PAR0 + 7, "sample_poisson_ratio", AFM_FLOAT64, AFM_PARAMETER, "",
   "sample Poisson ratio"},
  {VR_PAR0 + 8, "hamaker_j", AFM_FLOAT64, AFM_PARAMETER, "J", "Hamaker constant"},
  {VR_PAR0 + 9, "a0_m", AFM_FLOAT64, AFM_PARAMETER, "m", "intermolecular distance a0"},
  {VR_PAR0 + 10, "viscosity_pa_s", AFM_FLOAT64, AFM_PARAMETER, "Pa.s",
   "Kelvin-Voigt sample viscosity (dmt and hertz)"},
  {VR_PAR0 + 11, "temperature_k", AFM_FLOAT64, AFM_PARAMETER, "K",
   "thermal noise temperature (0: no noise)"},
  {VR_PAR0 + 12, "stats_period_s", AFM_FLOAT64, AFM_PARAMETER, "s",
   "period of the force statistics outputs (the servo period)"},
  {VR_PAR0 + 13, "cone_half_angle_rad", AFM_FLOAT64, AFM_PARAMETER, "rad",
   "half-angle of the tip's cone from its axis (tip_shape cone), in (0, pi/2)"},
  {VR_TIP_SHAPE, "tip_shape", AFM_STRING, AFM_PARAMETER, "",
   "tip: cone (capped by the apex sphere, tangent to it) or sphere (the apex sphere)"},
  {VR_FORCE_MODEL, "force_model", AFM_STRING, AFM_PARAMETER, "",
   "tip-sample force model: dmt, hertz, lj or jkr"},
  {VR_SAMPLE, "sample", AFM_STRING, AFM_PARAMETER, "",
   "sample: grating (the model's heightfield) or flat (its base plane, z = 0)"},
  {VR_SEED, "seed", AFM_INT32, AFM_PARAMETER, "", "thermal noise seed"},
};
#define NVARS ((int)(sizeof(kVars) / sizeof(kVars[0])))

/* probe config keys of the Float64 parameters, in vr order from VR_PAR0 */
const char* const kKeys[] = {
  "f0", "k", "q", "tip_radius", "tip_youngs_modulus", "tip_poisson_ratio",
  "sample_youngs_modulus", "sample_poisson_ratio", "hamaker", "a0", "viscosity",
  "temperature", "servo_period", "cone_half_angle"};
_Static_assert(sizeof(kKeys) / sizeof(kKeys[0]) == NPAR, "a key for each Float64 parameter");

const char* const kAxes[3] = {"stage_z", "scanner_x", "scanner_y"};

const char* afm_model_identifier(void) { return "afmsim_plant"; }
const char* afm_model_token(void) { return TOKEN; }
const char* afm_model_description(void) {
  return "afmsim: tapping-mode AFM plant (piezo z-stage, x-y scanner, sample, cantilever, "
         "tip-sample forces) simulated with MuJoCo";
}
int afm_model_nvars(void) { return NVARS; }
const afm_var* afm_model_vars(void) { return kVars; }
int afm_model_variable_step(void) { return 1; }
void afm_model_default_experiment(double* start, double* stop, double* step) {
  *start = 0.0;
  *stop = 0.02;
  *step = 2e-4;
}

/* ---------------------------------------------------------------- variables */

static int par_index(unsigned vr) {
  return (vr >= VR_PAR0 && vr < VR_PAR0 + NPAR) ? (int)(vr - VR_PAR0) : -1;
}

int afm_model_get_float64(afm_model* p, unsigned vr, double* v) {
  int i = par_index(vr);
  if (vr == VR_TIME) {
    *v = p->initialized == 1 ? afm_model_time(p) : p->start_time;
  } else if (vr >= VR_Z && vr <= VR_DRIVE) {
    *v = p->cur.in[vr - VR_Z];
  } else if (i >= 0) {
    *v = p->cur.par[i];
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
  int i = par_index(vr);
  if (i < 0) return AFM_ERROR;
  p->cur.par[i] = v;  /* the plugin checks the physical ranges when the plant is built */
  return AFM_OK;
}

int afm_model_get_int32(afm_model* p, unsigned vr, int* v) {
  if (vr != VR_SEED) return AFM_ERROR;
  *v = p->cur.seed;
  return AFM_OK;
}

int afm_model_set_int32(afm_model* p, unsigned vr, int v) {
  if (vr != VR_SEED) return AFM_ERROR;
  if (v < 0) {
    logf_(p, AFM_ERROR, "seed = %d must be >= 0", v);
    return AFM_ERROR;
  }
  p->cur.seed = v;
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
  if (vr == VR_FORCE_MODEL) *v = p->cur.force_model;
  else if (vr == VR_SAMPLE) *v = p->cur.sample;
  else if (vr == VR_TIP_SHAPE) *v = p->cur.tip_shape;
  else return AFM_ERROR;
  return AFM_OK;
}

/* whether v is one of the choices of the probe's parameter key (afm_probe_params.h);
 * where not, says which they are */
static int is_choice(afm_model* p, const char* key, const char* v) {
  const afm_probe_param_row* r;
  for (int i = 0; (r = afmsim_probe_param(i)) != NULL && strcmp(r->name, key); i++) {}
  if (!r) return 0;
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
  logf_(p, AFM_ERROR, "%s = '%s' is not one of %s", key, v, options);
  return 0;
}

int afm_model_set_string(afm_model* p, unsigned vr, const char* v) {
  if (!v) v = "";
  if (vr == VR_FORCE_MODEL) {
    if (!is_choice(p, "force_model", v)) return AFM_ERROR;
    snprintf(p->cur.force_model, sizeof(p->cur.force_model), "%s", v);
  } else if (vr == VR_SAMPLE) {
    if (strcmp(v, "grating") && strcmp(v, "flat")) {
      logf_(p, AFM_ERROR, "sample = '%s' is not one of grating, flat", v);
      return AFM_ERROR;
    }
    snprintf(p->cur.sample, sizeof(p->cur.sample), "%s", v);
  } else if (vr == VR_TIP_SHAPE) {
    if (!is_choice(p, "tip_shape", v)) return AFM_ERROR;
    snprintf(p->cur.tip_shape, sizeof(p->cur.tip_shape), "%s", v);
  } else {
    return AFM_ERROR;
  }
  return AFM_OK;
}
