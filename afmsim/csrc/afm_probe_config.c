/* afmsim: the probe plugin's MJCF attributes, checked and turned into its constants
 * (afm_data): force law, cantilever modes and their propagators, step rule,
 * demodulators, noise, and the addresses of its state. */
#include "afm_plugin.h"
#include "afm_probe_params.h"

#include <ctype.h>


int afm_cfg_double(const mjModel* m, int inst, const char* key, double dflt, double* out) {
  const char* s = mj_getPluginConfig(m, inst, key);
  if (!s || !s[0]) { *out = dflt; return 0; }
  char* end;
  double v = strtod(s, &end);
  while (*end == ' ') end++;
  if (end == s || *end) {
    mju_warning("afmsim.probe: config %s='%s' is not a number", key, s);
    return -1;
  }
  *out = v;
  return 0;
}

static int cfg_list(const mjModel* m, int inst, const char* key, double* out, int nmax) {
  const char* s = mj_getPluginConfig(m, inst, key);
  int n = 0;
  if (!s) return 0;
  while (*s && n < nmax) {
    char* end;
    double v = strtod(s, &end);
    if (end == s) break;
    out[n++] = v;
    s = end;
  }
  return n;
}

static const char* cfg_string(const mjModel* m, int inst, const char* key, const char* dflt) {
  const char* s = mj_getPluginConfig(m, inst, key);
  return (s && s[0]) ? s : dflt;
}

static int cfg_nmodes(const mjModel* m, int inst) {
  double v;
  if (afm_cfg_double(m, inst, "nmodes", 1, &v)) return -1;
  return (int)v;
}

static int cfg_order(const mjModel* m, int inst, const char* key) {
  double v;
  if (afm_cfg_double(m, inst, key, 3, &v)) return -1;
  return (int)v;
}

static int layout(const mjModel* m, int inst, afm_data* a) {
  int nm = cfg_nmodes(m, inst), lo = cfg_order(m, inst, "lockin_order"),
      ro = cfg_order(m, inst, "rms_order");
  if (nm < 1 || nm > AFM_MAX_MODES || lo < 1 || lo > AFM_MAX_LP_ORDER || ro < 1 ||
      ro > AFM_MAX_LP_ORDER)
    return -1;
  a->xadr = 0;
  a->nscalar_adr = 2 * nm;
  a->li_adr = a->nscalar_adr + S_NSCALAR;
  a->rms_adr = a->li_adr + 2 * lo;
  double nb;
  if (afm_cfg_double(m, inst, "burst_samples", 0, &nb) || nb < 0 || nb > 1e7) return -1;
  a->burst_n = (int)nb;
  a->burst_adr = a->rms_adr + ro;
  double dens, corner;
  if (afm_cfg_double(m, inst, "detector_noise_density", 0, &dens) ||
      afm_cfg_double(m, inst, "detector_noise_corner", 0, &corner))
    return -1;
  a->det_adr = a->burst_adr + a->burst_n;
  a->det_n = afm_detector_state_size(dens, corner);
  /* the averaged steps' burst, written when read (afm_averaged_probe.c) */
  a->pend_adr = a->det_adr + a->det_n;
  const int averaged = !strcmp(cfg_string(m, inst, "fidelity", "full"), "averaged");
  a->pend_n = averaged && a->burst_n ? AFM_BURST_PEND_N : 0;
  return a->pend_adr + a->pend_n;
}

int afm_probe_nstate(const mjModel* m, int inst) {
  afm_data a;
  int n = layout(m, inst, &a);
  return n < 0 ? 0 : n;
}

int afm_probe_nsensordata(const mjModel* m, int inst, int sensor_id) {
  (void)m; (void)inst; (void)sensor_id;
  return AFM_NSENSOR;
}

static int check_slide_chain(const mjModel* m, int body, const char* what) {
  for (int b = body; b > 0; b = m->body_parentid[b]) {
    if (m->body_mocapid[b] >= 0) FAIL("afmsim.probe: %s: mocap bodies are not supported", what);
    for (int j = 0; j < m->body_jntnum[b]; j++) {
      if (m->jnt_type[m->body_jntadr[b] + j] != mjJNT_SLIDE)
        FAIL("afmsim.probe: %s must be carried by slide joints only", what);
    }
  }
  return 0;
}

/* ------------------------------------------------------------------------ */
/* the table's range checks                                                  */

