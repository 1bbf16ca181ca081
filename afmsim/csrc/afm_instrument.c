/* afmsim: the probe side of the instrument (see afm_instrument.h): the detector's 1/f
 * shaping, designed once, and the geometry under the tip. */
#include "afm_instrument.h"

#include <math.h>

#ifndef M_PI
#define M_PI 3.14159265358979323846
#endif

/* sections a decade: r = 10 between poles, each zero half-way (in log) to the next pole,
 * so that the cascade falls 10 dB a decade on average (ripple 0.25 dB) */
#define SECTIONS_PER_DECADE 1.0

int afm_detector_state_size(double density, double corner) {
  if (!(density > 0.0)) return 0;
  return corner > 0.0 ? AFM_DET_STATE_PINK : 1;
}

/* |H(f)|^2 of the unit cascade: poles at r^k, zeros at r^(k + 1/2), k = 0..K-1 (rad/s
 * and frequency alike: a ratio of s-plane distances) */
static double unit_gain2(double f, double r) {
  double g = 1.0, p = 1.0;
  const double sr = sqrt(r);
  for (int k = 0; k < AFM_DET_SECTIONS; k++, p *= r) {
    const double z = p * sr;
    g *= (f * f + z * z) / (f * f + p * p);
  }
  return g;
}

/* The unit cascade's 1/f level c: (|H|^2 - 1) f, its geometric mean over the two middle
 * decades of the band (the shelves' ripple averages out there). */
static double unit_pink_level(double r) {
  const double mid = 0.5 * (AFM_DET_SECTIONS - 1) / SECTIONS_PER_DECADE;  /* decades */
  const int n = 81;
  double acc = 0.0;
  for (int i = 0; i < n; i++) {
    const double f = pow(10.0, mid - 1.0 + 2.0 * i / (n - 1));
    acc += log((unit_gain2(f, r) - 1.0) * f);
  }
  return exp(acc / n);
}

/* one shelf (s + wz) / (s + wp) by the bilinear transform at sample rate fs, its corners
 * pre-warped (fz, fp in Hz): y = b0 x + b1 x' - a1 y' */
static void shelf(double fz, double fp, double fs, double* b0, double* b1, double* a1) {
  const double kk = 2.0 * fs;
  const double wz = kk * tan(M_PI * fz / fs), wp = kk * tan(M_PI * fp / fs);
  *b0 = (kk + wz) / (kk + wp);
  *b1 = (wz - kk) / (kk + wp);
  *a1 = (wp - kk) / (kk + wp);
}

/* White: density^2 is the one-sided PSD, so a sample's variance is density^2 fs / 2.
 * 1/f: a fraction AFM_DET_PINK_TOP of that power goes through the cascade, scaled in
 * frequency so that its excess over its own flat top, AFM_DET_PINK_TOP (|H|^2 - 1), is
 * corner / f; the rest is white. The sum's PSD is density^2 (1 + corner / f). */
void afm_detector_design(afm_instrument* in, double density, double corner, double dt,
                         uint64_t seed) {
  const double fs = 1.0 / dt, sigma = density * sqrt(0.5 * fs);
  in->det_on = density > 0.0;
  in->det_pink = in->det_on && corner > 0.0;
  in->det_seed = seed ^ 0x6A09E667F3BCC909ull;  /* a stream apart from the thermal noise's */
  in->det_white = in->det_pink ? sigma * sqrt(1.0 - AFM_DET_PINK_TOP) : sigma;
  in->det_pink_in = in->det_pink ? sigma * sqrt(AFM_DET_PINK_TOP) : 0.0;
  if (!in->det_pink) return;
  const double r = pow(10.0, 1.0 / SECTIONS_PER_DECADE);
  const double scale = corner / AFM_DET_PINK_TOP / unit_pink_level(r);  /* Hz per unit */
  double p = scale;
  for (int k = 0; k < AFM_DET_SECTIONS; k++, p *= r)
    shelf(p * sqrt(r), p, fs, &in->pb0[k], &in->pb1[k], &in->pa1[k]);
}

double afm_instrument_height(const afm_instrument* in, double t, double u, double v,
                             double x, double y) {
  double dz = in->tilt_x * u + in->tilt_y * v + in->bow * (x * x + y * y) + in->xz * x +
              in->drift_z * t;
  for (int i = 0; i < in->ntones; i++) dz += in->tone_amp[i] * sin(in->tone_omega[i] * t);
  return dz;
}
