/* afmsim: pure C physics of the tapping-mode AFM probe (see afm_physics.h): force laws,
 * low-pass cascades, the cantilever's exact-propagator steps and the gap between
 * their stages; the heightfield's dilation is in afm_heightfield.c, the noise in
 * afm_noise.c. */
#include "afm_physics.h"

#include <float.h>
#include <math.h>
#include <string.h>

#ifndef M_PI
#define M_PI 3.14159265358979323846
#endif

/* ------------------------------------------------------------------------ */
/* force laws                                                                */

double afm_effective_modulus(double e_tip, double nu_tip, double e_sample, double nu_sample) {
  return 1.0 / ((1.0 - nu_tip * nu_tip) / e_tip + (1.0 - nu_sample * nu_sample) / e_sample);
}

void afm_force_prepare(afm_force_params* p) {
  p->sqrt_r = sqrt(p->radius);
  p->vdw = p->hamaker * p->radius / 6.0;
  p->elastic = (4.0 / 3.0) * p->estar * p->sqrt_r;
}

double afm_indentation(const afm_force_params* p, double gap) {
  if (p->model == AFM_FORCE_DMT || p->model == AFM_FORCE_LJ) return p->a0 - gap;
  return -gap;
}

/* Kelvin-Voigt term added to DMT or Hertz (Garcia, dForce): -eta sqrt(R delta) ddot,
 * repulsive while the gap closes. */
static double kelvin_voigt(const afm_force_params* p, double delta, double gap_rate) {
  if (p->viscosity == 0.0 || delta <= 0.0) return 0.0;
  return -p->viscosity * p->sqrt_r * sqrt(delta) * gap_rate;
}

static inline double dissipation(const afm_force_params* p, double gap, double gap_rate) {
  /* power the Kelvin-Voigt term takes from the motion: eta sqrt(R delta) ddot^2 */
  if (p->viscosity == 0.0) return 0.0;
  double delta = (p->model == AFM_FORCE_DMT) ? p->a0 - gap : -gap;
  if (delta <= 0.0) return 0.0;
  return p->viscosity * p->sqrt_r * sqrt(delta) * gap_rate * gap_rate;
}

double afm_dissipated_power(const afm_force_params* p, double gap, double gap_rate) {
  return dissipation(p, gap, gap_rate);
}

static double jkr_c(const afm_force_params* p) {
  return sqrt(2.0 * M_PI * p->adhesion / p->estar);
}

double afm_jkr_contact_radius(const afm_force_params* p, double delta) {
  /* delta = a^2/R - c sqrt(a); with s = sqrt(a): f(s) = s^4/R - c s - delta.
   * f is convex on s > 0, so Newton from a point where f >= 0 on the stable
   * branch converges monotonically from above. */
  const double r = p->radius, c = jkr_c(p);
  double s = cbrt(2.0 * c * r);
  if (delta > 0.0) {
    double s_hertz = sqrt(sqrt(2.0 * delta * r));
    if (s_hertz > s) s = s_hertz;
  }
  const double s_crit = cbrt(c * r / 4.0);
  for (int it = 0; it < 200; it++) {
    double f = s * s * s * s / r - c * s - delta;
    double fp = 4.0 * s * s * s / r - c;
    if (fp <= 0.0) break;
    double ds = f / fp;
    s -= ds;
    if (s < s_crit) { s = s_crit; break; }
    if (fabs(ds) <= 4.0 * DBL_EPSILON * s) break;
  }
  return s * s;
}

