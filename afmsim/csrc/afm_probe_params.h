/* afmsim: the probe plugin's parameters, written once. Each row: the MJCF attribute,
 * its SI unit, its kind, the lower and upper limits (AFM_UNBOUNDED where there is none)
 * with whether each end is open, the choices (a kind CHOICE's options, space-separated)
 * and one line of doc. The plugin's attribute list and the Python table
 * (afmsim/parameters.py, through afmsim_probe_param) come from it; the MJCF
 * (models/afm.xml) holds the default plant's values, not this table. A LIST's limits are
 * each item's. The plugin refuses a value the MJCF gives outside them
 * (afm_probe_config.c, afm_check_table); servo_period's bound keeps one call of the host
 * finite (10 Hz is far below any z servo). A CHOICE the MJCF leaves out takes its first
 * choice. */
#ifndef AFM_PROBE_PARAMS_H
#define AFM_PROBE_PARAMS_H

#include <math.h>

enum { AFM_PARAM_NUMBER, AFM_PARAM_INTEGER, AFM_PARAM_CHOICE, AFM_PARAM_LIST, AFM_PARAM_NAME };
#define AFM_UNBOUNDED INFINITY
#define AFM_OPEN 1
#define AFM_CLOSED 0
#define AFM_PI_2 1.5707963267948966

