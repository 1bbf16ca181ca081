/* afmsim: the probe plugin's averaged fidelity over one MuJoCo step: the first mode's
 * envelope by afm_averaged.c, its outputs in the meaning the fast mode gives them (the
 * instantaneous deflection and velocity from the envelope and the drive phase), the
 * demodulators as filters on the envelope, thermal noise by stochastic averaging. */
#include "afm_plugin.h"

/* An averaged tick's intervals agree with their predictors 33 times closer than a
 * MuJoCo step's: the midpoint rule's error over an interval grows as its length cubed,
 * and at a step's tolerance a tick's transients (stage steps of 1 to 5 nm, the scan loop's
 * response) missed the full plant's by 2 % and 3.6 dB, against 0.16 % and 0.06 dB here,
 * the tick's steps taking over where its intervals would be shorter than theirs
 * (docs/physics.md, "The averaged tick"). */
#define AVG_TICK_TOL 0.03

/* A tick tries first the intervals the last one took, and half as many where those
 * agreed 10 times closer than they must: the midpoint rule's error over an interval
 * grows as its length cubed, so half as many would then agree within 0.8 of the
 * tolerance. (With the explicit midpoint, steady tapping made one interval, or two,
 * disagree in 3 of 4 ticks, which the split's halving from one retried every tick; at the
 * implicit midpoint 93 % of the ticks at 3 um/s take one.) */
#define AVG_SPLIT_DOWN 0.1

/* The amplitude step of the implicit midpoint's difference quotient, of A_free: small
 * against the envelope's change over an interval, large against the lookups' rounding */
#define AVG_NEWTON_DA 1e-6

/* On the harmonic path the averaged probe's steady error grew as 1/Q: the force that
 * holds the amplitude against the drive's k A_free / Q, and its harmonics that move the
 * tip off that path, grow as Q falls; Q times the amplitude's error was 0.33 to 0.57 of
 * A_free from Q 5 to 1000 (benchmarks/study_validity.py), within its 0.2 % from here up.
 * The orbit takes those harmonics in, but is validated from here up only. */
#define AVG_MIN_Q 300.0

static void drive_constants(afm_data* a, double w);

int afm_probe_averaged_prepare(afm_data* a) {
  if (a->reference)
    FAIL("afmsim.probe: fidelity averaged replaces the fast cantilever; mode=reference "
         "needs fidelity full");
  if (a->cant.nmodes != 1)
    FAIL("afmsim.probe: fidelity averaged models the first mode only (its envelope at the "
         "drive frequency): nmodes=%d needs fidelity full, as the higher modes answer the "
         "force within each cycle, which the average over the cycle removes",
         a->cant.nmodes);
  if (a->q1 < AVG_MIN_Q)
    FAIL("afmsim.probe: fidelity averaged needs q >= %g (got q=%g): it is validated against "
         "the full plant from there up (below, its error grew as 1/Q on the harmonic path: "
         "docs/physics.md, \"Validity map\"); use fidelity full", AVG_MIN_Q, a->q1);
  const double w0 = a->cant.omega[0];
  a->env = (afm_envelope){a->k1, a->cant.mass[0], w0, a->q1, w0, 0.0};
  afm_cycle_key key;
  memset(&key, 0, sizeof(key));  /* (compared bytewise by the cache: no stray padding) */
  key.force = a->force;
  key.omega = 2.0 * M_PI * a->drive_frequency;
  key.stiffness = a->k1;
  key.pulloff_gap = a->jkr_pulloff_gap;
  key.jkr_loop = a->jkr_loop;
  const double thermal = sqrt(AFM_BOLTZMANN * a->temperature / a->k1);
  double amax = 2.0 * a->free_amplitude;
  if (amax < 10.0 * thermal) amax = 10.0 * thermal;
  if (amax < 1e-9) amax = 1e-9;
  key.a_max = amax;
  /* the deepest indentation the table holds: where the elastic force reaches twice
   * the drive's k A_free (deeper, the cycle is computed by quadrature) */
  const double fdeep = 2.0 * a->k1 * (a->free_amplitude > 1e-9 ? a->free_amplitude : 1e-9);
  double deep = a->force.elastic > 0.0 ? pow(fdeep / a->force.elastic, 2.0 / 3.0) : 0.0;
  if (a->force.model == AFM_FORCE_LJ) {  /* the gap where its repulsion reaches fdeep */
    double lo = 0.05 * a->force.a0, hi = a->force.a0;
    for (int i = 0; i < 60; i++) {
      const double mid = 0.5 * (lo + hi);
      if (afm_force(&a->force, mid, 0.0, 0) > fdeep) lo = mid; else hi = mid;
    }
    deep = a->force.a0 - lo;
  }
  if (deep < 1e-9 && a->force.model != AFM_FORCE_LJ) deep = 1e-9;
  const double gc = (a->force.model == AFM_FORCE_DMT || a->force.model == AFM_FORCE_LJ)
                        ? a->force.a0 : 0.0;
  key.d_low = gc - deep;
  /* the farthest: where the attraction falls below 1e-12 of k A_free (its effect on
   * the amplitude, Q times that, stays below 1e-9 of it); beyond, quadrature */
  double far = gc + 20e-9;
  if (a->force.vdw > 0.0) {
    const double f_small = 1e-12 * fdeep;
    const double d = sqrt(a->force.vdw / f_small);
    if (d > far) far = d;
  }
  if (far < a->jkr_pulloff_gap + 5e-9) far = a->jkr_pulloff_gap + 5e-9;
  key.d_high = far;
  a->cycles = afm_cycle_table_get(&key);
  if (!a->cycles) FAIL("afmsim.probe: out of memory for the averaged probe's table");
  a->avg_tol = 1e-4 * (a->free_amplitude > 1e-9 ? a->free_amplitude : 1e-9);
  afm_lowpass_ramp(a->rms_order, a->alpha_rms, a->ncoarse, a->rms_p, a->rms_q0, a->rms_q1);
  afm_lowpass_ramp(a->rms_order, a->alpha_rms, a->ncoarse * a->steps_per_servo, a->rms_tp,
                   a->rms_tq0, a->rms_tq1);
  drive_constants(a, key.omega);
  /* the detector's floor near the drive: its white part and the 1/f part's top */
  const afm_instrument* in = &a->inst;
  a->det_var = in->det_on ? in->det_white * in->det_white + in->det_pink_in * in->det_pink_in
                          : 0.0;
  for (int t = 0; t < 2 && a->det_var > 0.0; t++) {
    const long m = (long)a->ncoarse * (t ? a->steps_per_servo : 1);
    afm_lowpass_noise_factor(a->lockin_order, a->alpha_lockin, m, a->det_li[t]);
    afm_lowpass_noise_factor(a->rms_order, a->alpha_rms, m, a->det_rms[t]);
  }
  return 0;
}

