/* afmsim controller FMU: the z controller of an amplitude-modulation scan, PI or PI
 * plus the repetitive controller (afm_control.c, the same code as afmsim.control.PIRC).
 *
 * Each communication step is one servo sample: it reads the measured amplitude at
 * the step's start, e = setpoint - amplitude, u = PI(e + RC(e)), and outputs the
 * z command z_offset - u for the next servo period (as afmsim.scan does). The
 * defaults (gains, q and b filters designed for the default plant) are read from
 * resources/controller.txt, written by afmsim.fmu when it builds the FMU.
 */
#include <math.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "afm_control.h"
#include "afm_fmu.h"

#define TOKEN "{3f9a1c6e-8b2d-4e7f-a5c0-6d4b9e2f1a87}"
#define MAX_SOS_TEXT 16384

enum {
  VR_TIME = 0,
  VR_AMP = 1, VR_RC_ON = 2,
  VR_Z = 10, VR_ERR = 11, VR_V = 12,
  VR_SETPOINT = 20, VR_ZOFF, VR_ZMIN, VR_ZMAX, VR_KP, VR_KI, VR_PERIOD,  /* Float64 */
  VR_N = 27, VR_NQ, VR_NB,                                             /* Int32 */
  VR_QSOS = 30, VR_BSOS,                                               /* String */
};

static const afm_var kVars[] = {
  {VR_TIME, "time", AFM_FLOAT64, AFM_INDEPENDENT, "s", "simulation time"},
  {VR_AMP, "amplitude_m", AFM_FLOAT64, AFM_INPUT, "m", "measured oscillation amplitude"},
  {VR_RC_ON, "rc_enabled", AFM_BOOLEAN, AFM_INPUT, "",
   "repetitive add-on on (its memory starts empty when switched on)"},
  {VR_Z, "z_command_m", AFM_FLOAT64, AFM_OUTPUT, "m",
   "z-stage command for the next servo period: z_offset_m - u"},
  {VR_ERR, "error_m", AFM_FLOAT64, AFM_OUTPUT, "m", "amplitude error setpoint - amplitude"},
  {VR_V, "rc_output_m", AFM_FLOAT64, AFM_OUTPUT, "m", "output of the repetitive add-on"},
  {VR_SETPOINT, "setpoint_m", AFM_FLOAT64, AFM_PARAMETER, "m", "amplitude setpoint"},
  {VR_ZOFF, "z_offset_m", AFM_FLOAT64, AFM_PARAMETER, "m",
   "z command at zero controller output (the engage height)"},
  {VR_ZMIN, "z_min_m", AFM_FLOAT64, AFM_PARAMETER, "m", "lowest z command (output limit)"},
  {VR_ZMAX, "z_max_m", AFM_FLOAT64, AFM_PARAMETER, "m", "highest z command (output limit)"},
  {VR_KP, "kp", AFM_FLOAT64, AFM_PARAMETER, "", "PI proportional gain"},
  {VR_KI, "ki_per_s", AFM_FLOAT64, AFM_PARAMETER, "1/s", "PI integral gain"},
  {VR_PERIOD, "servo_period_s", AFM_FLOAT64, AFM_PARAMETER, "s",
   "servo period (the communication step)"},
  {VR_N, "rc_period", AFM_INT32, AFM_PARAMETER, "",
   "repetitive controller period in samples (0: PI only)"},
  {VR_NQ, "rc_nq", AFM_INT32, AFM_PARAMETER, "", "advance of the q filter, samples"},
  {VR_NB, "rc_nb", AFM_INT32, AFM_PARAMETER, "", "advance of the b filter, samples"},
  {VR_QSOS, "q_sos", AFM_STRING, AFM_PARAMETER, "",
   "q filter: second-order sections, rows of b0 b1 b2 a0 a1 a2"},
  {VR_BSOS, "b_sos", AFM_STRING, AFM_PARAMETER, "",
   "b filter: second-order sections, rows of b0 b1 b2 a0 a1 a2"},
};
#define NVARS ((int)(sizeof(kVars) / sizeof(kVars[0])))
#define NREAL 7

