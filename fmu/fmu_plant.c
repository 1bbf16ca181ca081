/* afmsim plant FMU: the MuJoCo model of resources/afm.xml with the afmsim.probe and
 * afmsim.stage_servo plugins, stepped exactly as afmsim.Plant steps it.
 *
 * Parameters are probe plugin configuration values: their start values are read
 * from the MJCF (the single source of truth), and at the end of initialization the
 * MJCF text is compiled with the values set by the importer written into the probe
 * instance's <config> elements. A communication step of h seconds is the plant core's
 * tick (afm_plant.c, which afmsim.Plant.step calls too) of h / timestep MuJoCo steps, so
 * a loop with h = servo period reproduces afmsim.Plant bit for bit.
 *
 * Every call into MuJoCo runs under guard(): mju_error (specified never to return)
 * is turned into a longjmp back to the FMI entry, which reports AFM_ERROR with the
 * message; the host process is never exited.
 *
 * The variable table and its getters and setters are in fmu_plant_vars.c.
 */
#ifndef _GNU_SOURCE  /* (CMake defines it too) */
#define _GNU_SOURCE /* dladdr, RTLD_NODELETE */
#endif
#include <dlfcn.h>
#include <math.h>
#include <pthread.h>
#include <setjmp.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include <mujoco/mujoco.h>

#include "fmu_plant.h"

_Static_assert(VR_OUT_END - VR_STAGE_Z == AFM_PLANT_NMEAS, "the outputs: the plant core's row");

int afmsim_probe_slot(const char* name);  /* exported by the plugin library */
int afmsim_check_state(const mjModel* m, const mjData* d, char* msg, int n);  /* likewise */

/* ---------------------------------------------------------------- logging, guard */

static _Thread_local jmp_buf* tl_jump;
static _Thread_local afm_model* tl_model;
static _Thread_local char tl_warning[512];
static _Thread_local char tl_error[512];

/* MuJoCo's hooks are process globals: they point here while any thread is inside an
 * FMU call (a count under a lock, so parallel masters cannot restore them under each
 * other), and back at the host's when the last call leaves. An error raised by a
 * thread that is not inside an FMU call meanwhile goes to the host's handler. */
static pthread_mutex_t g_lock = PTHREAD_MUTEX_INITIALIZER;
static int g_active;
static void (*g_host_error)(const char*);
static void (*g_host_warning)(const char*);

static void on_mj_error(const char* msg) {
  snprintf(tl_error, sizeof(tl_error), "%s", msg);
  if (tl_jump) longjmp(*tl_jump, 1);
  if (g_host_error) g_host_error(msg);
  else fprintf(stderr, "afmsim_plant: MuJoCo error outside an FMU call: %s\n", msg);
}

static void on_mj_warning(const char* msg) {
  if (!tl_model) {
    if (g_host_warning) g_host_warning(msg);
    return;
  }
  snprintf(tl_warning, sizeof(tl_warning), "%s", msg);
  logf_(tl_model, AFM_WARNING, "MuJoCo: %s", msg);
}

static void hooks_enter(void) {
  pthread_mutex_lock(&g_lock);
  if (g_active++ == 0) {
    g_host_error = mju_user_error;
    g_host_warning = mju_user_warning;
    mju_user_error = on_mj_error;
    mju_user_warning = on_mj_warning;
  }
  pthread_mutex_unlock(&g_lock);
}

static void hooks_leave(void) {
  pthread_mutex_lock(&g_lock);
  if (--g_active == 0) {
    mju_user_error = g_host_error;
    mju_user_warning = g_host_warning;
  }
  pthread_mutex_unlock(&g_lock);
}

typedef int (*guarded_fn)(afm_model* p, void* arg);

