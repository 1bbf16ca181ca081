/* afmsim: pure C physics of the tapping-mode AFM probe.
 *
 * Nothing in this file knows about MuJoCo: the same functions serve the MuJoCo
 * engine plugins (afm_plugin.c and the files afm_plugin.h lists), the FMU, and the
 * tests (through ctypes).
 * SI units throughout. Sign convention: z points up, from the sample to the
 * probe; the gap d is tip apex height minus the (tip-dilated) sample height;
 * a positive force is repulsive (pushes the tip up and the sample down).
 */
#ifndef AFMSIM_AFM_PHYSICS_H_
#define AFMSIM_AFM_PHYSICS_H_

#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define AFM_MAX_MODES 4
#define AFM_MAX_LP_ORDER 8

/* ------------------------------------------------------------------------ */
/* tip-sample force laws                                                     */

typedef enum {
  AFM_FORCE_DMT = 0,    /* Derjaguin-Muller-Toporov with van der Waals tail */
  AFM_FORCE_HERTZ = 1,  /* Hertz contact, no adhesion                       */
  AFM_FORCE_LJ = 2,     /* Lennard-Jones sphere-flat (Hamaker integrated)   */
  AFM_FORCE_JKR = 3,    /* Johnson-Kendall-Roberts, hysteretic              */
} afm_force_model;

typedef struct {
  int model;          /* afm_force_model */
  double radius;      /* tip radius R, m */
  double estar;       /* effective modulus E*, Pa */
  double hamaker;     /* Hamaker constant H, J */
  double a0;          /* intermolecular distance a0, m */
  double viscosity;   /* Kelvin-Voigt viscosity eta, Pa s (DMT, Hertz only) */
  double adhesion;    /* JKR work of adhesion w, J/m^2 */
  /* derived by afm_force_prepare */
  double vdw;         /* H R / 6 */
  double elastic;     /* 4/3 E* sqrt(R) */
  double sqrt_r;      /* sqrt(R) */
} afm_force_params;

/* Fills the derived constants; call after setting the parameters above. */
void afm_force_prepare(afm_force_params* p);

/* E* = [(1 - nu_t^2)/E_t + (1 - nu_s^2)/E_s]^-1 */
double afm_effective_modulus(double e_tip, double nu_tip, double e_sample, double nu_sample);

/* Indentation (m) that each model counts as contact: a0 - d for DMT and LJ,
 * -d for Hertz and JKR (may be negative: no contact). */
double afm_indentation(const afm_force_params* p, double gap);

/* Tip-sample force (N) at gap d (m) and gap rate ddot (m/s).
 * jkr_contact: the JKR branch (0: approach, no contact; 1: in contact); ignored
 * by the other models. */
double afm_force(const afm_force_params* p, double gap, double gap_rate, int jkr_contact);

/* |dF/dd| (N/m) of the conservative force at gap d: the stiffness (or, in the
 * attraction, the softening) the interaction adds to the tip, whose time scale
 * sqrt(m / |dF/dd|) the contact integrator resolves. JKR: the contact's elastic
 * stiffness 2 E* a on the contact branch (none off it). */
double afm_force_stiffness(const afm_force_params* p, double gap, int jkr_contact);

/* JKR branch after a gap change: contact forms at d <= 0, breaks at d > -delta_c
 * where delta_c is the (negative) critical indentation of fixed-grip pull-off. */
int afm_jkr_update_contact(const afm_force_params* p, double gap, int jkr_contact);

/* Power (W, >= 0) that the Kelvin-Voigt term takes from the motion. */
double afm_dissipated_power(const afm_force_params* p, double gap, double gap_rate);

/* Energy (J) lost in one JKR contact cycle: the area of the hysteresis loop between
 * snap-in at d = 0 and pull-off at the critical indentation. */
double afm_jkr_loop_energy(const afm_force_params* p);

/* JKR critical indentation (m, negative) at which contact breaks. */
double afm_jkr_critical_indentation(const afm_force_params* p);

