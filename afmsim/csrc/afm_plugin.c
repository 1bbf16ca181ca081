/* afmsim: MuJoCo engine plugin "afmsim.probe": the tapping-mode probe.
 *
 * Thin callbacks over afm_physics.c. One instance is the cantilever, the
 * tip-sample interaction, the dither drive and the measurement electronics.
 *
 * mode="fast" (default): the cantilever's modes live in plugin_state and are
 *   integrated in `advance` by many exact-propagator RK4 sub-steps per MuJoCo
 *   step, while MuJoCo steps only the slow stage and scanner joints; the
 *   step-averaged tip-sample force acts on the sample body during the next step.
 * mode="reference": the first mode is the MuJoCo slide joint `cantilever_joint`
 *   stepped by MuJoCo (RK4); `compute` applies the drive and the tip-sample force
 *   to it and the reaction to the sample body at every stage evaluation.
 *
 * State is changed only in `advance`; `compute` is read-only, so any integrator
 * and any number of mj_forward calls give the same trajectory.
 *
 * This file: the callbacks, the kinematics of the tip and the sample, the reference
 * mode, registration and the check of restored states; the rest is in the files
 * that afm_plugin.h lists.
 */
#include "afm_plugin.h"
#include "afm_probe_params.h"

#define AFM_PARAM_ATTRIBUTE(name, ...) #name,
static const char* kAttributes[] = {AFM_PROBE_PARAMS(AFM_PARAM_ATTRIBUTE)};
#undef AFM_PARAM_ATTRIBUTE
#define NATTR ((int)(sizeof(kAttributes) / sizeof(kAttributes[0])))

/* ------------------------------------------------------------------------ */
/* kinematics of slide-only chains, from qpos/qvel (valid inside `advance`; d = NULL: at qpos0) */

static void chain_point(const mjModel* m, const mjData* d, int body, const mjtNum local[3],
                        const mjtNum lquat[4], mjtNum pos[3], mjtNum* zdot, mjtNum quat[4]) {
  int chain[64], n = 0;
  for (int b = body; b > 0 && n < 64; b = m->body_parentid[b]) chain[n++] = b;
  mjtNum p[3] = {0, 0, 0}, q[4] = {1, 0, 0, 0}, v = 0, tmp[3], tq[4];
  for (int i = n - 1; i >= 0; i--) {
    int b = chain[i];
    mju_rotVecQuat(tmp, m->body_pos + 3 * b, q);
    mju_addTo3(p, tmp);
    mju_mulQuat(tq, q, m->body_quat + 4 * b);
    mju_copy4(q, tq);
    for (int j = m->body_jntadr[b]; d && j < m->body_jntadr[b] + m->body_jntnum[b]; j++) {
      mjtNum axis[3];
      mju_rotVecQuat(axis, m->jnt_axis + 3 * j, q);
      int qa = m->jnt_qposadr[j];
      mju_addToScl3(p, axis, d->qpos[qa] - m->qpos0[qa]);
      v += axis[2] * d->qvel[m->jnt_dofadr[j]];
    }
  }
  mju_rotVecQuat(tmp, local, q);
  mju_add3(pos, p, tmp);
  if (zdot) *zdot = v;
  if (quat) mju_mulQuat(quat, q, lquat);
}