/* Run fn with MuJoCo's error and warning hooks pointed here. */
static int guard(afm_model* p, guarded_fn fn, void* arg) {
  jmp_buf jb;
  jmp_buf* prev_jump = tl_jump;
  afm_model* prev_model = tl_model;
  hooks_enter();
  tl_jump = &jb;
  tl_model = p;
  tl_warning[0] = '\0';
  volatile int rc;
  if (setjmp(jb) == 0) {
    rc = fn(p, arg);
  } else {
    rc = AFM_ERROR;
    if (tl_warning[0])
      logf_(p, AFM_ERROR, "MuJoCo error: %s (after: %s)", tl_error, tl_warning);
    else
      logf_(p, AFM_ERROR, "MuJoCo error: %s", tl_error);
    /* the data may be mid-computation: it is not used again */
    p->initialized = -1;
  }
  tl_jump = prev_jump;
  tl_model = prev_model;
  hooks_leave();
  return rc;
}

/* ---------------------------------------------------------------- building */

static char* read_file(const char* path, size_t* n) {
  FILE* f = fopen(path, "rb");
  if (!f) return NULL;
  fseek(f, 0, SEEK_END);
  long len = ftell(f);
  fseek(f, 0, SEEK_SET);
  char* buf = (char*)malloc((size_t)len + 1);
  if (buf && fread(buf, 1, (size_t)len, f) != (size_t)len) {
    free(buf);
    buf = NULL;
  }
  fclose(f);
  if (buf) {
    buf[len] = '\0';
    if (n) *n = (size_t)len;
  }
  return buf;
}

typedef struct {
  const char* xml;
  mjModel* model;
  char error[1000];
} compile_args;

static int do_compile(afm_model* p, void* arg) {
  compile_args* c = (compile_args*)arg;
  mjVFS vfs;
  mj_defaultVFS(&vfs);
  /* the heightfield file of the model, resolved from resources/ */
  mj_addFileVFS(&vfs, p->resdir, "grating_3um.bin");
  mjSpec* spec = mj_parseXMLString(c->xml, &vfs, c->error, sizeof(c->error));
  if (spec) {
    c->model = mj_compile(spec, &vfs);
    if (!c->model) snprintf(c->error, sizeof(c->error), "%s", mjs_getError(spec));
    mj_deleteSpec(spec);
  }
  mj_deleteVFS(&vfs);
  return c->model ? AFM_OK : AFM_ERROR;
}

static int cfg_number(const mjModel* m, int inst, const char* key, double* out) {
  const char* s = mj_getPluginConfig(m, inst, key);
  if (!s || !*s) return -1;
  char* end;
  *out = strtod(s, &end);
  return end == s ? -1 : 0;
}

/* Read the parameter start values and the command ranges from the compiled MJCF. */
static int read_defaults(afm_model* p, const mjModel* m) {
  int inst = mj_name2id(m, mjOBJ_PLUGIN, "probe");
  if (inst < 0) {
    logf_(p, AFM_ERROR, "resources/afm.xml has no afmsim.probe instance named 'probe'");
    return AFM_ERROR;
  }
  settings* s = &p->defaults;
  if (afm_param_read(p, m) != AFM_OK) return AFM_ERROR;
  snprintf(s->sample, sizeof(s->sample), "grating");
  if (cfg_number(m, inst, "free_amplitude", &s->in[3])) {
    logf_(p, AFM_ERROR, "resources/afm.xml: probe config 'free_amplitude' is missing");
    return AFM_ERROR;
  }
  for (int a = 0; a < 3; a++) {
    int id = mj_name2id(m, mjOBJ_ACTUATOR, kAxes[a]);
    if (id < 0) {
      logf_(p, AFM_ERROR, "resources/afm.xml has no actuator '%s'", kAxes[a]);
      return AFM_ERROR;
    }
    p->lo[a] = m->actuator_ctrlrange[2 * id];
    p->hi[a] = m->actuator_ctrlrange[2 * id + 1];
    s->in[a] = p->lo[a] > 0 ? p->lo[a] : (p->hi[a] < 0 ? p->hi[a] : 0.0);
  }
  return AFM_OK;
}

