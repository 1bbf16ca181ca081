/* afmsim: the probe's fast mode over one MuJoCo step: the cantilever's modes by exact-
 * propagator RK4 sub-steps (fine near the sample, coarse in free flight, two coarse
 * intervals in one far from it), the contact integrator's located events and
 * stiffness-limited pieces, the thermal increments, the step's extrema and the
 * demodulators' samples. */
#include "afm_plugin.h"
#include "afm_fast_path.h"

/* the drive's rotations over the halvings h / 2^l of the fine step, l = 1..AFM_LEVELS,
 * computed as they are first needed in a MuJoCo step (bit l of have) */
typedef struct { afm_rotation r[AFM_LEVELS]; unsigned have; } level_rotations;

/* The contact integrator's contact: on while the tip is in it, t_on its onset, t_grid
 * the origin of its pieces (interval times of the current MuJoCo step), hk their length. */
typedef struct { int on; double t_on, t_grid, hk; } contact_phase;

/* One MuJoCo step of the fast mode: what its sub-steps share. Names used throughout:
 * h the fine step and h_coarse the coarse one (s); h_event the time the contact
 * integrator's event tolerances scale with (afm_data.event_h); (c, sn) the cos and sin
 * of the drive phase now; cs[6] those at a sub-step's start, midpoint and end, as
 * afm_cantilever_step takes them. The plugin's constants a go beside it, as every
 * function's first argument (why: docs/physics.md). */
typedef struct {
  afm_contact k;
  afm_drive_response dr;
  double w, fd;             /* the drive's angular frequency (rad/s) and force (N) */
  double amax0;             /* |gap''| bound from the drive and attraction, m/s^2 */
  afm_rotation rot, rotc;   /* the drive's rotations over h and h_coarse */
  double c, sn;
  int thermal;
  uint64_t ctr;             /* the thermal noise's counter */
  double impulse, work;     /* the step's sums: N s, J */
  double fmax, gmin;        /* the servo period's largest force (N), smallest gap (m) */
  double fprev;             /* contact integrator: |force| last seen, N */
  afm_cantilever piece;     /* the contact integrator's pieces retime a copy */
  level_rotations rotl;
  contact_phase ph;
  afm_cantilever cant_k;    /* the contact's pieces, of ph.hk */
  afm_rotation rot_k;
} fast_step;

/* cs[6] of a step from phase (c, sn) with rotations r over it */
static inline void step_phases(double c, double sn, const afm_rotation* r, double cs[6]) {
  cs[0] = c; cs[1] = sn;
  cs[2] = c * r->ch - sn * r->sh; cs[3] = sn * r->ch + c * r->sh;
  cs[4] = c * r->cf - sn * r->sf; cs[5] = sn * r->cf + c * r->sf;
}

/* The propagators and the drive's rotations for a piece of located_span whose length tau
 * is not the span's base length (level: the stiffness halving it was cut to; event: it
 * ends at an event): the fine step's, a level's, or the retimed piece's. */
static const afm_cantilever* piece_propagators(const afm_data* a, fast_step* S, double tau,
                                               int level, int event, afm_rotation* rp) {
  const double h = a->cant.h;
  const afm_cantilever* cj;
  if (tau == h) {
    cj = &a->cant;
  } else if (!event && level > 0 && tau == h / (double)(1 << level)) {
    cj = &a->cant_l[level - 1];
  } else {
    afm_cantilever_retime(&S->piece, tau);
    cj = &S->piece;
  }
  if (level > 0 && cj == &a->cant_l[level - 1]) {
    if (!(S->rotl.have & (1u << level))) {
      rotation(S->w, tau, &S->rotl.r[level - 1]);
      S->rotl.have |= 1u << level;
    }
    *rp = S->rotl.r[level - 1];
  } else if (cj == &a->cant) {
    *rp = S->rot;
  } else {
    rotation(S->w, tau, rp);
  }
  return cj;
}

