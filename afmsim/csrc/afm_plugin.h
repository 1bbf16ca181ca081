/* afmsim: internals shared by the files of the MuJoCo plugin library ("afmsim.probe"
 * and "afmsim.stage_servo"): the probe's state layout, its constants from the MJCF
 * (afm_data), the demodulators, and the helpers of configuration and state checks.
 *
 * afm_plugin.c       callbacks, kinematics, the reference mode, registration, states
 * afm_probe_config.c the probe's MJCF attributes, checked and turned into afm_data
 * afm_fast.c         the fast mode's sub-steps over one MuJoCo step
 * afm_averaged_probe.c the averaged fidelity over one MuJoCo step (afm_averaged.c)
 * afm_servo.c        the stage servo plugin
 */
#ifndef AFMSIM_AFM_PLUGIN_H_
#define AFMSIM_AFM_PLUGIN_H_

#include <float.h>
#include <math.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include <mujoco/mujoco.h>

#include "afm_instrument.h"
#include "afm_averaged.h"
#include "afm_physics.h"
#include "afm_probe_params.h"

#ifndef M_PI
#define M_PI 3.14159265358979323846
#endif

#define AFM_BOLTZMANN 1.380649e-23 /* J/K, exact (SI 2019) */

/* The servo period's running extrema start at these (no force, no gap seen yet): finite,
 * so that every state slot is, and replaced by any finite force or gap as infinities
 * would be (the same results bit for bit). min_gap_m reads AFM_NO_GMIN (DBL_MAX) until
 * the first servo period ends. */
#define AFM_NO_FMAX (-DBL_MAX)
#define AFM_NO_GMIN DBL_MAX

/* No cantilever deflects by 1 m (they are at most millimetres long): the bound of a
 * restored state's demodulator stages and burst samples, which hold deflections and
 * their squares (afm_plugin.c, check_probe). */
#define AFM_MAX_DEFLECTION 1.0 /* m */

/* sensor layout: one plugin sensor of AFM_NSENSOR values, written once:
 * X(index, name, unit, doc), the name as afmsim.Measurement's field and the plant FMU's
 * output (the plant core's table, afm_plant.h, puts the stage and scanner first) */
#define AFM_PROBE_OUTPUTS(X)                                                              \
  X(OUT_LOCKIN_AMPLITUDE, "lockin_amplitude_m", "m", "lock-in amplitude of the deflection") \
  X(OUT_LOCKIN_PHASE, "lockin_phase_rad", "rad",                                          \
    "lock-in phase of the deflection relative to the drive")                              \
  X(OUT_RMS_AMPLITUDE, "rms_amplitude_m", "m",                                            \
    "RMS-to-DC amplitude (sqrt(2) x the deflection's RMS)")                               \
  X(OUT_DEFLECTION, "deflection_m", "m", "instantaneous cantilever deflection")           \
  X(OUT_TIP_VELOCITY, "tip_velocity_m_s", "m/s", "tip velocity")                          \
  X(OUT_GAP, "gap_m", "m", "tip-sample gap")                                              \
  X(OUT_FORCE, "force_n", "N", "instantaneous tip-sample force (positive repulsive)")     \
  X(OUT_MEAN_FORCE, "mean_force_n", "N", "mean tip-sample force over the last servo period") \
  X(OUT_PEAK_FORCE, "peak_force_n", "N", "peak tip-sample force over the last servo period") \
  X(OUT_MIN_GAP, "min_gap_m", "m", "smallest gap over the last servo period")             \
  X(OUT_PEAK_INDENTATION, "peak_indentation_m", "m",                                      \
    "peak indentation over the last servo period")                                        \
  X(OUT_DISSIPATED_ENERGY, "dissipated_energy_j", "J",                                    \
    "tip-sample energy dissipated per drive cycle over the last servo period")            \
  X(OUT_SURFACE_HEIGHT, "surface_height_m", "m",                                          \
    "world z of the tip-dilated sample surface under the tip")