void afm_probe_geometry(const mjModel* m, const mjData* d, const afm_data* a,
                        afm_geometry* g) {
  chain_point(m, d, a->tip_body, m->site_pos + 3 * a->site, m->site_quat + 4 * a->site, g->tip,
              &g->tip_zdot, NULL);
  mjtNum gpos[3], gquat[4], rel[3], local[3], inv[4];
  chain_point(m, d, a->sample_body, m->geom_pos + 3 * a->geom, m->geom_quat + 4 * a->geom, gpos,
              &g->surface_zdot, gquat);
  mju_sub3(rel, g->tip, gpos);
  mju_negQuat(inv, gquat);
  mju_rotVecQuat(local, rel, inv);
  const afm_instrument* in = &a->inst;
  if (in->geo_on) {  /* the sample drifts under the tip */
    local[0] -= in->drift_x * d->time;
    local[1] -= in->drift_y * d->time;
  }
  const int h = a->hfield;
  afm_hfield hf = {m->hfield_data + m->hfield_adr[h], m->hfield_nrow[h], m->hfield_ncol[h],
                   m->hfield_size[4 * h], m->hfield_size[4 * h + 1], m->hfield_size[4 * h + 2],
                   a->block_max, a->block};
  double hz = a->tip_shape == AFM_TIP_CONE
                  ? afm_dilated_height_cone(&hf, local[0], local[1], a->force.radius,
                                            a->cone_half_angle)
                  : afm_dilated_height(&hf, local[0], local[1], a->force.radius);
  /* the heightfield frame's z axis is vertical (checked at init) */
  g->surface = gpos[2] + hz;
  if (in->geo_on)  /* tilt, bow, coupling, z drift, floor vibration */
    g->surface += afm_instrument_height(in, d->time, local[0], local[1],
                                        gpos[0] - in->origin_x, gpos[1] - in->origin_y);
  g->sample_point[0] = g->tip[0];
  g->sample_point[1] = g->tip[1];
  g->sample_point[2] = g->surface;
}

/* ------------------------------------------------------------------------ */
/* callbacks                                                                 */

static void afm_reset(const mjModel* m, mjtNum* state, void* pdata, int inst) {
  (void)m; (void)inst;
  const afm_data* a = (const afm_data*)pdata;
  int n = a->pend_adr + a->pend_n;
  memset(state, 0, sizeof(mjtNum) * n);
  mjtNum* s = state + a->nscalar_adr;
  s[S_BURST_DT] = a->timestep / a->ncoarse;
  s[S_DRIVE_F] = a->k1 * a->free_amplitude / a->q1;  /* A = F Q / k at resonance */
  s[S_DRIVE_W] = 2.0 * M_PI * a->drive_frequency;
  s[S_ACC_FMAX] = AFM_NO_FMAX;
  s[S_ACC_GMIN] = AFM_NO_GMIN;
  s[S_LAT_GMIN] = AFM_NO_GMIN;
}

static int afm_init(const mjModel* m, mjData* d, int inst) {
  afm_data* a = (afm_data*)malloc(sizeof(afm_data));
  if (!a) return -1;
  if (afm_probe_parse(m, inst, a)) {
    afm_cycle_table_release(a->cycles);
    free(a);
    return -1;
  }
  /* heightfield frame must have a vertical z axis (slide joints do not turn it) */
  mjtNum gq[4], zax[3], ez[3] = {0, 0, 1}, pos[3];
  /* with the joints at qpos0 (d = NULL: d->qpos is not yet set when MuJoCo makes the data) */
  chain_point(m, NULL, a->sample_body, m->geom_pos + 3 * a->geom, m->geom_quat + 4 * a->geom,
              pos, NULL, gq);
  mju_rotVecQuat(zax, ez, gq);
  a->inst.origin_x = pos[0];  /* the scanner at rest: its bow and coupling are 0 there */
  a->inst.origin_y = pos[1];
  if (fabs(zax[2] - 1.0) > 1e-9) {
    mju_warning("afmsim.probe: the sample heightfield must lie flat (z axis vertical)");
    free(a);
    return -1;
  }
  if (a->tip_shape == AFM_TIP_CONE) {
    /* block maxima of the heightfield as it is now (the sample is fixed for the run) */
    const int h = a->hfield;
    afm_hfield hf = {m->hfield_data + m->hfield_adr[h], m->hfield_nrow[h], m->hfield_ncol[h],
                     m->hfield_size[4 * h], m->hfield_size[4 * h + 1], m->hfield_size[4 * h + 2],
                     NULL, 0};
    int nbr, nbc;
    a->block = 16;
    afm_hfield_nblocks(&hf, a->block, &nbr, &nbc);
    a->nblock = nbr * nbc;
    a->block_max = (float*)malloc(sizeof(float) * (size_t)a->nblock);
    if (!a->block_max) { afm_cycle_table_release(a->cycles); free(a); return -1; }
    afm_hfield_block_max(&hf, a->block, a->block_max);
    for (int i = 0; i < a->nblock; i++) {
      if (!(a->block_max[i] <= 1.0f)) {
        mju_warning("afmsim.probe: heightfield data must lie in [0, 1] (MuJoCo's normalisation)");
        free(a->block_max);
        afm_cycle_table_release(a->cycles);
        free(a);
        return -1;
      }
    }
  }
  d->plugin_data[inst] = (uintptr_t)a;
  afm_reset(m, d->plugin_state + m->plugin_stateadr[inst], a, inst);
  return 0;
}