static int do_read_defaults(afm_model* p, void* arg) {
  compile_args c = {p->xml, NULL, ""};
  if (do_compile(p, &c) != AFM_OK) {
    logf_(p, AFM_ERROR, "cannot compile %safm.xml: %s", p->resdir, c.error);
    return AFM_ERROR;
  }
  int rc = read_defaults(p, c.model);
  mj_deleteModel(c.model);
  (void)arg;
  return rc;
}

/* MuJoCo keeps what it allocates for its plugin table and its first model (about 100 KB)
 * until the process ends; it has no call that frees them. An importer that unloads and
 * reloads the FMU would lose that much at each load, as the freshly loaded libmujoco
 * allocates them again. So the bundled libmujoco and plugin library stay loaded once
 * loaded (RTLD_NODELETE): the FMU's own library still unloads, and a reload finds them
 * with their plugins registered. */
static void keep_loaded(const void* symbol) {
  Dl_info info;
  if (dladdr(symbol, &info) && info.dli_fname)
    dlopen(info.dli_fname, RTLD_NOW | RTLD_NOLOAD | RTLD_NODELETE);
}

afm_model* afm_model_new(const char* resource_dir, afm_log_fn log, void* env) {
  keep_loaded((const void*)&mj_version);
  keep_loaded((const void*)&afmsim_probe_slot);
  afm_model* p = (afm_model*)calloc(1, sizeof(afm_model));
  if (!p) return NULL;
  p->log = log;
  p->env = env;
  size_t n = strlen(resource_dir);
  p->resdir = (char*)malloc(n + 2);
  memcpy(p->resdir, resource_dir, n + 1);
  if (n == 0 || p->resdir[n - 1] != '/') strcat(p->resdir, "/");
  char path[4096];
  snprintf(path, sizeof(path), "%safm.xml", p->resdir);
  p->xml = read_file(path, NULL);
  if (!p->xml) {
    logf_(p, AFM_ERROR, "cannot read the model file %s", path);
    afm_model_free(p);
    return NULL;
  }
  if (mj_version() != mjVERSION_HEADER) {
    logf_(p, AFM_ERROR, "libmujoco is version %d, the FMU was built against %d", mj_version(),
          mjVERSION_HEADER);
    afm_model_free(p);
    return NULL;
  }
  if (guard(p, do_read_defaults, NULL) != AFM_OK) {
    afm_model_free(p);
    return NULL;
  }
  p->cur = p->defaults;
  return p;
}

static void free_sim(afm_model* p) {
  if (p->d) mj_deleteData(p->d);
  if (p->m) mj_deleteModel(p->m);
  p->d = NULL;
  p->m = NULL;
}

void afm_model_free(afm_model* p) {
  if (!p) return;
  free_sim(p);
  free(p->xml);
  free(p->resdir);
  free(p);
}

/* The MJCF with the parameters set so far (the tables' rows, fmu_plant_params.c) and the
 * drive. NULL (logged) where it cannot be made. */
static char* configured_xml(afm_model* p) {
  char value[64];
  char* xml = (char*)malloc(strlen(p->xml) + 1);
  if (!xml) return NULL;
  strcpy(xml, p->xml);
  if (afm_param_xml(p, &xml) != AFM_OK) return NULL;
  snprintf(value, sizeof(value), "%.17g", p->cur.in[3]);
  char* next = afm_xml_set_config(xml, "probe", "free_amplitude", value);
  free(xml);
  if (!next) logf_(p, AFM_ERROR, "resources/afm.xml has no afmsim.probe instance 'probe'");
  return next;
}

