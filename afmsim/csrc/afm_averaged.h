/* afmsim: the averaged (slow-flow) first mode, pure C (no MuJoCo).
 *
 * Over the tip's periodic orbit, gap(psi) = D + A (1 + cos psi) + s(psi) (psi = 0 at the
 * top of the cycle, D the closest approach, A the amplitude, s the shape the mode's
 * quasi-static response to the force's higher harmonics gives it, s(pi) = 0), the
 * tip-sample force is replaced by its cycle integrals: the mean force,
 * the in-phase and quadrature first harmonics (per unit amplitude, regular as A -> 0),
 * the peak force and the energy dissipated per cycle. They are tabulated over (A, D)
 * once per probe configuration (cached for the process) and interpolated; outside the
 * table they are computed directly. The first mode's complex envelope u (deflection
 * Re(u e^{i theta}) + z0, theta the drive phase) then follows
 *     du/dt = mu (F_d - (L - K) u),  L = k - m w^2 + i w c,  mu = 1 / (m (i w - conj(l))),
 * K = K_c - i K_s the force's first harmonic per unit amplitude, l = -g + i w_d the
 * free mode's eigenvalue (so that the free lever's envelope is exact), integrated with
 * K frozen at the interval's midpoint (exponential integrator). See docs/physics.md,
 * "The averaged probe". */
#ifndef AFMSIM_AFM_AVERAGED_H_
#define AFMSIM_AFM_AVERAGED_H_

#include "afm_physics.h"