static void afm_destroy(mjData* d, int inst) {
  afm_data* a = (afm_data*)d->plugin_data[inst];
  if (a) {
    free(a->block_max);
    afm_cycle_table_release(a->cycles);
  }
  free(a);
  d->plugin_data[inst] = 0;
}

static void afm_copy(mjData* dest, const mjModel* m, const mjData* src, int inst) {
  (void)m;
  afm_copy_data(dest, src, inst, sizeof(afm_data));
  afm_data* a = (afm_data*)dest->plugin_data[inst];
  if (a && a->block_max) {  /* its own copy of the block maxima */
    float* b = (float*)malloc(sizeof(float) * (size_t)a->nblock);
    if (b) memcpy(b, a->block_max, sizeof(float) * (size_t)a->nblock);
    a->block_max = b;
    if (!b) a->block = 0;  /* falls back to the global bound */
  }
  if (a) afm_cycle_table_retain(a->cycles);  /* the table is shared, counted */
}

/* add a vertical force fz on `body` to qfrc_passive: for a slide-only chain the
 * generalized force on each joint is fz times the world z component of its axis */
static void apply_vertical(const mjModel* m, mjData* d, int body, mjtNum fz) {
  if (fz == 0.0) return;
  mjtNum q[4], tq[4], axis[3];
  int chain[64], n = 0;
  for (int b = body; b > 0 && n < 64; b = m->body_parentid[b]) chain[n++] = b;
  mju_copy4(q, (mjtNum[4]){1, 0, 0, 0});
  for (int i = n - 1; i >= 0; i--) {
    int b = chain[i];
    mju_mulQuat(tq, q, m->body_quat + 4 * b);
    mju_copy4(q, tq);
    for (int j = m->body_jntadr[b]; j < m->body_jntadr[b] + m->body_jntnum[b]; j++) {
      mju_rotVecQuat(axis, m->jnt_axis + 3 * j, q);
      d->qfrc_passive[m->jnt_dofadr[j]] += fz * axis[2];
    }
  }
}

static void afm_compute(const mjModel* m, mjData* d, int inst, int capability) {
  const afm_data* a = (const afm_data*)d->plugin_data[inst];
  const mjtNum* s = d->plugin_state + m->plugin_stateadr[inst] + a->nscalar_adr;
  if (capability & mjPLUGIN_PASSIVE) {
    if (!a->reference) {
      apply_vertical(m, d, a->sample_body, -s[S_FAVG]);
    } else {
      afm_geometry g;
      afm_probe_geometry(m, d, a, &g);
      double gap = g.tip[2] - g.surface;
      double rate = g.tip_zdot - g.surface_zdot;
      double f = afm_force(&a->force, gap, rate, (int)s[S_JKR]);
      double theta = s[S_THETA] + s[S_DRIVE_W] * (d->time - s[S_REF_T0]);
      d->qfrc_passive[a->cant_dof] += s[S_DRIVE_F] * cos(theta) + s[S_REF_NOISE];
      apply_vertical(m, d, a->tip_body, f);
      apply_vertical(m, d, a->sample_body, -f);
    }
  }
  if ((capability & mjPLUGIN_SENSOR) && a->sensor_adr >= 0)
    afm_probe_outputs(a, s, d->sensordata + a->sensor_adr);
}