/* whether v is outside row r's limits; then the relation it must meet and the limit */
static int out_of_range(const afm_probe_param_row* r, double v, const char** op,
                        double* limit) {
  if (r->lower_open ? !(v > r->lower) : !(v >= r->lower)) {
    *op = r->lower_open ? ">" : ">=";
    *limit = r->lower;
    return 1;
  }
  if (r->upper_open ? !(v < r->upper) : !(v <= r->upper)) {
    *op = r->upper_open ? "<" : "<=";
    *limit = r->upper;
    return 1;
  }
  return 0;
}

static int check_value(const char* plugin, const afm_probe_param_row* r, double v) {
  const char* op;
  double limit;
  if (!isfinite(v)) FAIL("%s: %s=%g is not finite", plugin, r->name, v);
  if (r->kind == AFM_PARAM_INTEGER && v != floor(v))
    FAIL("%s: %s=%g is not a whole number", plugin, r->name, v);
  if (out_of_range(r, v, &op, &limit))
    FAIL("%s: %s=%g must be %s %g", plugin, r->name, v, op, limit);
  return 0;
}

/* every list item the MJCF gives, against the row's limits */
static int check_list(const char* plugin, const afm_probe_param_row* r, const char* s) {
  while (*s) {
    char* end;
    double v = strtod(s, &end);
    if (end == s) FAIL("%s: %s='%s' is not a list of numbers", plugin, r->name, s);
    if (check_value(plugin, r, v)) return -1;
    for (s = end; isspace((unsigned char)*s); s++) {}
  }
  return 0;
}

/* The simple range checks, table-driven: each number the MJCF gives (the plugins'
 * fallbacks meet them by construction); the checks across fields are by hand. */
int afm_check_table(const mjModel* m, int inst, const afm_probe_param_row* (*row)(int),
                    const char* plugin) {
  const afm_probe_param_row* r;
  for (int i = 0; (r = row(i)) != NULL; i++) {
    const char* s = mj_getPluginConfig(m, inst, r->name);
    if (!s || !s[0] || r->kind == AFM_PARAM_CHOICE || r->kind == AFM_PARAM_NAME) continue;
    double v;
    if (r->kind == AFM_PARAM_LIST ? check_list(plugin, r, s)
                                  : afm_cfg_double(m, inst, r->name, 0.0, &v) ||
                                        check_value(plugin, r, v))
      return -1;
  }
  return 0;
}

/* ------------------------------------------------------------------------ */
/* the parse, in its stages                                                  */

static int parse_choices(const mjModel* m, int inst, afm_data* a) {
  const char* mode = cfg_string(m, inst, "mode", "fast");
  if (!strcmp(mode, "fast")) a->reference = 0;
  else if (!strcmp(mode, "reference")) a->reference = 1;
  else FAIL("afmsim.probe: mode='%s' is not one of fast, reference", mode);

  const char* fid = cfg_string(m, inst, "fidelity", "full");
  if (!strcmp(fid, "full")) a->averaged = 0;
  else if (!strcmp(fid, "averaged")) a->averaged = 1;
  else FAIL("afmsim.probe: fidelity='%s' is not one of full, averaged", fid);

  const char* integ = cfg_string(m, inst, "integrator", "contact");
  if (!strcmp(integ, "contact")) a->step_rule = AFM_RULE_CONTACT;
  else if (!strcmp(integ, "rk4-fixed")) a->step_rule = AFM_RULE_FIXED;
  else FAIL("afmsim.probe: integrator='%s' is not one of contact, rk4-fixed", integ);

  const char* fm = cfg_string(m, inst, "force_model", "dmt");
  if (!strcmp(fm, "dmt")) a->force.model = AFM_FORCE_DMT;
  else if (!strcmp(fm, "hertz")) a->force.model = AFM_FORCE_HERTZ;
  else if (!strcmp(fm, "lj")) a->force.model = AFM_FORCE_LJ;
  else if (!strcmp(fm, "jkr")) a->force.model = AFM_FORCE_JKR;
  else FAIL("afmsim.probe: force_model='%s' is not one of dmt, hertz, lj, jkr", fm);

  const char* ts = cfg_string(m, inst, "tip_shape", "sphere");
  if (!strcmp(ts, "sphere")) a->tip_shape = AFM_TIP_SPHERE;
  else if (!strcmp(ts, "cone")) a->tip_shape = AFM_TIP_CONE;
  else FAIL("afmsim.probe: tip_shape='%s' is not one of sphere, cone", ts);
  return 0;
}