double afm_jkr_loop_energy(const afm_force_params* p) {
  /* -integral of F d(delta) from delta_c to 0 along the contact branch, in the
   * contact radius a: delta(a) = a^2/R - c sqrt(a), F(a) = 4 E* a^3 / 3R -
   * sqrt(8 pi w E* a^3); composite Simpson, 4000 intervals (smooth integrand) */
  const double r = p->radius, c = jkr_c(p), e = p->estar, w = p->adhesion;
  const double s_crit = cbrt(c * r / 4.0);
  const double a_lo = s_crit * s_crit, a_hi = cbrt(2.0 * M_PI * w * r * r / e);
  const int n = 4000;
  const double da = (a_hi - a_lo) / n;
  double sum = 0.0;
  for (int i = 0; i <= n; i++) {
    double a = a_lo + i * da;
    double f = 4.0 * e * a * a * a / (3.0 * r) - sqrt(8.0 * M_PI * w * e * a * a * a);
    double dd = 2.0 * a / r - 0.5 * c / sqrt(a);
    double wt = (i == 0 || i == n) ? 1.0 : (i % 2 ? 4.0 : 2.0);
    sum += wt * f * dd;
  }
  return -sum * da / 3.0;
}

double afm_jkr_critical_indentation(const afm_force_params* p) {
  const double r = p->radius, c = jkr_c(p);
  const double s_crit = cbrt(c * r / 4.0);
  const double a_crit = s_crit * s_crit;
  return a_crit * a_crit / r - c * s_crit;
}

int afm_jkr_update_contact(const afm_force_params* p, double gap, int jkr_contact) {
  const double delta = -gap;
  if (!jkr_contact) return delta >= 0.0;
  return delta >= afm_jkr_critical_indentation(p);
}

static inline double force_eval(const afm_force_params* p, double gap, double gap_rate,
                                int jkr_contact) {
  const double r = p->radius;
  switch (p->model) {
    case AFM_FORCE_DMT: {
      /* F = -HR/(6 d^2) for d > a0; -HR/(6 a0^2) + 4/3 E* sqrt(R) (a0 - d)^3/2 */
      if (gap > p->a0) return -p->vdw / (gap * gap);
      double delta = p->a0 - gap;
      return -p->vdw / (p->a0 * p->a0) + p->elastic * delta * sqrt(delta)
             + kelvin_voigt(p, delta, gap_rate);
    }
    case AFM_FORCE_HERTZ: {
      double delta = -gap;
      if (delta <= 0.0) return 0.0;
      return p->elastic * delta * sqrt(delta) + kelvin_voigt(p, delta, gap_rate);
    }
    case AFM_FORCE_LJ: {
      /* sphere-flat integral of a 6-12 pair potential, zero force at d = a0:
       * F = -HR/(6 d^2) [1 - (a0/d)^6] */
      double g = gap > 0.05 * p->a0 ? gap : 0.05 * p->a0;  /* keep it finite */
      double s2 = (p->a0 / g) * (p->a0 / g);
      return -p->vdw / (g * g) * (1.0 - s2 * s2 * s2);
    }
    case AFM_FORCE_JKR: {
      if (!jkr_contact) return 0.0;
      double delta = -gap;
      double a = afm_jkr_contact_radius(p, delta);
      return 4.0 * p->estar * a * a * a / (3.0 * r)
             - sqrt(8.0 * M_PI * p->adhesion * p->estar * a * a * a);
    }
    default:
      return 0.0;
  }
}

double afm_force(const afm_force_params* p, double gap, double gap_rate, int jkr_contact) {
  return force_eval(p, gap, gap_rate, jkr_contact);
}

double afm_force_stiffness(const afm_force_params* p, double gap, int jkr_contact) {
  switch (p->model) {
    case AFM_FORCE_DMT:
      if (gap > p->a0) return 2.0 * p->vdw / (gap * gap * gap);
      return 1.5 * p->elastic * sqrt(p->a0 - gap);
    case AFM_FORCE_HERTZ:
      return gap < 0.0 ? 1.5 * p->elastic * sqrt(-gap) : 0.0;
    case AFM_FORCE_LJ: {
      /* dF/dd = HR/(6 d^3) [2 - 8 (a0/d)^6], at the clamp's edge below it */
      double g = gap > 0.05 * p->a0 ? gap : 0.05 * p->a0;
      double s2 = (p->a0 / g) * (p->a0 / g);
      return fabs(p->vdw / (g * g * g) * (2.0 - 8.0 * s2 * s2 * s2));
    }
    case AFM_FORCE_JKR:
      /* the contact's elastic stiffness 2 E* a (contact radius a), not dF/d(delta), which
       * grows without bound towards pull-off, where the branch ends with a vertical
       * tangent (F ~ sqrt(delta - delta_c)): the steps are graded towards it there */
      return jkr_contact ? 2.0 * p->estar * afm_jkr_contact_radius(p, -gap) : 0.0;
    default:
      return 0.0;
  }
}

