/* afmsim: discrete-time controllers (see afm_control.h). */
#include "afm_control.h"

#include <math.h>
#include <stdlib.h>
#include <string.h>

int afm_sos_init(afm_sos* f, int nsec, const double* sos) {
  if (nsec < 1 || nsec > AFM_MAX_SECTIONS) return -1;
  f->nsec = nsec;
  f->gain = 1.0;
  for (int i = 0; i < nsec; i++) {
    const double* r = sos + 6 * i;
    if (r[3] == 0.0) return -1;
    f->c[i][0] = r[0] / r[3];
    f->c[i][1] = r[1] / r[3];
    f->c[i][2] = r[2] / r[3];
    f->c[i][3] = r[4] / r[3];
    f->c[i][4] = r[5] / r[3];
  }
  afm_sos_reset(f);
  return 0;
}

void afm_sos_reset(afm_sos* f) { memset(f->z, 0, sizeof(f->z)); }

double afm_sos_step(afm_sos* f, double x) {
  for (int i = 0; i < f->nsec; i++) {
    const double* c = f->c[i];
    double* z = f->z[i];
    double y = c[0] * x + z[0];
    z[0] = c[1] * x - c[3] * y + z[1];
    z[1] = c[2] * x - c[4] * y;
    x = y;
  }
  return x;
}

double afm_pi_step(afm_pi* c, double e) {
  /* conditional integration: skip the update that would push further into a limit */
  int grows = (c->saturated > 0 && e > 0.0) || (c->saturated < 0 && e < 0.0);
  if (!grows) c->integ += c->ki_dt * e;
  double u = c->kp * e + c->integ;
  c->saturated = 0;
  if (u > c->umax) { u = c->umax; c->saturated = 1; }
  else if (u < c->umin) { u = c->umin; c->saturated = -1; }
  return u;
}

int afm_rc_max_period(void) { return AFM_RC_MAX_PERIOD; }

int afm_rc_init(afm_rc* r, int n, int nq, int nb, double* buffer, const afm_sos* q,
                const afm_sos* b) {
  /* nq + nb <= n - 1, written so that no sum can wrap */
  if (n < 1 || n > AFM_RC_MAX_PERIOD || nq < 0 || nb < 0 || nq > n - 1 || nb > n - 1 - nq)
    return -1;
  r->n = n;
  r->nq = nq;
  r->nb = nb;
  r->enabled = 0;
  r->s = buffer;
  r->q_loop = *q;
  r->q_out = *q;
  r->b = *b;
  afm_rc_reset(r);
  return 0;
}

void afm_rc_reset(afm_rc* r) {
  r->k = 0;
  memset(r->s, 0, sizeof(double) * r->n);
  afm_sos_reset(&r->q_loop);
  afm_sos_reset(&r->q_out);
  afm_sos_reset(&r->b);
}

/* s(k) = e(k) + p(k), p = q[s delayed by n - nq] (the memory loop);
 * v(k) = b[q[s delayed by n - nq - nb]], i.e. b applied to p advanced by nb. */
double afm_rc_step(afm_rc* r, double e) {
  if (!r->enabled) return 0.0;
  const int n = r->n;
  const long k = r->k;
  double s_loop = r->s[(k - (n - r->nq) % n + n) % n];  /* s(k - (n - nq)) */
  double s_out = r->s[(k - (n - r->nq - r->nb) % n + n) % n];
  double p = afm_sos_step(&r->q_loop, s_loop);
  double v = afm_sos_step(&r->b, afm_sos_step(&r->q_out, s_out));
  r->s[k % n] = e + p;
  r->k = k + 1;
  return v;
}

struct afm_pirc {
  afm_pi pi;
  afm_rc rc;
  int has_rc;
};

