/* afmsim: the z stage's piezo and converters (see afm_piezo.h). */
#include "afm_piezo.h"

#include <math.h>
#include <string.h>

double afm_quantise(double v, double lo, double lsb) {
  return lo + round((v - lo) / lsb) * lsb;
}

double afm_converter_lsb(int bits, double lo, double hi) {
  return bits > 0 ? (hi - lo) / (ldexp(1.0, bits) - 1.0) : 0.0;
}

/* Over a full-travel symmetric cycle (amplitude A) operator i spans 2 (A - r_i) and
 * opens the loop's middle by 2 min(r_i, A - r_i): the ratio's numerator and
 * denominator over the operators i >= 1, in units of A. */
static void loop_sums(int n, double* width, double* span) {
  *width = *span = 0.0;
  for (int i = 1; i < n; i++) {
    const double r = (double)i / n;
    *width += 2.0 * fmin(r, 1.0 - r);
    *span += 2.0 * (1.0 - r);
  }
}

double afm_hysteresis_max_ratio(int n) {
  double width, span;
  loop_sums(n, &width, &span);
  return span > 0.0 ? width / span : 0.0;
}

int afm_piezo_hysteresis(afm_piezo* p, double ratio, int n, double lo, double hi) {
  p->centre = 0.5 * (lo + hi);
  p->half = 0.5 * (hi - lo);
  p->nplay = 0;
  if (n == 0 || ratio == 0.0) return 0;
  if (!(ratio < afm_hysteresis_max_ratio(n))) return -1;
  double width, span;
  loop_sums(n, &width, &span);
  /* width w = 2 ratio (the loop over the cycle's span of 2), span 2 w0 + w span = 2 */
  const double w = 2.0 * ratio / width;
  p->nplay = n;
  p->r[0] = 0.0;
  p->w[0] = 1.0 - 0.5 * w * span;
  for (int i = 1; i < n; i++) {
    p->r[i] = p->half * i / n;
    p->w[i] = w;
  }
  return 0;
}

int afm_piezo_creep(afm_piezo* p, double ratio, double tmin, double tmax, double h) {
  p->nkelvin = 0;
  if (ratio == 0.0) return 0;
  const double t0 = tmin / 10.0;
  const int n = (int)ceil(AFM_KELVIN_PER_DECADE * log10(100.0 * tmax / t0) - 1e-9) + 1;
  if (n > AFM_MAX_KELVIN) return -1;
  const double jk = ratio / AFM_KELVIN_PER_DECADE;  /* ratio a decade */
  double at_tmin = 0.0, total = 0.0;
  for (int k = 0; k < n; k++) {
    const double tau = t0 * pow(10.0, (double)k / AFM_KELVIN_PER_DECADE);
    p->keep[k] = exp(-h / tau);
    at_tmin += jk * -expm1(-tmin / tau);
    total += jk;
  }
  const double j0 = 1.0 - at_tmin;
  if (!(j0 > 0.0)) return -1;
  total += j0;
  p->j0 = j0 / total;
  for (int k = 0; k < n; k++) p->j[k] = jk / total;
  p->nkelvin = n;
  return 0;
}

void afm_piezo_rest(const afm_piezo* p, double v, double* play, double* kelvin) {
  for (int i = 0; i < p->nplay; i++) play[i] = (v - p->centre) * (1.0 - p->r[i] / p->half);
  for (int k = 0; k < p->nkelvin; k++) kelvin[k] = p->j[k] * v;
}

double afm_piezo_step(const afm_piezo* p, double v, double* play, double* kelvin) {
  double y = v;
  if (p->nplay) {
    const double u = v - p->centre;
    y = p->centre;
    for (int i = 0; i < p->nplay; i++) {
      const double f = fmax(u - p->r[i], fmin(u + p->r[i], play[i]));
      play[i] = f;
      y += p->w[i] * f;
    }
  }
  if (p->nkelvin) {
    double out = p->j0 * y;
    for (int k = 0; k < p->nkelvin; k++) {
      kelvin[k] = p->keep[k] * kelvin[k] + (1.0 - p->keep[k]) * p->j[k] * y;
      out += kelvin[k];
    }
    y = out;
  }
  return y;
}