/* ------------------------------------------------------------------------ */
/* low-pass cascades                                                         */

double afm_lowpass_alpha(int order, double bandwidth_hz, double h) {
  /* n equal sections have |H|^2 = (1 + (f/fc)^2)^-n: -3 dB at fc sqrt(2^(1/n) - 1) */
  double fc = bandwidth_hz / sqrt(pow(2.0, 1.0 / order) - 1.0);
  return -expm1(-2.0 * M_PI * fc * h);
}

/* ------------------------------------------------------------------------ */
/* cantilever                                                                */

void afm_sincos(double x, double* s, double* c) {
  if (fabs(x) <= AFM_SMALL_ANGLE) {
    /* to x^9 and x^10: the first terms left out are below 1.6e-20 and 5e-24 of the
     * results */
    const double x2 = x * x;
    *s = x - x * x2 * (1.0 / 6.0 - x2 * (1.0 / 120.0 - x2 * (1.0 / 5040.0
                                                            - x2 * (1.0 / 362880.0))));
    *c = 1.0 - x2 * (0.5 - x2 * (1.0 / 24.0 - x2 * (1.0 / 720.0 - x2 * (1.0 / 40320.0
                                                                     - x2 / 3628800.0))));
  } else {
    *s = sin(x);
    *c = cos(x);
  }
}

double afm_exp(double x) {
  if (fabs(x) <= AFM_SMALL_EXP)  /* to x^7: the first term left out is below 2.6e-21 */
    return 1.0 + x * (1.0 + x * (1.0 / 2.0 + x * (1.0 / 6.0 + x * (1.0 / 24.0
               + x * (1.0 / 120.0 + x * (1.0 / 720.0 + x * (1.0 / 5040.0)))))));
  return exp(x);
}

static void damped_propagator(double w, double q, double t, double e[4]) {
  /* exact flow of x'' + (w/Q) x' + w^2 x = 0 over t (underdamped, Q > 1/2) */
  double sigma = 0.5 * w / q;
  double wd = w * sqrt(1.0 - 0.25 / (q * q));
  double ex = afm_exp(-sigma * t), cs, sn;
  afm_sincos(wd * t, &sn, &cs);
  e[0] = ex * (cs + sigma / wd * sn);
  e[1] = ex * sn / wd;
  e[2] = -ex * w * w / wd * sn;
  e[3] = ex * (cs - sigma / wd * sn);
}

int afm_cantilever_prepare(afm_cantilever* c, double h) {
  if (c->nmodes < 1 || c->nmodes > AFM_MAX_MODES || !(h > 0.0)) return -1;
  memset(c->noise_chol, 0, sizeof(c->noise_chol));
  for (int n = 0; n < c->nmodes; n++) {
    if (!(c->mass[n] > 0.0) || !(c->omega[n] > 0.0) || !(c->q[n] > 0.5)) return -1;
    damped_propagator(c->omega[n], c->q[n], 0.5 * h, c->e_half[n]);
    damped_propagator(c->omega[n], c->q[n], h, c->e_full[n]);
  }
  c->h = h;
  return 0;
}

void afm_cantilever_retime(afm_cantilever* c, double h) {
  for (int n = 0; n < c->nmodes; n++) {
    const double* a = c->e_half[n];
    damped_propagator(c->omega[n], c->q[n], 0.5 * h, c->e_half[n]);
    double* e = c->e_full[n];
    e[0] = a[0] * a[0] + a[1] * a[2];
    e[1] = a[0] * a[1] + a[1] * a[3];
    e[2] = a[2] * a[0] + a[3] * a[2];
    e[3] = a[2] * a[1] + a[3] * a[3];
  }
  c->h = h;
}

