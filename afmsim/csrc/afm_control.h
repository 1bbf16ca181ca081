/* afmsim: discrete-time controllers run at the servo rate (pure C, no MuJoCo).
 *
 * A second-order-section filter, a PI controller with output limits and
 * anti-windup, and the repetitive controller of the reference paper (its Fig. 2b):
 * a memory loop of n samples with the q filter advanced by nq samples and the b
 * filter advanced by nb, added in series with the PI:
 *
 *   u = PI(e + v),  v = RC(e) = b z^-(n-nq-nb) q / (1 - q z^-(n-nq)) e.
 *
 * The same code serves the Python controllers (through ctypes) and the FMU.
 */
#ifndef AFMSIM_AFM_CONTROL_H_
#define AFMSIM_AFM_CONTROL_H_

#ifdef __cplusplus
extern "C" {
#endif

#define AFM_MAX_SECTIONS 64

/* cascade of biquads, each [b0 b1 b2 1 a1 a2], transposed direct form II */
typedef struct {
  int nsec;
  double gain;
  double c[AFM_MAX_SECTIONS][5];  /* b0 b1 b2 a1 a2 */
  double z[AFM_MAX_SECTIONS][2];
} afm_sos;

/* Sets the sections from an array of nsec rows [b0 b1 b2 a0 a1 a2] (a0 != 0) and
 * clears the state; returns 0, or -1 for too many sections or a0 == 0. */
int afm_sos_init(afm_sos* f, int nsec, const double* sos);
void afm_sos_reset(afm_sos* f);
double afm_sos_step(afm_sos* f, double x);

typedef struct {
  double kp, ki_dt;      /* u = kp e + I,  I += ki dt e */
  double umin, umax;     /* output limits */
  double integ;
  int saturated;         /* -1, 0, +1: where the last output was clipped */
} afm_pi;

/* PI with conditional integration: the integral does not grow while the output is
 * held at a limit by an error of the same sign (anti-windup). */
double afm_pi_step(afm_pi* c, double e);

typedef struct {
  int n, nq, nb;         /* period, advances (samples) */
  int enabled;
  long k;                /* samples since reset */
  double* s;             /* ring buffer of the memory-loop signal, n entries */
  afm_sos q_loop, q_out, b;
} afm_rc;

/* The longest RC period, samples: 2^25, a memory of 256 MiB (and a saved state as large).
 * One period is one scan line, trace and retrace; at the plant's shortest servo period (one
 * 20 us MuJoCo step) this is a line of 671 s, 0.3 um/s over the scanner's whole 2 x 100 um:
 * slower than any scan the plant makes, and far from where n + nq + nb, the state's size in
 * doubles or in bytes could overflow. */
#define AFM_RC_MAX_PERIOD (1 << 25)
int afm_rc_max_period(void);  /* AFM_RC_MAX_PERIOD, for hosts */

/* Returns 0, or -1 if the advances do not fit the period (nq + nb > n - 1, or < 0) or the
 * period is not in [1, AFM_RC_MAX_PERIOD]. Computed without overflow at any int. */
int afm_rc_init(afm_rc* r, int n, int nq, int nb, double* buffer, const afm_sos* q,
                const afm_sos* b);
void afm_rc_reset(afm_rc* r);
/* One sample of the add-on: returns v for the error e (0 while disabled). */
double afm_rc_step(afm_rc* r, double e);

/* PI with the repetitive add-on in series, behind an opaque handle (for hosts). */
typedef struct afm_pirc afm_pirc;

/* n = 0: PI only. q_sos, b_sos: nq_sec and nb_sec rows [b0 b1 b2 a0 a1 a2].
 * Returns NULL on invalid arguments or when out of memory. */
afm_pirc* afm_pirc_new(double kp, double ki_dt, double umin, double umax, int n, int nq,
                       int nb, int q_nsec, const double* q_sos, int b_nsec,
                       const double* b_sos);
void afm_pirc_free(afm_pirc* c);
void afm_pirc_reset(afm_pirc* c);
void afm_pirc_enable_rc(afm_pirc* c, int enabled);
/* u = PI(e + v); also returns v (the RC output) through rc_out if not NULL */
double afm_pirc_step(afm_pirc* c, double e, double* rc_out);
/* The complete internal state as afm_pirc_state_size(c) doubles (to save and
 * restore it bit for bit). */
int afm_pirc_state_size(const afm_pirc* c);
void afm_pirc_get_state(afm_pirc* c, double* out);
/* Returns 0, or -1 (and changes nothing) if a value is not finite, a flag not one of its
 * values or the RC's tick count not a whole number in [0, 2^53]. */
int afm_pirc_set_state(afm_pirc* c, const double* in);

#ifdef __cplusplus
}
#endif

#endif  /* AFMSIM_AFM_CONTROL_H_ */