void afm_probe_outputs(const afm_data* a, const mjtNum* s, mjtNum* out) {
  out[OUT_LOCKIN_AMPLITUDE] = s[S_LI_AMP];
  out[OUT_LOCKIN_PHASE] = s[S_LI_PHASE];
  out[OUT_RMS_AMPLITUDE] = s[S_RMS_AMP];
  out[OUT_DEFLECTION] = s[S_Z];
  out[OUT_TIP_VELOCITY] = s[S_ZDOT];
  out[OUT_GAP] = s[S_GAP];
  out[OUT_FORCE] = s[S_F];
  out[OUT_MEAN_FORCE] = s[S_LAT_FMEAN];
  out[OUT_PEAK_FORCE] = s[S_LAT_FMAX];
  out[OUT_MIN_GAP] = s[S_LAT_GMIN];
  double ind = afm_indentation(&a->force, s[S_LAT_GMIN]);
  out[OUT_PEAK_INDENTATION] = ind > 0.0 ? ind : 0.0;
  out[OUT_DISSIPATED_ENERGY] = s[S_LAT_EDIS];
  out[OUT_SURFACE_HEIGHT] = s[S_SURF];
}

/* demodulator outputs from the last section of each cascade */
void afm_probe_demodulator_outputs(const afm_data* a, mjtNum* st) {
  const mjtNum* li = st + a->li_adr;
  double x = li[a->lockin_order - 1], y = li[2 * a->lockin_order - 1];
  double r = st[a->rms_adr + a->rms_order - 1];
  mjtNum* s = st + a->nscalar_adr;
  /* z = A cos(theta + phi): X = A cos(phi), Y = -A sin(phi) */
  s[S_LI_AMP] = 2.0 * sqrt(x * x + y * y);
  s[S_LI_PHASE] = atan2(-y, x);
  s[S_RMS_AMP] = sqrt(2.0 * (r > 0.0 ? r : 0.0));
  if (a->inst.adc_on) {  /* both amplitudes as the ADC reads them */
    s[S_LI_AMP] = afm_adc(&a->inst, s[S_LI_AMP]);
    s[S_RMS_AMP] = afm_adc(&a->inst, s[S_RMS_AMP]);
  }
}

void afm_probe_servo_tick(const afm_data* a, mjtNum* s) {
  s[S_STEP] += 1.0;
  if ((int)s[S_STEP] < a->steps_per_servo) return;
  const double period = a->steps_per_servo * a->timestep;
  s[S_LAT_FMEAN] = s[S_ACC_IMPULSE] / period;
  s[S_LAT_FMAX] = s[S_ACC_FMAX];
  s[S_LAT_GMIN] = s[S_ACC_GMIN];
  double cycles = s[S_DRIVE_W] / (2.0 * M_PI) * period;
  s[S_LAT_EDIS] = s[S_ACC_DIS] / cycles;
  s[S_STEP] = 0.0;
  s[S_ACC_IMPULSE] = 0.0;
  s[S_ACC_DIS] = 0.0;
  s[S_ACC_FMAX] = AFM_NO_FMAX;
  s[S_ACC_GMIN] = AFM_NO_GMIN;
}