void afm_drive_response_init(const afm_cantilever* c, double force, double omega,
                             afm_drive_response* r) {
  /* z = Re(Z e^{i theta}), Z = F / (k - m w^2 + i c w) for each mode */
  r->omega = omega;
  for (int n = 0; n < c->nmodes; n++) {
    double m = c->mass[n], wn = c->omega[n];
    double re = m * (wn * wn - omega * omega), im = m * wn / c->q[n] * omega;
    double den = re * re + im * im, f = force * c->drive[n];
    r->zr[n] = f * re / den;
    r->zi[n] = -f * im / den;
  }
}

/* the driven steady state of mode n at drive phase (cs, sn) */
static inline void particular(const afm_drive_response* r, int n, double cs, double sn,
                              double* q, double* v) {
  *q = r->zr[n] * cs - r->zi[n] * sn;
  *v = -r->omega * (r->zr[n] * sn + r->zi[n] * cs);
}

/* tip-sample force at modal positions/velocities x and interval time tau */
static inline double stage_force(const afm_cantilever* c, const double* x, double tau,
                                 const afm_contact* k, double* gap_out, double* rate_out,
                                 const double* known) {
  double z = 0.0, zdot = 0.0;
  for (int n = 0; n < c->nmodes; n++) { z += x[2 * n]; zdot += x[2 * n + 1]; }
  double gap = k->tip_rest + z - (k->surface0 + k->surface_rate * tau);
  double rate = zdot - k->surface_rate;
  *gap_out = gap;
  *rate_out = rate;
  return known ? *known : force_eval(k->force, gap, rate, k->jkr_contact);
}

/* afm_cantilever_step written out for one mode: the default cantilever's hot loop. */
static void step_one_mode(const afm_cantilever* c, double* x, double t, const afm_contact* k,
                          const afm_drive_response* dr, const double cs[6],
                          const double* start_force, afm_substep_out* out) {
  const double h = c->h, hm = h / c->mass[0];
  const double* e1 = c->e_half[0];
  const double* e2 = c->e_full[0];
  const double zr = dr->zr[0], zi = dr->zi[0], w = dr->omega;
  const double p0q = zr * cs[0] - zi * cs[1], p0v = -w * (zr * cs[1] + zi * cs[0]);
  const double p1q = zr * cs[2] - zi * cs[3], p1v = -w * (zr * cs[3] + zi * cs[2]);
  const double p2q = zr * cs[4] - zi * cs[5], p2v = -w * (zr * cs[5] + zi * cs[4]);
  const double yq = x[0] - p0q, yv = x[1] - p0v;
  const double aq = e1[0] * yq + e1[1] * yv, av = e1[2] * yq + e1[3] * yv;
  const double bq = e2[0] * yq + e2[1] * yv, bv = e2[2] * yq + e2[3] * yv;
  const double sr = k->surface_rate;
  const double base = k->tip_rest - (k->surface0 + sr * t);
  const afm_force_params* p = k->force;
  const int jc = k->jkr_contact;
  double g1, g2, g3, g4, f1, f2, f3, f4, r1, r2, r3, r4, gmin, uq, uv;

  g1 = base + x[0]; r1 = x[1] - sr; gmin = g1;
  f1 = start_force ? *start_force : force_eval(p, g1, r1, jc);
  const double ka = hm * f1;
  uq = aq + 0.5 * ka * e1[1] + p1q; uv = av + 0.5 * ka * e1[3] + p1v;
  g2 = base - sr * 0.5 * h + uq; r2 = uv - sr; if (g2 < gmin) gmin = g2;
  f2 = force_eval(p, g2, r2, jc);
  const double kb = hm * f2;
  uq = aq + p1q; uv = av + 0.5 * kb + p1v;
  g3 = base - sr * 0.5 * h + uq; r3 = uv - sr; if (g3 < gmin) gmin = g3;
  f3 = force_eval(p, g3, r3, jc);
  const double kc = hm * f3;
  uq = bq + kc * e1[1] + p2q; uv = bv + kc * e1[3] + p2v;
  g4 = base - sr * h + uq; r4 = uv - sr; if (g4 < gmin) gmin = g4;
  f4 = force_eval(p, g4, r4, jc);
  const double kd = hm * f4;
  const double bc = kb + kc;
  x[0] = bq + (ka * e2[1] + 2.0 * bc * e1[1]) / 6.0 + p2q;
  x[1] = bv + (ka * e2[3] + 2.0 * bc * e1[3] + kd) / 6.0 + p2v;

  out->mean_force = (f1 + 2.0 * (f2 + f3) + f4) / 6.0;
  out->start_force = f1;
  out->mid_force = 0.5 * (f2 + f3);
  out->end_force = f4;
  double fmax = f1 > f2 ? f1 : f2;
  if (f3 > fmax) fmax = f3;
  if (f4 > fmax) fmax = f4;
  out->max_force = fmax;
  out->min_gap = gmin;
  out->work = 0.0;
  if (p->viscosity != 0.0) {
    const double p1 = dissipation(p, g1, r1), p2 = dissipation(p, g2, r2);
    const double p3 = dissipation(p, g3, r3), p4 = dissipation(p, g4, r4);
    out->work = h * (p1 + 2.0 * (p2 + p3) + p4) / 6.0;
    out->power[0] = p1; out->power[1] = 0.5 * (p2 + p3); out->power[2] = p4;
  }
}