/* What one MuJoCo step of the envelope shares. */
typedef struct {
  afm_envelope env;
  double tip_rest, surf0, surf_rate;  /* m, m, m/s */
  double z0;                          /* mean deflection, m (quasi-static: F0 / k) */
  double dg;                          /* the orbit's closest approach less the harmonic
                                       * path's (afm_cycle's dgap), m */
  double rest, dd_rest, dz_rest;      /* the last solve's D_h (m), and how D and z0
                                       * answered it there (Newton's linearisation) */
  double impulse, work, fmax, gmin;   /* the step's sums and extrema */
  uint64_t ctr;
  int invalid;                        /* the cycle left the table's validity */
} avg_step;

/* the cycle at envelope (ur, ui) at interval time t. The mean deflection z0 and the
 * orbit's closest approach D follow it by Newton steps on k z0 = F0(D) and D = D_h + z0 +
 * dgap(D), D_h the harmonic path's closest approach less z0 (a fixed point would diverge
 * where the repulsion's mean stiffness exceeds k: LJ's wall). Where the pair has no
 * well-posed solution (the orbit's closest approach at a fixed amplitude answering the
 * stage more than 10 times over) the averaging is invalid. */
typedef struct {
  afm_cycle c;       /* the integrals, their peak the table's (avg_peak: the exact one) */
  double amp, at;    /* the amplitude and closest approach they were looked up at, m */
  double closest;    /* the solve's closest approach, m */
} avg_cycle;

static double avg_peak(const afm_data* a, const avg_cycle* c) {
  return afm_cycle_peak(a->cycles, c->amp, c->at, &c->c);
}

static void cycle_at(const afm_data* a, avg_step* S, double ur, double ui, double t,
                     avg_cycle* out) {
  afm_cycle* c = &out->c;
  const double amp = sqrt(ur * ur + ui * ui);
  out->amp = amp;
  const double rest = S->tip_rest - (S->surf0 + S->surf_rate * t) - amp;
  const double k = a->k1;
  if (S->dd_rest != 0.0) {  /* the last solve's linearisation moves (z0, D) with D_h */
    const double dr = rest - S->rest;
    S->z0 += S->dz_rest * dr;
    S->dg += (S->dd_rest - S->dz_rest - 1.0) * dr;
  }
  S->rest = rest;
  double d = rest + S->z0 + S->dg;
  for (int it = 0; it < 6; it++) {
    afm_cycle_lookup_bare(a->cycles, amp, d, c);
    out->at = d;
    const double r1 = k * S->z0 - c->mean, r2 = d - (rest + S->z0 + c->dgap);
    const double fd = c->dmean < 0.0 ? c->dmean : 0.0, gd = c->ddgap;
    const double det = k * (1.0 - gd) - fd;
    if (!(det > 0.1 * k)) {
      S->invalid = 1;
      break;
    }
    const double dd = -(r1 + k * r2) / det, dz = (1.0 - gd) * dd + r2;
    S->dd_rest = k / det;
    S->dz_rest = (1.0 - gd) * k / det - 1.0;
    S->z0 += dz;
    d += dd;
    S->dg = d - rest - S->z0;
    if (fabs(dz) <= 1e-3 * a->avg_tol && fabs(dd) <= 1e-3 * a->avg_tol) break;
  }
  out->closest = d;
  /* deeper than the table (the contact law's guard) or beyond its amplitudes */
  if (d < a->cycles->key.d_low || amp > a->cycles->key.a_max) S->invalid = 1;
}

/* the thermal increment of an interval whose flow is f: Gaussian, of covariance
 * P - f P f^T with P = diag(kT / k, kT / m), the free mode's equipartition (exact for
 * the free lever: the Ornstein-Uhlenbeck process's own discretisation) */