static int build(afm_model* p, void* arg) {
  (void)arg;
  char* xml = configured_xml(p);
  if (!xml) return AFM_ERROR;
  compile_args c = {xml, NULL, ""};
  int rc = do_compile(p, &c);
  free(xml);
  if (rc != AFM_OK) {
    logf_(p, AFM_ERROR, "cannot build the plant: %s", c.error);
    return AFM_ERROR;
  }
  mjModel* m = c.model;
  p->m = m;
  if (!strcmp(p->cur.sample, "flat")) {
    int h = mj_name2id(m, mjOBJ_HFIELD, "sample");
    if (h < 0) {
      logf_(p, AFM_ERROR, "resources/afm.xml has no heightfield 'sample'");
      return AFM_ERROR;
    }
    memset(m->hfield_data + m->hfield_adr[h], 0,
           sizeof(float) * (size_t)m->hfield_nrow[h] * (size_t)m->hfield_ncol[h]);
  }
  p->d = mj_makeData(m);
  if (!p->d) {
    logf_(p, AFM_ERROR, "cannot allocate the MuJoCo data");
    return AFM_ERROR;
  }
  /* the plant core's layout, as afmsim.Plant's (the FMU steps h / timestep) */
  char why[256];
  if (afm_plant_layout_init(m, p->d, &p->layout, why, (int)sizeof(why))) {
    logf_(p, AFM_ERROR, "resources/afm.xml: %s", why);
    return AFM_ERROR;
  }
  p->timestep = m->opt.timestep;
  p->nstate = mj_stateSize(m, mjSTATE_INTEGRATION);
  return AFM_OK;
}

/* afmsim.Plant.reset: everything at rest, held at the commands (the plant core's hold) */
static int hold(afm_model* p, void* arg) {
  (void)arg;
  int which;
  if (afm_plant_hold(p->m, p->d, &p->layout, p->cur.in[0], p->cur.in[1], p->cur.in[2],
                     &which) != AFM_PLANT_OK) {
    logf_(p, AFM_ERROR, "the %s command %g m is beyond its travel", kAxes[which],
          p->cur.in[which]);
    return AFM_ERROR;
  }
  p->nstep = 0;
  p->drive_applied = p->cur.in[3];
  return AFM_OK;
}

int afm_model_initialize(afm_model* p, double start_time) {
  if (!isfinite(start_time)) {
    logf_(p, AFM_ERROR, "start time %g s is not finite", start_time);
    return AFM_ERROR;
  }
  if (p->preloaded == 2 && p->initialized == 1) {  /* given a state before: it goes on */
    p->preloaded = 0;
    return AFM_OK;
  }
  p->preloaded = 0;
  free_sim(p);
  p->initialized = 0;
  if (guard(p, build, NULL) != AFM_OK || guard(p, hold, NULL) != AFM_OK) {
    free_sim(p);
    p->initialized = -1;
    return AFM_ERROR;
  }
  p->start_time = start_time;
  p->initialized = 1;
  return AFM_OK;
}

double afm_model_time(const afm_model* p) {
  return p->start_time + (double)p->nstep * p->timestep;
}

typedef struct {
  long long n;
} step_args;

static int do_step(afm_model* p, void* arg) {
  long long n = ((step_args*)arg)->n;
  mjModel* m = p->m;
  mjData* d = p->d;
  if (p->cur.in[3] != p->drive_applied) {
    d->plugin_state[p->layout.probe_scalars + afmsim_probe_slot("drive_force")] =
        p->layout.k * p->cur.in[3] / p->layout.q;  /* as Plant.set_drive */
    p->drive_applied = p->cur.in[3];
  }
  int which;
  const int rc = afm_plant_tick(m, d, &p->layout, n, p->cur.in[0], p->cur.in[1], p->cur.in[2],
                                AFM_PLANT_SET_X | AFM_PLANT_SET_Y, p->row, &which);
  if (rc == AFM_PLANT_COMMAND) {
    logf_(p, AFM_ERROR, "the %s command %g m is beyond its travel", kAxes[which],
          p->cur.in[which]);
    return AFM_ERROR;
  }
  if (rc == AFM_PLANT_RESET) {
    /* MuJoCo met a NaN, an infinity or a huge value and reset the state: stop, as
     * afmsim.Plant does, rather than go on from the reset */
    logf_(p, AFM_ERROR, "the simulation became unstable near t = %.17g s (MuJoCo reset it)",
          afm_model_time(p));
    p->initialized = -1;
    return AFM_ERROR;
  }
  p->nstep += n;
  if (rc == AFM_PLANT_DIVERGED) {
    /* no step returns with an output that is not finite (a state restored with absurd
     * values can make one so while the stepping itself stays finite) */
    logf_(p, AFM_ERROR, "the simulation diverged at t = %.17g s: %s = %g", afm_model_time(p),
          afm_var_name(VR_STAGE_Z + (unsigned)which), p->row[1 + which]);
    p->initialized = -1;
    return AFM_ERROR;
  }
  return AFM_OK;
}