/* the scalar numbers, with the plugin's fallbacks where the MJCF leaves a key out */
static int parse_numbers(const mjModel* m, int inst, afm_data* a) {
  double et, nt, es, ns, seed, lo, ro, cr;
  int err = 0;
  err |= afm_cfg_double(m, inst, "tip_radius", 7e-9, &a->force.radius);
  err |= afm_cfg_double(m, inst, "cone_half_angle", 0.3490658503988659, &a->cone_half_angle);
  err |= afm_cfg_double(m, inst, "tip_youngs_modulus", 130e9, &et);
  err |= afm_cfg_double(m, inst, "tip_poisson_ratio", 0.28, &nt);
  err |= afm_cfg_double(m, inst, "sample_youngs_modulus", 70e9, &es);
  err |= afm_cfg_double(m, inst, "sample_poisson_ratio", 0.17, &ns);
  err |= afm_cfg_double(m, inst, "hamaker", 1e-19, &a->force.hamaker);
  err |= afm_cfg_double(m, inst, "a0", 0.165e-9, &a->force.a0);
  err |= afm_cfg_double(m, inst, "viscosity", 0.0, &a->force.viscosity);
  err |= afm_cfg_double(m, inst, "f0", 350e3, &a->f0);
  err |= afm_cfg_double(m, inst, "k", 42.0, &a->k1);
  err |= afm_cfg_double(m, inst, "q", 436.0, &a->q1);
  err |= afm_cfg_double(m, inst, "free_amplitude", 52e-9, &a->free_amplitude);
  err |= afm_cfg_double(m, inst, "drive_frequency", a->f0, &a->drive_frequency);
  err |= afm_cfg_double(m, inst, "lockin_order", 3, &lo);
  err |= afm_cfg_double(m, inst, "lockin_bandwidth", 10e3, &a->lockin_bandwidth);
  err |= afm_cfg_double(m, inst, "rms_order", 3, &ro);
  err |= afm_cfg_double(m, inst, "rms_bandwidth", 10e3, &a->rms_bandwidth);
  err |= afm_cfg_double(m, inst, "temperature", 0.0, &a->temperature);
  err |= afm_cfg_double(m, inst, "seed", 0.0, &seed);
  err |= afm_cfg_double(m, inst, "servo_period", 2e-4, &a->servo_period);
  err |= afm_cfg_double(m, inst, "coarse_ratio", 5, &cr);
  err |= afm_cfg_double(m, inst, "fine_gap", 0.5e-9, &a->fine_gap);
  err |= afm_cfg_double(m, inst, "far_gap", 10e-9, &a->far_gap);
  if (err) return -1;
  a->coarse_ratio = (int)cr;
  a->lockin_order = (int)lo;
  a->rms_order = (int)ro;
  a->seed = (uint64_t)seed;
  a->force.estar = afm_effective_modulus(et, nt, es, ns);
  double w_default = a->force.hamaker / (12.0 * M_PI * a->force.a0 * a->force.a0);
  if (afm_cfg_double(m, inst, "work_of_adhesion", w_default, &a->force.adhesion)) return -1;
  afm_force_prepare(&a->force);
  int jkr = a->force.model == AFM_FORCE_JKR && a->force.radius > 0.0 &&
            a->force.adhesion > 0.0;
  a->jkr_loop = jkr ? afm_jkr_loop_energy(&a->force) : 0.0;
  a->jkr_pulloff_gap = jkr ? -afm_jkr_critical_indentation(&a->force) : 0.0;
  return 0;
}

/* the checks across fields, which the table cannot state */
static int check_cross(const mjModel* m, int inst, const afm_data* a) {
  if (a->force.viscosity > 0.0 && a->force.model != AFM_FORCE_DMT &&
      a->force.model != AFM_FORCE_HERTZ)
    FAIL("afmsim.probe: viscosity (Kelvin-Voigt) applies to dmt or hertz only, not '%s'",
         cfg_string(m, inst, "force_model", "dmt"));
  if (a->force.model == AFM_FORCE_JKR && !(a->force.adhesion > 0.0 && a->force.radius > 0.0))
    FAIL("afmsim.probe: jkr needs work_of_adhesion > 0 and tip_radius > 0");
  if (!(a->far_gap >= a->fine_gap)) FAIL("afmsim.probe: far_gap must be >= fine_gap");
  return 0;
}

