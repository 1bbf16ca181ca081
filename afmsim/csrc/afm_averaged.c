/* afmsim: the averaged first mode (see afm_averaged.h): the cycle integrals of the
 * tip-sample force over the tip's periodic orbit, their table and its cache, and the
 * envelope's exponential step. Pure C. */
#include "afm_averaged.h"

#include <complex.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>

#ifndef M_PI
#define M_PI 3.14159265358979323846
#endif

/* 16-point Gauss-Legendre on [-1, 1]: the positive nodes and their weights */
static const double kNode[8] = {
    0.09501250983763744, 0.2816035507792589, 0.45801677765722737, 0.6178762444026438,
    0.755404408355003, 0.8656312023878318, 0.9445750230732326, 0.9894009349916499};
static const double kWeight[8] = {
    0.18945061045506864, 0.18260341504492364, 0.16915651939500265, 0.1495959888165767,
    0.12462897125553407, 0.0951585116824926, 0.062253523938647456, 0.027152459411754176};

/* amplitudes below this are evaluated at it: K_c and K_s are limits there */
#define AVG_TINY_AMPLITUDE 1e-14
/* the table's grid: A in AVG_NA points; D = g_c + AVG_D_SCALE sinh(s), s in steps of
 * about AVG_DS */
#define AVG_NA 129
#define AVG_D_SCALE 0.1e-9
#define AVG_DS 0.025
#define AVG_ND_MAX 800
#define AVG_CACHE 16

/* the gap the force law's contact starts at (its kink, or JKR's snap-in) */
static double contact_gap(const afm_force_params* p) {
  return (p->model == AFM_FORCE_DMT || p->model == AFM_FORCE_LJ) ? p->a0 : 0.0;
}

/* JKR's branch at a point of the steady cycle: contact forms at gap 0 on the way down
 * and breaks at the pull-off gap on the way up; a cycle that never rises to it stays in */
static int jkr_branch(const afm_cycle_key* key, double closest, double amp, double gap,
                      int ascending) {
  if (key->force.model != AFM_FORCE_JKR || closest > 0.0) return 0;
  if (closest + 2.0 * amp <= key->pulloff_gap) return 1;
  return ascending ? gap <= key->pulloff_gap : gap <= 0.0;
}

/* The cycle's quadrature nodes, in increasing psi over [0, 2 pi]. */
#define AVG_MAX_NODES (2 * 9 * 16)
typedef struct {
  int n;
  double psi[AVG_MAX_NODES], w[AVG_MAX_NODES], c[AVG_MAX_NODES], s[AVG_MAX_NODES];
  unsigned char up[AVG_MAX_NODES];
} cycle_nodes;

/* The orbit's shape from the force f at the nodes: the mode's quasi-static response to
 * the force's harmonics n >= 2, delta(psi) = -(1 / (pi k)) sum_j w_j f_j G(psi - psi_j),
 * G(d) = sum over n >= 2 of cos(n d) / (n^2 - 1) = 1/2 + cos(d)/4 + d sin(d)/2 -
 * (pi/2) sign(d) sin(d) on |d| < 2 pi: separable in psi and psi_j but for the sign, which
 * the prefix sums below take (O(N) a node set, not O(N^2)). */
typedef struct {
  const cycle_nodes* nd;
  double pc[AVG_MAX_NODES + 1], ps[AVG_MAX_NODES + 1];  /* prefix sums of w f cos, w f sin */
  double s0, sc, ss, spc, sps;                          /* and the totals, w f psi cos ... */
  double scale;                                          /* -1 / (pi k) */
  int zero;                                              /* no shape yet (the harmonic path) */
} orbit_shape;

static void shape_build(orbit_shape* o, const cycle_nodes* nd, const double* f, double k) {
  o->nd = nd;
  o->zero = 0;
  o->scale = -1.0 / (M_PI * k);
  o->s0 = o->sc = o->ss = o->spc = o->sps = 0.0;
  o->pc[0] = o->ps[0] = 0.0;
  for (int j = 0; j < nd->n; j++) {
    const double wf = nd->w[j] * f[j], c = nd->c[j], sn = nd->s[j];
    o->s0 += wf;
    o->sc += wf * c;
    o->ss += wf * sn;
    o->spc += wf * nd->psi[j] * c;
    o->sps += wf * nd->psi[j] * sn;
    o->pc[j + 1] = o->sc;
    o->ps[j + 1] = o->ss;
  }
}