/* X(name, unit, kind, lower, lower_open, upper, upper_open, choices, doc) */
#define AFM_PROBE_PARAMS(X)                                                                  \
  X(mode, "", CHOICE, -AFM_UNBOUNDED, AFM_CLOSED, AFM_UNBOUNDED, AFM_CLOSED, "fast reference", \
    "fast (plugin-integrated cantilever) or reference (MuJoCo joint)")                       \
  X(force_model, "", CHOICE, -AFM_UNBOUNDED, AFM_CLOSED, AFM_UNBOUNDED, AFM_CLOSED,          \
    "dmt hertz lj jkr", "tip-sample force model")                                             \
  X(tip_radius, "m", NUMBER, 0, AFM_OPEN, AFM_UNBOUNDED, AFM_CLOSED, "",                      \
    "tip radius R (the apex sphere; at most half the sample heightfield's longer side)")     \
  X(tip_shape, "", CHOICE, -AFM_UNBOUNDED, AFM_CLOSED, AFM_UNBOUNDED, AFM_CLOSED,            \
    "sphere cone", "sphere, or cone (capped by the apex sphere, tangent to it)")             \
  X(cone_half_angle, "rad", NUMBER, 0, AFM_OPEN, AFM_PI_2, AFM_OPEN, "",                      \
    "the cone's half-angle from its axis (tip_shape cone)")                                   \
  X(tip_youngs_modulus, "Pa", NUMBER, 0, AFM_OPEN, AFM_UNBOUNDED, AFM_CLOSED, "",             \
    "tip Young's modulus")                                                                    \
  X(tip_poisson_ratio, "", NUMBER, -1, AFM_OPEN, 0.5, AFM_OPEN, "", "tip Poisson ratio")      \
  X(sample_youngs_modulus, "Pa", NUMBER, 0, AFM_OPEN, AFM_UNBOUNDED, AFM_CLOSED, "",          \
    "sample Young's modulus")                                                                 \
  X(sample_poisson_ratio, "", NUMBER, -1, AFM_OPEN, 0.5, AFM_OPEN, "", "sample Poisson ratio")\
  X(hamaker, "J", NUMBER, 0, AFM_CLOSED, AFM_UNBOUNDED, AFM_CLOSED, "", "Hamaker constant H") \
  X(a0, "m", NUMBER, 0, AFM_OPEN, AFM_UNBOUNDED, AFM_CLOSED, "", "intermolecular distance a0")\
  X(viscosity, "Pa s", NUMBER, 0, AFM_CLOSED, AFM_UNBOUNDED, AFM_CLOSED, "",                  \
    "Kelvin-Voigt viscosity (dmt, hertz)")                                                    \
  X(work_of_adhesion, "J/m^2", NUMBER, 0, AFM_OPEN, AFM_UNBOUNDED, AFM_CLOSED, "",            \
    "JKR work of adhesion (default H / (12 pi a0^2))")                                        \
  X(f0, "Hz", NUMBER, 0, AFM_OPEN, AFM_UNBOUNDED, AFM_CLOSED, "", "first resonance frequency")\
  X(k, "N/m", NUMBER, 0, AFM_OPEN, AFM_UNBOUNDED, AFM_CLOSED, "", "first-mode stiffness")     \
  X(q, "", NUMBER, 0.5, AFM_OPEN, AFM_UNBOUNDED, AFM_CLOSED, "", "first-mode quality factor") \
  X(nmodes, "", INTEGER, 1, AFM_CLOSED, 4, AFM_CLOSED, "", "number of eigenmodes")            \
  X(mode_frequency_ratios, "", LIST, 0, AFM_OPEN, AFM_UNBOUNDED, AFM_CLOSED, "",              \
    "f_n / f_1 for modes 2.. (Euler-Bernoulli default)")                                      \
  X(mode_stiffness_ratios, "", LIST, 0, AFM_OPEN, AFM_UNBOUNDED, AFM_CLOSED, "",              \
    "k_n / k_1 for modes 2.. (default (f_n/f_1)^2)")                                          \
  X(mode_q, "", LIST, 0.5, AFM_OPEN, AFM_UNBOUNDED, AFM_CLOSED, "",                           \
    "Q of modes 2.. (default Q_1 f_n / f_1)")                                                 \
  X(mode_drive_ratios, "", LIST, -AFM_UNBOUNDED, AFM_CLOSED, AFM_UNBOUNDED, AFM_CLOSED, "",   \
    "drive force on modes 2.. relative to mode 1 (default 0)")                                \
  X(free_amplitude, "m", NUMBER, 0, AFM_CLOSED, AFM_UNBOUNDED, AFM_CLOSED, "",                \
    "free amplitude the drive gives at resonance")                                            \
  X(drive_frequency, "Hz", NUMBER, 0, AFM_OPEN, AFM_UNBOUNDED, AFM_CLOSED, "",                \
    "drive frequency (default f0)")                                                           \
  X(burst_samples, "", INTEGER, 0, AFM_CLOSED, 1e7, AFM_CLOSED, "",                           \
    "raw deflection samples kept (at the demodulator rate)")                                  \
  X(lockin_order, "", INTEGER, 1, AFM_CLOSED, 8, AFM_CLOSED, "", "lock-in low-pass order")    \
  X(lockin_bandwidth, "Hz", NUMBER, 0, AFM_OPEN, AFM_UNBOUNDED, AFM_CLOSED, "",               \
    "lock-in low-pass -3 dB bandwidth")                                                       \
  X(rms_order, "", INTEGER, 1, AFM_CLOSED, 8, AFM_CLOSED, "",                                 \
    "RMS-to-DC converter low-pass order")                                                     \
  X(rms_bandwidth, "Hz", NUMBER, 0, AFM_OPEN, AFM_UNBOUNDED, AFM_CLOSED, "",                  \
    "RMS-to-DC converter -3 dB bandwidth")                                                    \
  X(temperature, "K", NUMBER, 0, AFM_CLOSED, AFM_UNBOUNDED, AFM_CLOSED, "",                   \
    "thermal noise temperature (0: off)")                                                     \
  X(seed, "", INTEGER, 0, AFM_CLOSED, 9007199254740992, AFM_CLOSED, "",                          \
    "seed of the thermal and the detector noise (each its own stream)")                      \
  X(servo_period, "s", NUMBER, 0, AFM_OPEN, 0.1, AFM_CLOSED, "",                              \
    "servo period T (at most 0.1 s: one step of the plant)")                                  \
  X(substeps_per_cycle, "", NUMBER, 8, AFM_CLOSED, AFM_UNBOUNDED, AFM_CLOSED, "",             \
    "fine sub-steps per cycle of the drive or the fastest driven mode (integrator contact), " \
    "of the highest mode (rk4-fixed)")                                                        \
  X(coarse_ratio, "", INTEGER, 1, AFM_CLOSED, 1e6, AFM_CLOSED, "",                            \
    "fine sub-steps per coarse (free-flight) sub-step, at most (the contact integrator "      \
    "lowers it to sample the highest mode 2.5 times per cycle)")                              \
  X(fine_gap, "m", NUMBER, 0, AFM_CLOSED, AFM_UNBOUNDED, AFM_CLOSED, "",                      \
    "gap below which fine sub-steps are used")                                                \
  X(far_gap, "m", NUMBER, 0, AFM_CLOSED, AFM_UNBOUNDED, AFM_CLOSED, "",                       \
    "gap beyond which coarse sub-steps use the two-stage scheme")                             \
  X(integrator, "", CHOICE, -AFM_UNBOUNDED, AFM_CLOSED, AFM_UNBOUNDED, AFM_CLOSED,           \
    "contact rk4-fixed",                                                                      \
    "fast mode's sub-step rule: contact (per cycle of the tip's motion, undriven modes "      \
    "carried exactly) or rk4-fixed (per cycle of the highest mode)")                          \
  X(detector_noise_density, "m/sqrt(Hz)", NUMBER, 0, AFM_CLOSED, AFM_UNBOUNDED, AFM_CLOSED, "",\
    "deflection detector's white noise floor, one-sided (0: off)")                          \
  X(detector_noise_corner, "Hz", NUMBER, 0, AFM_CLOSED, AFM_UNBOUNDED, AFM_CLOSED, "",      \
    "frequency below which the detector's 1/f noise exceeds its white floor (0: white)")    \
  X(amplitude_adc_bits, "", INTEGER, 0, AFM_CLOSED, 32, AFM_CLOSED, "",                       \
    "bits of the ADC of the lock-in and RMS amplitudes (0: off)")                            \
  X(amplitude_adc_range, "m", NUMBER, 0, AFM_CLOSED, AFM_UNBOUNDED, AFM_CLOSED, "",          \
    "the amplitude ADC's full scale, from 0")                                                 \
  X(sample_tilt_x, "", NUMBER, -AFM_UNBOUNDED, AFM_CLOSED, AFM_UNBOUNDED, AFM_CLOSED, "",    \
    "the sample plane's slope dz/dx along its own x")                                         \
  X(sample_tilt_y, "", NUMBER, -AFM_UNBOUNDED, AFM_CLOSED, AFM_UNBOUNDED, AFM_CLOSED, "",    \
    "the sample plane's slope dz/dy along its own y")                                         \
  X(scanner_bow, "1/m", NUMBER, -AFM_UNBOUNDED, AFM_CLOSED, AFM_UNBOUNDED, AFM_CLOSED, "",   \
    "scanner bow: z += scanner_bow (x^2 + y^2), x, y the scanner's displacement")            \
  X(xz_coupling, "", NUMBER, -AFM_UNBOUNDED, AFM_CLOSED, AFM_UNBOUNDED, AFM_CLOSED, "",      \
    "scanner x-to-z cross-coupling: z += xz_coupling x")                                      \
  X(drift_x, "m/s", NUMBER, -AFM_UNBOUNDED, AFM_CLOSED, AFM_UNBOUNDED, AFM_CLOSED, "",       \
    "thermal drift of the sample under the tip along x")                                      \
  X(drift_y, "m/s", NUMBER, -AFM_UNBOUNDED, AFM_CLOSED, AFM_UNBOUNDED, AFM_CLOSED, "",       \
    "thermal drift of the sample under the tip along y")                                      \
  X(drift_z, "m/s", NUMBER, -AFM_UNBOUNDED, AFM_CLOSED, AFM_UNBOUNDED, AFM_CLOSED, "",       \
    "thermal drift of the sample's surface along z")                                          \
  X(floor_vibration_amplitudes, "m", LIST, 0, AFM_CLOSED, AFM_UNBOUNDED, AFM_CLOSED, "",     \
    "floor vibration on the gap: the tones' amplitudes (0: off; at most 8 tones)")          \
  X(floor_vibration_frequencies, "Hz", LIST, 0, AFM_CLOSED, AFM_UNBOUNDED, AFM_CLOSED, "",   \
    "floor vibration on the gap: the tones' frequencies, one a tone")                        \
  X(sample_geom, "", NAME, -AFM_UNBOUNDED, AFM_CLOSED, AFM_UNBOUNDED, AFM_CLOSED, "",        \
    "heightfield geom of the sample")                                                         \
  X(tip_site, "", NAME, -AFM_UNBOUNDED, AFM_CLOSED, AFM_UNBOUNDED, AFM_CLOSED, "",           \
    "site at the tip apex")                                                                   \
  X(cantilever_joint, "", NAME, -AFM_UNBOUNDED, AFM_CLOSED, AFM_UNBOUNDED, AFM_CLOSED, "",   \
    "reference mode: the cantilever's slide joint")

#define AFM_PARAM_COUNT_ROW(name, ...) +1
/* the number of rows */
enum { AFM_PROBE_NPARAM = 0 AFM_PROBE_PARAMS(AFM_PARAM_COUNT_ROW) };

/* One row as hosts read it (afmsim_probe_param). lower_text/upper_text: the limits as
 * written above, so a host can print 1 as 1 and 1e7 as 1e7's value. */
typedef struct {
  const char* name;
  const char* unit;
  int kind;
  double lower, upper;
  int lower_open, upper_open;
  const char* lower_text;
  const char* upper_text;
  const char* choices;
  const char* doc;
} afm_probe_param_row;

const afm_probe_param_row* afmsim_probe_param(int i);

/* one X-macro row as an afm_probe_param_row initialiser (this table's and the stage's) */
#define AFM_PARAM_ROW(name, unit, kind, lo, lo_open, hi, hi_open, choices, doc) \
  {#name, unit, AFM_PARAM_##kind, lo, hi, lo_open, hi_open, #lo, #hi, choices, doc},

#endif