/* the cantilever's modes (Euler-Bernoulli clamped-free defaults); fr: their frequency
 * ratios */
static int parse_modes(const mjModel* m, int inst, afm_data* a, double fr[AFM_MAX_MODES]) {
  const int nm = cfg_nmodes(m, inst);
  const double fr0[AFM_MAX_MODES] = {1.0, 6.2669, 17.5475, 34.386};
  double kr[AFM_MAX_MODES] = {1.0, 6.2669 * 6.2669, 17.5475 * 17.5475, 34.386 * 34.386};
  double qs[AFM_MAX_MODES];
  double tmp[AFM_MAX_MODES];
  int n;
  for (int i = 0; i < AFM_MAX_MODES; i++) fr[i] = fr0[i];
  n = cfg_list(m, inst, "mode_frequency_ratios", tmp, AFM_MAX_MODES - 1);
  for (int i = 0; i < n; i++) fr[i + 1] = tmp[i];
  n = cfg_list(m, inst, "mode_stiffness_ratios", tmp, AFM_MAX_MODES - 1);
  for (int i = 0; i < n; i++) kr[i + 1] = tmp[i];
  for (int i = 0; i < AFM_MAX_MODES; i++) qs[i] = a->q1 * fr[i];
  n = cfg_list(m, inst, "mode_q", tmp, AFM_MAX_MODES - 1);
  for (int i = 0; i < n; i++) qs[i + 1] = tmp[i];
  a->drive_ratio[0] = 1.0;
  n = cfg_list(m, inst, "mode_drive_ratios", tmp, AFM_MAX_MODES - 1);
  for (int i = 0; i < n; i++) a->drive_ratio[i + 1] = tmp[i];
  a->cant.nmodes = nm;
  for (int i = 0; i < nm; i++) {
    if (!(fr[i] > 0.0) || !(kr[i] > 0.0) || !(qs[i] > 0.5))
      FAIL("afmsim.probe: mode %d needs frequency and stiffness ratios > 0 and Q > 0.5", i + 1);
    a->cant.omega[i] = 2.0 * M_PI * a->f0 * fr[i];
    a->cant.mass[i] = a->k1 * kr[i] / (a->cant.omega[i] * a->cant.omega[i]);
    a->cant.q[i] = qs[i];
    a->cant.drive[i] = a->drive_ratio[i];
  }
  return 0;
}

/* the model objects the probe names */
static int find_objects(const mjModel* m, int inst, afm_data* a) {
  const char* gname = cfg_string(m, inst, "sample_geom", "sample");
  a->geom = mj_name2id(m, mjOBJ_GEOM, gname);
  if (a->geom < 0) FAIL("afmsim.probe: sample_geom '%s' not found", gname);
  if (m->geom_type[a->geom] != mjGEOM_HFIELD)
    FAIL("afmsim.probe: sample_geom '%s' is not a heightfield", gname);
  a->hfield = m->geom_dataid[a->geom];
  a->sample_body = m->geom_bodyid[a->geom];
  if (check_slide_chain(m, a->sample_body, "the sample")) return -1;
  const char* sname = cfg_string(m, inst, "tip_site", "tip");
  a->site = mj_name2id(m, mjOBJ_SITE, sname);
  if (a->site < 0) FAIL("afmsim.probe: tip_site '%s' not found", sname);
  a->tip_body = m->site_bodyid[a->site];
  if (check_slide_chain(m, a->tip_body, "the tip")) return -1;
  a->cant_dof = a->cant_qpos = -1;
  if (a->reference) {
    if (a->cant.nmodes != 1) FAIL("afmsim.probe: mode=reference supports nmodes=1 only");
    const char* jname = cfg_string(m, inst, "cantilever_joint", "cantilever");
    int j = mj_name2id(m, mjOBJ_JOINT, jname);
    if (j < 0 || m->jnt_type[j] != mjJNT_SLIDE)
      FAIL("afmsim.probe: cantilever_joint '%s' must be a slide joint", jname);
    a->cant_dof = m->jnt_dofadr[j];
    a->cant_qpos = m->jnt_qposadr[j];
  }
  return 0;
}