/* delta and its psi-derivative (m, m/rad) at psi (cos c, sin sn), lo of o's nodes below */
static void shape_eval(const orbit_shape* o, double psi, double c, double sn, int lo,
                       double* d, double* dd) {
  const double cb = o->pc[lo], sb = o->ps[lo], ca = o->sc - cb, sa = o->ss - sb;
  const double cosd = c * o->sc + sn * o->ss, sind = sn * o->sc - c * o->ss;
  const double dsind = psi * sind - (sn * o->spc - c * o->sps);
  const double dcosd = psi * cosd - (c * o->spc + sn * o->sps);
  const double sg_sind = sn * (cb - ca) - c * (sb - sa), sg_cosd = c * (cb - ca) + sn * (sb - sa);
  *d = o->scale * (0.5 * o->s0 + 0.25 * cosd + 0.5 * dsind - 0.5 * M_PI * sg_sind);
  *dd = o->scale * (-0.25 * sind + 0.5 * (sind + dcosd) - 0.5 * M_PI * sg_cosd);
}

/* delta(psi) (m) and its psi-derivative (m/rad) */
static void shape_at(const orbit_shape* o, double psi, double* d, double* dd) {
  if (o->zero) { *d = *dd = 0.0; return; }
  int lo = 0, hi = o->nd->n;  /* the nodes below psi: [0, lo) */
  while (lo < hi) {
    const int mid = (lo + hi) / 2;
    if (o->nd->psi[mid] < psi) lo = mid + 1; else hi = mid;
  }
  shape_eval(o, psi, cos(psi), sin(psi), lo, d, dd);
}

/* the psi in one half (down: [0, pi], up: [pi, 2 pi]) where the orbit's gap, D + A (1 +
 * cos psi) + delta(psi) - delta(pi), is g */
static double orbit_cross(const orbit_shape* o, double amp, double closest, double dpi,
                          double g, int up) {
  double psi = acos((g - closest - amp) / amp), d, dd;
  if (up) psi = 2.0 * M_PI - psi;
  for (int it = 0; it < 6 && !o->zero; it++) {
    shape_at(o, psi, &d, &dd);
    double x = (g - closest - (d - dpi) - amp) / amp;
    x = x < -1.0 ? -1.0 : x > 1.0 ? 1.0 : x;
    psi = up ? 2.0 * M_PI - acos(x) : acos(x);
  }
  return psi;
}

static int cmp_double(const void* x, const void* y) {
  const double a = *(const double*)x, b = *(const double*)y;
  return (a > b) - (a < b);
}

/* Gauss-Legendre on the pieces of each half between the psi where the gap crosses the
 * law's kinks and jumps and a few grading gaps of its attraction, mapped by psi = mid +
 * half (3t - t^3) / 2 so that the nodes cluster at both ends, where the force's kinks and
 * square-root onsets lie */
static void cycle_nodes_build(const afm_cycle_key* key, const orbit_shape* o, double amp,
                              double closest, double dpi, cycle_nodes* nd) {
  const double gc = contact_gap(&key->force);
  const double gaps[8] = {gc, gc + 0.3e-9, gc + 2e-9, gc + 10e-9, gc - 0.05e-9, gc - 0.2e-9,
                          0.0, key->pulloff_gap};
  const int ng = key->force.model == AFM_FORCE_JKR ? 8 : 6;
  nd->n = 0;
  for (int up = 0; up < 2; up++) {
    double br[10];
    int nb = 0;
    br[nb++] = up ? M_PI : 0.0;
    br[nb++] = up ? 2.0 * M_PI : M_PI;
    for (int i = 0; i < ng; i++)
      if (gaps[i] > closest && gaps[i] < closest + 2.0 * amp)
        br[nb++] = orbit_cross(o, amp, closest, dpi, gaps[i], up);
    qsort(br, (size_t)nb, sizeof(double), cmp_double);
    for (int b = 0; b + 1 < nb; b++) {
      if (!(br[b + 1] > br[b])) continue;
      const double mid = 0.5 * (br[b] + br[b + 1]), half = 0.5 * (br[b + 1] - br[b]);
      for (int i = 0; i < 16; i++) {
        const double t = i < 8 ? -kNode[7 - i] : kNode[i - 8];
        nd->w[nd->n] = kWeight[i < 8 ? 7 - i : i - 8] * half * 1.5 * (1.0 - t * t);
        const double psi = nd->psi[nd->n] = mid + half * 0.5 * t * (3.0 - t * t);
        nd->c[nd->n] = cos(psi);
        nd->s[nd->n] = sin(psi);
        nd->up[nd->n++] = (unsigned char)up;
      }
    }
  }
}