static void thermal_kick(const afm_data* a, avg_step* S, const double f[4], double* q,
                         double* v) {
  const double kT = AFM_BOLTZMANN * a->temperature;
  const double pq = kT / a->k1, pv = kT / a->env.m;
  const double c00 = pq - (f[0] * f[0] * pq + f[1] * f[1] * pv);
  const double c01 = -(f[0] * f[2] * pq + f[1] * f[3] * pv);
  const double c11 = pv - (f[2] * f[2] * pq + f[3] * f[3] * pv);
  const double l11 = c00 > 0.0 ? sqrt(c00) : 0.0;
  const double l21 = l11 > 0.0 ? c01 / l11 : 0.0;
  const double r = c11 - l21 * l21, l22 = r > 0.0 ? sqrt(r) : 0.0;
  double z[2];
  afm_normal_fill(a->seed, &S->ctr, 2, z);
  *q += l11 * z[0];
  *v += l21 * z[0] + l22 * z[1];
}

/* An interval's end envelope taken from the corrector's to the implicit midpoint's: y
 * with y = G(y), G(x) the end of the flow over h from (q, v) with the cycle at the
 * midpoint of u0 and x. With the cycle explicit at the predicted midpoint the scheme is
 * unstable past about 50 us in contact (the integrals answer the amplitude faster than
 * the interval resolves: docs/physics.md, "The averaged tick"). The cycle depends on the
 * envelope through its amplitude alone, so G's Jacobian is g n^T / 2 (n the midpoint's
 * direction, g = dG/dA by a difference quotient) and one Newton step solves its rank-one
 * system by Sherman-Morrison. On entry (nq, nv) = G(x) at the predictor's end x; on
 * return (nq, nv), cm and fl are the flow, cycle and free flow at y's midpoint; returns
 * y's disagreement with its own flow's end, m (infinite where the step is ill-posed; 0,
 * the corrector's end kept, where the midpoint's amplitude is too small to have a
 * direction). */
static double implicit_midpoint(const afm_data* a, avg_step* S, double q, double v, double h,
                                double t, const double ph[4], double u0r, double u0i,
                                double xr, double xi, double* nq, double* nv, avg_cycle* cm,
                                afm_flow* fl) {
  const double c = ph[0], sn = ph[1], c1 = ph[2], s1 = ph[3];
  double gr, gi, hr, hi;
  afm_envelope_of(&S->env, *nq, *nv, S->z0, c1, s1, &gr, &gi);
  const double mr = 0.5 * (u0r + xr), mi = 0.5 * (u0i + xi), am = sqrt(mr * mr + mi * mi);
  const double da = AVG_NEWTON_DA * a->free_amplitude;
  if (!(am > da)) return 0.0;  /* no amplitude to take a direction from: the corrector's */
  const double sc = (am + da) / am;
  avg_cycle cp;
  cycle_at(a, S, mr * sc, mi * sc, t + 0.5 * h, &cp);
  double pq = q, pv = v;
  afm_envelope_step(&S->env, cp.c.kc, cp.c.ks, S->z0, h, c, sn, c1, s1, &pq, &pv, NULL);
  afm_envelope_of(&S->env, pq, pv, S->z0, c1, s1, &hr, &hi);
  const double g0 = (hr - gr) / da, g1 = (hi - gi) / da, n0 = mr / am, n1 = mi / am;
  const double r0 = gr - xr, r1 = gi - xi, den = 1.0 - 0.5 * (n0 * g0 + n1 * g1);
  if (!(den > 0.1)) return HUGE_VAL;  /* the step would magnify the residual tenfold */
  const double f = 0.5 * (n0 * r0 + n1 * r1) / den;
  const double yr = xr + r0 + g0 * f, yi = xi + r1 + g1 * f;
  cycle_at(a, S, 0.5 * (u0r + yr), 0.5 * (u0i + yi), t + 0.5 * h, cm);
  *nq = q;
  *nv = v;
  afm_envelope_step(&S->env, cm->c.kc, cm->c.ks, S->z0, h, c, sn, c1, s1, nq, nv, fl);
  double er, ei;
  afm_envelope_of(&S->env, *nq, *nv, S->z0, c1, s1, &er, &ei);
  return sqrt((er - yr) * (er - yr) + (ei - yi) * (ei - yi));
}

/* The step of length dt (ns demodulator samples) in n equal intervals from the drive
 * phase (c, sn), each by the exact flow with the cycle integrals at its midpoint (the
 * predictor's; implicit: at the implicit midpoint's, for the tick); first: the cycle at
 * the step's start, envelope (u0r, u0i), which every split shares (S carries its solve);
 * returns 0, or
 * -1 where an interval's predictor and corrector differ by more than avg_tol or the
 * cycle left the table's validity (then S, q and v are to be discarded). */