int afm_model_step(afm_model* p, double t, double h) {
  if (p->initialized != 1) {
    logf_(p, AFM_ERROR, "the plant is not initialized (or a previous error stopped it)");
    return AFM_ERROR;
  }
  if (!(h > 0) || !isfinite(h)) {
    logf_(p, AFM_ERROR, "communication step %g s must be > 0", h);
    return AFM_ERROR;
  }
  double now = afm_model_time(p);
  double tol = 1e-6 * p->timestep;  /* absorbs importers' rounding of t and h */
  if (!(fabs(t - now) <= tol + 1e-12 * fabs(now))) {
    logf_(p, AFM_ERROR, "step starts at t = %.12g s, but the plant is at t = %.12g s", t, now);
    return AFM_ERROR;
  }
  double steps = h / p->timestep;
  long long n = llround(steps);
  if (n < 1 || fabs(steps - (double)n) * p->timestep > tol) {
    logf_(p, AFM_ERROR,
          "communication step %.17g s is not a whole multiple of the MuJoCo timestep %g s", h,
          p->timestep);
    return AFM_ERROR;
  }
  step_args a = {n};
  return guard(p, do_step, &a);
}

int afm_model_failed(const afm_model* p) { return p->initialized == -1; }

int afm_model_reset(afm_model* p) {
  free_sim(p);
  p->cur = p->defaults;
  p->initialized = 0;
  p->preloaded = 0;
  p->nstep = 0;
  return AFM_OK;
}

/* ---------------------------------------------------------------- state */

#define STATE_MAGIC 0x41464d53504c4e54ull  /* "AFMSPLNT" */

typedef struct {
  uint64_t magic;
  uint64_t nstate;
  long long nstep;
  double start_time;
  double in[4];
  double drive_applied;
} state_header;

size_t afm_model_state_size(afm_model* p) {
  if (p->initialized == 0) {
    /* before initialization: the plant the parameters set so far make, at rest */
    free_sim(p);
    if (guard(p, build, NULL) == AFM_OK && guard(p, hold, NULL) == AFM_OK) {
      p->initialized = 1;
      p->preloaded = 1;
    } else {
      free_sim(p);
    }
  }
  /* after an error stopped it, the plant built at initialization is still there */
  if (p->initialized == 0 || !p->m || !p->d) return 0;
  return sizeof(state_header) + sizeof(double) * (size_t)p->nstate;
}

int afm_model_save(afm_model* p, void* buffer, size_t size) {
  if (p->initialized != 1 || size != afm_model_state_size(p)) {
    logf_(p, AFM_ERROR, "no state to save (the plant is not initialized, or an error "
          "stopped it)");
    return AFM_ERROR;
  }
  state_header h = {STATE_MAGIC, (uint64_t)p->nstate, p->nstep, p->start_time,
                    {p->cur.in[0], p->cur.in[1], p->cur.in[2], p->cur.in[3]},
                    p->drive_applied};
  double* st = (double*)malloc(sizeof(double) * (size_t)p->nstate);
  if (!st) return AFM_ERROR;
  mj_getState(p->m, p->d, st, mjSTATE_INTEGRATION);
  memcpy(buffer, &h, sizeof(h));
  memcpy((char*)buffer + sizeof(h), st, sizeof(double) * (size_t)p->nstate);
  free(st);
  return AFM_OK;
}

