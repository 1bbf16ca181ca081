/* afmsim: the z stage's piezo and its electronics as pure math (no MuJoCo), for the
 * stage servo plugin (afm_servo.c): the converters' quantisation, the sensor noise's
 * shaping, the Prandtl-Ishlinskii hysteresis and the Kelvin chain of creep. Lengths in
 * m (the drive in the stroke it would give a linear piezo), times in s. */
#ifndef AFMSIM_AFM_PIEZO_H_
#define AFMSIM_AFM_PIEZO_H_

#define AFM_MAX_PLAY 64    /* play operators (hysteresis_operators' bound) */
#define AFM_MAX_KELVIN 40  /* Kelvin elements: 3 a decade over at most 12 decades */
#define AFM_KELVIN_PER_DECADE 3

/* The piezo's stroke as a function of its drive's history.
 * Hysteresis (Kuhnen and Janocha; Al Janaideh, Rakheja and Su): a weighted sum of play
 * operators F_i = max(u - r_i, min(u + r_i, F_i)) of u = v - centre, thresholds r_i = i A / n (A half the
 * travel, i = 0 .. n - 1), the linear one weighted w0, the others alike w; stroke =
 * centre + sum w_i F_i. Creep: stroke = j0 h + sum x_k, each Kelvin element
 * x_k' = (j_k h - x_k) / tau_k, of unit static gain in all. */
typedef struct {
  int nplay;
  double centre, half;  /* of the travel */
  double r[AFM_MAX_PLAY], w[AFM_MAX_PLAY];
  int nkelvin;
  double j0, j[AFM_MAX_KELVIN], keep[AFM_MAX_KELVIN];  /* keep = exp(-h / tau_k) */
} afm_piezo;

/* Round v to the nearest of the codes lo + k lsb (ties away from lo). */
double afm_quantise(double v, double lo, double lsb);

/* The step of a converter of bits over [lo, hi]: (hi - lo) / (2^bits - 1), both ends
 * codes; 0 where bits is 0 (off). */
double afm_converter_lsb(int bits, double lo, double hi);

/* The largest hysteresis_ratio n operators reach (their linear weight 0), 0 for n < 2. */
double afm_hysteresis_max_ratio(int n);

/* Thresholds and weights of n operators over [lo, hi] whose full-travel symmetric cycle
 * spans the travel with the largest width ratio (hi - lo) at its middle; n = 0 (or ratio
 * 0): none. -1 where ratio is not below afm_hysteresis_max_ratio(n). */
int afm_piezo_hysteresis(afm_piezo* p, double ratio, int n, double lo, double hi);

/* The Kelvin chain of creep_ratio per decade within [tmin, tmax] for steps of h: 3 a
 * decade from tmin / 10 to 100 tmax (so that the law holds at both ends to 0.3 % of a
 * decade's creep), weighted alike, j0 such that the response to a unit step is 1 at
 * tmin, then all scaled to a static gain of 1. ratio 0: none. -1 where the span needs
 * more than AFM_MAX_KELVIN elements or j0 would be negative. */
int afm_piezo_creep(afm_piezo* p, double ratio, double tmin, double tmax, double h);

/* The state at rest under the drive v: the operators on their middle line
 * F_i = (v - centre)(1 - r_i / A) and every Kelvin element settled, so that the stroke
 * is v. play: nplay values, kelvin: nkelvin. */
void afm_piezo_rest(const afm_piezo* p, double v, double* play, double* kelvin);

/* One step under the drive v (held over it): the operators, then the creep of their
 * output; returns the stroke at the step's end. */
double afm_piezo_step(const afm_piezo* p, double v, double* play, double* kelvin);

/* One sample of the sensor noise, first-order low-passed white noise:
 * n <- keep n + (1 - keep) sigma z (keep = exp(-2 pi fc h), 0 for white; sigma =
 * density / sqrt(2 h), so that the one-sided density below fc is density). */
static inline double afm_lowpass_noise(double n, double keep, double sigma, double z) {
  return keep * n + (1.0 - keep) * sigma * z;
}

#endif  /* AFMSIM_AFM_PIEZO_H_ */