typedef struct {
  double real[NREAL];   /* setpoint ... servo period, in vr order */
  int n, nq, nb;
  char q[MAX_SOS_TEXT], b[MAX_SOS_TEXT];
  double amplitude;
  int rc_on;
} settings;

struct afm_model {
  afm_log_fn log;
  void* env;
  settings defaults, cur;
  afm_pirc* c;
  int initialized;
  int preloaded;  /* a state was set before initialization: initialization keeps it */
  int rc_applied;
  long long nstep;
  double start_time;
  double z, e, v;
};

const char* afm_model_identifier(void) { return "afmsim_controller"; }
const char* afm_model_token(void) { return TOKEN; }
const char* afm_model_description(void) {
  return "afmsim: PI and PI + repetitive z controller of an amplitude-modulation AFM scan";
}
int afm_model_nvars(void) { return NVARS; }
const afm_var* afm_model_vars(void) { return kVars; }
int afm_model_variable_step(void) { return 0; }
void afm_model_default_experiment(double* start, double* stop, double* step) {
  *start = 0.0;
  *stop = 0.02;
  *step = 2e-4;
}

#define logf_(p, status, ...) afm_logf((p)->log, (p)->env, status, __VA_ARGS__)


/* Parse rows of 6 numbers; returns the number of sections, or -1 (logged). */
static int parse_sos(afm_model* p, const char* name, const char* text, double* out, int max) {
  int n = 0;
  const char* s = text;
  for (;;) {
    while (*s == ' ' || *s == '\t' || *s == '\n' || *s == ',' || *s == ';') s++;
    if (!*s) break;
    char* end;
    double x = strtod(s, &end);
    if (end == s || !isfinite(x)) {
      logf_(p, AFM_ERROR, "%s: '%.20s' is not a finite number", name, s);
      return -1;
    }
    if (n >= 6 * max) {
      logf_(p, AFM_ERROR, "%s has more than %d second-order sections", name, max);
      return -1;
    }
    out[n++] = x;
    s = end;
  }
  if (n == 0 || n % 6) {
    logf_(p, AFM_ERROR, "%s has %d numbers: give rows of 6 (b0 b1 b2 a0 a1 a2)", name, n);
    return -1;
  }
  for (int i = 0; i < n / 6; i++) {
    const double* r = out + 6 * i;
    if (r[3] == 0) {
      logf_(p, AFM_ERROR, "%s section %d has a0 = 0", name, i);
      return -1;
    }
    double a1 = r[4] / r[3], a2 = r[5] / r[3];
    /* both roots of z^2 + a1 z + a2 inside the unit circle (the stability triangle) */
    if (!(fabs(a2) < 1 && fabs(a1) < 1 + a2)) {
      logf_(p, AFM_ERROR,
            "%s section %d is unstable: a1/a0 = %g, a2/a0 = %g (need |a2| < 1 and "
            "|a1| < 1 + a2)", name, i, a1, a2);
      return -1;
    }
  }
  return n / 6;
}