/* the force at the nodes on the orbit (o's shape, walked in psi order; the harmonic path
 * where it has none), and the gap rate there (1/s times m) */
static void cycle_forces(const afm_cycle_key* key, const orbit_shape* o, double amp,
                         double closest, double dpi, const cycle_nodes* nd, double* f,
                         double* gaps, double* rates) {
  int lo = 0;
  for (int j = 0; j < nd->n; j++) {
    double d = 0.0, dd = 0.0;
    if (!o->zero) {
      while (lo < o->nd->n && o->nd->psi[lo] < nd->psi[j]) lo++;
      shape_eval(o, nd->psi[j], nd->c[j], nd->s[j], lo, &d, &dd);
    }
    const double gap = closest + amp * (1.0 + nd->c[j]) + d - dpi;
    const double rate = key->omega * (-amp * nd->s[j] + dd);
    f[j] = afm_force(&key->force, gap, rate, jkr_branch(key, closest, amp, gap, nd->up[j]));
    gaps[j] = gap;
    rates[j] = rate;
  }
}

/* The largest force at the path's ends, the closest approach and the top (at rest): a
 * conservative law's peak on the path, whose force falls to a minimum and rises again
 * along the gap (DMT, Hertz, LJ; JKR's contact branch rises with the indentation). */
static double path_ends_peak(const afm_cycle_key* key, double amp, double closest) {
  const double top = closest + 2.0 * amp;
  const double fc = afm_force(&key->force, closest, 0.0, jkr_branch(key, closest, amp, closest, 0));
  const double ft = afm_force(&key->force, top, 0.0, jkr_branch(key, closest, amp, top, 0));
  return fc > ft ? fc : ft;
}

/* The orbit's fixed point: the force on the harmonic path, then on the path its higher
 * harmonics' response makes, until the shape's deflection at the closest approach
 * settles to AVG_ORBIT_SETTLED of itself (the closest approach is held at D, so only
 * the shape near it feeds back: the integrals then agree with 8 rounds' to 1e-7 on DMT,
 * 2e-6 on LJ's wall), at most AVG_ORBIT_ITERS rounds. Where the shape does not settle
 * (a wall far stiffer than the lever, deep in the table) the harmonic path's integrals
 * stand. */
#define AVG_ORBIT_ITERS 8
#define AVG_ORBIT_SETTLED 1e-4
/* a shape below this at the closest approach (m) leaves the harmonic path's integrals */
#define AVG_ORBIT_NEGLIGIBLE 1e-16
void afm_cycle_integrals(const afm_cycle_key* key, double amp, double closest, afm_cycle* out) {
  const double a = amp > AVG_TINY_AMPLITUDE ? amp : AVG_TINY_AMPLITUDE;
  static _Thread_local cycle_nodes nd[2];
  static _Thread_local double f[2][AVG_MAX_NODES], gap[AVG_MAX_NODES], rate[AVG_MAX_NODES];
  orbit_shape o;
  o.zero = 1;
  int cur = 0;
  double dpi = 0.0, dd, last = 0.0;
  cycle_nodes_build(key, &o, a, closest, 0.0, &nd[cur]);
  cycle_forces(key, &o, a, closest, 0.0, &nd[cur], f[cur], gap, rate);
  for (int it = 0; it < AVG_ORBIT_ITERS && key->stiffness > 0.0; it++) {
    shape_build(&o, &nd[cur], f[cur], key->stiffness);
    shape_at(&o, M_PI, &dpi, &dd);
    if (it == 0 && fabs(dpi) < AVG_ORBIT_NEGLIGIBLE) {
      o.zero = 1;
      dpi = 0.0;
      break;
    }
    if (!(fabs(dpi) < 0.1 * a) || (it > 1 && fabs(dpi - last) > 0.5 * fabs(last))) {
      o.zero = 1;  /* not settling: the harmonic path's */
      dpi = 0.0;
      cycle_nodes_build(key, &o, a, closest, 0.0, &nd[cur]);
      cycle_forces(key, &o, a, closest, 0.0, &nd[cur], f[cur], gap, rate);
      break;
    }
    if (it > 0 && fabs(dpi - last) <= AVG_ORBIT_SETTLED * fabs(dpi)) break;
    last = dpi;
    cycle_nodes_build(key, &o, a, closest, dpi, &nd[1 - cur]);
    cycle_forces(key, &o, a, closest, dpi, &nd[1 - cur], f[1 - cur], gap, rate);
    cur = 1 - cur;
  }
  const cycle_nodes* n = &nd[cur];
  double s0 = 0.0, sc = 0.0, ss = 0.0, pdis = 0.0, fmax = -INFINITY;
  for (int j = 0; j < n->n; j++) {
    const double w = n->w[j], fj = f[cur][j];
    s0 += w * fj;
    sc += w * fj * n->c[j];
    ss += w * fj * n->s[j];
    if (fj > fmax) fmax = fj;
    if (key->force.viscosity > 0.0) pdis += w * afm_dissipated_power(&key->force, gap[j], rate[j]);
  }
  /* the path's ends (the nodes miss them): a conservative law's peak */
  const double fe = path_ends_peak(key, a, closest);
  if (fe > fmax) fmax = fe;
  out->mean = s0 / (2.0 * M_PI);
  out->kc = sc / (M_PI * a);
  out->ks = ss / (M_PI * a);
  out->fmax = fmax;
  out->edis = pdis / key->omega;
  out->dgap = dpi;
  if (key->force.model == AFM_FORCE_JKR && closest <= 0.0 &&
      closest + 2.0 * a > key->pulloff_gap)
    out->edis += key->jkr_loop;  /* the loop closes once a cycle */
}