#ifdef __cplusplus
extern "C" {
#endif

/* The cycle integrals at one (A, D). */
typedef struct {
  double mean;   /* <F>, N */
  double kc;     /* 2 <F cos psi> / A, N/m (negative: the repulsion stiffens the mode) */
  double ks;     /* 2 <F sin psi> / A, N/m (positive: the force dissipates) */
  double fmax;   /* largest force on the path, N */
  double edis;   /* energy dissipated per cycle (Kelvin-Voigt and JKR's loop), J */
  double dmean;  /* d<F>/dD, N/m (afm_cycle_lookup only): the mean force's stiffness */
  double dgap;   /* the orbit's closest approach less the harmonic path's, m: the
                  * higher harmonics' deflection there (negative where the contact
                  * pushes: the tip dips under the harmonic path) */
  double ddgap;  /* d(dgap)/dD (afm_cycle_lookup only) */
} afm_cycle;

/* What the cycle integrals depend on besides (A, D). */
typedef struct {
  afm_force_params force;  /* prepared */
  double omega;            /* drive angular frequency the path's rate uses, rad/s */
  double stiffness;        /* the mode's, N/m: its quasi-static response to the force's
                            * higher harmonics, which shape the orbit */
  double pulloff_gap;      /* JKR: gap at which contact breaks, m (> 0); else 0 */
  double jkr_loop;         /* JKR: energy lost per contact cycle, J; else 0 */
  double a_max;            /* the table's largest amplitude, m */
  double d_low;            /* its smallest closest approach, m */
  double d_high;           /* its largest, m */
} afm_cycle_key;

/* The tabulated integrals over A in [0, a_max] (uniform) and D = g_c + d_scale
 * sinh(s), s uniform (fine near the force law's contact gap g_c, coarse far from it). */
typedef struct afm_cycle_table {
  afm_cycle_key key;
  int na, nd;
  double da, contact_gap, d_scale, s_low, ds;
  int j_contact;  /* the row of D = g_c */
  afm_cycle* v;  /* nd rows of na */
  double* d;     /* the rows' closest approaches D, m */
  int refs;      /* owners: the cache and the plugin instances (afm_averaged.c) */
  int cached;
} afm_cycle_table;

/* The integrals at (amp, closest) by quadrature over the path (Gauss-Legendre on the
 * pieces between the law's kinks and jumps, clustered at their ends). */
void afm_cycle_integrals(const afm_cycle_key* key, double amp, double closest, afm_cycle* out);

/* The table of key: from the process's cache, or built (and cached) now; NULL where
 * memory runs out. Release it with afm_cycle_table_release. */
afm_cycle_table* afm_cycle_table_get(const afm_cycle_key* key);
void afm_cycle_table_retain(afm_cycle_table* t);
void afm_cycle_table_release(afm_cycle_table* t);

/* The integrals at (amp, closest): bilinear in the table, or by quadrature outside it.
 * Returns 1 where the table gave them, 0 where quadrature did. */
int afm_cycle_lookup(const afm_cycle_table* t, double amp, double closest, afm_cycle* out);

/* afm_cycle_lookup less its exact peak (the path ends' force, for the laws without
 * viscosity inside the table): out->fmax is the table's there, and afm_cycle_peak(t, amp,
 * closest, out) afm_cycle_lookup's. The averaged probe's Newton steps take many lookups
 * and keep the peak of few. */
int afm_cycle_lookup_bare(const afm_cycle_table* t, double amp, double closest,
                          afm_cycle* out);
double afm_cycle_peak(const afm_cycle_table* t, double amp, double closest, const afm_cycle* c);

/* The first mode's slow flow. Over an interval the force is its describing function,
 * F ~ F0 + K_c (q - z0) - (K_s / w) dq/dt (the harmonic balance of the cycle integrals),
 * with (F0, K_c, K_s) frozen: the mode is then a linear oscillator of stiffness k - K_c
 * and damping c + K_s / w under the drive, whose flow is exact. */
typedef struct {
  double k, m, omega0, q;     /* the mode: N/m, kg, rad/s, Q */
  double omega;               /* drive angular frequency, rad/s */
  double fd;                  /* drive force amplitude, N */
} afm_envelope;

/* The envelope u = (q - z0 - i v / w) e^{-i theta} of the mode's state (q, v) at drive
 * phase (c, s) = (cos, sin)(theta): its Cartesian components (ur, ui), m. */
void afm_envelope_of(const afm_envelope* e, double q, double v, double z0, double c, double s,
                     double* ur, double* ui);

/* The free flow of an interval: its 2x2 propagator over h (row-major), and the
 * exponentials it took, e^{-g h} and (cos, sin)(w_d h) at the damping rate g (1/s) and
 * damped frequency w_d (rad/s; 0 where not under-damped), for the lock-in's interval. */
typedef struct {
  double f[4];
  double h, g, wd, ex, cs, sn;
} afm_flow;

/* One interval h (s) of the mode's state (q, v) (m, m/s) from drive phase (c0, s0) to
 * (c1, s1), the cycle integrals (kc, ks) (N/m) and the mean deflection z0 = F0 / k (m)
 * frozen. flow (may be NULL): the interval's free flow. */
void afm_envelope_step(const afm_envelope* e, double kc, double ks, double z0, double h,
                       double c0, double s0, double c1, double s1, double* q, double* v,
                       afm_flow* flow);

/* The lock-in's terms that depend only on the drive frequency and an interval's
 * sampling (afm_lockin_interval's, kept while those stay: the probe builds them for its
 * drive frequency and even splits, afm_data's lockin_drive; m = -1 for none). */
typedef struct {
  double w, alpha, hs, tau1;
  int m;
  /* (re, im) of e^{i w hs}, e^{i w (tau1 - hs)}, e^{i w hs m} and the sections' gains
   * alpha rho / (rho - 1 + alpha) at rho = e^{i w hs}, its square and 1 */
  double z[12];
  double hom[AFM_MAX_LP_ORDER];  /* (1 - alpha)^m alpha^d C(m + d - 1, d), d = 0, 1, ... */
} afm_lockin_drive;

/* c's terms for (w, alpha, hs, tau1, m), computed where c holds others (the drive's three
 * exponentials e^{i w t}, e^{2 i w t} and 1, which only these set) */
void afm_lockin_drive_terms(afm_lockin_drive* c, double w, double alpha, double hs,
                            double tau1, int m);

/* The lock-in's cascades (order sections of factor alpha: X in xs, Y in ys) over the m
 * samples of an interval of the flow of afm_envelope_step (the same kc, ks, z0; the
 * state (q, v) and phase (c0, s0) at its start), the first tau1 after its start, spaced
 * hs: fed q cos(theta) and q sin(theta) exactly, in closed form (the flow's five
 * exponentials through the cascade's forced and free responses). dc: the drive's terms,
 * recomputed where they do not match; flow (may be NULL): afm_envelope_step's of the
 * interval, whose exponentials over m samples are taken where they are those. */
void afm_lockin_interval(const afm_envelope* e, afm_lockin_drive* dc, const afm_flow* flow,
                         double kc, double ks, double z0, double c0, double s0, double q,
                         double v, int order, double alpha, double hs, double tau1, int m,
                         double* xs, double* ys);

/* A cascade of `order` equal sections (afm_lowpass_step, factor alpha) over n samples
 * whose input is the ramp x_j = x0 + (x1 - x0) j / n, j = 1..n, in closed form:
 * state <- P state + q0 x0 + q1 x1 (P: order x order, row-major, lower triangular). */
void afm_lowpass_ramp(int order, double alpha, int n, double* p, double* q0, double* q1);
void afm_lowpass_ramp_apply(int order, const double* p, const double* q0, const double* q1,
                            double* state, double x0, double x1);

/* The factor l (order x order, lower, row-major) of the covariance of a cascade's
 * state after m samples of white input of unit variance from rest: l z, z standard
 * normals, is the state that noise leaves (the detector's noise on the envelope). */
void afm_lowpass_noise_factor(int order, double alpha, long m, double* l);

#ifdef __cplusplus
}
#endif

#endif  /* AFMSIM_AFM_AVERAGED_H_ */
