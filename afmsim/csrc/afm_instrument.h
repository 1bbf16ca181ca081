/* afmsim: the probe side of the instrument's imperfections, pure C (no MuJoCo): the
 * deflection detector's noise floor (white and 1/f), the amplitude ADC, and the geometry
 * of the sample and the scanner (tilt, bow, x-to-z coupling, drift, floor vibration).
 * Each is off (and touches no number) when its parameters are 0. Units: SI. */
#ifndef AFMSIM_AFM_INSTRUMENT_H_
#define AFMSIM_AFM_INSTRUMENT_H_

#include <stdint.h>

#include "afm_physics.h"

/* the 1/f part: a cascade of first-order shelves, 1 a decade over 7 decades (2 a decade
 * cost 62 instructions a sample more, for a ripple of 0.16 dB instead of 0.25) */
#define AFM_DET_SECTIONS 7
/* the detector's normals are drawn this many samples at a time (one by one they cost 101
 * instructions each, 64 at a time 42) */
#define AFM_DET_BATCH 64
/* the 1/f cascade's flat top, relative to the white floor: it shapes this fraction of the
 * white power, so that 1/f reaches 100 corners before it flattens into the white */
#define AFM_DET_PINK_TOP 0.01
/* the corner at most this fraction of the demodulators' sample rate (the cascade's top
 * zero, 56 corners, then stays below a seventh of it) */
#define AFM_DET_MAX_CORNER_RATIO (1.0 / 400.0)
/* the detector's state: the counter of its normals, then the cascade's last input and
 * each section's last output */
#define AFM_DET_STATE_PINK (2 + AFM_DET_SECTIONS)
#define AFM_MAX_TONES 8

typedef struct {
  /* detection noise, added to the deflection the demodulators and the burst see */
  int det_on, det_pink;
  uint64_t det_seed;          /* its own stream of the probe's seed */
  double det_white;           /* the white part's standard deviation a sample, m */
  double det_pink_in;         /* the cascade's input's, m */
  double pb0[AFM_DET_SECTIONS], pb1[AFM_DET_SECTIONS], pa1[AFM_DET_SECTIONS];
  /* the amplitude ADC over [0, adc_step 2^bits) */
  int adc_on;
  double adc_step, adc_top_code;
  /* the geometry under the tip */
  int geo_on;
  double tilt_x, tilt_y, bow, xz, drift_x, drift_y, drift_z;
  double origin_x, origin_y;  /* the sample geom's world x, y with the scanner at rest, m */
  int ntones;
  double tone_amp[AFM_MAX_TONES], tone_omega[AFM_MAX_TONES];
} afm_instrument;

/* The detector's state slots for a density (m/sqrt(Hz)) and a corner (Hz): 0 (off), 1
 * (white: the counter) or AFM_DET_STATE_PINK. */
int afm_detector_state_size(double density, double corner);

/* The detector for a one-sided density (m/sqrt(Hz)) and a 1/f corner (Hz, 0: white
 * only) sampled every dt (s), seeded from seed: its PSD is density^2 (1 + corner / f)
 * from about 2e-5 corner up (within 0.25 dB; flat below). */
void afm_detector_design(afm_instrument* in, double density, double corner, double dt,
                         uint64_t seed);

/* One sample of the detector's noise (m) from its standard normals w (1, or 2 with the
 * 1/f part: afm_detector_normals); st its state (afm_detector_state_size), st[0] the
 * counter of the normals drawn, which the caller keeps. */
static inline double afm_detector_sample(const afm_instrument* in, double* st,
                                         const double* w);

/* The ADC's reading of a value v in [0, range): its nearest code's value. */
static inline double afm_adc(const afm_instrument* in, double v) {
  double code = __builtin_floor(v / in->adc_step + 0.5);
  if (code < 0.0) code = 0.0;
  if (code > in->adc_top_code) code = in->adc_top_code;
  return code * in->adc_step;
}

/* The surface's offset (m) at time t (s) under sample point (u, v) (m, the sample's own
 * frame, drift applied), the scanner at (x, y) (m, from rest): tilt, bow, coupling, z drift
 * and the floor's vibration. */
double afm_instrument_height(const afm_instrument* in, double t, double u, double v,
                             double x, double y);

/* ------------------------------------------------------------------------ */

static inline double afm_detector_sample(const afm_instrument* in, double* st,
                                         const double* w) {
  double n = in->det_white * w[0];
  if (in->det_pink) {
    /* st[1 + k]: section k's last input (section k - 1's last output) */
    double x = in->det_pink_in * w[1];
    for (int k = 0; k < AFM_DET_SECTIONS; k++) {
      const double y = in->pb0[k] * x + in->pb1[k] * st[1 + k] - in->pa1[k] * st[2 + k];
      st[1 + k] = x;
      x = y;
    }
    st[1 + AFM_DET_SECTIONS] = x;
    n += x;
  }
  return n;
}

#endif  /* AFMSIM_AFM_INSTRUMENT_H_ */
