/* afmsim: the averaged tick's stage (see afm_plant.h, afm_stage_map): MuJoCo's step of
 * the stage and scanner without MuJoCo. The joints are a linear system (slide joints with
 * springs and dampers, forces linear in the commands, Euler's step), so one step of
 * theirs is an affine map, taken off mj_step itself by finite differences; the z servo
 * steps by its own code (afm_servo.c), its nonlinear parts and noise included. The two
 * in MuJoCo's order make the averaged probe's tick cost no MuJoCo step. Checked against
 * mj_step over a few ticks of moving commands when the layout is built; where it misses,
 * the plant keeps MuJoCo's steps. */
#include <math.h>
#include <string.h>

#include "afm_plant.h"
#include "afm_plugin.h"

/* the check's bound on the map's error over its ticks, relative to how far each value
 * moved */
#define MAP_CHECK_TOL 1e-8
#define MAP_CHECK_TICKS 8

/* One MuJoCo step of the scratch data d from the joints' state x under the z servo's
 * force fz, scanner commands ux, uy and the probe's force f; the joints' state after it
 * into y. */
static void one_step(const mjModel* m, mjData* d, const afm_plant_layout* p,
                     const double* x, double fz, double ux, double uy, double f, double* y) {
  const afm_stage_map* s = &p->map;
  memcpy(d->qpos, x, sizeof(double) * s->nq);
  memcpy(d->qvel, x + s->nq, sizeof(double) * (s->n - s->nq));
  d->plugin_state[m->plugin_stateadr[s->servo] + s->force] = fz;
  d->ctrl[p->act[AFM_AXIS_X]] = ux;
  d->ctrl[p->act[AFM_AXIS_Y]] = uy;
  d->plugin_state[p->probe_scalars + S_FAVG] = f;
  mj_step(m, d);
  memcpy(y, d->qpos, sizeof(double) * s->nq);
  memcpy(y + s->nq, d->qvel, sizeof(double) * (s->n - s->nq));
}

/* y = a x (n x n, row-major) */
static void mat_vec(int n, const double* a, const double* x, double* y) {
  for (int i = 0; i < n; i++) {
    double v = 0.0;
    for (int j = 0; j < n; j++) v += a[i * n + j] * x[j];
    y[i] = v;
  }
}

/* The step's map by differences about the state x0 under force f0 (exact up to rounding
 * where the step is affine): a (and where it is nonzero), the input columns and the
 * constant c. */
static void step_map(const mjModel* m, mjData* d, afm_plant_layout* p, const double* x0,
                     double f0) {
  afm_stage_map* s = &p->map;
  const int n = s->n;
  double y0[AFM_MAP_MAXN], y[AFM_MAP_MAXN], x[AFM_MAP_MAXN];
  one_step(m, d, p, x0, f0, 0.0, 0.0, 0.0, y0);
  for (int j = 0; j < n; j++) {
    memcpy(x, x0, sizeof(double) * n);
    /* a step of the state's own size: the map is affine, and a small step would leave
     * the columns to the rounding of the large terms that cancel at rest */
    const double h = fmax(fabs(x0[j]), j < s->nq ? 1e-6 : 1e-3);
    x[j] += h;
    one_step(m, d, p, x, f0, 0.0, 0.0, 0.0, y);
    for (int i = 0; i < n; i++) s->a[i * n + j] = (y[i] - y0[i]) / h;
  }
  const double hz = fmax(fabs(f0), 1.0), hu = 1e-6, hf = 1.0;  /* N, m, N */
  const double in[4][4] = {{f0 + hz, 0, 0, 0}, {f0, hu, 0, 0}, {f0, 0, hu, 0}, {f0, 0, 0, hf}};
  const double hs[4] = {hz, hu, hu, hf};
  double* col[4] = {s->bz, s->bx, s->by, s->bf};
  for (int k = 0; k < 4; k++) {
    one_step(m, d, p, x0, in[k][0], in[k][1], in[k][2], in[k][3], y);
    for (int i = 0; i < n; i++) col[k][i] = (y[i] - y0[i]) / hs[k];
  }
  mat_vec(n, s->a, x0, y);
  for (int i = 0; i < n; i++) s->c[i] = y0[i] - y[i] - s->bz[i] * f0;
  /* the joints are coupled in blocks (each slide joint's qpos and qvel): the steps sum
   * only a's nonzero entries (a sum without its exact zeros is the same double) */
  s->nz = 0;
  for (int i = 0; i < n; i++)
    for (int j = 0; j < n; j++)
      if (s->a[i * n + j] != 0.0) {
        s->nz_row[s->nz] = i;
        s->nz_col[s->nz] = j;
        s->nz_val[s->nz++] = s->a[i * n + j];
      }
}

