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
 */
#include <math.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include <mujoco/mujoco.h>

#include "afm_physics.h"

#ifndef M_PI
#define M_PI 3.14159265358979323846
#endif

#define AFM_BOLTZMANN 1.380649e-23 /* J/K, exact (SI 2019) */

/* sensor layout: one plugin sensor of AFM_NSENSOR values */
enum {
  OUT_LOCKIN_AMPLITUDE = 0, /* m   */
  OUT_LOCKIN_PHASE,         /* rad, of the deflection relative to the drive */
  OUT_RMS_AMPLITUDE,        /* m, sqrt(2) x RMS of the deflection */
  OUT_DEFLECTION,           /* m   */
  OUT_TIP_VELOCITY,         /* m/s */
  OUT_GAP,                  /* m   */
  OUT_FORCE,                /* N   */
  OUT_MEAN_FORCE,           /* N, over the last servo period */
  OUT_PEAK_FORCE,           /* N, over the last servo period */
  OUT_MIN_GAP,              /* m, over the last servo period */
  OUT_PEAK_INDENTATION,     /* m, over the last servo period */
  OUT_DISSIPATED_ENERGY,    /* J per drive cycle, over the last servo period */
  OUT_SURFACE_HEIGHT,       /* m, world z of the tip-dilated surface under the tip */
  AFM_NSENSOR
};

/* scalar state slots, after the 2 * nmodes modal coordinates */
enum {
  S_THETA = 0,  /* drive phase at the current time, rad in [0, 2 pi) */
  S_DRIVE_F,    /* drive force amplitude on mode 1, N (settable at run time) */
  S_DRIVE_W,    /* drive angular frequency, rad/s (settable at run time) */
  S_STEP,       /* MuJoCo steps into the current servo period */
  S_SURF_PREV,  /* surface height at the last advance, m */
  S_VALID,      /* 1 once S_SURF_PREV and S_F are set */
  S_FAVG,       /* fast: mean tip-sample force over the last step, N */
  S_JKR,        /* JKR branch: 1 in contact */
  S_NOISE_CTR,  /* noise counter */
  S_REF_T0,     /* reference: d->time at the last advance */
  S_REF_NOISE,  /* reference: thermal force held over the step, N */
  S_ACC_IMPULSE, S_ACC_FMAX, S_ACC_GMIN, S_ACC_DIS,
  S_LAT_FMEAN, S_LAT_FMAX, S_LAT_GMIN, S_LAT_EDIS,
  S_F, S_GAP, S_Z, S_ZDOT, S_SURF, S_RATE,
  S_LI_AMP, S_LI_PHASE, S_RMS_AMP,
  S_BURST_COUNT, /* deflection samples written to the burst ring so far */
  S_BURST_DT,    /* their spacing, s */
  S_NSCALAR
};

static const char* kAttributes[] = {
  "mode", "force_model", "tip_radius", "tip_shape", "cone_half_angle", "tip_youngs_modulus", "tip_poisson_ratio",
  "sample_youngs_modulus", "sample_poisson_ratio", "hamaker", "a0", "viscosity",
  "work_of_adhesion", "f0", "k", "q", "nmodes", "mode_frequency_ratios",
  "mode_stiffness_ratios", "mode_q", "mode_drive_ratios", "free_amplitude", "drive_frequency",
  "burst_samples", "lockin_order",
  "lockin_bandwidth", "rms_order", "rms_bandwidth", "temperature", "seed", "servo_period",
  "substeps_per_cycle", "coarse_ratio", "fine_gap", "far_gap", "integrator", "sample_geom",
  "tip_site", "cantilever_joint",
};
#define NATTR ((int)(sizeof(kAttributes) / sizeof(kAttributes[0])))

/* contact integrator: a fine step is split down to h / 2^AFM_LEVELS where the contact's
 * stiffness needs it, to pieces of at most AFM_CONTACT_THETA rad of its rate */
#define AFM_LEVELS 12
#define AFM_CONTACT_THETA 0.3
/* contact integrator: an event's time is refined by up to AFM_EVENT_NEWTON Newton
 * steps on the stepped path until the end gap misses the event gap by at most
 * AFM_EVENT_TOL h times the gap's rate (the time to AFM_EVENT_TOL of a step) */
#define AFM_EVENT_NEWTON 3
#define AFM_EVENT_TOL 1e-3
/* contact integrator: the demodulators' samples per cycle of the highest mode, at least */
#define AFM_SAMPLES_PER_MODE_CYCLE 2.5

/* Half and full rotations of the drive phase over a step (cos, sin of w h / 2 and w h). */
typedef struct { double ch, sh, cf, sf; } afm_rotation;

static inline void rotation(double w, double h, afm_rotation* r) {
  r->ch = cos(0.5 * w * h);
  r->sh = sin(0.5 * w * h);
  r->cf = r->ch * r->ch - r->sh * r->sh;
  r->sf = 2.0 * r->sh * r->ch;
}

/* How the fast mode counts its sub-steps (attribute "integrator"). */
typedef enum {
  /* "contact" (default): per cycle of the tip's own motion, the drive or the fastest
   * driven mode; the modes that only the tip-sample force excites (higher eigenmodes)
   * are carried exactly by the propagators, whatever their frequency */
  AFM_RULE_CONTACT = 0,
  /* "rk4-fixed": per cycle of the highest mode, driven or not (the rule before) */
  AFM_RULE_FIXED = 1,
} afm_step_rule;

typedef struct {
  int reference;
  afm_force_params force;
  int tip_shape;           /* afm_tip_shape */
  double cone_half_angle;  /* rad */
  float* block_max;        /* the heightfield's block maxima (afm_hfield.block_max) */
  int block, nblock;
  afm_cantilever cant;    /* fast mode propagators at the fine sub-step */
  afm_cantilever cant_c;  /* ... and at the coarse sub-step (free flight) */
  afm_cantilever cant_2c; /* ... and at two coarse sub-steps (far from the sample) */
  afm_cantilever cant_l[AFM_LEVELS];  /* contact integrator: at h / 2^l, l = 1.. */
  double inv_mass_sum;    /* sum of 1 / m_n, 1/kg */
  int ncoarse, coarse_ratio;
  int step_rule;    /* afm_step_rule */
  double fine_gap, far_gap, accel_margin;
  double jkr_loop;  /* energy lost per JKR contact cycle, J */
  double jkr_pulloff_gap;  /* JKR: the gap at which contact breaks, m (> 0) */
  double k1, q1, f0, free_amplitude, drive_frequency;
  int lockin_order, rms_order;
  double lockin_bandwidth, rms_bandwidth;
  double alpha_lockin, alpha_rms;  /* at the demodulator's sample step */
  double temperature, noise_sigma[AFM_MAX_MODES];
  double drive_ratio[AFM_MAX_MODES];  /* modal drive force relative to mode 1 */
  uint64_t seed;
  int steps_per_servo, nsub;
  double timestep, servo_period;
  int geom, hfield, sample_body, site, tip_body, cant_dof, cant_qpos;
  int sensor_adr;
  int xadr, nscalar_adr, li_adr, rms_adr, burst_adr, burst_n;
} afm_data;

/* ------------------------------------------------------------------------ */
/* configuration                                                             */

static int cfg_double(const mjModel* m, int inst, const char* key, double dflt, double* out) {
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
  if (cfg_double(m, inst, "nmodes", 1, &v)) return -1;
  return (int)v;
}