static int read_resources(afm_model* p, const char* dir) {
  char path[4096];
  size_t n = strlen(dir);
  snprintf(path, sizeof(path), "%s%scontroller.txt", dir, (n && dir[n - 1] == '/') ? "" : "/");
  FILE* f = fopen(path, "r");
  if (!f) {
    logf_(p, AFM_ERROR, "cannot read the controller defaults %s", path);
    return AFM_ERROR;
  }
  settings* s = &p->defaults;
  char line[MAX_SOS_TEXT + 64];
  int seen = 0;
  while (fgets(line, sizeof(line), f)) {
    char key[64];
    int off = 0;
    if (line[0] == '#' || sscanf(line, "%63s %n", key, &off) < 1) continue;
    const char* val = line + off;
    size_t len = strcspn(val, "\r\n");
    int found = 0;
    for (int k = 0; k < NVARS; k++) {
      const afm_var* v = &kVars[k];
      if (v->causality != AFM_PARAMETER && v->causality != AFM_INPUT) continue;
      if (strcmp(v->name, key)) continue;
      found = 1;
      char* end;
      if (v->type == AFM_FLOAT64) {
        double x = strtod(val, &end);
        if (v->vr == VR_AMP) s->amplitude = x;
        else s->real[v->vr - VR_SETPOINT] = x;
      } else if (v->type == AFM_INT32) {
        long x = strtol(val, &end, 10);
        if (v->vr == VR_N) s->n = (int)x;
        else if (v->vr == VR_NQ) s->nq = (int)x;
        else s->nb = (int)x;
      } else if (v->type == AFM_BOOLEAN) {
        s->rc_on = !strncmp(val, "true", 4) || val[0] == '1';
      } else {
        char* dst = v->vr == VR_QSOS ? s->q : s->b;
        if (len >= MAX_SOS_TEXT) len = MAX_SOS_TEXT - 1;
        memcpy(dst, val, len);
        dst[len] = '\0';
      }
      seen++;
    }
    if (!found) {
      logf_(p, AFM_ERROR, "%s: unknown key '%s'", path, key);
      fclose(f);
      return AFM_ERROR;
    }
  }
  fclose(f);
  if (seen < NVARS - 4) {  /* every parameter and input: all but time and 3 outputs */
    logf_(p, AFM_ERROR, "%s sets %d of the %d parameters and inputs", path, seen, NVARS - 4);
    return AFM_ERROR;
  }
  return AFM_OK;
}

afm_model* afm_model_new(const char* resource_dir, afm_log_fn log, void* env) {
  afm_model* p = (afm_model*)calloc(1, sizeof(afm_model));
  if (!p) return NULL;
  p->log = log;
  p->env = env;
  if (read_resources(p, resource_dir) != AFM_OK) {
    free(p);
    return NULL;
  }
  p->cur = p->defaults;
  return p;
}

void afm_model_free(afm_model* p) {
  if (!p) return;
  afm_pirc_free(p->c);
  free(p);
}

int afm_model_initialize(afm_model* p, double start_time) {
  settings* s = &p->cur;
  if (p->preloaded == 2 && p->initialized == 1) {  /* given a state before: it goes on */
    p->preloaded = 0;
    return AFM_OK;
  }
  afm_pirc_free(p->c);
  p->c = NULL;
  p->initialized = -1;
  double dt = s->real[VR_PERIOD - VR_SETPOINT];
  double z0 = s->real[VR_ZOFF - VR_SETPOINT];
  double zmin = s->real[VR_ZMIN - VR_SETPOINT], zmax = s->real[VR_ZMAX - VR_SETPOINT];
  if (!(dt > 0)) {
    logf_(p, AFM_ERROR, "servo_period_s = %g s must be > 0", dt);
    return AFM_ERROR;
  }
  if (!(zmin < zmax)) {
    logf_(p, AFM_ERROR, "z_min_m = %g m must be < z_max_m = %g m", zmin, zmax);
    return AFM_ERROR;
  }
  if (s->n < 0 || s->n > AFM_RC_MAX_PERIOD) {
    logf_(p, AFM_ERROR, "rc_period = %d samples is beyond the limit of %d (2^25: a memory of "
          "256 MiB, a scan line of 671 s at the plant's shortest servo period)", s->n,
          AFM_RC_MAX_PERIOD);
    return AFM_ERROR;
  }
  /* nq + nb < n, written so that no sum can wrap */
  if (s->n > 0 && !(s->nq >= 0 && s->nb >= 0 && s->nq < s->n && s->nb < s->n - s->nq)) {
    logf_(p, AFM_ERROR, "rc_period = %d with rc_nq = %d, rc_nb = %d: need 0 <= rc_nq, rc_nb "
          "with rc_nq + rc_nb < rc_period", s->n, s->nq, s->nb);
    return AFM_ERROR;
  }
  /* the limits of u = z0 - z, as afmsim.scan gives them to afmsim.control.PIRC */
  const double umin = z0 - zmax, umax = z0 - zmin;
  if (!(umin < umax)) {
    logf_(p, AFM_ERROR, "z_offset_m = %g m is too large next to z_max_m - z_min_m = %g m: the "
          "output limits z_offset_m - z_max_m and z_offset_m - z_min_m round to one value "
          "(%.17g m)", z0, zmax - zmin, umin);
    return AFM_ERROR;
  }
  double q[6 * AFM_MAX_SECTIONS], b[6 * AFM_MAX_SECTIONS];
  int nq_sec = 0, nb_sec = 0;
  if (s->n > 0) {
    nq_sec = parse_sos(p, "q_sos", s->q, q, AFM_MAX_SECTIONS);
    nb_sec = parse_sos(p, "b_sos", s->b, b, AFM_MAX_SECTIONS);
    if (nq_sec < 0 || nb_sec < 0) return AFM_ERROR;
  }
  p->c = afm_pirc_new(s->real[VR_KP - VR_SETPOINT], s->real[VR_KI - VR_SETPOINT] * dt,
                      umin, umax, s->n, s->nq, s->nb, nq_sec, q, nb_sec, b);
  if (!p->c) {
    logf_(p, AFM_ERROR, "cannot create the controller (out of memory)");
    return AFM_ERROR;
  }
  afm_pirc_enable_rc(p->c, s->rc_on);
  p->rc_applied = s->rc_on;
  p->nstep = 0;
  p->start_time = start_time;
  p->z = z0;
  p->e = 0;
  p->v = 0;
  p->initialized = 1;
  return AFM_OK;
}

