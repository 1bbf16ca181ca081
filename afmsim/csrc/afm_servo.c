/* afmsim: MuJoCo actuator plugin "afmsim.stage_servo" (see below). */
#include "afm_plugin.h"

/* ------------------------------------------------------------------------ */
/* "afmsim.stage_servo": the drive electronics of a closed-loop piezo stage.  */
/*                                                                           */
/* The command reaches the stage's own controller after a latency `delay`;   */
/* a PI acts on the error between it and the stage's position sensor (the    */
/* actuator length), and its output drives the piezo through an amplifier     */
/* with a first-order lag `tau`:                                             */
/*   F' = (kp e + ki integral(e) - F) / tau,  e = r(t - delay) - y.           */
/* State (plugin_state): [integral, F, write index, ring of delayed commands]. */

static const char* kServoAttributes[] = {"kp", "ki", "tau", "delay"};

typedef struct {
  double kp, ki, tau, lag;  /* lag = exp(-timestep / tau) */
  int ndelay, actuator;
} servo_data;

static int servo_parse(const mjModel* m, int inst, servo_data* s) {
  double delay;
  if (afm_cfg_double(m, inst, "kp", 0.0, &s->kp) || afm_cfg_double(m, inst, "ki", 0.0, &s->ki) ||
      afm_cfg_double(m, inst, "tau", 0.0, &s->tau) || afm_cfg_double(m, inst, "delay", 0.0, &delay))
    return -1;
  if (!(s->kp >= 0.0) || !(s->ki >= 0.0)) FAIL("afmsim.stage_servo: kp and ki must be >= 0");
  if (!(s->tau >= 0.0)) FAIL("afmsim.stage_servo: tau must be >= 0");
  double steps = delay / m->opt.timestep;
  s->ndelay = (int)llround(steps);
  if (!(delay >= 0.0) || fabs(steps - s->ndelay) > 1e-6)
    FAIL("afmsim.stage_servo: delay=%g s must be >= 0 and a whole number of timesteps (%g s)",
         delay, m->opt.timestep);
  s->lag = s->tau > 0.0 ? exp(-m->opt.timestep / s->tau) : 0.0;
  s->actuator = -1;
  for (int i = 0; i < m->nu; i++)
    if (m->actuator_plugin[i] == inst) { s->actuator = i; break; }
  if (s->actuator < 0) FAIL("afmsim.stage_servo: no actuator uses this instance");
  return 0;
}

static int servo_nstate(const mjModel* m, int inst) {
  servo_data s;
  if (servo_parse(m, inst, &s)) return 0;
  return 3 + s.ndelay + 1;
}

static void servo_reset(const mjModel* m, mjtNum* state, void* pdata, int inst) {
  const servo_data* s = (const servo_data*)pdata;
  memset(state, 0, sizeof(mjtNum) * (3 + s->ndelay + 1));
  (void)m; (void)inst;
}

static int servo_init(const mjModel* m, mjData* d, int inst) {
  servo_data* s = (servo_data*)malloc(sizeof(servo_data));
  if (!s) return -1;
  if (servo_parse(m, inst, s)) { free(s); return -1; }
  d->plugin_data[inst] = (uintptr_t)s;
  servo_reset(m, d->plugin_state + m->plugin_stateadr[inst], s, inst);
  return 0;
}

static void servo_destroy(mjData* d, int inst) {
  free((void*)d->plugin_data[inst]);
  d->plugin_data[inst] = 0;
}

static void servo_copy(mjData* dest, const mjModel* m, const mjData* src, int inst) {
  (void)m;
  afm_copy_data(dest, src, inst, sizeof(servo_data));
}

static void servo_compute(const mjModel* m, mjData* d, int inst, int capability) {
  if (!(capability & mjPLUGIN_ACTUATOR)) return;
  const servo_data* s = (const servo_data*)d->plugin_data[inst];
  d->actuator_force[s->actuator] = d->plugin_state[m->plugin_stateadr[inst] + 1];
}

static void servo_advance(const mjModel* m, mjData* d, int inst) {
  const servo_data* s = (const servo_data*)d->plugin_data[inst];
  mjtNum* st = d->plugin_state + m->plugin_stateadr[inst];
  const int nring = s->ndelay + 1;
  int w = (int)st[2];
  double u = d->ctrl[s->actuator];
  if (m->actuator_ctrllimited[s->actuator]) {
    const mjtNum* r = m->actuator_ctrlrange + 2 * s->actuator;
    u = u < r[0] ? r[0] : (u > r[1] ? r[1] : u);
  }
  st[3 + w] = u;                                   /* newest command */
  double r_delayed = st[3 + (w + 1) % nring];      /* the one ndelay steps old */
  double e = r_delayed - d->actuator_length[s->actuator];
  st[0] += e * m->opt.timestep;
  double target = s->kp * e + s->ki * st[0];
  st[1] = s->lag * st[1] + (1.0 - s->lag) * target; /* exact first-order lag, held input */
  st[2] = (double)((w + 1) % nring);
}

void afm_servo_hold(const mjModel* m, mjData* d, int inst, double force, double z) {
  const servo_data* s = (const servo_data*)d->plugin_data[inst];
  mjtNum* st = d->plugin_state + m->plugin_stateadr[inst];
  st[0] = s->ki > 0 ? force / s->ki : 0.0;  /* the integral that gives force */
  st[1] = force;                             /* the amplifier settled on it */
  st[2] = 0.0;
  for (int i = 0; i < s->ndelay + 1; i++) st[3 + i] = z;  /* the latency line full of z */
}

void afm_servo_register(void) {
  mjpPlugin q;
  mjp_defaultPlugin(&q);
  q.name = "afmsim.stage_servo";
  q.capabilityflags = mjPLUGIN_ACTUATOR;
  q.nattribute = (int)(sizeof(kServoAttributes) / sizeof(kServoAttributes[0]));
  q.attributes = kServoAttributes;
  q.nstate = servo_nstate;
  q.init = servo_init;
  q.destroy = servo_destroy;
  q.copy = servo_copy;
  q.reset = servo_reset;
  q.compute = servo_compute;
  q.advance = servo_advance;
  mjp_registerPlugin(&q);
}

int afm_servo_check_state(const void* data, const mjtNum* st, int nstate, char* msg, int n) {
  const servo_data* sv = (const servo_data*)data;
  for (int i = 0; i < nstate; i++)
    if (!isfinite(st[i]))
      return afm_bad_state(msg, n, "stage servo state %d = %g is not finite", i, st[i]);
  if (!afm_whole_in(st[2], 0, sv->ndelay))
    return afm_bad_state(msg, n,
                         "stage servo state: the ring index %g is not a whole number in [0, %d]",
                         st[2], sv->ndelay);
  return 0;
}