/* The deviation y = x - x_p from the driven steady state x_p obeys the free damped
 * modes plus the tip-sample force, so the drive is integrated exactly and only the
 * tip-sample force goes through the Runge-Kutta stages. */
void afm_cantilever_step(const afm_cantilever* c, double* x, double t, const afm_contact* k,
                         const afm_drive_response* dr, const double cs[6],
                         const double* start_force, afm_substep_out* out) {
  const int nm = c->nmodes;
  if (nm == 1) {
    step_one_mode(c, x, t, k, dr, cs, start_force, out);
    return;
  }
  const double h = c->h;
  double ey[AFM_MAX_MODES][2], fy[AFM_MAX_MODES][2];  /* E_half y, E_full y */
  double xp[3][AFM_MAX_MODES][2];
  double u[2 * AFM_MAX_MODES] = {0};
  double ka[AFM_MAX_MODES], kb[AFM_MAX_MODES], kc[AFM_MAX_MODES];
  double f[4], g[4], r[4];

  for (int n = 0; n < nm; n++) {
    for (int j = 0; j < 3; j++)
      particular(dr, n, cs[2 * j], cs[2 * j + 1], &xp[j][n][0], &xp[j][n][1]);
    const double* e1 = c->e_half[n];
    const double* e2 = c->e_full[n];
    double yq = x[2 * n] - xp[0][n][0], yv = x[2 * n + 1] - xp[0][n][1];
    ey[n][0] = e1[0] * yq + e1[1] * yv;
    ey[n][1] = e1[2] * yq + e1[3] * yv;
    fy[n][0] = e2[0] * yq + e2[1] * yv;
    fy[n][1] = e2[2] * yq + e2[3] * yv;
  }
#define KICK(K, F) \
  for (int n = 0; n < nm; n++) K[n] = h * (F) / c->mass[n];

  f[0] = stage_force(c, x, t, k, &g[0], &r[0], start_force);
  KICK(ka, f[0]);
  for (int n = 0; n < nm; n++) {  /* E_half (y + (0, ka/2)) + x_p(t + h/2) */
    u[2 * n] = ey[n][0] + 0.5 * ka[n] * c->e_half[n][1] + xp[1][n][0];
    u[2 * n + 1] = ey[n][1] + 0.5 * ka[n] * c->e_half[n][3] + xp[1][n][1];
  }
  f[1] = stage_force(c, u, t + 0.5 * h, k, &g[1], &r[1], NULL);
  KICK(kb, f[1]);
  for (int n = 0; n < nm; n++) {  /* E_half y + (0, kb/2) + x_p(t + h/2) */
    u[2 * n] = ey[n][0] + xp[1][n][0];
    u[2 * n + 1] = ey[n][1] + 0.5 * kb[n] + xp[1][n][1];
  }
  f[2] = stage_force(c, u, t + 0.5 * h, k, &g[2], &r[2], NULL);
  KICK(kc, f[2]);
  for (int n = 0; n < nm; n++) {  /* E_full y + E_half (0, kc) + x_p(t + h) */
    u[2 * n] = fy[n][0] + kc[n] * c->e_half[n][1] + xp[2][n][0];
    u[2 * n + 1] = fy[n][1] + kc[n] * c->e_half[n][3] + xp[2][n][1];
  }
  f[3] = stage_force(c, u, t + h, k, &g[3], &r[3], NULL);
  for (int n = 0; n < nm; n++) {
    const double* e1 = c->e_half[n];
    const double* e2 = c->e_full[n];
    double kd = h * f[3] / c->mass[n];
    double bc = kb[n] + kc[n];
    x[2 * n] = fy[n][0] + (ka[n] * e2[1] + 2.0 * bc * e1[1]) / 6.0 + xp[2][n][0];
    x[2 * n + 1] = fy[n][1] + (ka[n] * e2[3] + 2.0 * bc * e1[3] + kd) / 6.0 + xp[2][n][1];
  }
#undef KICK
  out->mean_force = (f[0] + 2.0 * (f[1] + f[2]) + f[3]) / 6.0;
  out->start_force = f[0];
  out->mid_force = 0.5 * (f[1] + f[2]);
  out->end_force = f[3];
  double fmax = f[0], gmin = g[0];
  for (int i = 1; i < 4; i++) {
    if (f[i] > fmax) fmax = f[i];
    if (g[i] < gmin) gmin = g[i];
  }
  out->max_force = fmax;
  out->min_gap = gmin;
  const afm_force_params* p = k->force;
  out->work = 0.0;
  if (p->viscosity != 0.0) {
    double pw[4];
    for (int i = 0; i < 4; i++) pw[i] = dissipation(p, g[i], r[i]);
    out->work = h * (pw[0] + 2.0 * (pw[1] + pw[2]) + pw[3]) / 6.0;
    out->power[0] = pw[0]; out->power[1] = 0.5 * (pw[1] + pw[2]); out->power[2] = pw[3];
  }
}