static int cfg_order(const mjModel* m, int inst, const char* key) {
  double v;
  if (cfg_double(m, inst, key, 3, &v)) return -1;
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
  if (cfg_double(m, inst, "burst_samples", 0, &nb) || nb < 0 || nb > 1e7) return -1;
  a->burst_n = (int)nb;
  a->burst_adr = a->rms_adr + ro;
  return a->burst_adr + a->burst_n;
}

static int afm_nstate(const mjModel* m, int inst) {
  afm_data a;
  int n = layout(m, inst, &a);
  return n < 0 ? 0 : n;
}

static int afm_nsensordata(const mjModel* m, int inst, int sensor_id) {
  (void)m; (void)inst; (void)sensor_id;
  return AFM_NSENSOR;
}

#define FAIL(...) do { mju_warning(__VA_ARGS__); return -1; } while (0)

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

static int parse(const mjModel* m, int inst, afm_data* a) {
  memset(a, 0, sizeof(*a));
  if (layout(m, inst, a) < 0)
    FAIL("afmsim.probe: nmodes must be 1..%d and filter orders 1..%d", AFM_MAX_MODES,
         AFM_MAX_LP_ORDER);

  const char* mode = cfg_string(m, inst, "mode", "fast");
  if (!strcmp(mode, "fast")) a->reference = 0;
  else if (!strcmp(mode, "reference")) a->reference = 1;
  else FAIL("afmsim.probe: mode='%s' is not one of fast, reference", mode);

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

  double et, nt, es, ns, seed, nmodes, lo, ro, spc;
  int err = 0;
  err |= cfg_double(m, inst, "tip_radius", 7e-9, &a->force.radius);
  err |= cfg_double(m, inst, "cone_half_angle", 0.3490658503988659, &a->cone_half_angle);
  err |= cfg_double(m, inst, "tip_youngs_modulus", 130e9, &et);
  err |= cfg_double(m, inst, "tip_poisson_ratio", 0.28, &nt);
  err |= cfg_double(m, inst, "sample_youngs_modulus", 70e9, &es);
  err |= cfg_double(m, inst, "sample_poisson_ratio", 0.17, &ns);
  err |= cfg_double(m, inst, "hamaker", 1e-19, &a->force.hamaker);
  err |= cfg_double(m, inst, "a0", 0.165e-9, &a->force.a0);
  err |= cfg_double(m, inst, "viscosity", 0.0, &a->force.viscosity);
  err |= cfg_double(m, inst, "f0", 350e3, &a->f0);
  err |= cfg_double(m, inst, "k", 42.0, &a->k1);
  err |= cfg_double(m, inst, "q", 436.0, &a->q1);
  err |= cfg_double(m, inst, "nmodes", 1, &nmodes);
  err |= cfg_double(m, inst, "free_amplitude", 52e-9, &a->free_amplitude);
  err |= cfg_double(m, inst, "drive_frequency", a->f0, &a->drive_frequency);
  err |= cfg_double(m, inst, "lockin_order", 3, &lo);
  err |= cfg_double(m, inst, "lockin_bandwidth", 10e3, &a->lockin_bandwidth);
  err |= cfg_double(m, inst, "rms_order", 3, &ro);
  err |= cfg_double(m, inst, "rms_bandwidth", 10e3, &a->rms_bandwidth);
  err |= cfg_double(m, inst, "temperature", 0.0, &a->temperature);
  err |= cfg_double(m, inst, "seed", 0.0, &seed);
  err |= cfg_double(m, inst, "servo_period", 2e-4, &a->servo_period);
  err |= cfg_double(m, inst, "substeps_per_cycle", 100, &spc);
  double cr;
  err |= cfg_double(m, inst, "coarse_ratio", 5, &cr);
  err |= cfg_double(m, inst, "fine_gap", 0.5e-9, &a->fine_gap);
  err |= cfg_double(m, inst, "far_gap", 10e-9, &a->far_gap);
  a->coarse_ratio = (cr >= 1.0 && cr <= 1e6) ? (int)cr : 0;  /* 0: refused below */
  if (err) return -1;
  a->lockin_order = (int)lo;
  a->rms_order = (int)ro;
  a->seed = (uint64_t)seed;
  a->force.estar = afm_effective_modulus(et, nt, es, ns);
  double w_default = a->force.hamaker / (12.0 * M_PI * a->force.a0 * a->force.a0);
  if (cfg_double(m, inst, "work_of_adhesion", w_default, &a->force.adhesion)) return -1;
  afm_force_prepare(&a->force);
  a->jkr_loop = (a->force.model == AFM_FORCE_JKR && a->force.radius > 0.0 &&
                 a->force.adhesion > 0.0) ? afm_jkr_loop_energy(&a->force) : 0.0;
  a->jkr_pulloff_gap = (a->force.model == AFM_FORCE_JKR && a->force.radius > 0.0 &&
                        a->force.adhesion > 0.0) ? -afm_jkr_critical_indentation(&a->force) : 0.0;

  if (!(a->force.radius >= 0.0)) FAIL("afmsim.probe: tip_radius=%g must be >= 0", a->force.radius);
  if (a->tip_shape == AFM_TIP_CONE && !(a->cone_half_angle > 0.0 && a->cone_half_angle < 0.5 * M_PI))
    FAIL("afmsim.probe: cone_half_angle=%g rad must be in (0, pi/2)", a->cone_half_angle);
  if (!(et > 0.0) || !(es > 0.0)) FAIL("afmsim.probe: Young's moduli must be > 0");
  if (!(nt > -1.0 && nt < 0.5) || !(ns > -1.0 && ns < 0.5))
    FAIL("afmsim.probe: Poisson ratios must be in (-1, 0.5)");
  if (!(a->force.hamaker >= 0.0)) FAIL("afmsim.probe: hamaker=%g must be >= 0", a->force.hamaker);
  if (!(a->force.a0 > 0.0)) FAIL("afmsim.probe: a0=%g must be > 0", a->force.a0);
  if (!(a->force.viscosity >= 0.0)) FAIL("afmsim.probe: viscosity must be >= 0");
  if (a->force.viscosity > 0.0 && a->force.model != AFM_FORCE_DMT &&
      a->force.model != AFM_FORCE_HERTZ)
    FAIL("afmsim.probe: viscosity (Kelvin-Voigt) applies to dmt or hertz only, not '%s'", fm);
  if (a->force.model == AFM_FORCE_JKR && !(a->force.adhesion > 0.0 && a->force.radius > 0.0))
    FAIL("afmsim.probe: jkr needs work_of_adhesion > 0 and tip_radius > 0");
  if (!(a->f0 > 0.0)) FAIL("afmsim.probe: f0=%g must be > 0", a->f0);
  if (!(a->k1 > 0.0)) FAIL("afmsim.probe: k=%g must be > 0", a->k1);
  if (!(a->q1 > 0.5)) FAIL("afmsim.probe: q=%g must be > 0.5 (underdamped)", a->q1);
  if (!(a->free_amplitude >= 0.0)) FAIL("afmsim.probe: free_amplitude must be >= 0");
  if (!(a->drive_frequency > 0.0)) FAIL("afmsim.probe: drive_frequency must be > 0");
  if (!(a->lockin_bandwidth > 0.0) || !(a->rms_bandwidth > 0.0))
    FAIL("afmsim.probe: demodulator bandwidths must be > 0");
  if (!(a->temperature >= 0.0)) FAIL("afmsim.probe: temperature must be >= 0");
  if (!(spc >= 8.0)) FAIL("afmsim.probe: substeps_per_cycle=%g must be >= 8", spc);
  if (a->coarse_ratio < 1 || cr != a->coarse_ratio)
    FAIL("afmsim.probe: coarse_ratio=%g must be a whole number in [1, 1e6]", cr);
  if (!(a->fine_gap >= 0.0)) FAIL("afmsim.probe: fine_gap must be >= 0");
  if (!(a->far_gap >= a->fine_gap)) FAIL("afmsim.probe: far_gap must be >= fine_gap");

  /* modes: Euler-Bernoulli clamped-free defaults */
  const int nm = (int)nmodes;
  double fr[AFM_MAX_MODES] = {1.0, 6.2669, 17.5475, 34.386};
  double kr[AFM_MAX_MODES] = {1.0, 6.2669 * 6.2669, 17.5475 * 17.5475, 34.386 * 34.386};
  double qs[AFM_MAX_MODES];
  double tmp[AFM_MAX_MODES];
  int n;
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

  /* model objects */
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
    if (nm != 1) FAIL("afmsim.probe: mode=reference supports nmodes=1 only");
    const char* jname = cfg_string(m, inst, "cantilever_joint", "cantilever");
    int j = mj_name2id(m, mjOBJ_JOINT, jname);
    if (j < 0 || m->jnt_type[j] != mjJNT_SLIDE)
      FAIL("afmsim.probe: cantilever_joint '%s' must be a slide joint", jname);
    a->cant_dof = m->jnt_dofadr[j];
    a->cant_qpos = m->jnt_qposadr[j];
  }

  /* timing */
  a->timestep = m->opt.timestep;
  /* one servo period is one call of the host: a bound keeps each call finite (10 Hz is
   * far below any z servo) */
  if (!(a->servo_period > 0.0 && a->servo_period <= 0.1))
    FAIL("afmsim.probe: servo_period=%g s must be in (0, 0.1] s", a->servo_period);
  double ratio = a->servo_period / a->timestep;
  a->steps_per_servo = (int)llround(ratio);
  if (a->steps_per_servo < 1 || fabs(ratio - a->steps_per_servo) > 1e-6)
    FAIL("afmsim.probe: servo_period=%g s is not a whole number of timesteps (%g s)",
         a->servo_period, a->timestep);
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
  double h = a->timestep / a->nsub;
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

  a->sensor_adr = -1;
  for (int i = 0; i < m->nsensor; i++) {
    if (m->sensor_type[i] == mjSENS_PLUGIN && m->sensor_plugin[i] == inst) {
      a->sensor_adr = m->sensor_adr[i];
      break;
    }
  }
  return 0;
}