/* ------------------------------------------------------------------------ */
/* the table and its cache                                                   */

static afm_cycle_table* g_cache[AVG_CACHE];
static int g_cache_lock;

static void lock(void) { while (__atomic_test_and_set(&g_cache_lock, __ATOMIC_ACQUIRE)) {} }
static void unlock(void) { __atomic_clear(&g_cache_lock, __ATOMIC_RELEASE); }

static afm_cycle_table* table_build(const afm_cycle_key* key) {
  afm_cycle_table* t = (afm_cycle_table*)calloc(1, sizeof(afm_cycle_table));
  if (!t) return NULL;
  t->key = *key;
  t->na = AVG_NA;
  t->da = key->a_max / (AVG_NA - 1);
  t->contact_gap = contact_gap(&key->force);
  t->d_scale = AVG_D_SCALE;
  /* a node on the contact gap itself (s = 0): no cell straddles its kink or jump */
  const double s_low = asinh((key->d_low - t->contact_gap) / t->d_scale);
  const double s_high = asinh((key->d_high - t->contact_gap) / t->d_scale);
  double ds = AVG_DS;
  if ((s_high - s_low) / ds > AVG_ND_MAX - 3) ds = (s_high - s_low) / (AVG_ND_MAX - 3);
  const int nlow = s_low < 0.0 ? (int)ceil(-s_low / ds) : 0;
  const int nd = nlow + (int)ceil(s_high / ds) + 1;
  t->s_low = -nlow * ds;
  t->nd = nd;
  t->ds = ds;
  t->j_contact = nlow;
  t->v = (afm_cycle*)malloc(sizeof(afm_cycle) * (size_t)nd * AVG_NA);
  t->d = (double*)malloc(sizeof(double) * (size_t)nd);
  if (!t->v || !t->d) { free(t->v); free(t->d); free(t); return NULL; }
  for (int j = 0; j < nd; j++) {
    const double d = t->d[j] = t->contact_gap + t->d_scale * sinh(t->s_low + j * t->ds);
    for (int i = 0; i < AVG_NA; i++) afm_cycle_integrals(key, i * t->da, d, &t->v[j * AVG_NA + i]);
  }
  t->refs = 1;
  return t;
}

afm_cycle_table* afm_cycle_table_get(const afm_cycle_key* key) {
  lock();
  for (int i = 0; i < AVG_CACHE; i++) {
    if (g_cache[i] && !memcmp(&g_cache[i]->key, key, sizeof(*key))) {
      g_cache[i]->refs++;
      unlock();
      return g_cache[i];
    }
  }
  unlock();
  afm_cycle_table* t = table_build(key);  /* (outside the lock: it takes a while) */
  if (!t) return NULL;
  lock();
  for (int i = 0; i < AVG_CACHE; i++) {
    if (!g_cache[i]) {  /* the cache's own reference */
      g_cache[i] = t;
      t->cached = 1;
      t->refs++;
      break;
    }
  }
  unlock();
  return t;
}

void afm_cycle_table_retain(afm_cycle_table* t) {
  if (!t) return;
  lock();
  t->refs++;
  unlock();
}

void afm_cycle_table_release(afm_cycle_table* t) {
  if (!t) return;
  lock();
  const int left = --t->refs;
  unlock();
  if (left == 0) { free(t->v); free(t->d); free(t); }
}