double afm_model_time(const afm_model* p) {
  return p->start_time + (double)p->nstep * p->cur.real[VR_PERIOD - VR_SETPOINT];
}

int afm_model_step(afm_model* p, double t, double h) {
  if (p->initialized != 1) {
    logf_(p, AFM_ERROR, "the controller is not initialized");
    return AFM_ERROR;
  }
  double dt = p->cur.real[VR_PERIOD - VR_SETPOINT];
  if (!(h > 0) || !isfinite(h)) {
    logf_(p, AFM_ERROR, "communication step %g s must be > 0", h);
    return AFM_ERROR;
  }
  if (fabs(h - dt) > 1e-6 * dt) {
    logf_(p, AFM_ERROR, "communication step %.17g s is not the servo period %.17g s: the "
          "controller runs one sample per step", h, dt);
    return AFM_ERROR;
  }
  double now = afm_model_time(p);
  if (!(fabs(t - now) <= 1e-6 * dt + 1e-12 * fabs(now))) {
    logf_(p, AFM_ERROR, "step starts at t = %.12g s, but the controller is at t = %.12g s", t,
          now);
    return AFM_ERROR;
  }
  if (p->cur.rc_on != p->rc_applied) {
    afm_pirc_enable_rc(p->c, p->cur.rc_on);
    p->rc_applied = p->cur.rc_on;
  }
  p->e = p->cur.real[0] - p->cur.amplitude;
  p->z = p->cur.real[VR_ZOFF - VR_SETPOINT] - afm_pirc_step(p->c, p->e, &p->v);
  p->nstep++;
  /* no step returns with an output that is not finite (gains or a restored memory so
   * large that the sums overflow): the controller stops, as the plant does */
  if (!isfinite(p->z) || !isfinite(p->e) || !isfinite(p->v)) {
    logf_(p, AFM_ERROR, "the controller diverged at t = %.17g s: z_command_m = %g, error_m = "
          "%g, rc_output_m = %g", afm_model_time(p), p->z, p->e, p->v);
    p->initialized = -1;
    return AFM_ERROR;
  }
  return AFM_OK;
}

int afm_model_failed(const afm_model* p) { return p->initialized == -1; }

int afm_model_reset(afm_model* p) {
  afm_pirc_free(p->c);
  p->c = NULL;
  p->cur = p->defaults;
  p->initialized = 0;
  p->preloaded = 0;
  p->nstep = 0;
  return AFM_OK;
}