/* ------------------------------------------------------------------------ */
/* kinematics of slide-only chains, from qpos/qvel (valid inside `advance`)  */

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
    for (int j = m->body_jntadr[b]; j < m->body_jntadr[b] + m->body_jntnum[b]; j++) {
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

typedef struct {
  mjtNum tip[3];    /* world position of the tip apex (at rest in fast mode) */
  mjtNum tip_zdot;  /* its vertical velocity (reference mode) */
  mjtNum surface;   /* world z of the tip-dilated surface under the tip */
  mjtNum surface_zdot;
  mjtNum sample_point[3];
} afm_geometry;

static void geometry(const mjModel* m, const mjData* d, const afm_data* a, afm_geometry* g) {
  chain_point(m, d, a->tip_body, m->site_pos + 3 * a->site, m->site_quat + 4 * a->site, g->tip,
              &g->tip_zdot, NULL);
  mjtNum gpos[3], gquat[4], rel[3], local[3], inv[4];
  chain_point(m, d, a->sample_body, m->geom_pos + 3 * a->geom, m->geom_quat + 4 * a->geom, gpos,
              &g->surface_zdot, gquat);
  mju_sub3(rel, g->tip, gpos);
  mju_negQuat(inv, gquat);
  mju_rotVecQuat(local, rel, inv);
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
  g->sample_point[0] = g->tip[0];
  g->sample_point[1] = g->tip[1];
  g->sample_point[2] = g->surface;
}

/* ------------------------------------------------------------------------ */
/* callbacks                                                                 */

static void afm_reset(const mjModel* m, mjtNum* state, void* pdata, int inst) {
  (void)m; (void)inst;
  const afm_data* a = (const afm_data*)pdata;
  int n = a->burst_adr + a->burst_n;
  memset(state, 0, sizeof(mjtNum) * n);
  mjtNum* s = state + a->nscalar_adr;
  s[S_BURST_DT] = a->timestep / a->ncoarse;
  s[S_DRIVE_F] = a->k1 * a->free_amplitude / a->q1;  /* A = F Q / k at resonance */
  s[S_DRIVE_W] = 2.0 * M_PI * a->drive_frequency;
  s[S_ACC_FMAX] = -INFINITY;
  s[S_ACC_GMIN] = INFINITY;
  s[S_LAT_GMIN] = INFINITY;
}

static int afm_init(const mjModel* m, mjData* d, int inst) {
  afm_data* a = (afm_data*)malloc(sizeof(afm_data));
  if (!a) return -1;
  if (parse(m, inst, a)) { free(a); return -1; }
  /* heightfield frame must have a vertical z axis */
  mjtNum gq[4], zax[3], ez[3] = {0, 0, 1}, pos[3];
  chain_point(m, d, a->sample_body, m->geom_pos + 3 * a->geom, m->geom_quat + 4 * a->geom, pos,
              NULL, gq);
  mju_rotVecQuat(zax, ez, gq);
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
    if (!a->block_max) { free(a); return -1; }
    afm_hfield_block_max(&hf, a->block, a->block_max);
    for (int i = 0; i < a->nblock; i++) {
      if (!(a->block_max[i] <= 1.0f)) {
        mju_warning("afmsim.probe: heightfield data must lie in [0, 1] (MuJoCo's normalisation)");
        free(a->block_max);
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
  if (a) free(a->block_max);
  free(a);
  d->plugin_data[inst] = 0;
}

/* plugin_data holds constants only: a copied mjData gets its own copy */
static void copy_data(mjData* dest, const mjData* src, int inst, size_t size) {
  void* a = malloc(size);
  if (a) memcpy(a, (const void*)src->plugin_data[inst], size);
  dest->plugin_data[inst] = (uintptr_t)a;
}

static void afm_copy(mjData* dest, const mjModel* m, const mjData* src, int inst) {
  (void)m;
  copy_data(dest, src, inst, sizeof(afm_data));
  afm_data* a = (afm_data*)dest->plugin_data[inst];
  if (a && a->block_max) {  /* its own copy of the block maxima */
    float* b = (float*)malloc(sizeof(float) * (size_t)a->nblock);
    if (b) memcpy(b, a->block_max, sizeof(float) * (size_t)a->nblock);
    a->block_max = b;
    if (!b) a->block = 0;  /* falls back to the global bound */
  }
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
      geometry(m, d, a, &g);
      double gap = g.tip[2] - g.surface;
      double rate = g.tip_zdot - g.surface_zdot;
      double f = afm_force(&a->force, gap, rate, (int)s[S_JKR]);
      double theta = s[S_THETA] + s[S_DRIVE_W] * (d->time - s[S_REF_T0]);
      d->qfrc_passive[a->cant_dof] += s[S_DRIVE_F] * cos(theta) + s[S_REF_NOISE];
      apply_vertical(m, d, a->tip_body, f);
      apply_vertical(m, d, a->sample_body, -f);
    }
  }
  if ((capability & mjPLUGIN_SENSOR) && a->sensor_adr >= 0) {
    mjtNum* out = d->sensordata + a->sensor_adr;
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
}

/* demodulators: one sample of the deflection z at drive phase (c, sn) */
/* The demodulators' state, held in locals over one MuJoCo step (in mjData, the
 * compiler must assume every store into it may change the filters' next input). */
typedef struct {
  double li[2 * AFM_MAX_LP_ORDER], rms[AFM_MAX_LP_ORDER];
  double count;  /* burst samples written so far */
  long pos;      /* where the next one goes: count mod the ring's length */
  mjtNum* burst;
} afm_demod;

static void demod_load(const afm_data* a, mjtNum* st, afm_demod* dm) {
  memcpy(dm->li, st + a->li_adr, sizeof(double) * 2 * a->lockin_order);
  memcpy(dm->rms, st + a->rms_adr, sizeof(double) * a->rms_order);
  dm->count = st[a->nscalar_adr + S_BURST_COUNT];
  dm->burst = a->burst_n ? st + a->burst_adr : NULL;
  dm->pos = a->burst_n ? (long)dm->count % a->burst_n : 0;
}

static void demod_store(const afm_data* a, mjtNum* st, const afm_demod* dm) {
  memcpy(st + a->li_adr, dm->li, sizeof(double) * 2 * a->lockin_order);
  memcpy(st + a->rms_adr, dm->rms, sizeof(double) * a->rms_order);
  st[a->nscalar_adr + S_BURST_COUNT] = dm->count;
}

/* one sample of the deflection z at drive phase (c, sn) through the demodulators */
static inline void demodulate(const afm_data* a, afm_demod* dm, double z, double c,
                              double sn) {
  afm_lowpass_step(dm->li, a->lockin_order, a->alpha_lockin, z * c);
  afm_lowpass_step(dm->li + a->lockin_order, a->lockin_order, a->alpha_lockin, z * sn);
  afm_lowpass_step(dm->rms, a->rms_order, a->alpha_rms, z * z);
  if (dm->burst) {  /* the raw deflection, at the demodulators' sample rate */
    dm->burst[dm->pos] = z;
    if (++dm->pos == a->burst_n) dm->pos = 0;
    dm->count += 1.0;
  }
}

/* demodulator outputs from the last section of each cascade */
static void demodulator_outputs(const afm_data* a, mjtNum* st) {
  const mjtNum* li = st + a->li_adr;
  double x = li[a->lockin_order - 1], y = li[2 * a->lockin_order - 1];
  double r = st[a->rms_adr + a->rms_order - 1];
  mjtNum* s = st + a->nscalar_adr;
  /* z = A cos(theta + phi): X = A cos(phi), Y = -A sin(phi) */
  s[S_LI_AMP] = 2.0 * sqrt(x * x + y * y);
  s[S_LI_PHASE] = atan2(-y, x);
  s[S_RMS_AMP] = sqrt(2.0 * (r > 0.0 ? r : 0.0));
}

static void servo_tick(const afm_data* a, mjtNum* s) {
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
  s[S_ACC_FMAX] = -INFINITY;
  s[S_ACC_GMIN] = INFINITY;
}

/* Lower bound of the gap over the next step of length cj->h from modal state x at
 * drive phase (c, sn) and interval time t; (ce, se) is the drive phase at its end.
 * The tip's path without tip-sample force is known exactly (free modes plus the
 * driven steady state); the gap over the step is at least the smaller of its values
 * at the two ends less amax h^2 / 8 (|gap''| <= amax: the free modes' sum w_n^2 A_n,
 * the drive and the largest attraction beyond fine_gap, over the modal masses), less
 * what that attraction can move the tip, accel_margin h^2 / 2. */
static double gap_bound(const afm_data* a, const afm_cantilever* cj, const double* x,
                        const afm_contact* k, const afm_drive_response* dr, double amax0,
                        double t, double c, double sn, double ce, double se) {
  const int nm = a->cant.nmodes;
  const double hj = cj->h;
  double z = 0.0, z_end = 0.0, amax = amax0;
  for (int n = 0; n < nm; n++) {
    double wn = a->cant.omega[n], qn = x[2 * n], vn = x[2 * n + 1];
    const double* e2 = cj->e_full[n];
    double pq = dr->zr[n] * c - dr->zi[n] * sn;
    double pv = -dr->omega * (dr->zr[n] * sn + dr->zi[n] * c);
    z += qn;
    z_end += e2[0] * (qn - pq) + e2[1] * (vn - pv) + dr->zr[n] * ce - dr->zi[n] * se;
    amax += wn * (wn * fabs(qn) + fabs(vn));  /* >= w^2 A, without a sqrt */
  }
  double surf0 = k->surface0 + k->surface_rate * t;
  double gap = k->tip_rest + z - surf0;
  double gap_end = k->tip_rest + z_end - (surf0 + k->surface_rate * hj);
  return (gap < gap_end ? gap : gap_end) - (1.01 * amax / 8.0 + 0.5 * a->accel_margin) * hj * hj;
}

/* the gap (m), its rate (m/s) and its second derivative (m/s^2) at modal state x,
 * interval time t, drive force fd cos(theta), tip-sample force f; e[2] only if acc */
static inline void gap_state(const afm_data* a, const double* x, double t,
                             const afm_contact* k, double fdc, double f, int acc,
                             double e[3]) {
  double z = 0.0, zdot = 0.0;
  for (int n = 0; n < a->cant.nmodes; n++) { z += x[2 * n]; zdot += x[2 * n + 1]; }
  e[0] = k->tip_rest + z - (k->surface0 + k->surface_rate * t);
  e[1] = zdot - k->surface_rate;
  if (!acc) return;
  double dd = 0.0;
  for (int n = 0; n < a->cant.nmodes; n++) {
    const double w = a->cant.omega[n];
    dd += (fdc * a->cant.drive[n] + f) / a->cant.mass[n] - w * w * x[2 * n]
          - w / a->cant.q[n] * x[2 * n + 1];
  }
  e[2] = dd;
}

/* the largest force along the Hermite path of a step in viscous contact (where it is
 * not at the smallest gap): golden-section search on s in (0, 1) */
static double hermite_peak_force(const afm_force_params* p, int jkr, const double e0[3],
                                 const double e1[3], double h) {
  const double phi = 0.6180339887498949;
  double lo = 0.0, hi = 1.0, g, r, dd;
  double s1 = hi - phi * (hi - lo), s2 = lo + phi * (hi - lo);
  afm_hermite5(e0, e1, h, s1, &g, &r, &dd);
  double f1 = afm_force(p, g, r, jkr);
  afm_hermite5(e0, e1, h, s2, &g, &r, &dd);
  double f2 = afm_force(p, g, r, jkr);
  for (int i = 0; i < 40; i++) {  /* the bracket shrinks to 0.618^40 = 4e-9 of the step */
    if (f1 < f2) {
      lo = s1; s1 = s2; f1 = f2; s2 = lo + phi * (hi - lo);
      afm_hermite5(e0, e1, h, s2, &g, &r, &dd);
      f2 = afm_force(p, g, r, jkr);
    } else {
      hi = s2; s2 = s1; f2 = f1; s1 = hi - phi * (hi - lo);
      afm_hermite5(e0, e1, h, s1, &g, &r, &dd);
      f1 = afm_force(p, g, r, jkr);
    }
  }
  return f1 > f2 ? f1 : f2;
}

/* Smallest gap and largest force of a step from modal state x0 at time t0 to x1 at
 * t1 = t0 + h (drive force fd0, fd1 at the ends, tip-sample force f0 at the start),
 * from its stages (fmax_stages, the ends' gaps) and, where the gap has its minimum
 * inside the step, on the quintic Hermite path through the ends' gaps, rates and
 * second derivatives. Without viscosity each force law here is largest at the smallest
 * gap a step reaches (the force rises with indentation, and with distance in the
 * attraction); with it, the largest force on the path is searched for. */
static inline void extrema(const afm_data* a, const afm_contact* k, const double* x0,
                           double t0, double fd0, double f0, const double* x1, double fd1,
                           double h, double fmax_stages, double* fmax, double* gmin) {
  double e0[3], e1[3];
  gap_state(a, x0, t0, k, fd0, f0, 0, e0);
  gap_state(a, x1, t0 + h, k, fd1, 0.0, 0, e1);
  const double lo = e0[0] < e1[0] ? e0[0] : e1[0];
  if (lo < *gmin) *gmin = lo;
  if (fmax_stages > *fmax) *fmax = fmax_stages;
  if (!(e0[1] < 0.0 && e1[1] > 0.0)) return;  /* no minimum of the gap inside */
  const afm_force_params* p = k->force;
  /* Where the gap curves upwards over the step, as at the bottom of a swing, it lies
   * above both tangents at the ends: max(g0 + r0 t, g1 - r1 (h - t)) >= max(g0 - h |r0|,
   * g1 - h r1). A step that cannot come below the smallest gap so far (with a factor 2
   * on that bound) cannot hold the smallest gap, nor, without viscosity, the largest
   * force (which is at the smallest gap); it is not searched. */
  const double floor0 = e0[0] + 2.0 * h * e0[1], floor1 = e1[0] - 2.0 * h * e1[1];
  if (p->viscosity == 0.0 && (floor0 > floor1 ? floor0 : floor1) > *gmin) return;
  const double f1 = afm_force(p, e1[0], e1[1], k->jkr_contact);
  gap_state(a, x0, t0, k, fd0, f0, 1, e0);
  gap_state(a, x1, t0 + h, k, fd1, f1, 1, e1);
  double s, gs = afm_hermite5_min(e0, e1, h, &s);
  if (s < 0.0) return;
  if (gs < *gmin) *gmin = gs;
  const double f = p->viscosity > 0.0 ? hermite_peak_force(p, k->jkr_contact, e0, e1, h)
                                      : afm_force(p, gs, 0.0, k->jkr_contact);
  if (f > *fmax) *fmax = f;
}

/* The gap (m) at which the force law is next not smooth, for the contact integrator:
 * DMT's contact at a0 (a kink: the attraction's slope HR / 3 a0^3 meets none), Hertz's
 * and JKR's at 0 (F ~ delta^3/2), JKR's pull-off on the contact branch (a jump).
 * Returns 0 where there is none (LJ). */
static inline int event_gap(const afm_data* a, int jkr_contact, double* ge) {
  switch (a->force.model) {
    case AFM_FORCE_DMT: *ge = a->force.a0; return 1;
    case AFM_FORCE_HERTZ: *ge = 0.0; return 1;
    case AFM_FORCE_JKR: *ge = jkr_contact ? a->jkr_pulloff_gap : 0.0; return 1;
    default: return 0;
  }
}

/* Whether a gap d0 away from an event gap, moving at rate, can cross it within tau when
 * its path bends by at most bend (twice the curvature's bound times tau^2 / 2). */
static inline int can_cross(double d0, double rate, double tau, double bend) {
  return d0 > 0.0 ? d0 + (rate < 0.0 ? rate * tau : 0.0) - bend <= 0.0
                  : d0 + (rate > 0.0 ? rate * tau : 0.0) + bend >= 0.0;
}

/* Whether the gap, over a step of length h from state x at interval time t (with the
 * force last seen, fnear), can cross the force law's next event gap: where it cannot,
 * the contact integrator's step is rk4-fixed's. */
static inline int event_within(const afm_data* a, const afm_contact* k, const double* x,
                               double t, double h, double amax0, double fnear) {
  double e[3], ge, amax = amax0 + fnear * a->inv_mass_sum;
  if (!event_gap(a, k->jkr_contact, &ge)) return 0;
  gap_state(a, x, t, k, 0.0, 0.0, 0, e);
  for (int n = 0; n < a->cant.nmodes; n++) {
    const double wn = a->cant.omega[n];
    amax += wn * (wn * fabs(x[2 * n]) + fabs(x[2 * n + 1]));
  }
  return can_cross(e[0] - ge, e[1], h, amax * h * h);
}

/* One fine step of the contact integrator, of length h = a->cant.h from interval time t
 * at drive phase (c, sn) (rot: its rotations over h), in pieces:
 * - from the contact's own time scale: a piece is at most theta / w_c, where w_c^2 =
 *   |dF/dd| sum 1/m_n is the rate the interaction's stiffness gives the tip at the
 *   smallest gap the piece can reach on the force-free path (h / 2^l, l <= AFM_LEVELS);
 * - at the force law's kink or jump (event_gap), where the gap's Taylor path from the
 *   piece's start (gap, rate and curvature with the force there) crosses it, so that
 *   no RK4 step straddles it (at fixed steps the error then depends on where the
 *   contact falls between them); JKR changes branch there. Splits closer than h / 64 to
 *   a piece's ends are not made (the error of a kink there is (1/32)^2 of one mid-step);
 *   Newton's method on the stepped path then puts the end on the event gap.
 * The tip-sample force of a soft contact (DMT and Hertz at the defaults: w_c h < 0.2)
 * needs no pieces but those of the events; the stiff repulsion of LJ does. stiff: 0
 * where the caller found w_c h <= theta at the smallest gap the whole interval can
 * reach (then no piece is shortened for it). */
static void located_step(
    const afm_data* a, afm_contact* k, double* x, double t, double c, double sn,
    const afm_rotation* rot, double w, double fd, const afm_drive_response* dr, double amax0,
    int stiff, double* fprev, double* impulse, double* work, double* fmax, double* gmin) {
  const int nm = a->cant.nmodes;
  const double h = a->cant.h;
  double x0[2 * AFM_MAX_MODES], cs[6], rem = h, tt = t;
  afm_substep_out out;
  afm_cantilever local;
  int events = 0;
  double fnear = *fprev;  /* |force| of the last piece, N */
  while (rem > 0.0) {
    double e[3], amax = amax0, ge;
    gap_state(a, x, tt, k, 0.0, 0.0, 0, e);
    for (int n = 0; n < nm; n++) {
      const double wn = a->cant.omega[n];
      amax += wn * (wn * fabs(x[2 * n]) + fabs(x[2 * n + 1]));
    }
    /* the piece from the contact's time scale */
    int level = 0;
    double tau = rem;
    while (stiff) {
      const double low = e[0] - fabs(e[1]) * tau - 0.5 * amax * tau * tau;
      const double wc2 = afm_force_stiffness(&a->force, low, k->jkr_contact) * a->inv_mass_sum;
      if (wc2 * tau * tau <= AFM_CONTACT_THETA * AFM_CONTACT_THETA || level == AFM_LEVELS) break;
      level++;
      tau = h / (double)(1 << level);
      if (tau > rem) tau = rem;
    }
    /* ... and at an event inside it: predicted only where the gap, within the reach of
     * its rate and of twice its curvature's bound (with the force last seen), can cross
     * the event gap; the force at the start is then the step's first stage too */
    int event = 0, have_f = 0;
    double f = 0.0;
    if (events < 4 && event_gap(a, k->jkr_contact, &ge)) {
      if (can_cross(e[0] - ge, e[1], tau, (amax + fnear * a->inv_mass_sum) * tau * tau)) {
        f = afm_force(&a->force, e[0], e[1], k->jkr_contact);
        have_f = 1;
        gap_state(a, x, tt, k, fd * c, f, 1, e);
        const double tc = afm_first_crossing(e[0], e[1], e[2], ge, tau);
        if (a->force.model == AFM_FORCE_JKR && k->jkr_contact && tc > h / 16.0) {
          /* towards JKR's pull-off, where F ~ sqrt(delta - delta_c), halves of the time
           * left to it, down to h / 16 (RK4's error on the root's singularity falls as
           * the last piece's length^3/2) */
          tau = 0.5 * tc;
        } else if (tc > h / 64.0 && tc < tau - h / 64.0) {
          tau = tc;
          event = 1;
          events++;
        }
      }
    }
    if (rem - tau < h / 64.0) tau = rem;  /* no sliver left over */
    const afm_cantilever* cj = &a->cant;
    afm_rotation rp = *rot;
    for (int n = 0; n < 2 * nm; n++) x0[n] = x[n];
    /* an event's piece ends where the step's own path meets the event gap: the Taylor
     * path's time, corrected by Newton's method on the stepped end gap (the force
     * along the piece bends the path: JKR's towards pull-off) */
    for (int iter = 0;; iter++) {
      if (tau != h) {
        if (!event && level > 0 && tau == h / (double)(1 << level)) {
          cj = &a->cant_l[level - 1];
        } else {
          local = a->cant;
          afm_cantilever_prepare(&local, tau);
          cj = &local;
        }
        rotation(w, tau, &rp);
      }
      cs[0] = c; cs[1] = sn;
      cs[2] = c * rp.ch - sn * rp.sh; cs[3] = sn * rp.ch + c * rp.sh;
      cs[4] = c * rp.cf - sn * rp.sf; cs[5] = sn * rp.cf + c * rp.sf;
      afm_cantilever_step(cj, x, tt, k, dr, cs, have_f ? &f : NULL, &out);
      if (!event || iter == AFM_EVENT_NEWTON) break;
      double e1[3];
      gap_state(a, x, tt + tau, k, 0.0, 0.0, 0, e1);
      const double miss = e1[0] - ge;
      if (fabs(miss) <= AFM_EVENT_TOL * fabs(e1[1]) * h || e1[1] == 0.0) break;
      const double t_new = tau - miss / e1[1];
      if (!(t_new > h / 64.0 && t_new < rem - h / 64.0)) break;
      tau = t_new;
      for (int n = 0; n < 2 * nm; n++) x[n] = x0[n];
    }
    fnear = fabs(out.max_force) > fabs(out.start_force) ? fabs(out.max_force)
                                                        : fabs(out.start_force);
    *impulse += out.mean_force * tau;
    *work += out.work;
    extrema(a, k, x0, tt, fd * c, out.start_force, x, fd * cs[4], tau, out.max_force, fmax,
            gmin);
    tt += tau;
    rem -= tau;
    c = cs[4];
    sn = cs[5];
    if (event && a->force.model == AFM_FORCE_JKR) {
      if (k->jkr_contact) *work += a->jkr_loop;  /* pull-off closes the loop */
      k->jkr_contact = !k->jkr_contact;
    }
  }
  *fprev = fnear;
}

static void advance_fast(const mjModel* m, mjData* d, const afm_data* a, mjtNum* st) {
  mjtNum* s = st + a->nscalar_adr;
  mjtNum* x = st + a->xadr;
  const int nm = a->cant.nmodes;
  const double dt = a->timestep, h = a->cant.h;
  afm_geometry g;
  geometry(m, d, a, &g);
  if (!s[S_VALID]) { s[S_SURF_PREV] = g.surface; s[S_VALID] = 1.0; }

  afm_contact k = {&a->force, (int)s[S_JKR], s[S_SURF_PREV], (g.surface - s[S_SURF_PREV]) / dt,
                   g.tip[2]};
  const double w = s[S_DRIVE_W], fd = s[S_DRIVE_F];
  const int cr = a->coarse_ratio;
  const double hc = a->cant_c.h;
  double c = cos(s[S_THETA]), sn = sin(s[S_THETA]);
  afm_rotation rot, rotc;  /* the drive's rotations over h and hc */
  rotation(w, h, &rot);
  rotation(w, hc, &rotc);
  const double ch = rot.ch, sh = rot.sh, cf = rot.cf, sf = rot.sf;
  const double cch = rotc.ch, sch = rotc.sh, ccf = rotc.cf, scf = rotc.sf;
  double impulse = 0.0, work = 0.0, fmax = s[S_ACC_FMAX], gmin = s[S_ACC_GMIN];
  double fprev = fabs(s[S_F]);  /* contact integrator: |force| last seen, N */
  double x0[2 * AFM_MAX_MODES];
  const int thermal = a->temperature > 0.0;
  uint64_t ctr = (uint64_t)s[S_NOISE_CTR];
  afm_substep_out out;
  afm_drive_response dr;
  afm_drive_response_init(&a->cant, fd, w, &dr);
  double cs[6];
  afm_demod dm;
  demod_load(a, st, &dm);
  double amax0 = a->accel_margin;  /* drive and attraction, per unit... over the masses */
  for (int n = 0; n < nm; n++) amax0 += fabs(fd * a->cant.drive[n]) / a->cant.mass[n];
  for (int ic = 0; ic < a->ncoarse; ic++) {
    const double t0 = ic * hc;
    /* Far from the sample (gap_bound > far_gap) the only force left to integrate is
     * a weak, distant attraction: two coarse intervals in one two-stage step, whose
     * midpoint stage gives the demodulators their sample in between. Closer, one
     * coarse step while the gap cannot come within fine_gap; else fine steps. */
    int coarse = cr > 1, far = 0;
    const double ce = c * ccf - sn * scf, se = sn * ccf + c * scf;  /* phase at t0 + hc */
    /* with noise: rk4-fixed takes no pairs (every demodulator sample is at a step's
     * end, after its increment); the contact integrator draws the increments of both
     * halves, the first for the midpoint's sample */
    const int contact = a->step_rule == AFM_RULE_CONTACT;
    /* the bound lies below the gap now: within far_gap it cannot pass (not computed) */
    double znow = 0.0;
    for (int n = 0; n < nm; n++) znow += x[2 * n];
    const int maybe_far = k.tip_rest + znow - (k.surface0 + k.surface_rate * t0) > a->far_gap;
    if (coarse && maybe_far && (!thermal || contact) && ic + 1 < a->ncoarse) {
      const double ce2 = ce * ccf - se * scf, se2 = se * ccf + ce * scf;
      if (gap_bound(a, &a->cant_2c, x, &k, &dr, amax0, t0, c, sn, ce2, se2) > a->far_gap) {
        cs[0] = c; cs[1] = sn; cs[2] = ce; cs[3] = se; cs[4] = ce2; cs[5] = se2;
        for (int n = 0; n < 2 * nm; n++) x0[n] = x[n];
        afm_cantilever_step2(&a->cant_2c, x, t0, &k, &dr, cs, &out);
        impulse += out.mean_force * 2.0 * hc;
        work += out.work;
        extrema(a, &k, x0, t0, fd * c, out.start_force, x, fd * ce2, 2.0 * hc, out.max_force,
                &fmax, &gmin);
        if (thermal) {
          /* the exact increment over 2 hc is E(hc) w1 + w2, w1 and w2 those of its halves;
           * the midpoint has w1 */
          double w1[2 * AFM_MAX_MODES], w2[2 * AFM_MAX_MODES];
          afm_cantilever_noise_draw(&a->cant_c, a->seed, &ctr, w1);
          afm_cantilever_noise_draw(&a->cant_c, a->seed, &ctr, w2);
          for (int n = 0; n < nm; n++) {
            const double* e2 = a->cant_c.e_full[n];
            out.mid_deflection += w1[2 * n];
            x[2 * n] += e2[0] * w1[2 * n] + e2[1] * w1[2 * n + 1] + w2[2 * n];
            x[2 * n + 1] += e2[2] * w1[2 * n] + e2[3] * w1[2 * n + 1] + w2[2 * n + 1];
          }
        }
        demodulate(a, &dm, out.mid_deflection, ce, se);
        c = ce2;
        sn = se2;
        double z = 0.0;
        for (int n = 0; n < nm; n++) z += x[2 * n];
        demodulate(a, &dm, z, c, sn);
        ic++;
        continue;
      }
    }
    double low = -INFINITY;
    if (coarse) {
      low = gap_bound(a, &a->cant_c, x, &k, &dr, amax0, t0, c, sn, ce, se);
      coarse = low > a->fine_gap;
      far = low > a->far_gap;
    }
    if (coarse) {
      cs[0] = c; cs[1] = sn;
      cs[2] = c * cch - sn * sch; cs[3] = sn * cch + c * sch;
      cs[4] = ce; cs[5] = se;
      for (int n = 0; n < 2 * nm; n++) x0[n] = x[n];
      if (far) afm_cantilever_step2(&a->cant_c, x, t0, &k, &dr, cs, &out);
      else afm_cantilever_step(&a->cant_c, x, t0, &k, &dr, cs, NULL, &out);
      impulse += out.mean_force * hc;
      work += out.work;
      extrema(a, &k, x0, t0, fd * c, out.start_force, x, fd * ce, hc, out.max_force, &fmax,
              &gmin);
      /* the thermal increment of the step, added at its end (the force saw the path
       * without it) */
      if (thermal) afm_cantilever_add_noise(&a->cant_c, x, a->seed, &ctr);
      double cn = c * ccf - sn * scf;
      sn = sn * ccf + c * scf;
      c = cn;
    } else {
      /* contact integrator: whether the contact's stiffness can shorten a fine step here,
       * from that at the smallest gap the interval can reach (the JKR contact branch
       * assumed: it may form during the interval) */
      const int stiff = a->step_rule == AFM_RULE_CONTACT &&
          afm_force_stiffness(&a->force, low, 1) * a->inv_mass_sum * h * h >
              AFM_CONTACT_THETA * AFM_CONTACT_THETA;
      for (int i = 0; i < cr; i++) {
        if (contact && (stiff || event_within(a, &k, x, t0 + i * h, h, amax0, fprev))) {
          located_step(a, &k, x, t0 + i * h, c, sn, &rot, w, fd, &dr, amax0, stiff, &fprev,
                       &impulse, &work, &fmax, &gmin);
        } else {  /* rk4-fixed's step, and the contact integrator's away from events */
          cs[0] = c; cs[1] = sn;
          cs[2] = c * ch - sn * sh; cs[3] = sn * ch + c * sh;
          cs[4] = c * cf - sn * sf; cs[5] = sn * cf + c * sf;
          for (int n = 0; n < 2 * nm; n++) x0[n] = x[n];
          afm_cantilever_step(&a->cant, x, t0 + i * h, &k, &dr, cs, NULL, &out);
          impulse += out.mean_force * h;
          work += out.work;
          extrema(a, &k, x0, t0 + i * h, fd * c, out.start_force, x, fd * cs[4], h,
                  out.max_force, &fmax, &gmin);
          if (contact) {
            fprev = fabs(out.max_force) > fabs(out.start_force) ? fabs(out.max_force)
                                                                : fabs(out.start_force);
          }
        }
        if (thermal && !contact) afm_cantilever_add_noise(&a->cant, x, a->seed, &ctr);
        double cn = c * cf - sn * sf;
        sn = sn * cf + c * sf;
        c = cn;
        if (a->force.model == AFM_FORCE_JKR) {
          double z = 0.0;
          for (int n = 0; n < nm; n++) z += x[2 * n];
          int was = k.jkr_contact;
          k.jkr_contact = afm_jkr_update_contact(
              &a->force, k.tip_rest + z - (k.surface0 + k.surface_rate * (t0 + (i + 1) * h)),
              k.jkr_contact);
          if (was && !k.jkr_contact) work += a->jkr_loop;  /* pull-off closes the loop */
        }
      }
      /* contact integrator: the interval's thermal increment at its end, as for a coarse
       * step (the fine steps' force saw the path without it) */
      if (thermal && contact) afm_cantilever_add_noise(&a->cant_c, x, a->seed, &ctr);
    }
    double z = 0.0;
    for (int n = 0; n < nm; n++) z += x[2 * n];
    demodulate(a, &dm, z, c, sn);
  }
  demod_store(a, st, &dm);
  s[S_NOISE_CTR] = (double)ctr;
  s[S_JKR] = k.jkr_contact;
  s[S_FAVG] = impulse / dt;
  s[S_ACC_IMPULSE] += impulse;
  s[S_ACC_DIS] += work;
  s[S_ACC_FMAX] = fmax;
  s[S_ACC_GMIN] = gmin;

  double z = 0.0, zdot = 0.0;
  for (int n = 0; n < nm; n++) { z += x[2 * n]; zdot += x[2 * n + 1]; }
  s[S_Z] = z;
  s[S_ZDOT] = zdot;
  s[S_SURF] = g.surface;
  s[S_RATE] = k.surface_rate;
  s[S_GAP] = g.tip[2] + z - g.surface;
  s[S_F] = afm_force(&a->force, s[S_GAP], zdot - k.surface_rate, k.jkr_contact);
  s[S_SURF_PREV] = g.surface;
  double th = s[S_THETA] + w * dt;
  th = fmod(th, 2.0 * M_PI);
  s[S_THETA] = th;
  demodulator_outputs(a, st);
  servo_tick(a, s);
}

static void advance_reference(const mjModel* m, mjData* d, const afm_data* a, mjtNum* st) {
  mjtNum* s = st + a->nscalar_adr;
  const double dt = a->timestep;
  afm_geometry g;
  geometry(m, d, a, &g);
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
  demodulator_outputs(a, st);
  servo_tick(a, s);
}

static void afm_advance(const mjModel* m, mjData* d, int inst) {
  const afm_data* a = (const afm_data*)d->plugin_data[inst];
  mjtNum* st = d->plugin_state + m->plugin_stateadr[inst];
  if (m->opt.timestep != a->timestep) {
    mju_error("afmsim.probe: timestep changed from %g s to %g s after init; rebuild the data",
              a->timestep, m->opt.timestep);
    return;
  }
  if (a->reference) advance_reference(m, d, a, st);
  else advance_fast(m, d, a, st);
}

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
  if (cfg_double(m, inst, "kp", 0.0, &s->kp) || cfg_double(m, inst, "ki", 0.0, &s->ki) ||
      cfg_double(m, inst, "tau", 0.0, &s->tau) || cfg_double(m, inst, "delay", 0.0, &delay))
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
  copy_data(dest, src, inst, sizeof(servo_data));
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

mjPLUGIN_LIB_INIT(afmsim_probe) {
  mjpPlugin p;
  mjp_defaultPlugin(&p);
  p.name = "afmsim.probe";
  p.capabilityflags = mjPLUGIN_PASSIVE | mjPLUGIN_SENSOR;
  p.nattribute = NATTR;
  p.attributes = kAttributes;
  p.needstage = mjSTAGE_POS;
  p.nstate = afm_nstate;
  p.nsensordata = afm_nsensordata;
  p.init = afm_init;
  p.destroy = afm_destroy;
  p.copy = afm_copy;
  p.reset = afm_reset;
  p.compute = afm_compute;
  p.advance = afm_advance;
  mjp_registerPlugin(&p);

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

/* State layout for hosts (Python, FMU): the index of a named scalar slot after the
 * 2 * nmodes modal coordinates, or -1. The lock-in cascades (2 x lockin_order)
 * and the RMS cascade (rms_order) follow the AFM_NSCALAR scalars. */
int afmsim_probe_slot(const char* name) {
  static const char* names[S_NSCALAR + 1] = {
    "theta", "drive_force", "drive_omega", "step", "surface_prev", "valid", "force_step_mean",
    "jkr_contact", "noise_counter", "ref_t0", "ref_noise", "acc_impulse", "acc_fmax",
    "acc_gmin", "acc_dissipated", "lat_fmean", "lat_fmax", "lat_gmin", "lat_edis", "force", "gap",
    "deflection", "velocity", "surface", "surface_rate", "lockin_amplitude", "lockin_phase",
    "rms_amplitude", "burst_count", "burst_dt", "nscalar"};
  for (int i = 0; i <= S_NSCALAR; i++) if (!strcmp(names[i], name)) return i;
  return -1;
}

int afmsim_probe_nsensor(void) { return AFM_NSENSOR; }

/* ------------------------------------------------------------------------ */
/* restored states                                                           */

static int bad(char* msg, int n, const char* fmt, ...) {
  if (msg && n > 0) {
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(msg, (size_t)n, fmt, ap);
    va_end(ap);
  }
  return -1;
}

/* a whole number in [lo, hi] */
static int whole_in(double v, double lo, double hi) {
  return isfinite(v) && v == floor(v) && v >= lo && v <= hi;
}

static int check_probe(const afm_data* a, const mjtNum* st, char* msg, int n) {
  const mjtNum* s = st + a->nscalar_adr;
  for (int i = 0; i < a->nscalar_adr; i++)
    if (!isfinite(st[i])) return bad(msg, n, "modal coordinate %d = %g is not finite", i, st[i]);
  for (int i = 0; i < S_NSCALAR; i++) {
    const int may_be_infinite = i == S_ACC_FMAX || i == S_ACC_GMIN || i == S_LAT_FMAX ||
                                i == S_LAT_GMIN || i == S_GAP;
    if (isnan(s[i]) || (!may_be_infinite && !isfinite(s[i])))
      return bad(msg, n, "probe state slot %d = %g is not finite", i, s[i]);
  }
  const double max_count = 9007199254740992.0;  /* 2^53: counters stay exact */
  if (!whole_in(s[S_STEP], 0, a->steps_per_servo - 1))
    return bad(msg, n, "probe state: step = %g is not a whole number in [0, %d]", s[S_STEP],
               a->steps_per_servo - 1);
  if (!whole_in(s[S_VALID], 0, 1) || !whole_in(s[S_JKR], 0, 1))
    return bad(msg, n, "probe state: the flags valid = %g, jkr_contact = %g must be 0 or 1",
               s[S_VALID], s[S_JKR]);
  if (!whole_in(s[S_NOISE_CTR], 0, max_count))
    return bad(msg, n, "probe state: noise_counter = %g is not a whole number in [0, 2^53]",
               s[S_NOISE_CTR]);
  if (!whole_in(s[S_BURST_COUNT], 0, max_count))
    return bad(msg, n, "probe state: burst_count = %g is not a whole number in [0, 2^53]",
               s[S_BURST_COUNT]);
  if (!(s[S_BURST_DT] > 0.0) || !(s[S_DRIVE_W] > 0.0) || !(s[S_THETA] >= 0.0) ||
      !(s[S_THETA] < 2.0 * M_PI + 1e-9))
    return bad(msg, n, "probe state: burst_dt = %g s and drive_omega = %g rad/s must be > 0, "
               "theta = %g rad in [0, 2 pi)", s[S_BURST_DT], s[S_DRIVE_W], s[S_THETA]);
  const int rest = a->burst_adr + a->burst_n;
  for (int i = a->li_adr; i < rest; i++)
    if (!isfinite(st[i])) return bad(msg, n, "probe state: filter or burst value %d = %g is not "
                                     "finite", i, st[i]);
  return 0;
}

static int check_servo(const servo_data* sv, const mjtNum* st, int nstate, char* msg, int n) {
  for (int i = 0; i < nstate; i++)
    if (!isfinite(st[i])) return bad(msg, n, "stage servo state %d = %g is not finite", i, st[i]);
  if (!whole_in(st[2], 0, sv->ndelay))
    return bad(msg, n, "stage servo state: the ring index %g is not a whole number in [0, %d]",
               st[2], sv->ndelay);
  return 0;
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
      if (check_servo((const servo_data*)d->plugin_data[i], st, m->plugin_statenum[i], msg, n))
        return -1;
    }
  }
  for (int i = 0; i < m->nq; i++)
    if (!isfinite(d->qpos[i])) return bad(msg, n, "qpos[%d] = %g is not finite", i, d->qpos[i]);
  for (int i = 0; i < m->nv; i++)
    if (!isfinite(d->qvel[i])) return bad(msg, n, "qvel[%d] = %g is not finite", i, d->qvel[i]);
  for (int i = 0; i < m->na; i++)
    if (!isfinite(d->act[i])) return bad(msg, n, "act[%d] = %g is not finite", i, d->act[i]);
  for (int i = 0; i < m->nv; i++)
    if (!isfinite(d->qacc_warmstart[i]) || !isfinite(d->qfrc_applied[i]))
      return bad(msg, n, "qacc_warmstart[%d] = %g or qfrc_applied[%d] = %g is not finite", i,
                 d->qacc_warmstart[i], i, d->qfrc_applied[i]);
  for (int i = 0; i < 6 * m->nbody; i++)
    if (!isfinite(d->xfrc_applied[i]))
      return bad(msg, n, "xfrc_applied[%d] = %g is not finite", i, d->xfrc_applied[i]);
  for (int i = 0; i < m->nu; i++)
    if (!isfinite(d->ctrl[i])) return bad(msg, n, "ctrl[%d] = %g is not finite", i, d->ctrl[i]);
  for (int i = 0; i < m->nuserdata; i++)
    if (isnan(d->userdata[i])) return bad(msg, n, "userdata[%d] is NaN", i);
  if (!isfinite(d->time)) return bad(msg, n, "time = %g is not finite", d->time);
  return 0;
}