static void advance_reference(const mjModel* m, mjData* d, const afm_data* a, mjtNum* st) {
  mjtNum* s = st + a->nscalar_adr;
  const double dt = a->timestep;
  afm_geometry g;
  afm_probe_geometry(m, d, a, &g);
  double z = d->qpos[a->cant_qpos] - m->qpos_spring[a->cant_qpos];
  double zdot = d->qvel[a->cant_dof];
  double gap = g.tip[2] - g.surface, rate = g.tip_zdot - g.surface_zdot;
  int jkr = (int)s[S_JKR];
  double f = afm_force(&a->force, gap, rate, jkr);
  if (!s[S_VALID]) { s[S_F] = f; s[S_GAP] = gap; s[S_RATE] = rate; s[S_VALID] = 1.0; }
  /* trapezoidal quadrature over the step */
  s[S_ACC_IMPULSE] += 0.5 * (s[S_F] + f) * dt;
  s[S_ACC_DIS] += 0.5 * (afm_dissipated_power(&a->force, s[S_GAP], s[S_RATE]) +
                         afm_dissipated_power(&a->force, gap, rate)) * dt;
  if (f > s[S_ACC_FMAX]) s[S_ACC_FMAX] = f;
  if (gap < s[S_ACC_GMIN]) s[S_ACC_GMIN] = gap;
  if (a->force.model == AFM_FORCE_JKR) {
    s[S_JKR] = afm_jkr_update_contact(&a->force, gap, jkr);
    if (jkr && !s[S_JKR]) s[S_ACC_DIS] += a->jkr_loop;  /* pull-off closes the loop */
  }

  double th = fmod(s[S_THETA] + s[S_DRIVE_W] * dt, 2.0 * M_PI);
  s[S_THETA] = th;
  s[S_REF_T0] = d->time;
  afm_demod dm;
  demod_load(a, st, &dm);
  demodulate(a, &dm, z, cos(th), sin(th));
  demod_store(a, st, &dm);
  if (a->temperature > 0.0) {
    uint64_t ctr = (uint64_t)s[S_NOISE_CTR];
    s[S_REF_NOISE] = a->noise_sigma[0] * afm_normal(a->seed, ctr++);
    s[S_NOISE_CTR] = (double)ctr;
  }
  s[S_Z] = z;
  s[S_ZDOT] = zdot;
  s[S_SURF] = g.surface;
  s[S_GAP] = gap;
  s[S_RATE] = rate;
  s[S_F] = f;
  s[S_SURF_PREV] = g.surface;
  afm_probe_demodulator_outputs(a, st);
  afm_probe_servo_tick(a, s);
}

static void afm_advance(const mjModel* m, mjData* d, int inst) { afm_probe_step(m, d, inst); }

void afm_probe_step(const mjModel* m, mjData* d, int inst) {
  const afm_data* a = (const afm_data*)d->plugin_data[inst];
  mjtNum* st = d->plugin_state + m->plugin_stateadr[inst];
  if (m->opt.timestep != a->timestep) {
    mju_error("afmsim.probe: timestep changed from %g s to %g s after init; rebuild the data",
              a->timestep, m->opt.timestep);
    return;
  }
  if (a->reference) advance_reference(m, d, a, st);
  else if (a->averaged) afm_probe_advance_averaged(m, d, a, st);
  else afm_probe_advance_fast(m, d, a, st);
}

mjPLUGIN_LIB_INIT(afmsim_probe) {
  mjpPlugin p;
  mjp_defaultPlugin(&p);
  p.name = "afmsim.probe";
  p.capabilityflags = mjPLUGIN_PASSIVE | mjPLUGIN_SENSOR;
  p.nattribute = NATTR;
  p.attributes = kAttributes;
  p.needstage = mjSTAGE_POS;
  p.nstate = afm_probe_nstate;
  p.nsensordata = afm_probe_nsensordata;
  p.init = afm_init;
  p.destroy = afm_destroy;
  p.copy = afm_copy;
  p.reset = afm_reset;
  p.compute = afm_compute;
  p.advance = afm_advance;
  mjp_registerPlugin(&p);

  afm_servo_register();
}