/* A piece's length from the contact's time scale: at most theta / w_c, w_c^2 = |dF/dd|
 * sum 1/m_n at the smallest gap it can reach on the force-free path from gap state e
 * (amax its curvature's bound), halving the fine step down to h / 2^AFM_LEVELS; rem the
 * span left; *level the halvings made. */
static double stiff_piece(const afm_data* a, const fast_step* S, const double e[3],
                          double amax, double rem, int* level) {
  double tau = rem;
  *level = 0;
  for (;;) {
    const double low = e[0] - fabs(e[1]) * tau - 0.5 * amax * tau * tau;
    const double wc2 = afm_force_stiffness(&a->force, low, S->k.jkr_contact) * a->inv_mass_sum;
    if (wc2 * tau * tau <= AFM_CONTACT_THETA * AFM_CONTACT_THETA || *level == AFM_LEVELS)
      return tau;
    (*level)++;
    tau = a->cant.h / (double)(1 << *level);
    if (tau > rem) tau = rem;
  }
}

/* A piece of length tau cut at an event inside it: predicted only where the gap, within
 * the reach of its rate and of twice its curvature's bound (with the force last seen,
 * fnear), can cross the event gap ge; the force there is then the step's first stage too
 * (*f, *have_f). Returns the piece's length; *event where it ends at the event. */
static double event_piece(const afm_data* a, fast_step* S, const double* x, double tt, double tau,
                          double amax, double fnear, double ge, double sliver, double e[3],
                          double* f, int* have_f, int* event) {
  const afm_contact* k = &S->k;
  if (!can_cross(e[0] - ge, e[1], tau, (amax + fnear * a->inv_mass_sum) * tau * tau))
    return tau;
  *f = afm_force(&a->force, e[0], e[1], k->jkr_contact);
  *have_f = 1;
  gap_state(a, x, tt, k, S->fd * S->c, *f, 1, e);
  const double tc = afm_first_crossing(e[0], e[1], e[2], ge, tau);
  if (a->force.model == AFM_FORCE_JKR && k->jkr_contact && tc > a->event_h / 16.0) {
    /* towards JKR's pull-off, where F ~ sqrt(delta - delta_c), halves of the time left
     * to it, down to h_event / 16 (RK4's error on the root's singularity falls as the
     * last piece's length^3/2) */
    return 0.5 * tc;
  }
  if (tc > sliver && tc < tau - sliver) {
    *event = 1;
    return tc;
  }
  return tau;
}

/* The sums, the extrema and the drive phase after a piece of located_span from x0 at
 * interval time tt to x (out its stages, cs its phases), and JKR's branch at its event. */
static void piece_done(const afm_data* a, fast_step* S, const double* x0, const double* x,
                       double tt, double tau, const afm_substep_out* out, const double cs[6],
                       int event) {
  S->impulse += out->mean_force * tau;
  S->work += out->work;
  extrema(a, &S->k, x0, tt, S->fd * S->c, out->start_force, x, S->fd * cs[4], tau, &S->fmax,
          &S->gmin);
  S->c = cs[4];
  S->sn = cs[5];
  if (event && a->force.model == AFM_FORCE_JKR) {
    if (S->k.jkr_contact) S->work += a->jkr_loop;  /* pull-off closes the loop */
    S->k.jkr_contact = !S->k.jkr_contact;
  }
}

/* The contact integrator over span (s) from interval time t at the drive phase S->c,
 * S->sn, in pieces, up to the end of the span or of the first piece that ends at an
 * event (returned: the time advanced; S's phase is then that at its end):
 * - from the contact's own time scale (stiff_piece), where the caller found the
 *   interaction stiff enough at the smallest gap the interval can reach (stiff);
 * - at the force law's kink or jump (event_gap, event_piece), where the gap's Taylor
 *   path from the piece's start crosses it, so that no RK4 step straddles it (at fixed
 *   steps the error then depends on where the contact falls between them); JKR changes
 *   branch there. Splits closer than h_event / 64 to a piece's ends are not made (the
 *   error of a kink there is (1/32)^2 of one mid-step), but at JKR's jumps; Newton's
 *   method on the stepped path then puts the end on the event gap.
 * base, base_rot: the propagators and rotations of a piece as long as the span is meant
 * to be. onset: the span starts where the tip entered the contact; events_ok: 0 where
 * the caller has seen enough events in the interval. Why the tolerances scale with
 * h_event and what each weight does: docs/physics.md, "The contact integrator". */