static int envelope_steps(const afm_data* a, avg_step* S, double* q, double* v, double dt,
                          long ns, int n, double c, double sn, int thermal, int implicit,
                          double tol, const avg_cycle* first, double u0r, double u0i,
                          afm_lockin_drive* dc, double* lx, double* ly, double* worst) {
  const double h = dt / n, w = S->env.omega, hc = dt / ns;
  const double cr = cos(w * h), sr = sin(w * h);
  for (int i = 0; i < n; i++) {
    const double t = i * h, c1 = c * cr - sn * sr, s1 = sn * cr + c * sr;
    avg_cycle c0, cm;
    double u1r, u1i;
    afm_flow fl;
    if (i) {
      afm_envelope_of(&S->env, *q, *v, S->z0, c, sn, &u0r, &u0i);
      cycle_at(a, S, u0r, u0i, t, &c0);
    } else {
      c0 = *first;
    }
    double pq = *q, pv = *v;
    afm_envelope_step(&S->env, c0.c.kc, c0.c.ks, S->z0, h, c, sn, c1, s1, &pq, &pv, NULL);
    afm_envelope_of(&S->env, pq, pv, S->z0, c1, s1, &u1r, &u1i);
    cycle_at(a, S, 0.5 * (u0r + u1r), 0.5 * (u0i + u1i), t + 0.5 * h, &cm);
    double nq = *q, nv = *v;
    afm_envelope_step(&S->env, cm.c.kc, cm.c.ks, S->z0, h, c, sn, c1, s1, &nq, &nv, &fl);
    const double eq = nq - pq, ev = (nv - pv) / w;
    double miss = sqrt(eq * eq + ev * ev);  /* (hypot guards overflows pm never reach) */
    if (implicit && !S->invalid && miss <= tol) {
      const double ph[4] = {c, sn, c1, s1};
      const double res = implicit_midpoint(a, S, *q, *v, h, t, ph, u0r, u0i, u1r, u1i, &nq,
                                           &nv, &cm, &fl);
      if (res > miss) miss = res;
    }
    if (S->invalid || miss > tol) return -1;
    if (miss > *worst) *worst = miss;
    /* the lock-in's samples in (t, t + h]: j in (i N / n, (i + 1) N / n] */
    const long ja = (long)i * ns / n + 1, jb = (long)(i + 1) * ns / n;
    const double tau1 = ns % n ? ja * hc - t : hc;  /* (even splits: each interval's) */
    afm_lockin_interval(&S->env, dc, &fl, cm.c.kc, cm.c.ks, S->z0, c, sn, *q, *v,
                        a->lockin_order, a->alpha_lockin, hc, tau1, (int)(jb - ja + 1), lx, ly);
    if (thermal) thermal_kick(a, S, fl.f, &nq, &nv);
    *q = nq;
    *v = nv;
    c = c1;
    sn = s1;
    S->impulse += cm.c.mean * h;
    S->work += cm.c.edis * w * h / (2.0 * M_PI);
    const double p0 = avg_peak(a, &c0), pm = avg_peak(a, &cm);
    if (p0 > S->fmax) S->fmax = p0;
    if (pm > S->fmax) S->fmax = pm;
    if (c0.closest < S->gmin) S->gmin = c0.closest;
    if (cm.closest < S->gmin) S->gmin = cm.closest;
  }
  return 0;
}

/* the burst's raw deflections at the demodulators' n samples over the step dt from
 * sample count0 on (the ring's positions from count0 mod its length; those a later one
 * of the n overwrites are left out): the envelope and the mean deflection linear over
 * it, the drive phase exact from th0 */
static void burst_write(const afm_data* a, mjtNum* st, double count0, double th0, double w,
                        double dt, long n, const double u0[3], const double u1[3]) {
  mjtNum* burst = st + a->burst_adr;
  long pos = (long)count0 % a->burst_n;
  const long first = n > a->burst_n ? n - a->burst_n : 0;
  const double hc = dt / n;
  const double cr = cos(w * hc), sr = sin(w * hc);
  double c = cos(th0), sn = sin(th0), z[64];
  /* the detector's noise: a stream of its own for each step, keyed by its first sample */
  const double sigma = sqrt(a->det_var);
  const uint64_t key = a->inst.det_seed ^ (0x9E3779B97F4A7C15ull * (uint64_t)(count0 + 1.0));
  uint64_t ctr = 0;
  int nz = 64;
  for (long j = 1; j <= n; j++) {
    const double cn = c * cr - sn * sr;
    sn = sn * cr + c * sr;
    c = cn;
    if (j > first) {
      const double f = (double)j / n;
      const double ur = u0[0] + (u1[0] - u0[0]) * f, ui = u0[1] + (u1[1] - u0[1]) * f;
      double v = ur * c - ui * sn + u0[2] + (u1[2] - u0[2]) * f;
      if (sigma > 0.0) {
        if (nz == 64) {
          afm_normal_fill(key, &ctr, 64, z);
          nz = 0;
        }
        v += sigma * z[nz++];
      }
      burst[pos] = v;
    }
    if (++pos == a->burst_n) pos = 0;
  }
}

/* a pending segment's slots: the sample count at its start, the drive phase there, the
 * drive's angular frequency, its length in s and in samples, the envelope (u_r, u_i, z0)
 * at its start and at its end */
enum { G_COUNT0, G_TH0, G_W, G_DT, G_N, G_U0, G_U1 = G_U0 + 3 };

/* The burst of a step of n samples, left pending until read: writing the ring costs more
 * than the rest of an averaged step. The segments the ring's last burst_n samples no
 * longer reach are dropped; where all AFM_BURST_SEGS are taken, they are written first. */
static void burst_fill(const afm_data* a, mjtNum* st, double th0, double w, double dt, long n,
                       const double u0[3], const double u1[3]) {
  mjtNum* s = st + a->nscalar_adr;
  mjtNum* p = st + a->pend_adr;
  const double count0 = s[S_BURST_COUNT], end = count0 + (double)n;
  s[S_BURST_COUNT] = end;
  int k = (int)p[0], gone = 0;
  while (gone < k && p[1 + gone * AFM_BURST_SEG_N + G_COUNT0] +
                         p[1 + gone * AFM_BURST_SEG_N + G_N] <= end - a->burst_n)
    gone++;
  if (gone) {
    k -= gone;
    memmove(p + 1, p + 1 + gone * AFM_BURST_SEG_N, sizeof(mjtNum) * k * AFM_BURST_SEG_N);
  }
  p[0] = k;
  if (k == AFM_BURST_SEGS) {
    afm_probe_burst_flush(a, st);
    k = 0;
  }
  mjtNum* g = p + 1 + k * AFM_BURST_SEG_N;
  g[G_COUNT0] = count0;
  g[G_TH0] = th0;
  g[G_W] = w;
  g[G_DT] = dt;
  g[G_N] = (double)n;
  memcpy(g + G_U0, u0, 3 * sizeof(double));
  memcpy(g + G_U1, u1, 3 * sizeof(double));
  p[0] = k + 1;
}

