/* afmsim: the plant core, written once for afmsim.Plant (through ctypes), the compiled
 * loop (afm_loop.c) and the plant FMU (fmu/fmu_plant.c): the servo tick (commands, MuJoCo
 * steps, sensors, the divergence and reset checks) and the hold at rest (afm_plant.c). */
#ifndef AFMSIM_AFM_PLANT_H_
#define AFMSIM_AFM_PLANT_H_

#include <stddef.h>

#include <mujoco/mujoco.h>

#ifdef __cplusplus
extern "C" {
#endif

/* the axes, in the order of every array below */
enum { AFM_AXIS_Z = 0, AFM_AXIS_X = 1, AFM_AXIS_Y = 2, AFM_NAXIS = 3 };

/* the measurement row after its time: the stage_z, scanner_x and scanner_y sensors, the
 * probe's AFM_NSENSOR outputs (afm_plugin.h, AFM_PROBE_OUTPUTS), then the stage's true
 * position (the true_stage_z sensor: its joint, without the stage sensor's noise and
 * ADC) */
#define AFM_PLANT_NMEAS 17
#define AFM_MEAS_TRUE_Z (AFM_PLANT_NMEAS - 1)

/* One field of the measurement row as hosts read it (afmsim_measurement): the name of
 * afmsim.Measurement's field and of the plant FMU's output, its unit and meaning. */
typedef struct {
  const char* name;
  const char* unit;
  const char* doc;
} afm_measurement_row;

/* field j of the measurement row (0 <= j < AFM_PLANT_NMEAS), or NULL */
const afm_measurement_row* afmsim_measurement(int j);

/* The stage and scanner stepped without MuJoCo, for the averaged probe's tick
 * (afm_stage_map.c): the joints (slide joints with springs and dampers under the
 * scanner's actuators and the z servo's force, Euler's step) by the exact map of
 * MuJoCo's own step of them, derived from mj_step by finite differences when the layout
 * is built and checked against it there; the z servo by its own step (afm_servo.c, its
 * noise, converters, hysteresis and creep with it). Over each MuJoCo step, x the
 * joints' state (qpos, qvel):
 *     x <- a x + bz F + bx u_x + by u_y + bf f + c,
 * F the servo's force, u_x, u_y the scanner's commands, f the probe's mean force on the
 * sample (held over the tick). */
#define AFM_MAP_MAXN 12   /* qpos and qvel */
#define AFM_MAP_KEEP 256  /* the z servo's plugin_state slots, at most */

/* why a layout has no map (afm_stage_map.why) */
enum {
  AFM_MAP_ON = 0,
  AFM_MAP_FULL = 1,       /* the probe is at fidelity full: every step is MuJoCo's */
  AFM_MAP_NO_SERVO = 2,   /* the z actuator is not an afmsim.stage_servo on its joint */
  AFM_MAP_SIZE = 3,       /* more joints (or activations, or servo state) than it holds */
  AFM_MAP_SENSORS = 4,    /* a stage sensor is not a plain jointpos of its joint */
  AFM_MAP_CHECK = 5,      /* the map missed MuJoCo's steps in the check */
  AFM_MAP_MEMORY = 6      /* no memory for the scratch data */
};

typedef struct {
  int why;              /* AFM_MAP_ON where the averaged tick may use it */
  int n, nq;            /* the joints' state: qpos (nq), qvel */
  int servo, force;     /* the z servo's plugin instance, its force's plugin_state slot */
  double gear;          /* the z actuator's length per m of its joint */
  double err;           /* the check's largest error, relative to how far each value moved */
  double a[AFM_MAP_MAXN * AFM_MAP_MAXN];  /* row-major */
  double bz[AFM_MAP_MAXN], bx[AFM_MAP_MAXN], by[AFM_MAP_MAXN], bf[AFM_MAP_MAXN],
      c[AFM_MAP_MAXN];
  /* a's nz nonzero entries, row by row: a[nz_row[e]][nz_col[e]] = nz_val[e] */
  int nz, nz_row[AFM_MAP_MAXN * AFM_MAP_MAXN], nz_col[AFM_MAP_MAXN * AFM_MAP_MAXN];
  double nz_val[AFM_MAP_MAXN * AFM_MAP_MAXN];
} afm_stage_map;

/* The plant's layout: the MuJoCo steps of one servo period, the actuators and joints of
 * z, x, y, their travels (m, the actuators' ctrlrange), the sensordata index of each
 * measurement field (nmeas of them) and where the probe's state lies. */
typedef struct {
  int steps_per_tick;
  int act[AFM_NAXIS], jnt[AFM_NAXIS];
  double lo[AFM_NAXIS], hi[AFM_NAXIS];
  int nmeas;
  int meas[AFM_PLANT_NMEAS];
  /* the probe's plugin_state: its start (the 2 nmodes modal coordinates), its named
   * scalars (afm_plugin.h, S_*; afmsim_probe_slot names them) and its deflection burst
   * ring of burst_n samples */
  int probe_state, probe_scalars, probe_burst, burst_n;
  /* the probe's constants as the plugin parsed them (the MJCF's values, or the plugin's
   * own where it leaves them out): its servo period (s), modes, free amplitude (m),
   * first-mode k (N/m) and Q, tip radius (m), shape (AFM_TIP_*) and cone half-angle (rad) */
  double servo_period, free_amplitude, k, q, tip_radius, cone_half_angle;
  int nmodes, tip_shape;
  /* the plugin_state indices of the probe's lock-in stages (2 per order: in phase and
   * quadrature) and RMS stages, and of the stage servo's state */
  int probe_lockin, probe_rms, servo_state;
  int probe_inst;  /* the probe's plugin instance */
  afm_stage_map map;  /* the averaged tick's stage (map.why: whether it has one) */
} afm_plant_layout;

enum {
  AFM_PLANT_OK = 0,
  AFM_PLANT_COMMAND = 1,  /* a command beyond its travel or not finite (*which: its axis) */
  AFM_PLANT_DIVERGED = 2, /* a measurement not finite (*which: its place among the nmeas) */
  AFM_PLANT_RESET = 3     /* MuJoCo reset the state (it found a NaN or a huge value) */
};

/* which scanner commands a tick applies (the others are held) */
enum { AFM_PLANT_SET_X = 1, AFM_PLANT_SET_Y = 2 };

/* The layout of the plant in m (d: its data, with the probe's constants): the actuators,
 * joints and sensors named stage_z, scanner_x, scanner_y, the afmsim.probe sensor named
 * probe, the servo period's MuJoCo steps, the probe's state addresses and constants. 0, or
 * -1 with the reason in msg (n bytes). */
int afm_plant_layout_init(const mjModel* m, const mjData* d, afm_plant_layout* p, char* msg,
                          int n);

/* sizeof(afm_plant_layout), for hosts that mirror it (afmsim._native) */
size_t afm_plant_layout_size(void);

/* The map of p (p->map) for model m, p's other fields set (afm_stage_map.c). */
void afm_stage_map_build(const mjModel* m, afm_plant_layout* p);

/* The stage and scanner of d over the tick's MuJoCo steps by p->map (the commands in
 * d->ctrl, the probe's force from its state): qpos, qvel, the servo's state and d->time
 * as MuJoCo's steps leave them (the sensors and the probe untouched). */
void afm_stage_map_tick(const mjModel* m, mjData* d, const afm_plant_layout* p);
/* ... over nstep MuJoCo steps (the probe's force read at the first: it holds over them) */
void afm_stage_map_steps(const mjModel* m, mjData* d, const afm_plant_layout* p, int nstep);

/* One servo tick of nstep MuJoCo steps: the z command (and x, y where set says so)
 * checked against its travel and applied, the steps, the sensors at the new state, and
 * row[0] = d->time, row[1 + j] = the measurement field j. With the probe averaged and a
 * map (p->map.why AFM_MAP_ON), a tick of the servo period's steps is the averaged tick
 * where the probe can take it: the map's steps, one averaged interval, no MuJoCo step. A refused command stops it
 * before any step (z is applied before the scanner's are checked); DIVERGED is reported
 * before RESET. Returns an AFM_PLANT_ code, *which as said there (else 0). */
int afm_plant_tick(const mjModel* m, mjData* d, const afm_plant_layout* p, long long nstep,
                   double z, double x, double y, int set, double* row, int* which);

/* The plant at rest, time zero: mj_resetData, the stage and scanner at z, x, y (m),
 * commanded there, the stage's drive in the steady state that holds it (afm_servo.c),
 * mj_forward. COMMAND (nothing changed, *which: the axis) where one is beyond its travel. */
int afm_plant_hold(const mjModel* m, mjData* d, const afm_plant_layout* p, double z,
                   double x, double y, int* which);

#ifdef __cplusplus
}
#endif

#endif  /* AFMSIM_AFM_PLANT_H_ */