static double located_span(const afm_data* a, fast_step* S, double* x, double t, double span,
                           const afm_cantilever* base, const afm_rotation* base_rot,
                           int stiff, int onset, int events_ok) {
  const int nm = a->cant.nmodes;
  const double he = a->event_h;
  double x0[2 * AFM_MAX_MODES], cs[6], rem = span, tt = t;
  afm_substep_out out;
  const int kv = a->force.viscosity > 0.0;
  const int s32 = a->force.model == AFM_FORCE_HERTZ;  /* singular_end's weights */
  /* at JKR's jumps the force steps by the jump: a piece straddling one errs by it times
   * the overlap, so no sliver is left unsplit there */
  const double sliver = a->force.model == AFM_FORCE_JKR ? 0.0 : he / 64.0;
  double fnear = S->fprev;  /* |force| of the last piece, N */
  while (rem > 0.0) {
    double e[3], amax = S->amax0, ge = 0.0;
    gap_state(a, x, tt, &S->k, 0.0, 0.0, 0, e);
    for (int n = 0; n < nm; n++) {
      const double wn = a->cant.omega[n];
      amax += wn * (wn * fabs(x[2 * n]) + fabs(x[2 * n + 1]));
    }
    int level = 0, event = 0, have_f = 0;
    double tau = stiff ? stiff_piece(a, S, e, amax, rem, &level) : rem, f = 0.0;
    if (events_ok && event_gap(a, S->k.jkr_contact, &ge))
      tau = event_piece(a, S, x, tt, tau, amax, fnear, ge, sliver, e, &f, &have_f, &event);
    if (rem - tau < sliver) tau = rem;  /* no sliver left over */
    const afm_cantilever* cj = base;
    afm_rotation rp = *base_rot;
    for (int n = 0; n < 2 * nm; n++) x0[n] = x[n];
    /* an event's piece ends where the step's own path meets the event gap: the Taylor
     * path's time, corrected by Newton's method on the stepped end gap (the force
     * along the piece bends the path: JKR's towards pull-off) */
    for (int iter = 0;; iter++) {
      if (tau != base->h) cj = piece_propagators(a, S, tau, level, event, &rp);
      step_phases(S->c, S->sn, &rp, cs);
      afm_cantilever_step(cj, x, tt, &S->k, &S->dr, cs, have_f ? &f : NULL, &out);
      if (s32 && (onset || (event && e[0] < ge))) singular_end(a, cj, x, &out, onset);
      if (!event || iter == AFM_EVENT_NEWTON) break;
      double e1[3];
      gap_state(a, x, tt + tau, &S->k, 0.0, 0.0, 0, e1);
      const double miss = e1[0] - ge;
      if (fabs(miss) <= AFM_EVENT_TOL * fabs(e1[1]) * he || e1[1] == 0.0) break;
      const double t_new = tau - miss / e1[1];
      if (!(t_new > sliver && t_new < rem - sliver)) break;
      tau = t_new;
      for (int n = 0; n < 2 * nm; n++) x[n] = x0[n];
    }
    fnear = fabs(out.max_force) > fabs(out.start_force) ? fabs(out.max_force)
                                                        : fabs(out.start_force);
    if (kv && (onset || (event && e[0] < ge))) {
      /* Kelvin-Voigt power goes as sqrt(delta), delta ~ t from where the tip enters or
       * leaves the contact at one end of the piece: a rule exact for sqrt(s) (a + b s)
       * from the midpoint and the other end (RK4's weights are 4 % low on sqrt(s)) */
      const double other = onset ? out.power[2] : out.power[0];
      out.work = tau * (AFM_KV_MID * out.power[1] + AFM_KV_END * other);
    }
    onset = 0;
    piece_done(a, S, x0, x, tt, tau, &out, cs, event);
    tt += tau;
    rem -= tau;
    if (event) break;  /* the caller lays out what follows the event */
  }
  S->fprev = fnear;
  return tt - t;
}