void afm_probe_burst_flush(const afm_data* a, mjtNum* st) {
  if (!a->pend_n) return;
  mjtNum* p = st + a->pend_adr;
  for (int k = 0; k < (int)p[0]; k++) {
    const mjtNum* g = p + 1 + k * AFM_BURST_SEG_N;
    burst_write(a, st, g[G_COUNT0], g[G_TH0], g[G_W], g[G_DT], (long)g[G_N], g + G_U0,
                g + G_U1);
  }
  p[0] = 0.0;
}

int afm_probe_burst_check(const afm_data* a, const mjtNum* st, char* msg, int n) {
  const mjtNum* p = st + a->pend_adr;
  if (!afm_whole_in(p[0], 0, AFM_BURST_SEGS))
    return afm_bad_state(msg, n, "probe state: burst_pending = %g is not a whole number in "
                         "[0, %d]", p[0], AFM_BURST_SEGS);
  double next = st[a->nscalar_adr + S_BURST_COUNT];
  for (int k = (int)p[0] - 1; k >= 0; k--) {  /* from the newest, which ends at the count */
    const mjtNum* g = p + 1 + k * AFM_BURST_SEG_N;
    if (!afm_whole_in(g[G_N], 1, 1e7) || g[G_COUNT0] + g[G_N] != next || g[G_COUNT0] < 0.0 ||
        !(g[G_DT] > 0.0 && g[G_DT] < 1.0) || !(g[G_W] > 0.0 && g[G_W] < 1e12) ||
        !(fabs(g[G_TH0]) < 1e3))
      return afm_bad_state(msg, n, "probe state: the pending burst's segment %d (%g samples "
                           "from %g, over %g s at %g rad/s from phase %g) does not end where "
                           "the next one starts (%g)", k, g[G_N], g[G_COUNT0], g[G_DT], g[G_W],
                           g[G_TH0], next);
    for (int i = G_U0; i < G_U1 + 3; i++)
      if (!(fabs(g[i]) <= AFM_MAX_DEFLECTION))
        return afm_bad_state(msg, n, "probe state: the pending burst's envelope value %g is "
                             "not finite within +-%g m", g[i], AFM_MAX_DEFLECTION);
    next = g[G_COUNT0];
  }
  return 0;
}

/* state[r] += scale (l z)[r] (l: order x order, lower) */
static void add_noise(int order, const double* l, double scale, const double* z,
                      mjtNum* state) {
  for (int r = 0; r < order; r++) {
    double v = 0.0;
    for (int k = 0; k <= r; k++) v += l[r * order + k] * z[k];
    state[r] += scale * v;
  }
}

/* The detector's noise in the demodulators over a step (tick: the servo period's, else a
 * MuJoCo step's): its floor near the drive, which the lock-in mixes down, as the
 * Gaussian state that white input of that level leaves in each cascade over the step's
 * samples (n cos(theta) and n sin(theta) are white of half n's variance); in the RMS
 * converter the fluctuation of z^2 = (z + n)^2 about its mean, 4 var <z^2> + 2 var^2
 * (ms: <z^2>). The 1/f part lies at low frequencies, which the lock-in's mixing moves to
 * the drive frequency and its filter removes; the averaged probe leaves it out. */
static void detector_states(const afm_data* a, mjtNum* st, int tick, double ms) {
  const int lo = a->lockin_order, ro = a->rms_order;
  const double var = a->det_var;
  double z[3 * AFM_MAX_LP_ORDER];
  uint64_t ctr = (uint64_t)st[a->det_adr];
  afm_normal_fill(a->inst.det_seed, &ctr, 2 * lo + ro, z);
  st[a->det_adr] = (double)ctr;
  const double sl = sqrt(0.5 * var);
  add_noise(lo, a->det_li[tick], sl, z, st + a->li_adr);
  add_noise(lo, a->det_li[tick], sl, z + lo, st + a->li_adr + lo);
  add_noise(ro, a->det_rms[tick], sqrt(4.0 * var * ms + 2.0 * var * var), z + 2 * lo,
            st + a->rms_adr);
}

/* The RMS converter's z^2 is |u|^2 / 2 + z0^2 on the envelope (the harmonics at once
 * and twice the drive, which its filter takes out, are left out before it), taken
 * linear over the step (one MuJoCo step, or the servo period's: tick). (The lock-in is
 * fed the flow exactly: afm_lockin_interval.) */
static void demod_envelope(const afm_data* a, mjtNum* st, int tick, const double u0[3],
                           const double u1[3]) {
  const double var = a->det_var;  /* the detector's noise adds its mean square */
  const double r0 = 0.5 * (u0[0] * u0[0] + u0[1] * u0[1]) + u0[2] * u0[2] + var;
  const double r1 = 0.5 * (u1[0] * u1[0] + u1[1] * u1[1]) + u1[2] * u1[2] + var;
  if (tick)
    afm_lowpass_ramp_apply(a->rms_order, a->rms_tp, a->rms_tq0, a->rms_tq1, st + a->rms_adr,
                           r0, r1);
  else
    afm_lowpass_ramp_apply(a->rms_order, a->rms_p, a->rms_q0, a->rms_q1, st + a->rms_adr, r0,
                           r1);
  /* (after the step's own update: the noise is what the step's samples leave) */
  if (var > 0.0) detector_states(a, st, tick, 0.5 * (r0 + r1) - var);
}