/* the sensor at sensordata index adr reads joint j's qpos and nothing else */
static int plain_jointpos(const mjModel* m, int adr, int j) {
  for (int i = 0; i < m->nsensor; i++) {
    if (m->sensor_adr[i] != adr) continue;
    return m->sensor_type[i] == mjSENS_JOINTPOS && m->sensor_objid[i] == j &&
           m->sensor_cutoff[i] == 0 && m->jnt_type[j] == mjJNT_SLIDE;
  }
  return 0;
}

/* the values the check compares: the joints' state, then the servo's plugin_state */
static int check_values(const mjModel* m, const mjData* d, const afm_stage_map* s,
                        double* v) {
  const int ns = m->plugin_statenum[s->servo];
  memcpy(v, d->qpos, sizeof(double) * s->nq);
  memcpy(v + s->nq, d->qvel, sizeof(double) * (s->n - s->nq));
  memcpy(v + s->n, d->plugin_state + m->plugin_stateadr[s->servo], sizeof(double) * ns);
  return s->n + ns;
}

/* The largest error of the map against mj_step over MAP_CHECK_TICKS ticks of moving
 * commands from rest at z0, each value's relative to how far it moved from rest (-1
 * where the scratch data runs out). */
static double check_map(const mjModel* m, const afm_plant_layout* p, double z0) {
  mjData* ds = mj_makeData(m);
  mjData* dm = mj_makeData(m);
  double err = -1.0;
  int which;
  if (ds && dm && !afm_plant_hold(m, ds, p, z0, 0.0, 0.0, &which) &&
      !afm_plant_hold(m, dm, p, z0, 0.0, 0.0, &which)) {
    const double f = 1e-8, span = 1e-3 * (p->hi[AFM_AXIS_Z] - p->lo[AFM_AXIS_Z]);
    double v0[AFM_MAP_MAXN + AFM_MAP_KEEP], vs[AFM_MAP_MAXN + AFM_MAP_KEEP],
        vm[AFM_MAP_MAXN + AFM_MAP_KEEP], moved[AFM_MAP_MAXN + AFM_MAP_KEEP] = {0},
        missed[AFM_MAP_MAXN + AFM_MAP_KEEP] = {0};
    const int nv = check_values(m, ds, &p->map, v0);
    for (int t = 0; t < MAP_CHECK_TICKS; t++) {
      const double cmd[AFM_NAXIS] = {z0 + span * sin(1.3 * t + 0.4), 1e-7 * t, -2e-7 * t};
      for (int a = 0; a < AFM_NAXIS; a++)
        ds->ctrl[p->act[a]] = dm->ctrl[p->act[a]] = cmd[a];
      for (int k = 0; k < p->steps_per_tick; k++) {
        ds->plugin_state[p->probe_scalars + S_FAVG] = f;  /* held, as the map holds it */
        mj_step(m, ds);
      }
      dm->plugin_state[p->probe_scalars + S_FAVG] = f;
      afm_stage_map_tick(m, dm, p);
      check_values(m, ds, &p->map, vs);
      check_values(m, dm, &p->map, vm);
      for (int i = 0; i < nv; i++) {
        moved[i] = fmax(moved[i], fabs(vs[i] - v0[i]));
        missed[i] = fmax(missed[i], fabs(vs[i] - vm[i]));
      }
    }
    err = 0.0;
    for (int i = 0; i < nv; i++)
      if (missed[i] > 0.0) err = fmax(err, moved[i] > 0.0 ? missed[i] / moved[i] : INFINITY);
  }
  if (ds) mj_deleteData(ds);
  if (dm) mj_deleteData(dm);
  return err;
}