/* whether the table holds (amp, closest) */
static int in_table(const afm_cycle_key* key, double amp, double closest) {
  return amp <= key->a_max && closest >= key->d_low && closest <= key->d_high;
}

/* the peak where it lies at the path's ends (no viscosity): exactly, else the table's */
static int exact_peak(const afm_cycle_key* key, double amp, double closest) {
  return key->force.viscosity <= 0.0 && in_table(key, amp, closest);
}

static double ends_peak(const afm_cycle_key* key, double amp, double closest) {
  return path_ends_peak(key, amp > AVG_TINY_AMPLITUDE ? amp : AVG_TINY_AMPLITUDE, closest);
}

int afm_cycle_lookup(const afm_cycle_table* t, double amp, double closest, afm_cycle* out) {
  const int in = afm_cycle_lookup_bare(t, amp, closest, out);
  if (exact_peak(&t->key, amp, closest)) out->fmax = ends_peak(&t->key, amp, closest);
  return in;
}

double afm_cycle_peak(const afm_cycle_table* t, double amp, double closest, const afm_cycle* c) {
  return exact_peak(&t->key, amp, closest) ? ends_peak(&t->key, amp, closest) : c->fmax;
}

int afm_cycle_lookup_bare(const afm_cycle_table* t, double amp, double closest,
                          afm_cycle* out) {
  const afm_cycle_key* key = &t->key;
  if (!in_table(key, amp, closest)) {
    afm_cycle_integrals(key, amp, closest, out);
    afm_cycle up;
    const double dd = 1e-12 + 1e-6 * fabs(closest);
    afm_cycle_integrals(key, amp, closest + dd, &up);
    out->dmean = (up.mean - out->mean) / dd;
    out->ddgap = (up.dgap - out->dgap) / dd;
    return 0;
  }
  double x = amp / t->da, y = (asinh((closest - t->contact_gap) / t->d_scale) - t->s_low) / t->ds;
  int i = (int)x, j = (int)y;
  if (i > t->na - 2) i = t->na - 2;
  if (j > t->nd - 2) j = t->nd - 2;
  if (j < 0) j = 0;
  double fx = x - i, fy = y - j;
  /* JKR's cycle jumps at D = 0 (a contact forms or never does): just above it, the
   * no-contact side's node alone */
  if (key->force.model == AFM_FORCE_JKR && j == t->j_contact && closest > t->contact_gap)
    fy = 1.0;
  const afm_cycle* c00 = &t->v[j * t->na + i];
  const afm_cycle* c10 = c00 + 1;
  const afm_cycle* c01 = c00 + t->na;
  const afm_cycle* c11 = c01 + 1;
  const double w00 = (1 - fx) * (1 - fy), w10 = fx * (1 - fy), w01 = (1 - fx) * fy,
               w11 = fx * fy;
#define BILINEAR(f) (w00 * c00->f + w10 * c10->f + w01 * c01->f + w11 * c11->f)
  out->mean = BILINEAR(mean);
  out->kc = BILINEAR(kc);
  out->ks = BILINEAR(ks);
  out->fmax = BILINEAR(fmax);  /* (afm_cycle_lookup puts the exact one where it can) */
  out->edis = BILINEAR(edis);
  out->dgap = BILINEAR(dgap);
#undef BILINEAR
  out->dmean = ((1 - fx) * (c01->mean - c00->mean) + fx * (c11->mean - c10->mean)) /
               (t->d[j + 1] - t->d[j]);
  out->ddgap = ((1 - fx) * (c01->dgap - c00->dgap) + fx * (c11->dgap - c10->dgap)) /
               (t->d[j + 1] - t->d[j]);
  return 1;
}

/* ------------------------------------------------------------------------ */
/* the envelope                                                              */

void afm_envelope_of(const afm_envelope* e, double q, double v, double z0, double c, double s,
                     double* ur, double* ui) {
  const double x = q - z0, y = -v / e->omega;
  *ur = x * c + y * s;
  *ui = y * c - x * s;
}

/* e^{M h} of M = [[0, 1], [-w2, -2 g]]: under-, critically or over-damped, or unstable
 * (w2 < 0: an attraction stronger than the lever) */