/* State layout for hosts (Python, FMU): the index of a named scalar slot after the
 * 2 * nmodes modal coordinates (AFM_PROBE_SLOTS' names), or -1. The lock-in cascades
 * (2 x lockin_order) and the RMS cascade (rms_order) follow the S_NSCALAR scalars. */
int afmsim_probe_slot(const char* name) {
#define AFM_SLOT_NAME(slot, slot_name) slot_name,
  static const char* const names[] = {AFM_PROBE_SLOTS(AFM_SLOT_NAME)};
#undef AFM_SLOT_NAME
  for (int i = 0; i <= S_NSCALAR; i++) if (!strcmp(names[i], name)) return i;
  return -1;
}

int afmsim_probe_nsensor(void) { return AFM_NSENSOR; }

void afm_probe_write_outputs(const mjModel* m, mjData* d, int inst) {
  const afm_data* a = (const afm_data*)d->plugin_data[inst];
  const mjtNum* s = d->plugin_state + m->plugin_stateadr[inst] + a->nscalar_adr;
  if (a->sensor_adr >= 0) afm_probe_outputs(a, s, d->sensordata + a->sensor_adr);
}

/* For hosts, before they read the burst ring: the averaged tick's pending burst written
 * into it (afm_averaged_probe.c). */
void afmsim_probe_burst_flush(const mjModel* m, mjData* d) {
  int slot = -1;
  mjp_getPlugin("afmsim.probe", &slot);
  for (int i = 0; i < m->nplugin; i++)
    if (m->plugin[i] == slot && d->plugin_data[i])
      afm_probe_burst_flush((const afm_data*)d->plugin_data[i],
                            d->plugin_state + m->plugin_stateadr[i]);
}

/* The parameter table (afm_probe_params.h) for hosts: row i, or NULL past its end. */
const afm_probe_param_row* afmsim_probe_param(int i) {
  static const afm_probe_param_row rows[] = {AFM_PROBE_PARAMS(AFM_PARAM_ROW)};
  return (i >= 0 && i < (int)(sizeof(rows) / sizeof(rows[0]))) ? &rows[i] : NULL;
}

/* ------------------------------------------------------------------------ */
/* restored states                                                           */

/* The demodulators' stages are low-passes of unit DC gain (each a convex combination of
 * its input and its past), so the lock-in's never exceed the largest |deflection| they
 * were fed, the RMS cascade's lie between 0 and the largest squared deflection, and the
 * burst ring holds deflections; their outputs follow: amplitude 2 |(X, Y)| and sqrt(2 R).
 * Beyond AFM_MAX_DEFLECTION none is a cantilever's (and a value like 1e300 would make
 * the amplitude overflow). */
static int check_demodulators(const afm_data* a, const mjtNum* st, char* msg, int n) {
  const double zmax = AFM_MAX_DEFLECTION;
  const mjtNum* s = st + a->nscalar_adr;
  for (int i = a->li_adr; i < a->li_adr + 2 * a->lockin_order; i++)
    if (!(fabs(st[i]) <= zmax))
      return afm_bad_state(msg, n, "probe state: lock-in filter value %d = %g is not finite "
                           "within +-%g m (no cantilever deflects so far)", i, st[i], zmax);
  for (int i = a->rms_adr; i < a->rms_adr + a->rms_order; i++)
    if (!(st[i] >= 0.0 && st[i] <= zmax * zmax))
      return afm_bad_state(msg, n, "probe state: RMS filter value %d = %g is not a mean "
                           "square in [0, %g] m^2", i, st[i], zmax * zmax);
  for (int i = a->burst_adr; i < a->burst_adr + a->burst_n; i++)
    if (!(fabs(st[i]) <= zmax))
      return afm_bad_state(msg, n, "probe state: burst sample %d = %g is not finite within "
                           "+-%g m", i, st[i], zmax);
  if (a->pend_n && afm_probe_burst_check(a, st, msg, n)) return -1;
  for (int i = a->det_adr; i < a->det_adr + a->det_n; i++) {
    const int counter = i == a->det_adr;
    if (counter ? !afm_whole_in(st[i], 0, 9007199254740992.0) : !(fabs(st[i]) <= zmax))
      return afm_bad_state(msg, n, "probe state: detector value %d = %g is not %s", i, st[i],
                           counter ? "a whole number in [0, 2^53]"
                                   : "finite within +-1 m (a detector's noise)");
  }
  if (!(s[S_LI_AMP] >= 0.0 && s[S_LI_AMP] <= 2.0 * sqrt(2.0) * zmax) ||
      !(s[S_RMS_AMP] >= 0.0 && s[S_RMS_AMP] <= sqrt(2.0) * zmax))
    return afm_bad_state(msg, n, "probe state: lockin_amplitude = %g m must be in [0, %g], "
                         "rms_amplitude = %g m in [0, %g]", s[S_LI_AMP],
                         2.0 * sqrt(2.0) * zmax, s[S_RMS_AMP], sqrt(2.0) * zmax);
  return 0;
}