#define AFM_OUTPUT_ENUM(index, name, unit, doc) index,
enum { AFM_PROBE_OUTPUTS(AFM_OUTPUT_ENUM) AFM_NSENSOR };
#undef AFM_OUTPUT_ENUM

/* scalar state slots, after the 2 * nmodes modal coordinates: X(slot, name), the name
 * hosts (Python, the FMU) find the slot by (afmsim_probe_slot) */
#define AFM_PROBE_SLOTS(X)                                                              \
  X(S_THETA, "theta")           /* drive phase at the current time, rad in [0, 2 pi) */  \
  X(S_DRIVE_F, "drive_force")   /* drive force amplitude on mode 1, N (settable) */      \
  X(S_DRIVE_W, "drive_omega")   /* drive angular frequency, rad/s (settable) */          \
  X(S_STEP, "step")             /* MuJoCo steps into the current servo period */         \
  X(S_SURF_PREV, "surface_prev") /* surface height at the last advance, m */            \
  X(S_VALID, "valid")           /* 1 once S_SURF_PREV and S_F are set */                 \
  X(S_FAVG, "force_step_mean")  /* fast: mean tip-sample force over the last step, N */  \
  X(S_JKR, "jkr_contact")       /* JKR branch: 1 in contact */                           \
  X(S_NOISE_CTR, "noise_counter") /* noise counter */                                   \
  X(S_REF_T0, "ref_t0")         /* reference: d->time at the last advance */             \
  X(S_REF_NOISE, "ref_noise")   /* reference: thermal force held over the step, N */     \
  X(S_ACC_IMPULSE, "acc_impulse") X(S_ACC_FMAX, "acc_fmax") X(S_ACC_GMIN, "acc_gmin")    \
  X(S_ACC_DIS, "acc_dissipated")                                                         \
  X(S_LAT_FMEAN, "lat_fmean") X(S_LAT_FMAX, "lat_fmax") X(S_LAT_GMIN, "lat_gmin")        \
  X(S_LAT_EDIS, "lat_edis")                                                              \
  X(S_F, "force") X(S_GAP, "gap") X(S_Z, "deflection") X(S_ZDOT, "velocity")             \
  X(S_SURF, "surface") X(S_RATE, "surface_rate")                                         \
  X(S_LI_AMP, "lockin_amplitude") X(S_LI_PHASE, "lockin_phase")                          \
  X(S_RMS_AMP, "rms_amplitude")                                                          \
  X(S_BURST_COUNT, "burst_count") /* deflection samples written to the burst ring */    \
  X(S_BURST_DT, "burst_dt")     /* their spacing, s */                                   \
  /* contact integrator: the contact the tip is in, laid out from its onset */           \
  X(S_CPH_ON, "contact_on")     /* 1 while in it */                                      \
  X(S_CPH_TON, "contact_onset") /* its onset, s after the current step's start (<= 0) */ \
  X(S_CPH_TGRID, "contact_grid") /* the origin of its pieces, likewise */               \
  X(S_CPH_HK, "contact_piece")  /* their length, s */                                    \
  /* fidelity averaged: the hybrid switch to full resolution (afm_averaged_probe.c) */    \
  X(S_AVG_FULL, "full_steps")   /* MuJoCo steps taken at full resolution */              \
  X(S_AVG_HOLD, "full_hold")    /* steps still to take at full resolution */             \
  X(S_AVG_LAST, "full_last")    /* 1 where the last step was at full resolution */       \
  X(S_AVG_SPLIT, "tick_split")  /* the intervals the next averaged tick tries first */   \
  X(S_NSCALAR, "nscalar")       /* their count */

/* fidelity averaged: the burst's pending segments, written when read (their count, then
 * AFM_BURST_SEGS of AFM_BURST_SEG_N slots: afm_averaged_probe.c); 16 hold a ring of up to
 * 16 MuJoCo steps' samples (the default's is a tick's, 10), a longer ring is written every
 * 16 steps */
