/* afmsim: the plant core, written once for afmsim.Plant (through ctypes), the compiled
 * loop (afm_loop.c) and the plant FMU (fmu/fmu_plant.c): the servo tick (commands, MuJoCo
 * steps, sensors, the divergence and reset checks) and the hold at rest (afm_plant.c). */
#ifndef AFMSIM_AFM_PLANT_H_
#define AFMSIM_AFM_PLANT_H_

#include <mujoco/mujoco.h>

#ifdef __cplusplus
extern "C" {
#endif

/* the axes, in the order of every array below */
enum { AFM_AXIS_Z = 0, AFM_AXIS_X = 1, AFM_AXIS_Y = 2, AFM_NAXIS = 3 };

/* the measurement row after its time: the stage_z, scanner_x and scanner_y sensors, then
 * the probe's AFM_NSENSOR outputs (afm_plugin.h, AFM_PROBE_OUTPUTS) */
#define AFM_PLANT_NMEAS 16

/* One field of the measurement row as hosts read it (afmsim_measurement): the name of
 * afmsim.Measurement's field and of the plant FMU's output, its unit and meaning. */
typedef struct {
  const char* name;
  const char* unit;
  const char* doc;
} afm_measurement_row;

/* field j of the measurement row (0 <= j < AFM_PLANT_NMEAS), or NULL */
const afm_measurement_row* afmsim_measurement(int j);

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

/* One servo tick of nstep MuJoCo steps: the z command (and x, y where set says so)
 * checked against its travel and applied, the steps, the sensors at the new state, and
 * row[0] = d->time, row[1 + j] = the measurement field j. A refused command stops it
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