static int check_probe(const afm_data* a, const mjtNum* st, char* msg, int n) {
  const mjtNum* s = st + a->nscalar_adr;
  for (int i = 0; i < a->nscalar_adr; i++)
    if (!isfinite(st[i]))
      return afm_bad_state(msg, n, "modal coordinate %d = %g is not finite", i, st[i]);
  for (int i = 0; i < S_NSCALAR; i++)
    if (!isfinite(s[i]))
      return afm_bad_state(msg, n, "probe state slot %d = %g is not finite", i, s[i]);
  const double max_count = 9007199254740992.0;  /* 2^53: counters stay exact */
  if (!afm_whole_in(s[S_STEP], 0, a->steps_per_servo - 1))
    return afm_bad_state(msg, n, "probe state: step = %g is not a whole number in [0, %d]",
                         s[S_STEP], a->steps_per_servo - 1);
  if (!afm_whole_in(s[S_VALID], 0, 1) || !afm_whole_in(s[S_JKR], 0, 1))
    return afm_bad_state(msg, n,
                         "probe state: the flags valid = %g, jkr_contact = %g must be 0 or 1",
                         s[S_VALID], s[S_JKR]);
  if (!afm_whole_in(s[S_NOISE_CTR], 0, max_count))
    return afm_bad_state(msg, n,
                         "probe state: noise_counter = %g is not a whole number in [0, 2^53]",
                         s[S_NOISE_CTR]);
  if (!afm_whole_in(s[S_BURST_COUNT], 0, max_count))
    return afm_bad_state(msg, n,
                         "probe state: burst_count = %g is not a whole number in [0, 2^53]",
                         s[S_BURST_COUNT]);
  if (!(s[S_BURST_DT] > 0.0) || !(s[S_DRIVE_W] > 0.0) || !(s[S_THETA] >= 0.0) ||
      !(s[S_THETA] < 2.0 * M_PI + 1e-9))
    return afm_bad_state(msg, n,
                         "probe state: burst_dt = %g s and drive_omega = %g rad/s must be > 0, "
                         "theta = %g rad in [0, 2 pi)", s[S_BURST_DT], s[S_DRIVE_W], s[S_THETA]);
  if (!afm_whole_in(s[S_CPH_ON], 0, 1) || !(s[S_CPH_TON] <= 0.0) ||
      !(s[S_CPH_TGRID] <= 0.0) || !(s[S_CPH_HK] >= 0.0) || !(s[S_CPH_HK] <= a->cant.h) ||
      (s[S_CPH_ON] == 1.0 && !(s[S_CPH_HK] > 0.0)))
    return afm_bad_state(msg, n,
                         "probe state: contact_on = %g must be 0 or 1, contact_onset = %g s "
                         "and contact_grid = %g s <= 0, contact_piece = %g s in [0, %g] (> 0 "
                         "in contact)", s[S_CPH_ON], s[S_CPH_TON], s[S_CPH_TGRID], s[S_CPH_HK],
                         a->cant.h);
  if (!afm_whole_in(s[S_AVG_FULL], 0, max_count) ||
      !afm_whole_in(s[S_AVG_HOLD], 0, AFM_AVG_HOLD_STEPS) || !afm_whole_in(s[S_AVG_LAST], 0, 1) ||
      !afm_whole_in(s[S_AVG_SPLIT], 0, AFM_AVG_MAX_SPLIT))
    return afm_bad_state(msg, n, "probe state: full_steps = %g must be a whole number in "
                         "[0, 2^53], full_hold = %g in [0, %d], full_last = %g 0 or 1, "
                         "tick_split = %g in [0, %d]", s[S_AVG_FULL], s[S_AVG_HOLD],
                         AFM_AVG_HOLD_STEPS, s[S_AVG_LAST], s[S_AVG_SPLIT], AFM_AVG_MAX_SPLIT);
  return check_demodulators(a, st, msg, n);
}