static int do_load(afm_model* p, void* arg) {
  const char* buffer = (const char*)arg;
  const size_t n = sizeof(double) * (size_t)p->nstate;
  double* st = (double*)malloc(2 * n);
  if (!st) return AFM_ERROR;
  double* before = st + p->nstate;
  memcpy(st, buffer + sizeof(state_header), n);
  /* after an error the data may have been left mid-computation (a MuJoCo error jumps
   * out of it): cleared first; the restored state then sets all that a step reads */
  if (p->initialized == -1) mj_resetData(p->m, p->d);
  mj_getState(p->m, p->d, before, mjSTATE_INTEGRATION);
  mj_setState(p->m, p->d, st, mjSTATE_INTEGRATION);
  char why[256];
  if (afmsim_check_state(p->m, p->d, why, (int)sizeof(why))) {
    mj_setState(p->m, p->d, before, mjSTATE_INTEGRATION);  /* the plant keeps its state */
    free(st);
    logf_(p, AFM_ERROR, "the state is not one this plant can run from: %s", why);
    return AFM_ERROR;
  }
  free(st);
  mj_forward(p->m, p->d);
  return AFM_OK;
}

int afm_model_load(afm_model* p, const void* buffer, size_t size) {
  state_header h;
  const int before_init = p->initialized == 0;
  if (before_init) afm_model_state_size(p);  /* builds the plant of these parameters */
  /* after an error stopped the plant (initialized -1) its model and data are still
   * there: a state retrieved before may be restored (FMI's restore after an Error) */
  if (!p->m || !p->d || p->initialized == 0) {
    logf_(p, AFM_ERROR, "cannot restore a state: the plant could not be built with these "
          "parameters");
    return AFM_ERROR;
  }
  if (size < sizeof(h)) {
    logf_(p, AFM_ERROR, "cannot restore a state: %zu bytes is shorter than a state's "
          "header (%zu)", size, sizeof(h));
    return AFM_ERROR;
  }
  memcpy(&h, buffer, sizeof(h));
  if (h.magic != STATE_MAGIC || h.nstate != (uint64_t)p->nstate ||
      size != sizeof(h) + sizeof(double) * (size_t)p->nstate) {
    logf_(p, AFM_ERROR, "the state (%zu bytes) is not an afmsim plant state of this model "
                        "(%zu bytes expected)", size,
          sizeof(h) + sizeof(double) * (size_t)p->nstate);
    return AFM_ERROR;
  }
  for (int a = 0; a < 3; a++) {
    if (!(h.in[a] >= p->lo[a] && h.in[a] <= p->hi[a])) {
      logf_(p, AFM_ERROR, "the state's %s command %g m is beyond its travel", kAxes[a], h.in[a]);
      return AFM_ERROR;
    }
  }
  if (!(isfinite(h.start_time) && isfinite(h.drive_applied) && h.drive_applied >= 0 &&
        isfinite(h.in[3]) && h.in[3] >= 0 && h.nstep >= 0)) {
    logf_(p, AFM_ERROR, "the state is not one this plant can run from: its start time, step "
          "count or drive is not finite and >= 0");
    return AFM_ERROR;
  }
  if (guard(p, do_load, (void*)buffer) != AFM_OK) return AFM_ERROR;
  if (before_init || p->preloaded) p->preloaded = 2;  /* initialization keeps it */
  p->nstep = h.nstep;
  p->start_time = h.start_time;
  memcpy(p->cur.in, h.in, sizeof(h.in));
  p->drive_applied = h.drive_applied;
  p->initialized = 1;
  return AFM_OK;
}