/* JKR contact radius a (m) at indentation delta on the stable branch (Newton). */
double afm_jkr_contact_radius(const afm_force_params* p, double delta);

/* ------------------------------------------------------------------------ */
/* heightfield: sample height under a spherical tip                          */

typedef struct {
  const float* data;  /* nrow x ncol, row-major, rows from -y to +y, in [0, 1] */
  int nrow, ncol;
  double half_x, half_y;  /* half extents, m */
  double scale_z;         /* elevation of data == 1, m */
  /* optional (NULL: bounded by scale_z): the largest data value over each block of
   * block x block cells, vertices on the block's far edges included, row-major over
   * afm_hfield_nblocks; filled by afm_hfield_block_max. Lets the cone search skip
   * blocks that cannot reach the tip. */
  const float* block_max;
  int block;
} afm_hfield;

/* Tip shapes. Both have the apex sphere of radius R; the cone (half-angle theta from
 * the axis) continues it along the tangent, so its flank meets the sphere at the
 * lateral distance R cos(theta) and height R (1 - sin(theta)) above the apex. */
typedef enum {
  AFM_TIP_SPHERE = 0,
  AFM_TIP_CONE = 1,
} afm_tip_shape;

/* Apex height (m, in the heightfield frame) of a sphere of radius R lowered
 * vertically at (x, y) until it touches the triangulated heightfield surface
 * (each cell split along its (c, r)-(c+1, r+1) diagonal). This is the tip-dilated
 * surface: image(x) = max_u [s(x + u) - tip(u)] (Villarrubia 1997), evaluated
 * exactly against every vertex, edge and face within R. R = 0 gives the surface.
 * Points outside the grid are clamped to its edge. */
double afm_dilated_height(const afm_hfield* hf, double x, double y, double radius);

/* Height (m) of the tip's lower surface above its apex at lateral distance rho (m):
 * R - sqrt(R^2 - rho^2) on the sphere, rho cot(theta) + R (1 - 1/sin(theta)) on the
 * flank (rho > R cos(theta)). half_angle in (0, pi/2). */
double afm_cone_profile(double rho, double radius, double half_angle);

/* The same as afm_dilated_height for the sphere-capped cone of half-angle half_angle
 * (rad, in (0, pi/2)): the sphere's exact result, raised where the cone's flank meets a
 * vertex or an edge first (the flank meets a face only along a line when the face is
 * exactly as steep as the flank, where that face's edges meet it too). Exact; never
 * below the sphere's value. The search reaches as far as the flank can meet heights up
 * to scale_z (or the blocks' maxima). */
double afm_dilated_height_cone(const afm_hfield* hf, double x, double y, double radius,
                               double half_angle);

/* Number of blocks (rows, columns) of block x block cells. */
void afm_hfield_nblocks(const afm_hfield* hf, int block, int* nbrow, int* nbcol);

/* Fills out (nbrow x nbcol) with the block maxima of hf->data; returns 0, or -1 if
 * block < 1. */
int afm_hfield_block_max(const afm_hfield* hf, int block, float* out);

/* ------------------------------------------------------------------------ */
/* elementary functions of the propagators                                   */

/* sin and cos of x (rad), and exp(x): libm's, but for the small arguments of the
 * contact integrator's pieces and their retimes (|x| <= AFM_SMALL_ANGLE, a piece's
 * half-step angle is at most pi/100 for the first mode; |x| <= AFM_SMALL_EXP for the
 * damping), where a Taylor polynomial, whose next term is below 1e-19 of the result,
 * is rounded within 0.52 ulp, as libm's are (tests/test_cantilever.py), at a third of
 * their cost: libm's were 5 % of a tapping tick. */
#define AFM_SMALL_ANGLE 0.06
#define AFM_SMALL_EXP 0.01
void afm_sincos(double x, double* s, double* c);
double afm_exp(double x);

/* ------------------------------------------------------------------------ */
/* low-pass cascades (lock-in and RMS-to-DC converter)                       */