/* One RK4 step of cj's length from interval time t at S's drive phase (rot: its
 * rotations over that length), with its impulse, dissipation and extrema; the phase
 * advanced to its end. */
static inline void plain_step(const afm_data* a, fast_step* S, double* x, double t,
                              const afm_cantilever* cj, const afm_rotation* rot,
                              afm_substep_out* out) {
  double cs[6], x0[2 * AFM_MAX_MODES];
  const double c0 = S->c;
  step_phases(S->c, S->sn, rot, cs);
  for (int n = 0; n < 2 * a->cant.nmodes; n++) x0[n] = x[n];
  afm_cantilever_step(cj, x, t, &S->k, &S->dr, cs, NULL, out);
  S->impulse += out->mean_force * cj->h;
  S->work += out->work;
  extrema(a, &S->k, x0, t, S->fd * c0, out->start_force, x, S->fd * cs[4], cj->h,
          &S->fmax, &S->gmin);
  S->c = cs[4];
  S->sn = cs[5];
}

/* A contact begins at interval time t, the tip's modal state x, its gap closing at rate:
 * pieces of equal length, at least AFM_CONTACT_PIECES over the time the free first mode
 * would take to turn the tip and bring it back, 2 |rate| / (w1^2 A1) (A1 its amplitude;
 * a contact ends sooner, its repulsion turning the tip faster), no longer than the fine
 * step and no shorter than a sixteenth of it; after twice that time, fine steps (a JKR
 * contact lasts until pull-off). S->cant_k, S->rot_k: the propagators and the drive's
 * rotations over the pieces. */
static void contact_begin(const afm_data* a, fast_step* S, double t, const double* x, double rate) {
  contact_phase* ph = &S->ph;
  const double h = a->cant.h, w1 = a->cant.omega[0];
  const double amp = sqrt(x[0] * x[0] + x[1] * x[1] / (w1 * w1));
  double hk = h;
  if (amp > 0.0) {
    const double turn = 2.0 * fabs(rate) / (w1 * w1 * amp);
    if (turn < AFM_CONTACT_PIECES * h) hk = turn / AFM_CONTACT_PIECES;
  }
  if (hk < h / 16.0) hk = h / 16.0;  /* a tip that meets the sample at rest: no turn */
  ph->on = 1;
  ph->t_on = ph->t_grid = t;
  if (hk != S->cant_k.h) {
    if (hk == h) S->cant_k = a->cant;
    else afm_cantilever_retime(&S->cant_k, hk);
    rotation(S->w, hk, &S->rot_k);
  }
  ph->hk = hk;
}

/* JKR's branch after a step ending at interval time t: pull-off below the critical
 * indentation (closing the loop's energy), contact from a gap of 0 */
static inline void jkr_update(const afm_data* a, fast_step* S, const double* x, double t) {
  afm_contact* k = &S->k;
  double z = 0.0;
  for (int n = 0; n < a->cant.nmodes; n++) z += x[2 * n];
  const int was = k->jkr_contact;
  k->jkr_contact = afm_jkr_update_contact(
      &a->force, k->tip_rest + z - (k->surface0 + k->surface_rate * t), k->jkr_contact);
  if (was && !k->jkr_contact) S->work += a->jkr_loop;  /* pull-off closes the loop */
}

/* The contact integrator's layout at interval time tl, the tip at gap state e: the
 * contact switched on at its onset (returned 1: the span starts there), off when the tip
 * has left it, and to fine steps when it lasts beyond twice the free turn (JKR's
 * adhesion). */