/* the MuJoCo steps of one servo period */
static int servo_steps(const mjModel* m, afm_data* a) {
  a->timestep = m->opt.timestep;
  double ratio = a->servo_period / a->timestep;
  a->steps_per_servo = (int)llround(ratio);
  if (a->steps_per_servo < 1 || fabs(ratio - a->steps_per_servo) > 1e-6)
    FAIL("afmsim.probe: servo_period=%g s is not a whole number of timesteps (%g s)",
         a->servo_period, a->timestep);
  return 0;
}

/* the fine and coarse sub-steps of one MuJoCo step; spc: the fine sub-steps per cycle, as
 * the step rule uses them */
static int substeps(afm_data* a, const double fr[AFM_MAX_MODES], double* spc_out) {
  const int nm = a->cant.nmodes;
  double spc = *spc_out;
  /* fine sub-steps: spc per cycle of the step frequency, a whole number of coarse steps.
   * rk4-fixed: the highest mode. contact: the tip's motion, whose time scale the contact
   * inherits (its duration is a fraction of the drive period; its stiffness only shifts
   * the modes the force couples): the drive frequency or the fastest driven mode. The
   * undriven modes move only by the tip-sample force, which the Lawson steps integrate
   * against their exact propagators; that the force's own time scale is resolved at spc
   * per drive cycle is what the tests check against rk4-fixed at 400 per highest-mode
   * cycle. */
  double fmax = a->f0 * fr[0];
  for (int i = 0; i < nm; i++) {
    int counts = a->step_rule == AFM_RULE_FIXED || i == 0 || a->drive_ratio[i] != 0.0;
    if (counts && a->f0 * fr[i] > fmax) fmax = a->f0 * fr[i];
  }
  if (a->step_rule == AFM_RULE_CONTACT && a->drive_frequency > fmax) fmax = a->drive_frequency;
  /* The demodulators and the burst sample the deflection once per coarse step. Under
   * the contact rule that step follows the drive, so it is shortened until the highest
   * mode has at least AFM_SAMPLES_PER_MODE_CYCLE samples per cycle (above the Nyquist
   * rate: its motion, which the tip-sample force excites, would fold onto lower
   * frequencies and into the lock-in's input): fewer fine steps per coarse one, and
   * more coarse steps if even one fine step is too long. */
  double fhigh = a->f0 * fr[0];
  for (int i = 0; i < nm; i++) if (a->f0 * fr[i] > fhigh) fhigh = a->f0 * fr[i];
  int cr_ = a->reference ? 1 : a->coarse_ratio;
  double ncoarse_min = 1.0;
  /* JKR with higher modes: its force jumps at snap-in and pull-off and rises steeply in
   * between, which the higher modes follow; measured against rk4-fixed at 400 sub-steps
   * per third-mode cycle, their amplitudes are 3.7 % off at 100 fine steps per drive
   * cycle and 0.02 % at 200: twice the fine steps per coarse step */
  if (!a->reference && a->step_rule == AFM_RULE_CONTACT && a->force.model == AFM_FORCE_JKR &&
      nm > 1) {
    spc *= 2.0;
    cr_ *= 2;
  }
  if (!a->reference && a->step_rule == AFM_RULE_CONTACT) {
    const double per_sample = spc * fmax / (AFM_SAMPLES_PER_MODE_CYCLE * fhigh);
    if (cr_ > per_sample) cr_ = per_sample >= 1.0 ? (int)per_sample : 1;
    ncoarse_min = ceil(AFM_SAMPLES_PER_MODE_CYCLE * fhigh * a->timestep - 1e-9);
  }
  /* a bound that keeps one MuJoCo step finite: at 2e-5 s and 100 sub-steps per cycle it
   * admits modes up to 500 MHz (the fourth mode of a 15 MHz lever) */
  const double max_sub = 1e6;
  double nc = ceil(spc * fmax * a->timestep / cr_ - 1e-9);
  if (nc < ncoarse_min) nc = ncoarse_min;
  const double want = a->reference ? 1.0 : nc * cr_;
  if (!(want <= max_sub))
    FAIL("afmsim.probe: stepping at %g Hz needs %g sub-steps per MuJoCo step of %g s, "
         "more than %g: lower f0, the mode ratios or substeps_per_cycle, or the timestep",
         fmax, want, a->timestep, max_sub);
  if (!(want * a->steps_per_servo <= 2e7))
    FAIL("afmsim.probe: %g sub-steps per servo period of %g s (stepping at %g Hz) are "
         "more than 2e7, seconds for each step of the plant: lower the servo period, f0, the "
         "mode ratios or substeps_per_cycle", want * a->steps_per_servo, a->servo_period, fmax);
  a->ncoarse = a->reference ? 1 : (int)nc;
  if (a->ncoarse < 1) a->ncoarse = 1;
  a->coarse_ratio = cr_;
  a->nsub = a->ncoarse * cr_;
  *spc_out = spc;
  return 0;
}