#define AFM_BURST_SEGS 16
#define AFM_BURST_SEG_N 11
#define AFM_BURST_PEND_N (1 + AFM_BURST_SEGS * AFM_BURST_SEG_N)

/* fidelity averaged: the MuJoCo steps at full resolution after the averaging last failed,
 * before it is tried again */
#define AFM_AVG_HOLD_STEPS 50

/* fidelity averaged: the largest number of intervals a MuJoCo step is split into; a tick,
 * into intervals no shorter than its MuJoCo steps: where those do not agree, the tick's
 * steps take over, each split finer (trying the tick's 64 would cost 127 intervals first) */
#define AFM_AVG_MAX_SPLIT 64
#define AFM_AVG_SPLIT_LEVELS 7  /* 1, 2, 4, ... 64 */

#define AFM_SLOT_ENUM(slot, name) slot,
enum { AFM_PROBE_SLOTS(AFM_SLOT_ENUM) };
#undef AFM_SLOT_ENUM

/* contact integrator: a fine step is split down to h / 2^AFM_LEVELS where the contact's
 * stiffness needs it, to pieces of at most AFM_CONTACT_THETA rad of its rate */
#define AFM_LEVELS 12
#define AFM_CONTACT_THETA 0.3
/* contact integrator: a contact is stepped in pieces of equal length laid out from its
 * onset, at least AFM_CONTACT_PIECES of them over the time the free first mode takes to
 * turn the tip */
#define AFM_CONTACT_PIECES 6
/* weights of the RK4 stages at the ends and the midpoint of a piece, exact for
 * a + b s^3/2 + c s^5/2 with s from one end (NEAR): (29 - 16 sqrt 2) / 35, 16 sqrt 2 / 35
 * and 6 / 35 (Hertz's onset and exit) */
#define AFM_S32_NEAR 0.18207380005801371
#define AFM_S32_MID 0.64649762851341487
#define AFM_S32_FAR 0.17142857142857143
/* contact integrator: an event's time is refined by up to AFM_EVENT_NEWTON Newton
 * steps on the stepped path until the end gap misses the event gap by at most
 * AFM_EVENT_TOL h times the gap's rate (the time to AFM_EVENT_TOL of a step) */
#define AFM_EVENT_NEWTON 3
#define AFM_EVENT_TOL 1e-3
/* weights of the midpoint and of the far end for the integral over a piece of
 * sqrt(s) (a + b s), s from the end where it vanishes: 8 sqrt(2) / 15 and 2 / 15 */
#define AFM_KV_MID 0.7542472332656508
#define AFM_KV_END 0.13333333333333333
/* contact integrator: the demodulators' samples per cycle of the highest mode, at least */
#define AFM_SAMPLES_PER_MODE_CYCLE 2.5

/* Half and full rotations of the drive phase over a step (cos, sin of w h / 2 and w h). */
typedef struct { double ch, sh, cf, sf; } afm_rotation;