static void oscillator_flow(double w2, double g, double h, afm_flow* out) {
  const double disc = w2 - g * g;
  double c, s;  /* the even and odd parts: cos(wd h) and sin(wd h) / wd, or their limits */
  out->wd = 0.0;
  if (disc > 1e-12 * (fabs(w2) + g * g)) {
    const double wd = sqrt(disc);
    c = cos(wd * h);
    out->sn = sin(wd * h);
    out->wd = wd;
    s = out->sn / wd;
  } else if (disc < -1e-12 * (fabs(w2) + g * g)) {
    const double kap = sqrt(-disc);
    c = cosh(kap * h);
    s = sinh(kap * h) / kap;
  } else {
    c = 1.0;
    s = h;
  }
  const double ex = exp(-g * h);
  out->f[0] = ex * (c + g * s);
  out->f[1] = ex * s;
  out->f[2] = -ex * w2 * s;
  out->f[3] = ex * (c - g * s);
  out->h = h;
  out->g = g;
  out->ex = ex;
  out->cs = c;
}

void afm_envelope_step(const afm_envelope* e, double kc, double ks, double z0, double h,
                       double c0, double s0, double c1, double s1, double* q, double* v,
                       afm_flow* flow) {
  const double w = e->omega, m = e->m;
  const double kk = e->k - kc, cc = e->m * e->omega0 / e->q + ks / w;
  /* the drive's steady response U = F_d / (k' - m w^2 + i w c') */
  const double dr = kk - m * w * w, di = w * cc, dn = dr * dr + di * di;
  const double ur = e->fd * dr / dn, ui = -e->fd * di / dn;
  /* q_p = z0 + Re(U e^{i theta}), v_p = Re(i w U e^{i theta}) */
  const double qp0 = z0 + ur * c0 - ui * s0, vp0 = -w * (ur * s0 + ui * c0);
  const double qp1 = z0 + ur * c1 - ui * s1, vp1 = -w * (ur * s1 + ui * c1);
  afm_flow fl;
  afm_flow* o = flow ? flow : &fl;
  oscillator_flow(kk / m, 0.5 * cc / m, h, o);
  const double* f = o->f;
  const double dq = *q - qp0, dv = *v - vp0;
  *q = qp1 + f[0] * dq + f[1] * dv;
  *v = vp1 + f[2] * dq + f[3] * dv;
}

/* ------------------------------------------------------------------------ */
/* the demodulators' cascades over n samples of a ramp                       */

void afm_lowpass_ramp(int order, double alpha, int n, double* p, double* q0, double* q1) {
  double s[AFM_MAX_LP_ORDER];
  for (int k = 0; k < order; k++) {  /* column k of P: from the unit state k, no input */
    memset(s, 0, sizeof(s));
    s[k] = 1.0;
    for (int j = 0; j < n; j++) afm_lowpass_step(s, order, alpha, 0.0);
    for (int r = 0; r < order; r++) p[r * order + k] = s[r];
  }
  memset(s, 0, sizeof(s));
  for (int j = 1; j <= n; j++) afm_lowpass_step(s, order, alpha, 1.0 - (double)j / n);
  memcpy(q0, s, sizeof(double) * (size_t)order);
  memset(s, 0, sizeof(s));
  for (int j = 1; j <= n; j++) afm_lowpass_step(s, order, alpha, (double)j / n);
  memcpy(q1, s, sizeof(double) * (size_t)order);
}

void afm_lowpass_ramp_apply(int order, const double* p, const double* q0, const double* q1,
                            double* state, double x0, double x1) {
  double s[AFM_MAX_LP_ORDER];
  for (int r = 0; r < order; r++) {
    double v = q0[r] * x0 + q1[r] * x1;
    for (int k = 0; k <= r; k++) v += p[r * order + k] * state[k];  /* P is lower */
    s[r] = v;
  }
  memcpy(state, s, sizeof(double) * (size_t)order);
}

/* ------------------------------------------------------------------------ */
/* the lock-in over an interval of the exact flow                            */

/* a b as C99's product gives it for finite values, without its check for NaN results
 * (whose recovery, __muldc3, the flow's finite values never need) */
static inline double complex cmul(double complex a, double complex b) {
  return CMPLX(creal(a) * creal(b) - cimag(a) * cimag(b),
               creal(a) * cimag(b) + cimag(a) * creal(b));
}

/* the forced response of section r (1..order) to x_j = c rho^j: c (alpha rho /
 * (rho - beta))^r rho^j, at j = 0 (f0) and j = m (fm; rm = rho^m), added into f0[], fm[];
 * h: the section's gain alpha rho / (rho - beta) */
static void forced(double complex c, double complex h, double complex rm, int order,
                   double complex* f0, double complex* fm) {
  double complex hr = c;
  for (int r = 0; r < order; r++) {
    hr = cmul(hr, h);
    f0[r] += hr;
    fm[r] += cmul(hr, rm);
  }
}