int afm_model_get_float64(afm_model* p, unsigned vr, double* v) {
  /* after an error stopped it, the values it stopped at (for diagnosis) */
  const int built = p->initialized != 0 && p->c;
  if (vr == VR_TIME) *v = built ? afm_model_time(p) : p->start_time;
  else if (vr == VR_AMP) *v = p->cur.amplitude;
  else if (vr == VR_Z) *v = built ? p->z : p->cur.real[VR_ZOFF - VR_SETPOINT];
  else if (vr == VR_ERR) *v = built ? p->e : 0.0;
  else if (vr == VR_V) *v = built ? p->v : 0.0;
  else if (vr >= VR_SETPOINT && vr <= VR_PERIOD) *v = p->cur.real[vr - VR_SETPOINT];
  else return AFM_ERROR;
  return AFM_OK;
}

/* a parameter changes: a controller built before initialization only to size a state
 * is built again at initialization, with it */
static void unsize(afm_model* p) {
  if (p->preloaded != 1) return;
  afm_pirc_free(p->c);
  p->c = NULL;
  p->initialized = 0;
  p->preloaded = 0;
}

int afm_model_set_float64(afm_model* p, unsigned vr, double v) {
  if (!isfinite(v)) {
    logf_(p, AFM_ERROR, "%s = %g is not finite", afm_var_name(vr), v);
    return AFM_ERROR;
  }
  if (vr == VR_AMP) p->cur.amplitude = v;
  else if (vr >= VR_SETPOINT && vr <= VR_PERIOD) unsize(p), p->cur.real[vr - VR_SETPOINT] = v;
  else return AFM_ERROR;
  return AFM_OK;
}

int afm_model_range(afm_model* p, unsigned vr, double* lo, double* hi) {
  (void)p; (void)vr; (void)lo; (void)hi;
  return -1;
}

int afm_model_get_int32(afm_model* p, unsigned vr, int* v) {
  if (vr == VR_N) *v = p->cur.n;
  else if (vr == VR_NQ) *v = p->cur.nq;
  else if (vr == VR_NB) *v = p->cur.nb;
  else return AFM_ERROR;
  return AFM_OK;
}

int afm_model_set_int32(afm_model* p, unsigned vr, int v) {
  if (v < 0) {
    logf_(p, AFM_ERROR, "%s = %d must be >= 0", afm_var_name(vr), v);
    return AFM_ERROR;
  }
  unsize(p);
  if (vr == VR_N) p->cur.n = v;
  else if (vr == VR_NQ) p->cur.nq = v;
  else if (vr == VR_NB) p->cur.nb = v;
  else return AFM_ERROR;
  return AFM_OK;
}

int afm_model_get_boolean(afm_model* p, unsigned vr, int* v) {
  if (vr != VR_RC_ON) return AFM_ERROR;
  *v = p->cur.rc_on;
  return AFM_OK;
}

int afm_model_set_boolean(afm_model* p, unsigned vr, int v) {
  if (vr != VR_RC_ON) return AFM_ERROR;
  if (v && p->initialized == 1 && p->cur.n == 0) {
    logf_(p, AFM_ERROR, "rc_enabled: this controller has no repetitive add-on (rc_period = 0)");
    return AFM_ERROR;
  }
  p->cur.rc_on = v ? 1 : 0;
  return AFM_OK;
}

int afm_model_get_string(afm_model* p, unsigned vr, const char** v) {
  if (vr == VR_QSOS) *v = p->cur.q;
  else if (vr == VR_BSOS) *v = p->cur.b;
  else return AFM_ERROR;
  return AFM_OK;
}

int afm_model_set_string(afm_model* p, unsigned vr, const char* v) {
  if (!v) v = "";
  if (strlen(v) >= MAX_SOS_TEXT) {
    logf_(p, AFM_ERROR, "%s is longer than %d characters", afm_var_name(vr), MAX_SOS_TEXT - 1);
    return AFM_ERROR;
  }
  unsize(p);
  if (vr == VR_QSOS) strcpy(p->cur.q, v);
  else if (vr == VR_BSOS) strcpy(p->cur.b, v);
  else return AFM_ERROR;
  return AFM_OK;
}

#define STATE_MAGIC 0x41464d5343544c52ull  /* "AFMSCTLR" */

typedef struct {
  uint64_t magic;
  uint64_t ndouble;
  long long nstep;
  double start_time, amplitude, z, e, v;
  int rc_on, rc_applied;
} state_header;