static inline void rotation(double w, double h, afm_rotation* r) {
  afm_sincos(0.5 * w * h, &r->sh, &r->ch);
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
  double event_h;  /* contact integrator: the time its event tolerances scale with, s (the
                     fine step, at most a hundredth of the step frequency's cycle) */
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
  afm_instrument inst;  /* the instrument's imperfections (afm_instrument.h) */
  int det_adr, det_n;   /* the detector's state, after the burst (det_n 0: off) */
  /* fidelity averaged with a burst: the averaged steps' burst, written when read (pend_n 0:
   * none; AFM_BURST_PEND_N slots after the detector's: afm_averaged_probe.c) */
  int pend_adr, pend_n;
  /* fidelity averaged (afm_averaged_probe.c) */
  int averaged;
  afm_cycle_table* cycles;  /* the cycle integrals (shared, counted) */
  afm_envelope env;         /* the first mode's slow flow (its drive set each step) */
  double avg_tol;           /* an interval's largest predictor-corrector gap, m */
  /* the RMS converter over one MuJoCo step of a ramp input (afm_lowpass_ramp) */
  double rms_p[AFM_MAX_LP_ORDER * AFM_MAX_LP_ORDER], rms_q0[AFM_MAX_LP_ORDER],
      rms_q1[AFM_MAX_LP_ORDER];
  /* the detector's noise (afm_averaged_probe.c): its variance a demodulator sample, m^2
   * (0: off), and the factors of the lock-in's and the RMS converter's state noise over
   * one MuJoCo step [0] and one servo period [1] (afm_lowpass_noise_factor) */
  double det_var;
  double det_li[2][AFM_MAX_LP_ORDER * AFM_MAX_LP_ORDER],
      det_rms[2][AFM_MAX_LP_ORDER * AFM_MAX_LP_ORDER];
  /* ... and over one servo period (the plant core's averaged tick) */
  double rms_tp[AFM_MAX_LP_ORDER * AFM_MAX_LP_ORDER], rms_tq0[AFM_MAX_LP_ORDER],
      rms_tq1[AFM_MAX_LP_ORDER];
  /* the lock-in's drive terms at the drive frequency the probe was built with, for a
   * MuJoCo step [0] and a servo period [1] split in 1, 2, 4, ... AFM_AVG_MAX_SPLIT equal
   * intervals (m -1 where the samples do not split evenly) */
  afm_lockin_drive lockin_drive[2][AFM_AVG_SPLIT_LEVELS];
  /* the RMS converter's response (re, im) at that drive frequency w and at 2 w */
  double rms_w, rms_resp[4];
} afm_data;

typedef struct {
  mjtNum tip[3];    /* world position of the tip apex (at rest in fast mode) */
  mjtNum tip_zdot;  /* its vertical velocity (reference mode) */
  mjtNum surface;   /* world z of the tip-dilated surface under the tip */
  mjtNum surface_zdot;
  mjtNum sample_point[3];
} afm_geometry;

/* demodulators: one sample of the deflection z at drive phase (c, sn) */
/* The demodulators' state, held in locals over one MuJoCo step (in mjData, the
 * compiler must assume every store into it may change the filters' next input). */
typedef struct {
  double li[2 * AFM_MAX_LP_ORDER], rms[AFM_MAX_LP_ORDER];
  double count;  /* burst samples written so far */
  long pos;      /* where the next one goes: count mod the ring's length */
  mjtNum* burst;
  double det[AFM_DET_STATE_PINK];  /* the detector's state */
  /* its normals, drawn in batches of at most the step's samples left (det_left), so
   * that the counter stored at the step's end counts the normals used */
  double nrm[2 * AFM_DET_BATCH];
  int nrm_pos, nrm_len;
  long det_left;
} afm_demod;

static inline void demod_load(const afm_data* a, mjtNum* st, afm_demod* dm) {
  memcpy(dm->li, st + a->li_adr, sizeof(double) * 2 * a->lockin_order);
  memcpy(dm->rms, st + a->rms_adr, sizeof(double) * a->rms_order);
  dm->count = st[a->nscalar_adr + S_BURST_COUNT];
  dm->burst = a->burst_n ? st + a->burst_adr : NULL;
  dm->pos = a->burst_n ? (long)dm->count % a->burst_n : 0;
  if (a->det_n) memcpy(dm->det, st + a->det_adr, sizeof(double) * a->det_n);
  dm->nrm_pos = dm->nrm_len = 0;
  dm->det_left = a->ncoarse;  /* one sample a coarse interval */
}

static inline void demod_store(const afm_data* a, mjtNum* st, const afm_demod* dm) {
  memcpy(st + a->li_adr, dm->li, sizeof(double) * 2 * a->lockin_order);
  memcpy(st + a->rms_adr, dm->rms, sizeof(double) * a->rms_order);
  st[a->nscalar_adr + S_BURST_COUNT] = dm->count;
  if (a->det_n) memcpy(st + a->det_adr, dm->det, sizeof(double) * a->det_n);
}