afm_pirc* afm_pirc_new(double kp, double ki_dt, double umin, double umax, int n, int nq,
                       int nb, int q_nsec, const double* q_sos, int b_nsec,
                       const double* b_sos) {
  if (!(umin < umax)) return NULL;
  afm_pirc* c = (afm_pirc*)calloc(1, sizeof(afm_pirc));
  if (!c) return NULL;
  c->pi.kp = kp;
  c->pi.ki_dt = ki_dt;
  c->pi.umin = umin;
  c->pi.umax = umax;
  if (n > 0) {
    afm_sos q, b;
    double* buf = (double*)calloc((size_t)n, sizeof(double));
    if (!buf || afm_sos_init(&q, q_nsec, q_sos) || afm_sos_init(&b, b_nsec, b_sos) ||
        afm_rc_init(&c->rc, n, nq, nb, buf, &q, &b)) {
      free(buf);
      free(c);
      return NULL;
    }
    c->has_rc = 1;
  }
  return c;
}

void afm_pirc_free(afm_pirc* c) {
  if (!c) return;
  if (c->has_rc) free(c->rc.s);
  free(c);
}

void afm_pirc_reset(afm_pirc* c) {
  c->pi.integ = 0.0;
  c->pi.saturated = 0;
  if (c->has_rc) afm_rc_reset(&c->rc);
}

void afm_pirc_enable_rc(afm_pirc* c, int enabled) {
  if (!c->has_rc) return;
  if (enabled && !c->rc.enabled) afm_rc_reset(&c->rc);  /* learning starts afresh */
  c->rc.enabled = enabled ? 1 : 0;
}

double afm_pirc_step(afm_pirc* c, double e, double* rc_out) {
  double v = c->has_rc ? afm_rc_step(&c->rc, e) : 0.0;
  if (rc_out) *rc_out = v;
  return afm_pi_step(&c->pi, e + v);
}

/* state: integral, saturation flag, RC enabled flag, sample count, memory, and the
 * delay lines of the three RC filters */
static int sos_nstate(const afm_sos* f) { return 2 * f->nsec; }

int afm_pirc_state_size(const afm_pirc* c) {
  int n = 4;
  if (c->has_rc)
    n += c->rc.n + sos_nstate(&c->rc.q_loop) + sos_nstate(&c->rc.q_out) + sos_nstate(&c->rc.b);
  return n;
}

static double* sos_copy(double* out, afm_sos* f, int save) {
  for (int i = 0; i < f->nsec; i++, out += 2) {
    if (save) { out[0] = f->z[i][0]; out[1] = f->z[i][1]; }
    else { f->z[i][0] = out[0]; f->z[i][1] = out[1]; }
  }
  return out;
}

void afm_pirc_get_state(afm_pirc* c, double* out) {
  out[0] = c->pi.integ;
  out[1] = c->pi.saturated;
  out[2] = c->has_rc ? c->rc.enabled : 0;
  out[3] = c->has_rc ? (double)c->rc.k : 0;
  if (!c->has_rc) return;
  memcpy(out + 4, c->rc.s, sizeof(double) * c->rc.n);
  double* p = out + 4 + c->rc.n;
  p = sos_copy(p, &c->rc.q_loop, 1);
  p = sos_copy(p, &c->rc.q_out, 1);
  sos_copy(p, &c->rc.b, 1);
}

int afm_pirc_set_state(afm_pirc* c, const double* in) {
  /* refuse what the controller cannot run from, before changing anything */
  const int n = afm_pirc_state_size(c);
  for (int i = 0; i < n; i++)
    if (!isfinite(in[i])) return -1;
  if (!(in[1] == -1.0 || in[1] == 0.0 || in[1] == 1.0)) return -1;
  if (c->has_rc && !(in[2] == 0.0 || in[2] == 1.0)) return -1;
  if (c->has_rc && !(in[3] >= 0.0 && in[3] <= 9007199254740992.0 && in[3] == floor(in[3])))
    return -1;
  c->pi.integ = in[0];
  c->pi.saturated = (int)in[1];
  if (!c->has_rc) return 0;
  c->rc.enabled = (int)in[2];
  c->rc.k = (long)in[3];
  memcpy(c->rc.s, in + 4, sizeof(double) * c->rc.n);
  double* p = (double*)in + 4 + c->rc.n;
  p = sos_copy(p, &c->rc.q_loop, 0);
  p = sos_copy(p, &c->rc.q_out, 0);
  sos_copy(p, &c->rc.b, 0);
  return 0;
}