/* Per-section smoothing factor for a cascade of `order` equal first-order
 * sections whose overall -3 dB frequency is bandwidth_hz, at sample step h. */
double afm_lowpass_alpha(int order, double bandwidth_hz, double h);

/* One sample through the cascade (state has `order` entries); returns output. */
static inline double afm_lowpass_step(double* state, int order, double alpha, double x) {
  if (order == 3) {  /* the default, unrolled: 9 sections per demodulator sample */
    const double s0 = state[0] + alpha * (x - state[0]);
    const double s1 = state[1] + alpha * (s0 - state[1]);
    const double s2 = state[2] + alpha * (s1 - state[2]);
    state[0] = s0; state[1] = s1; state[2] = s2;
    return s2;
  }
  for (int i = 0; i < order; i++) {
    state[i] += alpha * (x - state[i]);
    x = state[i];
  }
  return x;
}

/* ------------------------------------------------------------------------ */
/* reproducible noise                                                        */

/* Standard normal deviate, a pure function of (seed, counter) (Box-Muller; the
 * reference configuration's thermal force, held over each MuJoCo step). */
double afm_normal(uint64_t seed, uint64_t counter);

/* n standard normal deviates into z (the ziggurat method, as the thermal increments
 * draw them), a pure function of (seed, *counter); advances *counter by the 64-bit
 * words they took (1.03 a draw on average). */
void afm_normal_fill(uint64_t seed, uint64_t* counter, int n, double* z);

/* ------------------------------------------------------------------------ */
/* the multi-mode cantilever                                                 */

typedef struct {
  int nmodes;
  double mass[AFM_MAX_MODES];   /* modal mass m_n = k_n / w_n^2, kg        */
  double omega[AFM_MAX_MODES];  /* modal angular frequency w_n, rad/s      */
  double q[AFM_MAX_MODES];      /* quality factor Q_n                       */
  double drive[AFM_MAX_MODES];  /* drive force on mode n per unit drive force */
  /* Exact propagators of the free damped modes over h/2 and h, row-major
   * 2x2 acting on (displacement, velocity). Filled by afm_cantilever_prepare. */
  double e_half[AFM_MAX_MODES][4];
  double e_full[AFM_MAX_MODES][4];
  double h;
  /* Thermal noise over one step h, exactly: the Cholesky factor (l11, l21, l22) of the
   * covariance of mode n's (displacement, velocity) increment driven by its white
   * thermal force. Filled by afm_cantilever_noise; zero without noise. */
  double noise_chol[AFM_MAX_MODES][3];
} afm_cantilever;

/* Everything that enters the tip-sample force during one integration interval. */
typedef struct {
  const afm_force_params* force;
  int jkr_contact;
  double surface0;     /* dilated surface height at the interval start, m      */
  double surface_rate; /* its rate of change (linear over the interval), m/s    */
  double tip_rest;     /* tip apex height with all modes at rest, m            */
} afm_contact;

/* Result of one sub-step, integrated with the RK4 quadrature weights. */
typedef struct {
  double mean_force;   /* time average of the tip-sample force, N             */
  double max_force;    /* largest force at the stage evaluations, N           */
  double min_gap;      /* smallest gap at the stage evaluations, m            */
  double work;         /* energy dissipated by the Kelvin-Voigt term, J (>= 0)     */
  double mid_deflection; /* afm_cantilever_step2: deflection at the midpoint stage, m */
  double start_force;    /* force at the first stage (the step's start), N */
  double power[3];  /* Kelvin-Voigt power at the start, the midpoint (the mean of its two
                       stages) and the end stage, W (set only with viscosity) */
  double mid_force;  /* the mean of the two midpoint stages' forces, N */
  double end_force;  /* the force at the last stage, N */
} afm_substep_out;

/* The driven steady state of the linear modes: z_n = zr_n cos(theta) - zi_n sin(theta). */
typedef struct {
  double zr[AFM_MAX_MODES], zi[AFM_MAX_MODES];
  double omega;  /* drive angular frequency, rad/s */
} afm_drive_response;