/* one sample of the detector's noise: its normals from the batch, refilled with those of
 * the step's samples left (at least one: the same stream in any case) */
static inline double detector_noise(const afm_data* a, afm_demod* dm) {
  const int k = a->inst.det_pink ? 2 : 1;
  if (dm->nrm_pos == dm->nrm_len) {
    long m = dm->det_left < AFM_DET_BATCH ? dm->det_left : AFM_DET_BATCH;
    if (m < 1) m = 1;
    uint64_t ctr = (uint64_t)dm->det[0];
    afm_normal_fill(a->inst.det_seed, &ctr, (int)(k * m), dm->nrm);
    dm->det[0] = (double)ctr;
    dm->nrm_pos = 0;
    dm->nrm_len = (int)(k * m);
  }
  dm->det_left--;
  const double* w = dm->nrm + dm->nrm_pos;
  dm->nrm_pos += k;
  return afm_detector_sample(&a->inst, dm->det, w);
}

/* one sample of the deflection z at drive phase (c, sn) through the detector (its noise
 * floor) and the demodulators */
static inline void demodulate(const afm_data* a, afm_demod* dm, double z, double c,
                              double sn) {
  if (a->inst.det_on) z += detector_noise(a, dm);
  afm_lowpass_step(dm->li, a->lockin_order, a->alpha_lockin, z * c);
  afm_lowpass_step(dm->li + a->lockin_order, a->lockin_order, a->alpha_lockin, z * sn);
  afm_lowpass_step(dm->rms, a->rms_order, a->alpha_rms, z * z);
  if (dm->burst) {  /* the detected deflection, at the demodulators' sample rate */
    dm->burst[dm->pos] = z;
    if (++dm->pos == a->burst_n) dm->pos = 0;
    dm->count += 1.0;
  }
}

/* ------------------------------------------------------------------------ */
/* shared helpers                                                            */

#define FAIL(...) do { mju_warning(__VA_ARGS__); return -1; } while (0)

/* a numeric attribute of instance inst (dflt where absent); -1 (with a warning) where
 * it is not a number */
int afm_cfg_double(const mjModel* m, int inst, const char* key, double dflt, double* out);

/* the range checks of a parameter table (row(i): its rows, NULL past the end) on the
 * numbers instance inst's MJCF gives; -1 with a warning "plugin: key=value must be ..." */
int afm_check_table(const mjModel* m, int inst, const afm_probe_param_row* (*row)(int),
                    const char* plugin);

/* plugin_data holds constants only: a copied mjData gets its own copy */
static inline void afm_copy_data(mjData* dest, const mjData* src, int inst, size_t size) {
  void* a = malloc(size);
  if (a) memcpy(a, (const void*)src->plugin_data[inst], size);
  dest->plugin_data[inst] = (uintptr_t)a;
}

/* -1, with the message formatted into msg (n bytes) */
static inline int afm_bad_state(char* msg, int n, const char* fmt, ...) {
  if (msg && n > 0) {
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(msg, (size_t)n, fmt, ap);
    va_end(ap);
  }
  return -1;
}

/* a whole number in [lo, hi] */
static inline int afm_whole_in(double v, double lo, double hi) {
  return isfinite(v) && v == floor(v) && v >= lo && v <= hi;
}

/* ------------------------------------------------------------------------ */
/* across the probe's files                                                  */

/* afm_probe_config.c: afm_data of instance inst from its attributes; -1 (with a
 * warning naming the attribute and its limit) where they are invalid */