/* 0 if every afmsim plugin state in d is one its instance can run from (finite where it
 * must be, counters and indices whole numbers within their ranges), else -1 with a
 * message in msg. Hosts call it after restoring a state, before stepping. */
int afmsim_check_state(const mjModel* m, const mjData* d, char* msg, int n) {
  int probe_slot = -1, servo_slot = -1;
  mjp_getPlugin("afmsim.probe", &probe_slot);
  mjp_getPlugin("afmsim.stage_servo", &servo_slot);
  for (int i = 0; i < m->nplugin; i++) {
    const mjtNum* st = d->plugin_state + m->plugin_stateadr[i];
    if (!d->plugin_data[i]) continue;
    if (m->plugin[i] == probe_slot) {
      if (check_probe((const afm_data*)d->plugin_data[i], st, msg, n)) return -1;
    } else if (m->plugin[i] == servo_slot) {
      const void* sv = (const void*)d->plugin_data[i];
      if (afm_servo_check_state(sv, st, m->plugin_statenum[i], msg, n)) return -1;
    }
  }
  for (int i = 0; i < m->nq; i++)
    if (!isfinite(d->qpos[i]))
      return afm_bad_state(msg, n, "qpos[%d] = %g is not finite", i, d->qpos[i]);
  for (int i = 0; i < m->nv; i++)
    if (!isfinite(d->qvel[i]))
      return afm_bad_state(msg, n, "qvel[%d] = %g is not finite", i, d->qvel[i]);
  for (int i = 0; i < m->na; i++)
    if (!isfinite(d->act[i]))
      return afm_bad_state(msg, n, "act[%d] = %g is not finite", i, d->act[i]);
  for (int i = 0; i < m->nv; i++)
    if (!isfinite(d->qacc_warmstart[i]) || !isfinite(d->qfrc_applied[i]))
      return afm_bad_state(msg, n, "qacc_warmstart[%d] = %g or qfrc_applied[%d] = %g is not finite",
                           i, d->qacc_warmstart[i], i, d->qfrc_applied[i]);
  for (int i = 0; i < 6 * m->nbody; i++)
    if (!isfinite(d->xfrc_applied[i]))
      return afm_bad_state(msg, n, "xfrc_applied[%d] = %g is not finite", i, d->xfrc_applied[i]);
  for (int i = 0; i < m->nu; i++)
    if (!isfinite(d->ctrl[i]))
      return afm_bad_state(msg, n, "ctrl[%d] = %g is not finite", i, d->ctrl[i]);
  for (int i = 0; i < m->nuserdata; i++)
    if (isnan(d->userdata[i])) return afm_bad_state(msg, n, "userdata[%d] is NaN", i);
  if (!isfinite(d->time)) return afm_bad_state(msg, n, "time = %g is not finite", d->time);
  return 0;
}