static int contact_layout(const afm_data* a, fast_step* S, const double* x, double tl,
                          const double e[3], int inside) {
  contact_phase* ph = &S->ph;
  if (ph->on && !inside) {
    ph->on = 0;
  } else if (!ph->on && inside) {
    contact_begin(a, S, tl, x, e[1]);
    return 1;
  } else if (ph->on && ph->hk < a->cant.h &&
             tl >= ph->t_on + (2 * AFM_CONTACT_PIECES - 1e-6) * ph->hk) {
    ph->hk = a->cant.h;
    S->cant_k = a->cant;
    S->rot_k = S->rot;
    ph->t_grid = tl;
  }
  return 0;
}

/* The contact integrator over the coarse interval from t0: fine steps on the interval's
 * grid outside the contact; inside it pieces laid out from its onset, so that their
 * layout, and with it the error of the contact's steps, does not depend on where the
 * onset falls between the fine steps (detuned 100 Hz, the contact drifts along the grid,
 * and at 100 steps per cycle the peak force of a 15 nm Hertz tapping moved by 0.2 % with
 * it). stiff: whether the contact's stiffness can shorten a fine step here. */
static void contact_interval(const afm_data* a, fast_step* S, double* x, double t0, int stiff) {
  const double h = a->cant.h, he = a->event_h;
  const double tend = t0 + a->cant_c.h;
  double tl = t0;
  int events_left = 4 * a->coarse_ratio;  /* against a chatter of events (4 a fine step) */
  afm_substep_out out;
  while (tend - tl > 1e-9 * h) {
    double e[3], ge = 0.0;
    gap_state(a, x, tl, &S->k, 0.0, 0.0, 0, e);
    const int inside = event_gap(a, S->k.jkr_contact, &ge) &&
        (a->force.model == AFM_FORCE_JKR ? S->k.jkr_contact : e[0] + e[1] * 2e-3 * he < ge);
    const int first = contact_layout(a, S, x, tl, e, inside);
    /* the pieces' grid: the contact's from its onset, else the fine steps' */
    const double base_h = S->ph.on ? S->ph.hk : h, origin = S->ph.on ? S->ph.t_grid : t0;
    double span = origin + (floor((tl - origin) / base_h + 1e-6) + 1.0) * base_h - tl;
    if (span > tend - tl - he / 64.0) span = tend - tl;  /* no sliver after it */
    if (fabs(span - base_h) < 1e-9 * base_h) span = base_h;  /* (the sum's rounding) */
    const int own = S->ph.on && span == S->ph.hk;
    const afm_cantilever* cb = own ? &S->cant_k : &a->cant;
    const afm_rotation* rb = own ? &S->rot_k : &S->rot;
    if (span == cb->h && !stiff && !first &&
        !event_within(a, &S->k, x, tl, span, S->amax0, S->fprev)) {
      /* no event, no stiffness: rk4-fixed's step, of the fine step or the contact's piece */
      plain_step(a, S, x, tl, cb, rb, &out);
      S->fprev = fabs(out.max_force) > fabs(out.start_force) ? fabs(out.max_force)
                                                             : fabs(out.start_force);
      tl += span;
    } else {
      const double adv = located_span(a, S, x, tl, span, cb, rb, stiff, first, events_left > 0);
      if (adv < span) events_left--;  /* it ended at an event */
      tl += adv;
    }
    if (a->force.model == AFM_FORCE_JKR) jkr_update(a, S, x, tl);
  }
}

/* Near the sample (the gap can come within fine_gap: its bound low over the interval):
 * the coarse interval from t0 in fine steps, by the contact integrator or rk4-fixed. */