/* Fills the propagators for step h. Returns 0, or -1 if a parameter is invalid. */
int afm_cantilever_prepare(afm_cantilever* c, double h);

/* The propagators of a prepared cantilever for another step h, without checks and
 * without the noise factor (the contact integrator's pieces): E(h/2) as prepare
 * computes it, E(h) = E(h/2)^2 (the flow's group property; one exponential and one
 * sine-cosine per mode instead of two). */
void afm_cantilever_retime(afm_cantilever* c, double h);

/* Fills c->noise_chol for thermal energy kT (J) over the step c->h (after
 * afm_cantilever_prepare). A mode driven by white force noise of one-sided PSD 4 kT c_n
 * has the stationary covariance diag(kT / k_n, kT / m_n) (equipartition); over a step
 * its state moves by the exact propagator E plus a Gaussian increment of covariance
 * diag(kT / k_n, kT / m_n) - E diag(kT / k_n, kT / m_n) E^T, whatever the step's length
 * (Gillespie 1996, the exact discretisation of the Ornstein-Uhlenbeck process). */
void afm_cantilever_noise(afm_cantilever* c, double kT);

/* The thermal increment of one step, w = (dq_0, dv_0, dq_1, ...), from the seeded
 * counter-based normals (one pair per mode, from counter *counter on). */
void afm_cantilever_noise_draw(const afm_cantilever* c, uint64_t seed, uint64_t* counter,
                               double* w);

/* Adds the thermal increment of one step to the modal state x (noise_draw). */
void afm_cantilever_add_noise(const afm_cantilever* c, double* x, uint64_t seed,
                              uint64_t* counter);

/* Steady response of each mode to a drive force amplitude `force` (N, times the mode's
 * drive ratio) at angular frequency omega. */
void afm_drive_response_init(const afm_cantilever* c, double force, double omega,
                             afm_drive_response* r);

/* Advances the modal state x = (q_0, v_0, q_1, v_1, ...) by one step h from time offset
 * t (s, from the interval start). The deviation from the driven steady state is
 * propagated exactly through the free damped modes and the tip-sample force is added
 * with the integrating-factor RK4 of Lawson (1967): the drive is exact, the nonlinear
 * force fourth order. cs holds cos and sin of the drive phase at t, t + h/2 and t + h.
 * start_force: the tip-sample force at the start where the caller has it (or NULL). */
void afm_cantilever_step(const afm_cantilever* c, double* x, double t, const afm_contact* k,
                         const afm_drive_response* dr, const double cs[6],
                         const double* start_force, afm_substep_out* out);

/* The same with the two-stage (midpoint) Lawson scheme, for free flight where the only
 * tip-sample force is a weak, distant attraction; mean_force and work by the midpoint
 * rule. */
void afm_cantilever_step2(const afm_cantilever* c, double* x, double t, const afm_contact* k,
                          const afm_drive_response* dr, const double cs[6],
                          afm_substep_out* out);

/* ------------------------------------------------------------------------ */
/* the gap between the stages of a step                                      */

/* The quintic Hermite interpolant over a step of length h (s) of the gap through its
 * value (m), rate (m/s) and second derivative (m/s^2) at both ends, e0 and e1: at s in
 * [0, 1], the gap, its rate and its second derivative. Its error is O(h^6). */
void afm_hermite5(const double e0[3], const double e1[3], double h, double s, double* g,
                  double* rate, double* curv);

/* Its minimum inside the step, where the gap falls at the start and rises at the end:
 * the minimum and its place s in *s_min; else the smaller end value and *s_min = -1. */
double afm_hermite5_min(const double e0[3], const double e1[3], double h, double* s_min);

/* The first time t in (0, tmax] at which the quadratic g + rate t + acc t^2 / 2 reaches
 * target (the gap's Taylor path from a step's start), or -1 if it does not. */
double afm_first_crossing(double g, double rate, double acc, double target, double tmax);

#ifdef __cplusplus
}
#endif

#endif  /* AFMSIM_AFM_PHYSICS_H_ */