/* why the model cannot have a map (AFM_MAP_ON where it can) */
static int map_fits(const mjModel* m, afm_plant_layout* p) {
  afm_stage_map* s = &p->map;
  const int act = p->act[AFM_AXIS_Z];
  s->servo = afm_servo_instance(m, act);
  if (s->servo < 0 || m->actuator_trntype[act] != mjTRN_JOINT ||
      m->actuator_trnid[2 * act] != p->jnt[AFM_AXIS_Z])
    return AFM_MAP_NO_SERVO;
  s->gear = m->actuator_gear[6 * act];
  s->nq = m->nq;
  s->n = m->nq + m->nv;
  if (s->n > AFM_MAP_MAXN || m->nq != m->nv || m->na ||
      m->plugin_statenum[s->servo] > AFM_MAP_KEEP)
    return AFM_MAP_SIZE;
  for (int a = 0; a < AFM_NAXIS; a++)
    if (!plain_jointpos(m, p->meas[a], p->jnt[a])) return AFM_MAP_SENSORS;
  if (!plain_jointpos(m, p->meas[AFM_MEAS_TRUE_Z], p->jnt[AFM_AXIS_Z])) return AFM_MAP_SENSORS;
  return AFM_MAP_ON;
}

void afm_stage_map_build(const mjModel* m, afm_plant_layout* p) {
  afm_stage_map* s = &p->map;
  memset(s, 0, sizeof(*s));
  s->why = map_fits(m, p);
  if (s->why != AFM_MAP_ON) return;
  mjData* d = mj_makeData(m);
  const double z0 = 0.5 * (p->lo[AFM_AXIS_Z] + p->hi[AFM_AXIS_Z]);
  int which;
  s->why = AFM_MAP_MEMORY;
  if (d && !afm_plant_hold(m, d, p, z0, 0.0, 0.0, &which)) {
    double x0[AFM_MAP_MAXN];
    memcpy(x0, d->qpos, sizeof(double) * s->nq);
    memcpy(x0 + s->nq, d->qvel, sizeof(double) * (s->n - s->nq));
    s->force = afm_servo_force_slot(d, s->servo);
    step_map(m, d, p, x0, d->plugin_state[m->plugin_stateadr[s->servo] + s->force]);
    s->why = AFM_MAP_ON;  /* for the check's ticks */
    s->err = check_map(m, p, 0.5 * (z0 + p->hi[AFM_AXIS_Z]));
    if (!(s->err >= 0.0 && s->err <= MAP_CHECK_TOL))
      s->why = s->err < 0.0 ? AFM_MAP_MEMORY : AFM_MAP_CHECK;
  }
  if (d) mj_deleteData(d);
}

void afm_stage_map_tick(const mjModel* m, mjData* d, const afm_plant_layout* p) {
  afm_stage_map_steps(m, d, p, p->steps_per_tick);
}

void afm_stage_map_steps(const mjModel* m, mjData* d, const afm_plant_layout* p, int nstep) {
  const afm_stage_map* s = &p->map;
  const int n = s->n, act = p->act[AFM_AXIS_Z];
  const int zq = m->jnt_qposadr[p->jnt[AFM_AXIS_Z]];
  const mjtNum* force = d->plugin_state + m->plugin_stateadr[s->servo] + s->force;
  double x[AFM_MAP_MAXN], y[AFM_MAP_MAXN], in[AFM_MAP_MAXN];
  memcpy(x, d->qpos, sizeof(double) * s->nq);
  memcpy(x + s->nq, d->qvel, sizeof(double) * (n - s->nq));
  const double ux = d->ctrl[p->act[AFM_AXIS_X]], uy = d->ctrl[p->act[AFM_AXIS_Y]];
  const double f = d->plugin_state[p->probe_scalars + S_FAVG];
  for (int i = 0; i < n; i++) in[i] = s->bx[i] * ux + s->by[i] * uy + s->bf[i] * f + s->c[i];
  for (int k = 0; k < nstep; k++) {
    /* MuJoCo's order: the force of the servo's state and the length at the step's start
     * move the joints; the servo then steps on that length */
    const double fz = *force;
    d->actuator_length[act] = s->gear * x[zq];
    for (int i = 0; i < n; i++) y[i] = 0.0;
    for (int e = 0; e < s->nz; e++) y[s->nz_row[e]] += s->nz_val[e] * x[s->nz_col[e]];
    for (int i = 0; i < n; i++) x[i] = y[i] + s->bz[i] * fz + in[i];
    afm_servo_step(m, d, s->servo);
    d->time += m->opt.timestep;
  }
  memcpy(d->qpos, x, sizeof(double) * s->nq);
  memcpy(d->qvel, x + s->nq, sizeof(double) * (n - s->nq));
}
