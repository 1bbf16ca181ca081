/* afmsim: the tip's path over a sub-step of the fast mode, for afm_fast.c: bounds of
 * the gap, the step's extrema (smallest gap, largest force) on the Hermite path, the
 * force law's events and whether a step can reach them, and Hertz's singular ends; static,
 * for the one file that includes it, which compiles them in as before. */
#ifndef AFMSIM_AFM_FAST_PATH_H_
#define AFMSIM_AFM_FAST_PATH_H_

#include "afm_plugin.h"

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
 * t1 = t0 + h (drive force fd0, fd1 at the ends, tip-sample force f0 at the start):
 * at its ends (the force at the start, which is the exact state's; the end's is the
 * next step's start, or the MuJoCo step's last force) and, where the gap has its
 * minimum inside the step, on the quintic Hermite path through the ends' gaps, rates
 * and second derivatives. Not at the RK4 stages between: their states are predictions
 * (the second's pushed by the start's force alone), whose gaps in contact overshoot the
 * path's (peak forces 0.4 % high at 60 steps per cycle). Without viscosity each force
 * law here is largest at the smallest gap a step reaches where it is repulsive (the
 * force rises with indentation), and at the largest where it is attractive only (it
 * rises with distance); with it (in contact at an end or inside), the largest force on
 * the path is searched for. */
static inline void extrema(const afm_data* a, const afm_contact* k, const double* x0,
                           double t0, double fd0, double f0, const double* x1, double fd1,
                           double h, double* fmax, double* gmin) {
  double e0[3], e1[3];
  gap_state(a, x0, t0, k, fd0, f0, 0, e0);
  gap_state(a, x1, t0 + h, k, fd1, 0.0, 0, e1);
  const double lo = e0[0] < e1[0] ? e0[0] : e1[0];
  if (lo < *gmin) *gmin = lo;
  if (f0 > *fmax) *fmax = f0;
  const afm_force_params* p = k->force;
  const int inside = e0[1] < 0.0 && e1[1] > 0.0;  /* a minimum of the gap inside */
  const int viscous = p->viscosity > 0.0 &&
      (inside || lo < (p->model == AFM_FORCE_DMT ? p->a0 : 0.0));
  /* a maximum of the gap inside, while no force so far is repulsive: the attraction is
   * weakest, the force largest, at the largest gap */
  const int top = !viscous && e0[1] > 0.0 && e1[1] < 0.0 && *fmax < 0.0;
  if (!inside && !viscous && !top) return;
  /* Where the gap curves upwards over the step, as at the bottom of a swing, it lies
   * above both tangents at the ends: max(g0 + r0 t, g1 - r1 (h - t)) >= max(g0 - h |r0|,
   * g1 - h r1). A step that cannot come below the smallest gap so far (with a factor 2
   * on that bound) cannot hold the smallest gap, nor, without viscosity, the largest
   * force (which is at the smallest gap); it is not searched. */
  const double floor0 = e0[0] + 2.0 * h * e0[1], floor1 = e1[0] - 2.0 * h * e1[1];
  if (inside && !viscous && (floor0 > floor1 ? floor0 : floor1) > *gmin) return;
  const double f1 = afm_force(p, e1[0], e1[1], k->jkr_contact);
  gap_state(a, x0, t0, k, fd0, f0, 1, e0);
  gap_state(a, x1, t0 + h, k, fd1, f1, 1, e1);
  double s = -1.0, f;
  if (top) {  /* the smallest of the negated gap */
    const double n0[3] = {-e0[0], -e0[1], -e0[2]}, n1[3] = {-e1[0], -e1[1], -e1[2]};
    const double gtop = -afm_hermite5_min(n0, n1, h, &s);
    if (s < 0.0) return;
    f = afm_force(p, gtop, 0.0, k->jkr_contact);
  } else {
    double gs = lo;
    if (inside) {
      gs = afm_hermite5_min(e0, e1, h, &s);
      if (s >= 0.0 && gs < *gmin) *gmin = gs;
    }
    if (viscous && inside) {
      f = hermite_peak_force(p, k->jkr_contact, e0, e1, h);
    } else if (viscous) {
      /* searched only where the parabola through the forces at the ends and at the
       * midpoint of the path rises at the start and falls at the end (a peak inside);
       * else the largest of the three */
      double g, r, dd;
      afm_hermite5(e0, e1, h, 0.5, &g, &r, &dd);
      const double fm = afm_force(p, g, r, k->jkr_contact);
      const double cq = 2.0 * (f0 - 2.0 * fm + f1), bq = f1 - f0 - cq;
      if (cq < 0.0 && bq > 0.0 && bq + 2.0 * cq < 0.0)
        f = hermite_peak_force(p, k->jkr_contact, e0, e1, h);
      else
        f = fm > f1 ? fm : f1;
    } else if (s >= 0.0) f = afm_force(p, gs, 0.0, k->jkr_contact);
    else return;
  }
  if (f > *fmax) *fmax = f;
}

/* extrema() for a coarse step whose gap stays above low, the bound gap_bound gave
 * before it: where low is above the smallest gap so far and beyond 2 a0 (where every
 * force law here rises with the gap and none depends on its rate: attraction only) and
 * a force so far was repulsive, neither the step's gaps nor its forces can set a new
 * extremum but its start's; the same numbers as extrema(), without its work. */
static inline void extrema_coarse(const afm_data* a, const afm_contact* k, double low,
                                  const double* x0, double t0, double fd0, double f0,
                                  const double* x1, double fd1, double h, double* fmax,
                                  double* gmin) {
  if (low > *gmin && low > 2.0 * a->force.a0 && *fmax >= 0.0) {
    if (f0 > *fmax) *fmax = f0;
    return;
  }
  extrema(a, k, x0, t0, fd0, f0, x1, fd1, h, fmax, gmin);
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

/* A piece that starts (at_start) or ends where the tip enters or leaves Hertz's contact,
 * whose force there rises as s^3/2 (s the time from that end): its update and mean force
 * by weights on the RK4 stages exact for a + b s^3/2 + c s^5/2 instead of 1/6, 2/3, 1/6
 * (on s^3/2 RK4's read 0.6 % off). Not for DMT, whose error there is the attraction's
 * outside a0 (with them its peak force moved from 5e-4 to 1.1e-3 of the converged plant's
 * at 100 steps per cycle; Hertz's from 6e-4 to 1.5e-4). cj: the piece's propagators,
 * out its stages. */
static void singular_end(const afm_data* a, const afm_cantilever* cj, double* x,
                         afm_substep_out* out, int at_start) {
  const double w0 = at_start ? AFM_S32_NEAR : AFM_S32_FAR;
  const double w1 = at_start ? AFM_S32_FAR : AFM_S32_NEAR;
  const double d0 = w0 - 1.0 / 6.0, dm = AFM_S32_MID - 2.0 / 3.0, d1 = w1 - 1.0 / 6.0;
  const double f0 = out->start_force, fm = out->mid_force, f1 = out->end_force;
  for (int n = 0; n < a->cant.nmodes; n++) {
    const double hm = cj->h / a->cant.mass[n];
    const double* e1 = cj->e_half[n];
    const double* e2 = cj->e_full[n];
    x[2 * n] += hm * (d0 * f0 * e2[1] + dm * fm * e1[1]);
    x[2 * n + 1] += hm * (d0 * f0 * e2[3] + dm * fm * e1[3] + d1 * f1);
  }
  out->mean_force = w0 * f0 + AFM_S32_MID * fm + w1 * f1;
}

#endif  /* AFMSIM_AFM_FAST_PATH_H_ */