static void fine_interval(const afm_data* a, fast_step* S, double* x, double t0, double low) {
  const double h = a->cant.h;
  const int contact = a->step_rule == AFM_RULE_CONTACT;
  /* whether the contact's stiffness can shorten a fine step here, from that at the
   * smallest gap the interval can reach (the JKR contact branch assumed: it may form
   * during the interval) */
  const int stiff = contact &&
      afm_force_stiffness(&a->force, low, 1) * a->inv_mass_sum * h * h >
          AFM_CONTACT_THETA * AFM_CONTACT_THETA;
  if (contact) {
    contact_interval(a, S, x, t0, stiff);
    /* the interval's thermal increment at its end, as for a coarse step (the fine
     * steps' force saw the path without it) */
    if (S->thermal) afm_cantilever_add_noise(&a->cant_c, x, a->seed, &S->ctr);
    return;
  }
  afm_substep_out out;
  for (int i = 0; i < a->coarse_ratio; i++) {  /* rk4-fixed */
    plain_step(a, S, x, t0 + i * h, &a->cant, &S->rot, &out);
    if (S->thermal) afm_cantilever_add_noise(&a->cant, x, a->seed, &S->ctr);
    if (a->force.model == AFM_FORCE_JKR) jkr_update(a, S, x, t0 + (i + 1) * h);
  }
}

/* Far from the sample (its bound low2 beyond far_gap over both): two coarse intervals
 * from t0 in one two-stage step, whose midpoint stage gives the demodulators their
 * sample in between; (ce, se) the phase at the midpoint, (ce2, se2) at the end. The
 * exact thermal increment over 2 h_coarse is E(h_coarse) w1 + w2, w1 and w2 those of its
 * halves; the midpoint has w1. */
static inline void far_pair(const afm_data* a, fast_step* S, afm_demod* dm, double* x,
                            double t0, double low2, double ce, double se, double ce2,
                            double se2) {
  const int nm = a->cant.nmodes;
  const double hc = a->cant_c.h;
  double cs[6] = {S->c, S->sn, ce, se, ce2, se2}, x0[2 * AFM_MAX_MODES];
  afm_substep_out out;
  S->ph.on = 0;  /* (left at the interval's start) */
  for (int n = 0; n < 2 * nm; n++) x0[n] = x[n];
  afm_cantilever_step2(&a->cant_2c, x, t0, &S->k, &S->dr, cs, &out);
  S->impulse += out.mean_force * 2.0 * hc;
  S->work += out.work;
  extrema_coarse(a, &S->k, low2, x0, t0, S->fd * S->c, out.start_force, x, S->fd * ce2,
                 2.0 * hc, &S->fmax, &S->gmin);
  if (S->thermal) {
    double w1[2 * AFM_MAX_MODES], w2[2 * AFM_MAX_MODES];
    afm_cantilever_noise_draw(&a->cant_c, a->seed, &S->ctr, w1);
    afm_cantilever_noise_draw(&a->cant_c, a->seed, &S->ctr, w2);
    for (int n = 0; n < nm; n++) {
      const double* e2 = a->cant_c.e_full[n];
      out.mid_deflection += w1[2 * n];
      x[2 * n] += e2[0] * w1[2 * n] + e2[1] * w1[2 * n + 1] + w2[2 * n];
      x[2 * n + 1] += e2[2] * w1[2 * n] + e2[3] * w1[2 * n + 1] + w2[2 * n + 1];
    }
  }
  demodulate(a, dm, out.mid_deflection, ce, se);
  S->c = ce2;
  S->sn = se2;
}

/* One coarse step from t0 (the gap above fine_gap: its bound low; far: above far_gap,
 * by the two-stage scheme); (ce, se) the phase at its end. Its thermal increment is
 * added at its end (the force saw the path without it). */
static inline void coarse_step(const afm_data* a, fast_step* S, double* x, double t0,
                               double low, int far, double ce, double se,
                               const afm_rotation* r) {
  double cs[6], x0[2 * AFM_MAX_MODES];
  afm_substep_out out;
  S->ph.on = 0;
  step_phases(S->c, S->sn, r, cs);
  cs[4] = ce; cs[5] = se;
  for (int n = 0; n < 2 * a->cant.nmodes; n++) x0[n] = x[n];
  if (far) afm_cantilever_step2(&a->cant_c, x, t0, &S->k, &S->dr, cs, &out);
  else afm_cantilever_step(&a->cant_c, x, t0, &S->k, &S->dr, cs, NULL, &out);
  S->impulse += out.mean_force * a->cant_c.h;
  S->work += out.work;
  extrema_coarse(a, &S->k, low, x0, t0, S->fd * S->c, out.start_force, x, S->fd * ce,
                 a->cant_c.h, &S->fmax, &S->gmin);
  if (S->thermal) afm_cantilever_add_noise(&a->cant_c, x, a->seed, &S->ctr);
  const double cn = S->c * r->cf - S->sn * r->sf;
  S->sn = S->sn * r->cf + S->c * r->sf;
  S->c = cn;
}