/* a / b in the plain formula (libm's __divdc3 guards against overflows that the flow's
 * values, rates of 1e7 /s at most, cannot reach, at the cost of a call) */
static double complex cdiv(double complex a, double complex b) {
  const double br = creal(b), bi = cimag(b), n = br * br + bi * bi;
  return CMPLX((creal(a) * br + cimag(a) * bi) / n, (cimag(a) * br - creal(a) * bi) / n);
}

/* a section's gain alpha rho / (rho - beta) at rho */
static double complex gain(double alpha, double complex rho) {
  return cdiv(alpha * rho, rho - (1.0 - alpha));
}

/* e^z for the flow's exponents: 1 at 0, cos + i sin on the imaginary axis (libm's cexp
 * costs more than the rest of the lock-in's interval) */
static double complex exp_flow(double complex z) {
  const double re = creal(z), im = cimag(z);
  if (im == 0.0) return re == 0.0 ? 1.0 : exp(re);
  double sn, cs;
  afm_sincos(im, &sn, &cs);
  if (re == 0.0) return CMPLX(cs, sn);
  const double g = exp(re);
  return CMPLX(g * cs, g * sn);
}

void afm_lockin_drive_terms(afm_lockin_drive* c, double w, double alpha, double hs,
                            double tau1, int m) {
  if (c->m == m && c->w == w && c->alpha == alpha && c->hs == hs && c->tau1 == tau1) return;
  c->w = w;
  c->alpha = alpha;
  c->hs = hs;
  c->tau1 = tau1;
  c->m = m;
  const double complex rho = exp_flow(I * w * hs), lead = exp_flow(I * w * (tau1 - hs));
  const double complex rm = exp_flow(I * w * (hs * m));
  const double complex v[6] = {rho, lead, rm, gain(alpha, rho), gain(alpha, rho * rho),
                               gain(alpha, 1.0)};
  for (int k = 0; k < 6; k++) {
    c->z[2 * k] = creal(v[k]);
    c->z[2 * k + 1] = cimag(v[k]);
  }
  double coefd = pow(1.0 - alpha, m);
  for (int d = 0; d < AFM_MAX_LP_ORDER; d++) {
    c->hom[d] = coefd;
    coefd *= alpha * (m + d) / (d + 1);
  }
}