/* the response (hr, hi) at the samples of a cascade of `order` sections (factor alpha,
 * sample step h) to a sinusoid of angular frequency w */
static void cascade_response(int order, double alpha, double w, double h, double* hr,
                             double* hi) {
  const double dr = 1.0 - (1.0 - alpha) * cos(w * h), di = (1.0 - alpha) * sin(w * h);
  const double n = dr * dr + di * di;
  const double sr = alpha * dr / n, si = -alpha * di / n;  /* alpha / (1 - (1-alpha) e^-iwh) */
  double r = 1.0, i = 0.0;
  for (int k = 0; k < order; k++) {
    const double t = r * sr - i * si;
    i = r * si + i * sr;
    r = t;
  }
  *hr = r;
  *hi = i;
}

/* The steady ripple the drive's harmonics leave in each section of the RMS converter
 * ((u^2/2) e^{2 i theta} and 2 z0 u e^{i theta}), added (sign 1) to its envelope states
 * where the full integrator takes them over, taken out (-1) where it hands them back:
 * the handover's continuity. */
static void ripple_states(const afm_data* a, mjtNum* st, const double u[3], double th,
                          double w, double sign) {
  const double hc = a->timestep / a->ncoarse, c2 = cos(2.0 * th), s2 = sin(2.0 * th);
  const double c1 = cos(th), s1 = sin(th);
  const double qr0 = 0.5 * (u[0] * u[0] - u[1] * u[1]), qi0 = u[0] * u[1];
  const double qr = qr0 * c2 - qi0 * s2, qi = qr0 * s2 + qi0 * c2;
  const double pr = 2.0 * u[2] * (u[0] * c1 - u[1] * s1), pi_ = 2.0 * u[2] * (u[0] * s1 + u[1] * c1);
  mjtNum* rms = st + a->rms_adr;
  for (int k = 1; k <= a->rms_order; k++) {
    double hr, hi, gr, gi;
    cascade_response(k, a->alpha_rms, 2.0 * w, hc, &hr, &hi);
    cascade_response(k, a->alpha_rms, w, hc, &gr, &gi);
    rms[k - 1] += sign * (hr * qr - hi * qi + gr * pr - gi * pi_);
  }
}

/* The demodulators' outputs: the lock-in's from its states (fed exactly), the RMS
 * converter's from its envelope state plus the steady ripple its filter leaves of z^2's
 * harmonics, (u^2/2) e^{2 i theta} and 2 z0 u e^{i theta}, as the full plant's samples
 * carry it; (c1, s1) = (cos, sin)(theta), the drive phase now. */
static void demod_outputs(const afm_data* a, mjtNum* st, const double u1[3], double c1,
                          double s1, double w) {
  const double hc = a->timestep / a->ncoarse, c2 = c1 * c1 - s1 * s1, s2 = 2.0 * s1 * c1;
  double hr, hi;
  const mjtNum* li = st + a->li_adr;
  const double x = li[a->lockin_order - 1], y = li[2 * a->lockin_order - 1];
  double resp[4];  /* at 2 w and w */
  if (w == a->rms_w) {
    memcpy(resp, a->rms_resp, sizeof(resp));
  } else {
    cascade_response(a->rms_order, a->alpha_rms, 2.0 * w, hc, &resp[0], &resp[1]);
    cascade_response(a->rms_order, a->alpha_rms, w, hc, &resp[2], &resp[3]);
  }
  hr = resp[0];
  hi = resp[1];
  const double qr = 0.5 * (u1[0] * u1[0] - u1[1] * u1[1]), qi = u1[0] * u1[1];
  double r = st[a->rms_adr + a->rms_order - 1] + hr * (qr * c2 - qi * s2) - hi * (qr * s2 + qi * c2);
  hr = resp[2];
  hi = resp[3];
  r += 2.0 * u1[2] * (hr * (u1[0] * c1 - u1[1] * s1) - hi * (u1[0] * s1 + u1[1] * c1));
  mjtNum* s = st + a->nscalar_adr;
  s[S_LI_AMP] = 2.0 * sqrt(x * x + y * y);
  s[S_LI_PHASE] = atan2(-y, x);
  s[S_RMS_AMP] = sqrt(2.0 * (r > 0.0 ? r : 0.0));
  if (a->inst.adc_on) {  /* both amplitudes as the ADC reads them, as at full resolution */
    s[S_LI_AMP] = afm_adc(&a->inst, s[S_LI_AMP]);
    s[S_RMS_AMP] = afm_adc(&a->inst, s[S_RMS_AMP]);
  }
}

/* The demodulators' constants at the drive frequency w the probe is built with: the
 * lock-in's drive terms over even splits of a step and a tick, the RMS converter's
 * response at w and 2 w (recomputed where the drive is set to another) */
static void drive_constants(afm_data* a, double w) {
  for (int t = 0; t < 2; t++) {
    const int nsub = t ? a->steps_per_servo : 1;
    const long ns = (long)a->ncoarse * nsub;
    const double hc = a->timestep * nsub / ns;
    for (int l = 0; l < AFM_AVG_SPLIT_LEVELS; l++) {
      afm_lockin_drive* c = &a->lockin_drive[t][l];
      c->m = -1;
      if (ns % (1L << l) == 0)
        afm_lockin_drive_terms(c, w, a->alpha_lockin, hc, hc, (int)(ns >> l));
    }
  }
  a->rms_w = w;
  const double hc = a->timestep / a->ncoarse;
  cascade_response(a->rms_order, a->alpha_rms, 2.0 * a->rms_w, hc, &a->rms_resp[0],
                   &a->rms_resp[1]);
  cascade_response(a->rms_order, a->alpha_rms, a->rms_w, hc, &a->rms_resp[2], &a->rms_resp[3]);
}