/* the propagators of each kind of sub-step, the noise and the demodulators */
static int prepare_steps(afm_data* a, double spc) {
  const int nm = a->cant.nmodes, cr_ = a->coarse_ratio;
  double h = a->timestep / a->nsub;
  a->event_h = spc >= 100.0 ? h : h * (spc / 100.0);
  a->cant_c = a->cant;
  if (!a->reference && (afm_cantilever_prepare(&a->cant, h) ||
                        afm_cantilever_prepare(&a->cant_c, h * cr_)))
    FAIL("afmsim.probe: invalid cantilever parameters");
  if (!a->reference) {
    a->cant_2c = a->cant;
    afm_cantilever_prepare(&a->cant_2c, 2.0 * h * cr_);
    a->inv_mass_sum = 0.0;
    for (int i = 0; i < nm; i++) a->inv_mass_sum += 1.0 / a->cant.mass[i];
    for (int l = 1; l <= AFM_LEVELS; l++) {
      a->cant_l[l - 1] = a->cant;
      afm_cantilever_prepare(&a->cant_l[l - 1], h / (double)(1 << l));
    }
    if (a->temperature > 0.0) {  /* exact thermal increments over each kind of step */
      const double kT = AFM_BOLTZMANN * a->temperature;
      afm_cantilever_noise(&a->cant, kT);
      afm_cantilever_noise(&a->cant_c, kT);
      afm_cantilever_noise(&a->cant_2c, kT);
    }
  }
  /* largest acceleration the attraction beyond fine_gap can give any mode */
  a->accel_margin = 0.0;
  if (a->fine_gap > 0.0) {
    for (int i = 0; i < nm; i++) {
      double f = fabs(afm_force(&a->force, a->fine_gap, 0.0, 0)) / a->cant.mass[i];
      if (f > a->accel_margin) a->accel_margin = f;
    }
    a->accel_margin *= nm;
  }
  /* the demodulators sample the deflection once per coarse step */
  h *= cr_;
  a->alpha_lockin = afm_lowpass_alpha(a->lockin_order, a->lockin_bandwidth, h);
  a->alpha_rms = afm_lowpass_alpha(a->rms_order, a->rms_bandwidth, h);
  /* reference: white force noise of one-sided PSD 4 kB T c, held over each MuJoCo step */
  for (int i = 0; i < nm; i++) {
    double c = a->cant.mass[i] * a->cant.omega[i] / a->cant.q[i];
    a->noise_sigma[i] = sqrt(2.0 * AFM_BOLTZMANN * a->temperature * c / (a->timestep / a->nsub));
  }
  return 0;
}

/* the floor vibration's tones: as many frequencies as amplitudes, at most
 * AFM_MAX_TONES, each tone with an amplitude at a frequency > 0 */
static int parse_tones(const mjModel* m, int inst, afm_instrument* in) {
  double amp[AFM_MAX_TONES + 1], freq[AFM_MAX_TONES + 1];
  const int na = cfg_list(m, inst, "floor_vibration_amplitudes", amp, AFM_MAX_TONES + 1);
  const int nf = cfg_list(m, inst, "floor_vibration_frequencies", freq, AFM_MAX_TONES + 1);
  if (na > AFM_MAX_TONES || nf > AFM_MAX_TONES)
    FAIL("afmsim.probe: floor_vibration_amplitudes and _frequencies hold at most %d tones",
         AFM_MAX_TONES);
  in->ntones = 0;
  for (int i = 0; i < na || i < nf; i++) {
    const double ai = i < na ? amp[i] : 0.0;
    if (ai == 0.0) continue;  /* a tone of amplitude 0 is off */
    if (i >= nf || !(freq[i] > 0.0))
      FAIL("afmsim.probe: floor vibration tone %d of amplitude %g m needs a frequency > 0 in "
           "floor_vibration_frequencies", i + 1, ai);
    in->tone_amp[in->ntones] = ai;
    in->tone_omega[in->ntones++] = 2.0 * M_PI * freq[i];
  }
  return 0;
}