void afm_lockin_interval(const afm_envelope* e, afm_lockin_drive* dc, const afm_flow* flow,
                         double kc, double ks, double z0, double c0, double s0, double q,
                         double v, int order, double alpha, double hs, double tau1, int m,
                         double* xs, double* ys) {
  if (m <= 0) return;
  const double w = e->omega, mass = e->m;
  const double kk = e->k - kc, cc = mass * e->omega0 / e->q + ks / w;
  double w2 = kk / mass;
  const double g = 0.5 * cc / mass;
  if (fabs(g * g - w2) < 1e-9 * (g * g + fabs(w2))) w2 *= 1.0 + 1e-6;  /* off the double root */
  const double disc = g * g - w2;
  const double complex root = disc < 0.0 ? CMPLX(0.0, sqrt(-disc)) : sqrt(disc);
  const double complex l1 = -g + root, l2 = -g - root;
  const double complex u = cdiv(e->fd, kk - mass * w * w + I * w * cc);  /* the drive's U */
  const double complex ea = c0 + I * s0;                                 /* e^{i theta_a} */
  const double qp = z0 + creal(cmul(u, ea)), vp = creal(cmul(cmul(I * w, u), ea));
  const double dq = q - qp, dv = v - vp;
  const double complex c1 = cdiv(dv - l2 * dq, l1 - l2), c2 = dq - c1;
  /* q e^{i theta} = z0 E e^{i w t} + (U/2) E^2 e^{2 i w t} + conj(U)/2
   *                 + c1 E e^{(l1 + i w) t} + c2 E e^{(l2 + i w) t} */
  afm_lockin_drive_terms(dc, w, alpha, hs, tau1, m);
  double complex f0[AFM_MAX_LP_ORDER], fm[AFM_MAX_LP_ORDER];
  for (int r = 0; r < order; r++) f0[r] = fm[r] = 0.0;
  double complex dz[6];
  for (int k = 0; k < 6; k++) dz[k] = CMPLX(dc->z[2 * k], dc->z[2 * k + 1]);
  const double complex lead = dz[1], rm1 = dz[2];
  forced(cmul(z0 * ea, lead), dz[3], rm1, order, f0, fm);
  forced(cmul(cmul(cmul(0.5 * u, ea), ea), cmul(lead, lead)), dz[4], cmul(rm1, rm1), order,
         f0, fm);
  forced(0.5 * conj(u), dz[5], 1.0, order, f0, fm);
  /* the free response's two: under-damped, e^{(l + i w) t} = e^{-g t} e^{i w t}
   * e^{+-i w_d t}, with the drive's part kept */
  const double complex sig[2] = {l1 + I * w, l2 + I * w}, cf[2] = {cmul(c1, ea), cmul(c2, ea)};
  double complex rho[2], rm[2];
  if (disc < 0.0) {
    const double wd = cimag(root), hm = hs * m, eh = exp(-g * hs);
    /* the flow's own over the interval where it spans the m samples: the same doubles */
    const int same = flow && flow->h == hm && flow->g == g && flow->wd == wd &&
                     fabs(wd * hm) > AFM_SMALL_ANGLE;
    const double ehm = same ? flow->ex : exp(-g * hm);
    const double complex p = exp_flow(I * wd * hs),
                         pm = same ? CMPLX(flow->cs, flow->sn) : exp_flow(I * wd * hm);
    rho[0] = cmul(eh * dz[0], p);
    rho[1] = cmul(eh * dz[0], conj(p));
    rm[0] = cmul(ehm * rm1, pm);
    rm[1] = cmul(ehm * rm1, conj(pm));
  } else {
    for (int k = 0; k < 2; k++) {
      rho[k] = exp_flow(sig[k] * hs);
      rm[k] = exp_flow(sig[k] * (hs * m));
    }
  }
  for (int k = 0; k < 2; k++)
    forced(cmul(cf[k], exp_flow(sig[k] * (tau1 - hs))), gain(alpha, rho[k]), rm[k], order, f0,
           fm);
  /* the homogeneous part over m samples: section r gains beta^m alpha^d C(m+d-1, d) of
   * section r - d's deviation from the forced response */
  double complex y[AFM_MAX_LP_ORDER];
  for (int r = 0; r < order; r++) y[r] = xs[r] + I * ys[r] - f0[r];
  for (int r = order - 1; r >= 0; r--) {
    double complex acc = 0.0;
    for (int d = 0; d <= r; d++) acc += dc->hom[d] * y[r - d];
    const double complex s = acc + fm[r];
    xs[r] = creal(s);
    ys[r] = cimag(s);
  }
}

void afm_lowpass_noise_factor(int order, double alpha, long m, double* l) {
  double p1[AFM_MAX_LP_ORDER * AFM_MAX_LP_ORDER], q1[AFM_MAX_LP_ORDER], s[AFM_MAX_LP_ORDER];
  double c[AFM_MAX_LP_ORDER * AFM_MAX_LP_ORDER], t[AFM_MAX_LP_ORDER * AFM_MAX_LP_ORDER];
  const int n = order;
  for (int k = 0; k < n; k++) {  /* one sample's map: column k from the unit state k */
    memset(s, 0, sizeof(s));
    s[k] = 1.0;
    afm_lowpass_step(s, n, alpha, 0.0);
    for (int r = 0; r < n; r++) p1[r * n + k] = s[r];
  }
  memset(s, 0, sizeof(s));
  afm_lowpass_step(s, n, alpha, 1.0);
  memcpy(q1, s, sizeof(double) * (size_t)n);
  memset(c, 0, sizeof(c));
  for (long j = 0; j < m; j++) {  /* C <- P C P^T + q q^T */
    for (int r = 0; r < n; r++)
      for (int k = 0; k < n; k++) {
        double v = 0.0;
        for (int i = 0; i < n; i++) v += p1[r * n + i] * c[i * n + k];
        t[r * n + k] = v;
      }
    for (int r = 0; r < n; r++)
      for (int k = 0; k < n; k++) {
        double v = q1[r] * q1[k];
        for (int i = 0; i < n; i++) v += t[r * n + i] * p1[k * n + i];
        c[r * n + k] = v;
      }
  }
  memset(l, 0, sizeof(double) * (size_t)(n * n));
  for (int r = 0; r < n; r++)  /* Cholesky, lower */
    for (int k = 0; k <= r; k++) {
      double v = c[r * n + k];
      for (int i = 0; i < k; i++) v -= l[r * n + i] * l[k * n + i];
      if (k == r) l[r * n + r] = v > 0.0 ? sqrt(v) : 0.0;
      else l[r * n + k] = l[k * n + k] > 0.0 ? v / l[k * n + k] : 0.0;
    }
}

