/* afmsim: the closed loop of a scan line in C (see afm_loop.c). */
#ifndef AFMSIM_AFM_LOOP_H_
#define AFMSIM_AFM_LOOP_H_

#include <mujoco/mujoco.h>

#include "afm_plant.h"

#ifdef __cplusplus
extern "C" {
#endif

/* u = step(ctrl, e, rc_out): afm_pirc_step's signature */
typedef double (*afm_ctrl_step_fn)(void* ctrl, double e, double* rc_out);

/* The loop's law: y = the measurement field `field` (its place among the nmeas) less
 * offset, e = reference[i] - y, z = z0 + sign u (sign +1 or -1, exact in IEEE). A scan:
 * the lock-in amplitude against the setpoint, z = z0 - u; tracking: the stage sensor
 * less z0 against the reference, z = z0 + u. */
typedef struct {
  const double* reference;  /* n values, m */
  int field;
  double offset, z0, sign;
} afm_loop_law;

/* n ticks of the law (measured0: the field before the first tick), each the plant's
 * tick (afm_plant_tick, p->steps_per_tick MuJoCo steps) with the commands z and
 * x_cmd[i], y_cmd[i] (NULL: held). Writes z_out[i], e_out[i], y_out[i] and
 * meas_out[i * (nmeas + 1) + ...] = (time, the nmeas fields). Returns the AFM_PLANT_
 * code of the tick that stopped it; *fail_tick is the tick it stopped at (n when all
 * ran); for COMMAND only that tick's z_out, e_out and y_out are written. */
int afm_loop_run(const mjModel* m, mjData* d, const afm_plant_layout* p,
                 afm_ctrl_step_fn step, void* ctrl, double* rc_out, const afm_loop_law* law,
                 double measured0, const double* x_cmd, const double* y_cmd, int n,
                 double* z_out, double* e_out, double* y_out, double* meas_out,
                 int* fail_tick);

#ifdef __cplusplus
}
#endif

#endif  /* AFMSIM_AFM_LOOP_H_ */