/* The instrument's imperfections (afm_instrument.h): the detector at the demodulators'
 * sample step dt (s), the amplitude ADC and the geometry under the tip. */
static int parse_instrument(const mjModel* m, int inst, afm_data* a, double dt) {
  afm_instrument* in = &a->inst;
  double dens, corner, bits, range;
  int err = 0;
  err |= afm_cfg_double(m, inst, "detector_noise_density", 0, &dens);
  err |= afm_cfg_double(m, inst, "detector_noise_corner", 0, &corner);
  err |= afm_cfg_double(m, inst, "amplitude_adc_bits", 0, &bits);
  err |= afm_cfg_double(m, inst, "amplitude_adc_range", 0, &range);
  err |= afm_cfg_double(m, inst, "sample_tilt_x", 0, &in->tilt_x);
  err |= afm_cfg_double(m, inst, "sample_tilt_y", 0, &in->tilt_y);
  err |= afm_cfg_double(m, inst, "scanner_bow", 0, &in->bow);
  err |= afm_cfg_double(m, inst, "xz_coupling", 0, &in->xz);
  err |= afm_cfg_double(m, inst, "drift_x", 0, &in->drift_x);
  err |= afm_cfg_double(m, inst, "drift_y", 0, &in->drift_y);
  err |= afm_cfg_double(m, inst, "drift_z", 0, &in->drift_z);
  if (err || parse_tones(m, inst, in)) return -1;
  const double corner_max = AFM_DET_MAX_CORNER_RATIO / dt;
  if (dens > 0.0 && corner > corner_max)
    FAIL("afmsim.probe: detector_noise_corner=%g Hz must be <= %g Hz, 1/400 of the "
         "demodulators' sample rate (%g Hz)", corner, corner_max, 1.0 / dt);
  afm_detector_design(in, dens, corner, dt, a->seed);
  in->adc_on = bits > 0.0;
  if (in->adc_on && !(range > 0.0))
    FAIL("afmsim.probe: amplitude_adc_bits=%g needs amplitude_adc_range > 0 m", bits);
  in->adc_step = in->adc_on ? range / ldexp(1.0, (int)bits) : 0.0;
  in->adc_top_code = in->adc_on ? ldexp(1.0, (int)bits) - 1.0 : 0.0;
  in->geo_on = in->tilt_x != 0.0 || in->tilt_y != 0.0 || in->bow != 0.0 || in->xz != 0.0 ||
               in->drift_x != 0.0 || in->drift_y != 0.0 || in->drift_z != 0.0 ||
               in->ntones > 0;
  return 0;
}

/* the sensordata address of the instance's sensor, or -1 */
static void find_sensor(const mjModel* m, int inst, afm_data* a) {
  a->sensor_adr = -1;
  for (int i = 0; i < m->nsensor; i++) {
    if (m->sensor_type[i] == mjSENS_PLUGIN && m->sensor_plugin[i] == inst) {
      a->sensor_adr = m->sensor_adr[i];
      break;
    }
  }
}

int afm_probe_parse(const mjModel* m, int inst, afm_data* a) {
  memset(a, 0, sizeof(*a));
  if (afm_check_table(m, inst, afmsim_probe_param, "afmsim.probe")) return -1;
  if (layout(m, inst, a) < 0)
    FAIL("afmsim.probe: nmodes must be 1..%d and filter orders 1..%d", AFM_MAX_MODES,
         AFM_MAX_LP_ORDER);
  double fr[AFM_MAX_MODES], spc;
  if (parse_choices(m, inst, a) || parse_numbers(m, inst, a) || check_cross(m, inst, a) ||
      parse_modes(m, inst, a, fr) || find_objects(m, inst, a) || servo_steps(m, a) ||
      afm_cfg_double(m, inst, "substeps_per_cycle", 100, &spc) || substeps(a, fr, &spc) ||
      prepare_steps(a, spc) ||
      parse_instrument(m, inst, a, a->timestep / a->nsub * a->coarse_ratio))
    return -1;
  if (a->averaged && afm_probe_averaged_prepare(a)) return -1;
  find_sensor(m, inst, a);
  return 0;
}