int afm_probe_parse(const mjModel* m, int inst, afm_data* a);
/* plugin_state and sensor sizes of instance inst (the nstate, nsensordata callbacks) */
int afm_probe_nstate(const mjModel* m, int inst);
int afm_probe_nsensordata(const mjModel* m, int inst, int sensor_id);
/* afm_plugin.c: the tip, the dilated surface under it and their rates */
void afm_probe_geometry(const mjModel* m, const mjData* d, const afm_data* a,
                        afm_geometry* g);
/* afm_plugin.c: the demodulators' outputs, and the servo period's bookkeeping, at the
 * end of each MuJoCo step */
void afm_probe_demodulator_outputs(const afm_data* a, mjtNum* st);
void afm_probe_servo_tick(const afm_data* a, mjtNum* s);
/* afm_averaged_probe.c: the averaged probe's constants and table (after the parse; -1
 * with a warning where it cannot be built), and one MuJoCo step of it */
int afm_probe_averaged_prepare(afm_data* a);
void afm_probe_advance_averaged(const mjModel* m, mjData* d, const afm_data* a, mjtNum* st);
/* afm_averaged_probe.c: the plant core's averaged tick (afm_plant.c): one interval of
 * the averaged probe of instance inst over the nstep MuJoCo steps of a servo period,
 * the stage and scanner already at its end (qpos, qvel, time). -1, nothing changed,
 * where the tick must take MuJoCo's steps instead (not
 * averaged, the period's bookkeeping not at its start, at full resolution, the
 * averaging failing). */
int afm_probe_tick_averaged(const mjModel* m, mjData* d, int inst, int nstep);
/* afm_averaged_probe.c: the averaged steps' burst into the ring where it is pending
 * (hosts call it before they read the ring: afmsim_probe_burst_flush); a restored
 * state's pending burst checked (-1, msg, where it is not one) */
void afm_probe_burst_flush(const afm_data* a, mjtNum* st);
int afm_probe_burst_check(const afm_data* a, const mjtNum* st, char* msg, int n);
/* afm_plugin.c, for the plant core's steps without MuJoCo (afm_plant.c): one MuJoCo step
 * of instance inst as MuJoCo's advance takes it (the stage already at its end), and its
 * sensor's outputs into sensordata */
void afm_probe_step(const mjModel* m, mjData* d, int inst);
void afm_probe_write_outputs(const mjModel* m, mjData* d, int inst);
/* afm_plugin.c: the sensor's outputs (AFM_PROBE_OUTPUTS) from the named scalars s */
void afm_probe_outputs(const afm_data* a, const mjtNum* s, mjtNum* out);
/* afm_fast.c: one MuJoCo step of the fast mode (st: the instance's plugin_state) */
void afm_probe_advance_fast(const mjModel* m, mjData* d, const afm_data* a, mjtNum* st);
/* afm_servo.c: registers "afmsim.stage_servo"; checks a restored state of it */
void afm_servo_register(void);
int afm_servo_check_state(const void* data, const mjtNum* st, int nstate, char* msg, int n);
/* afm_servo.c: the stage_servo instance that drives actuator, or -1 */
int afm_servo_instance(const mjModel* m, int actuator);
/* afm_servo.c: instance inst's state in the steady state that holds the stage at rest
 * under the command z (m) against the flexure's stiffness (N/m); returns the rest
 * position (z through the DAC) */
double afm_servo_hold(const mjModel* m, mjData* d, int inst, double stiffness, double z);
/* afm_servo.c: the stage sensor's reading as the instrument reports it: the position y
 * (m) plus the sensor's current noise, through its ADC (y itself where both are off) */
double afm_servo_reading(const mjModel* m, const mjData* d, int inst, double y);

/* afm_servo.c, for the plant core's averaged tick (afm_stage_map.c): one step of
 * instance inst as MuJoCo's advance takes it (from d->ctrl and d->actuator_length), and
 * the index in its plugin_state of the force its actuator applies */
void afm_servo_step(const mjModel* m, mjData* d, int inst);
int afm_servo_force_slot(const mjData* d, int inst);

#endif  /* AFMSIM_AFM_PLUGIN_H_ */