static void step2_one_mode(const afm_cantilever* c, double* x, double t, const afm_contact* k,
                           const afm_drive_response* dr, const double cs[6],
                           afm_substep_out* out) {
  const double h = c->h, hm = h / c->mass[0];
  const double* e1 = c->e_half[0];
  const double* e2 = c->e_full[0];
  const double zr = dr->zr[0], zi = dr->zi[0], w = dr->omega;
  const double yq = x[0] - (zr * cs[0] - zi * cs[1]);
  const double yv = x[1] + w * (zr * cs[1] + zi * cs[0]);
  const double sr = k->surface_rate;
  const double base = k->tip_rest - (k->surface0 + sr * t);
  const double g0 = base + x[0], r0 = x[1] - sr;
  const double f0 = force_eval(k->force, g0, r0, k->jkr_contact);
  const double vq = yv + 0.5 * hm * f0;
  const double uq = e1[0] * yq + e1[1] * vq + (zr * cs[2] - zi * cs[3]);
  const double uv = e1[2] * yq + e1[3] * vq - w * (zr * cs[3] + zi * cs[2]);
  const double g1 = base - sr * 0.5 * h + uq, r1 = uv - sr;
  const double f1 = force_eval(k->force, g1, r1, k->jkr_contact);
  const double kb = hm * f1;
  x[0] = e2[0] * yq + e2[1] * yv + kb * e1[1] + (zr * cs[4] - zi * cs[5]);
  x[1] = e2[2] * yq + e2[3] * yv + kb * e1[3] - w * (zr * cs[5] + zi * cs[4]);
  out->mean_force = f1;
  out->start_force = f0;
  out->max_force = f0 > f1 ? f0 : f1;
  out->min_gap = g0 < g1 ? g0 : g1;
  out->work = h * dissipation(k->force, g1, r1);
  out->mid_deflection = uq;
}