/* the tip's state at the step's end: the mode's (q, v), the gap, the force there (JKR's
 * branch from where on the cycle the tip is) */
static void avg_end(const afm_data* a, avg_step* S, mjtNum* s, const double u1[3], double z,
                    double zdot, double dt, const afm_geometry* g) {
  const double amp = hypot(u1[0], u1[1]);
  const double closest = g->tip[2] - g->surface + u1[2] - amp;
  s[S_Z] = z;
  s[S_ZDOT] = zdot;
  s[S_SURF] = g->surface;
  s[S_RATE] = S->surf_rate;
  s[S_GAP] = g->tip[2] + z - g->surface;
  int jc = 0;
  if (a->force.model == AFM_FORCE_JKR && closest <= 0.0) {
    const int stuck = closest + 2.0 * amp <= a->jkr_pulloff_gap;
    jc = stuck || (zdot > 0.0 ? s[S_GAP] <= a->jkr_pulloff_gap : s[S_GAP] <= 0.0);
  }
  s[S_JKR] = jc;
  s[S_F] = afm_force(&a->force, s[S_GAP], zdot - S->surf_rate, jc);
  if (s[S_F] > S->fmax) S->fmax = s[S_F];
  s[S_FAVG] = S->impulse / dt;
  s[S_ACC_IMPULSE] += S->impulse;
  s[S_ACC_DIS] += S->work;
  s[S_ACC_FMAX] = S->fmax;
  s[S_ACC_GMIN] = S->gmin;
  s[S_NOISE_CTR] = (double)S->ctr;
  s[S_SURF_PREV] = g->surface;
}

/* the envelope (u, z0) of the state now, from the mean force of the last step */
static void envelope_now(const afm_data* a, const mjtNum* st, double u[3]) {
  const mjtNum* s = st + a->nscalar_adr;
  const mjtNum* x = st + a->xadr;
  u[2] = s[S_FAVG] / a->k1;
  afm_envelope e = a->env;
  e.omega = s[S_DRIVE_W];
  afm_envelope_of(&e, x[0], x[1], u[2], cos(s[S_THETA]), sin(s[S_THETA]), &u[0], &u[1]);
}

/* One MuJoCo step at full resolution (the fast mode's), its demodulator states carrying
 * the drive's ripple from the averaged steps before it; the count of such steps. */
static void full_step(const mjModel* m, mjData* d, const afm_data* a, mjtNum* st) {
  mjtNum* s = st + a->nscalar_adr;
  if (!s[S_AVG_LAST]) {
    double u[3];
    envelope_now(a, st, u);
    ripple_states(a, st, u, s[S_THETA], s[S_DRIVE_W], 1.0);
    s[S_CPH_ON] = 0.0;  /* the contact integrator lays out any contact afresh */
  }
  afm_probe_burst_flush(a, st);  /* the averaged steps' burst, before the samples of this */
  afm_probe_advance_fast(m, d, a, st);
  s[S_AVG_FULL] += 1.0;
  s[S_AVG_LAST] = 1.0;
}

/* One averaged interval over nsub MuJoCo steps (1, or the servo period's: the plant
 * core's averaged tick), the stage already at its end; returns -1 (nothing changed)
 * where the averaging fails. */