size_t afm_model_state_size(afm_model* p) {
  /* before initialization, the state of the controller the parameters set so far make */
  if (p->initialized == 0 && afm_model_initialize(p, p->start_time) == AFM_OK)
    p->preloaded = 1;
  /* after an error stopped it, the controller built at initialization is still there */
  if (p->initialized == 0 || !p->c) return 0;
  return sizeof(state_header) + sizeof(double) * (size_t)afm_pirc_state_size(p->c);
}

int afm_model_save(afm_model* p, void* buffer, size_t size) {
  if (p->initialized != 1 || size != afm_model_state_size(p)) {
    logf_(p, AFM_ERROR, "no state to save (the controller is not initialized)");
    return AFM_ERROR;
  }
  int n = afm_pirc_state_size(p->c);
  state_header h = {STATE_MAGIC, (uint64_t)n, p->nstep, p->start_time, p->cur.amplitude,
                    p->z, p->e, p->v, p->cur.rc_on, p->rc_applied};
  double* st = (double*)malloc(sizeof(double) * (size_t)n);
  if (!st) return AFM_ERROR;
  afm_pirc_get_state(p->c, st);
  memcpy(buffer, &h, sizeof(h));
  memcpy((char*)buffer + sizeof(h), st, sizeof(double) * (size_t)n);
  free(st);
  return AFM_OK;
}

int afm_model_load(afm_model* p, const void* buffer, size_t size) {
  state_header h;
  const int before_init = p->initialized == 0;
  if (before_init) afm_model_state_size(p);  /* builds the controller of these parameters */
  /* after an error stopped the controller (initialized -1) it is still there: a state
   * retrieved before may be restored (FMI's restore after an Error) */
  if (p->initialized == 0 || !p->c) {
    logf_(p, AFM_ERROR, "cannot restore a state: the controller could not be built with "
          "these parameters");
    return AFM_ERROR;
  }
  if (size < sizeof(h)) {
    logf_(p, AFM_ERROR, "cannot restore a state: %zu bytes is shorter than a state's header "
          "(%zu)", size, sizeof(h));
    return AFM_ERROR;
  }
  memcpy(&h, buffer, sizeof(h));
  int n = afm_pirc_state_size(p->c);
  if (h.magic != STATE_MAGIC || h.ndouble != (uint64_t)n ||
      size != sizeof(h) + sizeof(double) * (size_t)n) {
    logf_(p, AFM_ERROR, "the state (%zu bytes) is not an afmsim controller state of this "
          "configuration", size);
    return AFM_ERROR;
  }
  if (!(isfinite(h.start_time) && isfinite(h.amplitude) && isfinite(h.z) && isfinite(h.e) &&
        isfinite(h.v)) || h.nstep < 0 || (h.rc_on != 0 && h.rc_on != 1) ||
      (h.rc_applied != 0 && h.rc_applied != 1)) {
    logf_(p, AFM_ERROR, "the state is not one this controller can run from: a value is not "
          "finite, the step count negative or a flag not 0 or 1");
    return AFM_ERROR;
  }
  double* st = (double*)malloc(sizeof(double) * (size_t)n);
  if (!st) return AFM_ERROR;
  memcpy(st, (const char*)buffer + sizeof(h), sizeof(double) * (size_t)n);
  int rc = afm_pirc_set_state(p->c, st);
  free(st);
  if (rc != 0) {
    logf_(p, AFM_ERROR, "the state is not one this controller can run from: a value is not "
          "finite, a flag not one of its values or the RC's tick count not a whole number "
          ">= 0");
    return AFM_ERROR;
  }
  p->nstep = h.nstep;
  p->start_time = h.start_time;
  p->cur.amplitude = h.amplitude;
  p->z = h.z;
  p->e = h.e;
  p->v = h.v;
  p->cur.rc_on = h.rc_on;
  p->rc_applied = h.rc_applied;
  p->initialized = 1;
  if (before_init || p->preloaded) p->preloaded = 2;  /* initialization keeps it */
  return AFM_OK;
}