void afm_cantilever_step2(const afm_cantilever* c, double* x, double t, const afm_contact* k,
                          const afm_drive_response* dr, const double cs[6],
                          afm_substep_out* out) {
  const int nm = c->nmodes;
  if (nm == 1) {
    step2_one_mode(c, x, t, k, dr, cs, out);
    return;
  }
  const double h = c->h;
  double u[2 * AFM_MAX_MODES] = {0}, y[AFM_MAX_MODES][2], xpe[AFM_MAX_MODES][2];
  double g0, r0, g1, r1;
  const double f0 = stage_force(c, x, t, k, &g0, &r0, NULL);
  for (int n = 0; n < nm; n++) {  /* midpoint E_half (y + (0, ka/2)) + x_p(t + h/2) */
    const double* e1 = c->e_half[n];
    double pq, pv;
    particular(dr, n, cs[0], cs[1], &pq, &pv);
    y[n][0] = x[2 * n] - pq;
    y[n][1] = x[2 * n + 1] - pv;
    double vq = y[n][1] + 0.5 * h * f0 / c->mass[n];
    particular(dr, n, cs[2], cs[3], &pq, &pv);
    u[2 * n] = e1[0] * y[n][0] + e1[1] * vq + pq;
    u[2 * n + 1] = e1[2] * y[n][0] + e1[3] * vq + pv;
    particular(dr, n, cs[4], cs[5], &xpe[n][0], &xpe[n][1]);
  }
  const double f1 = stage_force(c, u, t + 0.5 * h, k, &g1, &r1, NULL);
  for (int n = 0; n < nm; n++) {  /* E_full y + E_half (0, kb) + x_p(t + h) */
    const double* e1 = c->e_half[n];
    const double* e2 = c->e_full[n];
    double kb = h * f1 / c->mass[n];
    x[2 * n] = e2[0] * y[n][0] + e2[1] * y[n][1] + kb * e1[1] + xpe[n][0];
    x[2 * n + 1] = e2[2] * y[n][0] + e2[3] * y[n][1] + kb * e1[3] + xpe[n][1];
  }
  out->mean_force = f1;
  out->start_force = f0;
  out->max_force = f0 > f1 ? f0 : f1;
  out->min_gap = g0 < g1 ? g0 : g1;
  out->work = h * dissipation(k->force, g1, r1);
  double zm = 0.0;
  for (int n = 0; n < nm; n++) zm += u[2 * n];
  out->mid_deflection = zm;
}

/* ------------------------------------------------------------------------ */
/* the gap between the stages of a step                                      */

void afm_hermite5(const double e0[3], const double e1[3], double h, double s, double* g,
                  double* rate, double* curv) {
  const double s2 = s * s, s3 = s2 * s, s4 = s3 * s, s5 = s4 * s;
  const double v0 = h * e0[1], v1 = h * e1[1], a0 = h * h * e0[2], a1 = h * h * e1[2];
  const double dg = e1[0] - e0[0];
  /* quintic Hermite basis: g = g0 + H1 v0 + H2 a0 + H3 a1 + H4 v1 + H5 (g1 - g0) */
  *g = e0[0] + (s - 6.0 * s3 + 8.0 * s4 - 3.0 * s5) * v0
     + (0.5 * s2 - 1.5 * s3 + 1.5 * s4 - 0.5 * s5) * a0
     + (0.5 * s3 - s4 + 0.5 * s5) * a1 + (-4.0 * s3 + 7.0 * s4 - 3.0 * s5) * v1
     + (10.0 * s3 - 15.0 * s4 + 6.0 * s5) * dg;
  const double d = (1.0 - 18.0 * s2 + 32.0 * s3 - 15.0 * s4) * v0
                 + (s - 4.5 * s2 + 6.0 * s3 - 2.5 * s4) * a0
                 + (1.5 * s2 - 4.0 * s3 + 2.5 * s4) * a1
                 + (-12.0 * s2 + 28.0 * s3 - 15.0 * s4) * v1
                 + (30.0 * s2 - 60.0 * s3 + 30.0 * s4) * dg;
  const double dd = (-36.0 * s + 96.0 * s2 - 60.0 * s3) * v0
                  + (1.0 - 9.0 * s + 18.0 * s2 - 10.0 * s3) * a0
                  + (3.0 * s - 12.0 * s2 + 10.0 * s3) * a1
                  + (-24.0 * s + 84.0 * s2 - 60.0 * s3) * v1
                  + (60.0 * s - 180.0 * s2 + 120.0 * s3) * dg;
  *rate = d / h;
  *curv = dd / (h * h);
}