/* One coarse interval ic of the MuJoCo step (returned: the intervals it took, 1 or 2).
 * Far from the sample (the gap's bound beyond far_gap) the only force left to integrate
 * is a weak, distant attraction: two intervals in one two-stage step; closer, one coarse
 * step while the gap cannot come within fine_gap; else fine steps. */
static inline int coarse_interval(const afm_data* a, fast_step* S, afm_demod* dm, double* x,
                                  int ic, const afm_rotation* r) {
  const int nm = a->cant.nmodes;
  const double t0 = ic * a->cant_c.h;
  int coarse = a->coarse_ratio > 1, far = 0;
  const double c = S->c, sn = S->sn;
  const double ce = c * r->cf - sn * r->sf, se = sn * r->cf + c * r->sf;  /* at t0 + hc */
  /* with noise: rk4-fixed takes no pairs (every demodulator sample is at a step's end,
   * after its increment); the contact integrator draws the increments of both halves,
   * the first for the midpoint's sample */
  const int contact = a->step_rule == AFM_RULE_CONTACT;
  /* the bound lies below the gap now: within far_gap it cannot pass (not computed) */
  double znow = 0.0;
  for (int n = 0; n < nm; n++) znow += x[2 * n];
  const afm_contact* k = &S->k;
  const int maybe_far = k->tip_rest + znow - (k->surface0 + k->surface_rate * t0) > a->far_gap;
  if (coarse && maybe_far && (!S->thermal || contact) && ic + 1 < a->ncoarse) {
    const double ce2 = ce * r->cf - se * r->sf, se2 = se * r->cf + ce * r->sf;
    const double low2 = gap_bound(a, &a->cant_2c, x, k, &S->dr, S->amax0, t0, c, sn, ce2,
                                  se2);
    if (low2 > a->far_gap) {
      far_pair(a, S, dm, x, t0, low2, ce, se, ce2, se2);
      return 2;
    }
  }
  double low = -INFINITY;
  if (coarse) {
    low = gap_bound(a, &a->cant_c, x, k, &S->dr, S->amax0, t0, c, sn, ce, se);
    coarse = low > a->fine_gap;
    far = low > a->far_gap;
  }
  if (coarse) coarse_step(a, S, x, t0, low, far, ce, se, r);
  else fine_interval(a, S, x, t0, low);
  return 1;
}

/* The step's state from the plugin's scalars s: the contact, the drive, the extrema so
 * far, the thermal counter and the contact integrator's layout. */
static inline void fast_begin(const afm_data* a, fast_step* S, const mjtNum* s,
                              const afm_geometry* g) {
  const double dt = a->timestep, h = a->cant.h;
  S->k = (afm_contact){&a->force, (int)s[S_JKR], s[S_SURF_PREV],
                       (g->surface - s[S_SURF_PREV]) / dt, g->tip[2]};
  S->w = s[S_DRIVE_W];
  S->fd = s[S_DRIVE_F];
  S->c = cos(s[S_THETA]);
  S->sn = sin(s[S_THETA]);
  rotation(S->w, h, &S->rot);
  rotation(S->w, a->cant_c.h, &S->rotc);
  S->impulse = 0.0;
  S->work = 0.0;
  S->fmax = s[S_ACC_FMAX];
  S->gmin = s[S_ACC_GMIN];
  S->fprev = fabs(s[S_F]);
  S->thermal = a->temperature > 0.0;
  S->ctr = (uint64_t)s[S_NOISE_CTR];
  afm_drive_response_init(&a->cant, S->fd, S->w, &S->dr);
  S->piece = a->cant;
  S->ph = (contact_phase){(int)s[S_CPH_ON], s[S_CPH_TON], s[S_CPH_TGRID], s[S_CPH_HK]};
  S->cant_k = a->cant;
  S->rot_k = S->rot;
  S->rotl.have = 0;
  if (S->ph.on && S->ph.hk != h) {
    afm_cantilever_retime(&S->cant_k, S->ph.hk);
    rotation(S->w, S->ph.hk, &S->rot_k);
  }
  S->amax0 = a->accel_margin;  /* drive and attraction, over the masses */
  for (int n = 0; n < a->cant.nmodes; n++)
    S->amax0 += fabs(S->fd * a->cant.drive[n]) / a->cant.mass[n];
}