static int averaged_interval(const mjModel* m, mjData* d, const afm_data* a, mjtNum* st,
                             int nsub) {
  mjtNum* s = st + a->nscalar_adr;
  mjtNum* x = st + a->xadr;
  const double dt = a->timestep * nsub;
  const long ns = (long)a->ncoarse * nsub;
  const double tol = nsub > 1 ? a->avg_tol * AVG_TICK_TOL : a->avg_tol;
  afm_geometry g;
  afm_probe_geometry(m, d, a, &g);
  const double surf_prev = s[S_VALID] ? s[S_SURF_PREV] : g.surface;
  avg_step S0;
  S0.env = a->env;
  S0.env.omega = s[S_DRIVE_W];
  S0.env.fd = s[S_DRIVE_F];
  S0.tip_rest = g.tip[2];
  S0.surf0 = surf_prev;
  S0.surf_rate = (g.surface - surf_prev) / dt;
  S0.z0 = s[S_FAVG] / a->k1;
  S0.dg = 0.0;
  S0.rest = S0.dd_rest = S0.dz_rest = 0.0;
  S0.impulse = S0.work = 0.0;
  S0.fmax = s[S_ACC_FMAX];
  S0.gmin = s[S_ACC_GMIN];
  S0.ctr = (uint64_t)s[S_NOISE_CTR];
  S0.invalid = 0;
  const double th0 = s[S_THETA], c0 = cos(th0), s0 = sin(th0);
  double u0[3] = {0.0, 0.0, S0.z0};
  afm_envelope_of(&S0.env, x[0], x[1], S0.z0, c0, s0, &u0[0], &u0[1]);
  const int thermal = a->temperature > 0.0;
  avg_step S;
  double q, v, lx[AFM_MAX_LP_ORDER], ly[AFM_MAX_LP_ORDER];
  mjtNum* li = st + a->li_adr;
  const int lo = a->lockin_order;
  const int max_split = nsub > 1 && nsub < AFM_AVG_MAX_SPLIT ? nsub : AFM_AVG_MAX_SPLIT;
  const int tick = nsub > 1;
  double worst = 0.0;
  int n = tick && s[S_AVG_SPLIT] > 1.0 ? (int)s[S_AVG_SPLIT] : 1;
  avg_cycle first;
  cycle_at(a, &S0, u0[0], u0[1], 0.0, &first);
  if (S0.invalid) return -1;  /* no split can bring it back into the table */
  for (;; n *= 2) {  /* halve the intervals until the predictor agrees */
    if (n > max_split) return -1;  /* the envelope moves too fast for the cycle */
    worst = 0.0;
    int level = 0;
    while (level < AFM_AVG_SPLIT_LEVELS - 1 && (1 << level) < n) level++;
    afm_lockin_drive dc = a->lockin_drive[tick][level];  /* (recomputed if it does not fit) */
    S = S0;
    q = x[0];
    v = x[1];
    memcpy(lx, li, sizeof(double) * lo);
    memcpy(ly, li + lo, sizeof(double) * lo);
    if (!envelope_steps(a, &S, &q, &v, dt, ns, n, c0, s0, thermal, tick, tol, &first, u0[0],
                        u0[1], &dc, lx, ly, &worst))
      break;
    if (S.invalid) return -1;  /* no split can bring it back into the table */
  }
  if (s[S_AVG_LAST]) {  /* back from full resolution: the ripple out of the states */
    double un[3];
    envelope_now(a, st, un);
    ripple_states(a, st, un, th0, S.env.omega, -1.0);
    s[S_AVG_LAST] = 0.0;
  }
  s[S_VALID] = 1.0;
  if (tick) s[S_AVG_SPLIT] = n > 1 && worst <= AVG_SPLIT_DOWN * tol ? n / 2 : n;
  x[0] = q;
  x[1] = v;
  memcpy(li, lx, sizeof(double) * lo);
  memcpy(li + lo, ly, sizeof(double) * lo);
  s[S_THETA] = fmod(th0 + S.env.omega * dt, 2.0 * M_PI);
  const double c1 = cos(s[S_THETA]), s1 = sin(s[S_THETA]);
  double u1[3];
  afm_envelope_of(&S.env, q, v, S.z0, c1, s1, &u1[0], &u1[1]);
  u1[2] = S.z0;
  demod_envelope(a, st, nsub > 1, u0, u1);
  if (a->burst_n) burst_fill(a, st, th0, S.env.omega, dt, ns, u0, u1);
  avg_end(a, &S, s, u1, q, v, dt, &g);
  demod_outputs(a, st, u1, c1, s1, S.env.omega);
  s[S_STEP] += nsub - 1;  /* the servo period's bookkeeping counts MuJoCo steps */
  afm_probe_servo_tick(a, s);
  return 0;
}

/* The hybrid switch: averaged steps while the averaging holds; where it fails (the cycle
 * deeper than the table, the contact law's guard; an amplitude beyond it; the envelope
 * moving too fast for the predictor to agree within AFM_AVG_MAX_SPLIT intervals) the fast
 * mode's full resolution, from the same modal state, for AFM_AVG_HOLD_STEPS steps. */
void afm_probe_advance_averaged(const mjModel* m, mjData* d, const afm_data* a, mjtNum* st) {
  mjtNum* s = st + a->nscalar_adr;
  if (s[S_AVG_HOLD] > 0.0) {
    s[S_AVG_HOLD] -= 1.0;
    full_step(m, d, a, st);
    return;
  }
  if (averaged_interval(m, d, a, st, 1)) {
    s[S_AVG_HOLD] = AFM_AVG_HOLD_STEPS - 1;
    full_step(m, d, a, st);
  }
}

int afm_probe_tick_averaged(const mjModel* m, mjData* d, int inst, int nstep) {
  const afm_data* a = (const afm_data*)d->plugin_data[inst];
  mjtNum* st = d->plugin_state + m->plugin_stateadr[inst];
  const mjtNum* s = st + a->nscalar_adr;
  if (!a->averaged || nstep != a->steps_per_servo || s[S_STEP] != 0.0 || s[S_AVG_HOLD] > 0.0)
    return -1;
  return averaged_interval(m, d, a, st, nstep);
}

/* For hosts' checks of the table: the cycle integrals of the averaged probe of d at
 * (amp, closest) (m), interpolated (table, 5 values: mean, kc, ks, fmax, edis) and by
 * direct quadrature (direct). Returns 1 where the table holds the point, 0 where it
 * does not (both then by quadrature), -1 where d has no averaged probe. */
int afmsim_cycle_check(const mjModel* m, const mjData* d, double amp, double closest,
                       double* table, double* direct) {
  int slot = -1;
  mjp_getPlugin("afmsim.probe", &slot);
  for (int i = 0; i < m->nplugin; i++) {
    const afm_data* a = (const afm_data*)d->plugin_data[i];
    if (m->plugin[i] != slot || !a || !a->averaged) continue;
    afm_cycle ct, cd;
    const int in = afm_cycle_lookup(a->cycles, amp, closest, &ct);
    afm_cycle_integrals(&a->cycles->key, amp, closest, &cd);
    const double vt[5] = {ct.mean, ct.kc, ct.ks, ct.fmax, ct.edis};
    const double vd[5] = {cd.mean, cd.kc, cd.ks, cd.fmax, cd.edis};
    memcpy(table, vt, sizeof(vt));
    memcpy(direct, vd, sizeof(vd));
    return in;
  }
  return -1;
}