double afm_hermite5_min(const double e0[3], const double e1[3], double h, double* s_min) {
  const double lo = e0[0] < e1[0] ? e0[0] : e1[0];
  *s_min = -1.0;
  if (!(e0[1] < 0.0 && e1[1] > 0.0)) return lo;
  /* start from the minimum of the cubic through the values and rates, then Newton on
   * the quintic's rate */
  const double p0 = h * e0[1], p1 = h * e1[1];
  const double a = 6.0 * (e0[0] - e1[0]) + 3.0 * (p0 + p1);
  const double b = 6.0 * (e1[0] - e0[0]) - 4.0 * p0 - 2.0 * p1;
  double s;
  if (fabs(a) <= 1e-12 * (fabs(b) + fabs(p0))) {
    s = -p0 / b;
  } else {
    const double disc = b * b - 4.0 * a * p0;
    const double q = -0.5 * (b + (b >= 0.0 ? sqrt(disc > 0.0 ? disc : 0.0)
                                           : -sqrt(disc > 0.0 ? disc : 0.0)));
    const double sa = q / a, sb = q != 0.0 ? p0 / q : sa;
    s = 2.0 * a * sa + b > 0.0 ? sa : sb;
  }
  if (!(s > 0.0 && s < 1.0)) s = 0.5;
  double g, rate, curv;
  for (int i = 0; i < 8; i++) {
    afm_hermite5(e0, e1, h, s, &g, &rate, &curv);
    if (!(curv > 0.0)) break;
    const double sn = s - rate / (curv * h);
    if (!(sn > 0.0 && sn < 1.0)) break;
    const double ds = sn - s;
    s = sn;
    /* quadratic convergence: the next step would be ~1e-18, below the rounding of the
     * rate (a tolerance of 1e-12 ran to the 8 iterations on rounding alone) */
    if (fabs(ds) < 1e-9) break;
  }
  afm_hermite5(e0, e1, h, s, &g, &rate, &curv);
  if (!(g < lo)) return lo;
  *s_min = s;
  return g;
}

double afm_first_crossing(double g, double rate, double acc, double target, double tmax) {
  const double c0 = g - target, b = rate, a = 0.5 * acc;
  if (c0 == 0.0) return -1.0;
  double r1 = -1.0, r2 = -1.0;
  if (fabs(a) * tmax < 1e-12 * fabs(b)) {  /* linear */
    if (b != 0.0) r1 = -c0 / b;
  } else {
    const double disc = b * b - 4.0 * a * c0;
    if (disc < 0.0) return -1.0;
    /* the cancellation-free pair of roots */
    const double qq = -0.5 * (b + (b >= 0.0 ? sqrt(disc) : -sqrt(disc)));
    r1 = qq / a;
    r2 = qq != 0.0 ? c0 / qq : -1.0;
  }
  double t = -1.0;
  if (r1 > 0.0 && r1 <= tmax) t = r1;
  if (r2 > 0.0 && r2 <= tmax && (t < 0.0 || r2 < t)) t = r2;
  return t;
}