/* The step's results into the plugin's scalars s: the contact integrator's layout (its
 * times made relative to the next step), the sums, the tip's state and force at the end
 * (the last step's end force can be the period's largest), the drive phase. */
static inline void fast_end(const afm_data* a, const fast_step* S, mjtNum* s, const double* x,
                            const afm_geometry* g) {
  const double dt = a->timestep;
  const contact_phase* ph = &S->ph;
  s[S_CPH_ON] = ph->on;
  s[S_CPH_TON] = ph->on ? ph->t_on - dt : 0.0;
  s[S_CPH_TGRID] = ph->on ? ph->t_grid - dt : 0.0;
  s[S_CPH_HK] = ph->on ? ph->hk : 0.0;
  s[S_NOISE_CTR] = (double)S->ctr;
  s[S_JKR] = S->k.jkr_contact;
  s[S_FAVG] = S->impulse / dt;
  s[S_ACC_IMPULSE] += S->impulse;
  s[S_ACC_DIS] += S->work;
  s[S_ACC_FMAX] = S->fmax;
  s[S_ACC_GMIN] = S->gmin;
  double z = 0.0, zdot = 0.0;
  for (int n = 0; n < a->cant.nmodes; n++) { z += x[2 * n]; zdot += x[2 * n + 1]; }
  s[S_Z] = z;
  s[S_ZDOT] = zdot;
  s[S_SURF] = g->surface;
  s[S_RATE] = S->k.surface_rate;
  s[S_GAP] = g->tip[2] + z - g->surface;
  s[S_F] = afm_force(&a->force, s[S_GAP], zdot - S->k.surface_rate, S->k.jkr_contact);
  if (s[S_F] > s[S_ACC_FMAX]) s[S_ACC_FMAX] = s[S_F];
  s[S_SURF_PREV] = g->surface;
  s[S_THETA] = fmod(s[S_THETA] + S->w * dt, 2.0 * M_PI);
}

void afm_probe_advance_fast(const mjModel* m, mjData* d, const afm_data* a, mjtNum* st) {
  mjtNum* s = st + a->nscalar_adr;
  mjtNum* x = st + a->xadr;
  afm_geometry g;
  afm_probe_geometry(m, d, a, &g);
  if (!s[S_VALID]) { s[S_SURF_PREV] = g.surface; s[S_VALID] = 1.0; }
  fast_step S;
  fast_begin(a, &S, s, &g);
  afm_demod dm;
  demod_load(a, st, &dm);
  const afm_rotation rotc = S.rotc;  /* (a copy for the loop: kept in registers) */
  for (int ic = 0; ic < a->ncoarse;) {
    ic += coarse_interval(a, &S, &dm, x, ic, &rotc);
    double z = 0.0;
    for (int n = 0; n < a->cant.nmodes; n++) z += x[2 * n];
    demodulate(a, &dm, z, S.c, S.sn);
  }
  demod_store(a, st, &dm);
  fast_end(a, &S, s, x, &g);
  afm_probe_demodulator_outputs(a, st);
  afm_probe_servo_tick(a, s);
}
