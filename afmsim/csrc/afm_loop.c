/* afmsim: the closed loop of a scan line in C.
 *
 * One call runs n servo ticks of a built-in controller on the plant: each tick the
 * error of a measured signal against its reference, the controller's command, the
 * plant's MuJoCo steps and its sensors, in exactly the order and arithmetic of the
 * Python loops over Plant.step in afmsim.scan and afmsim.experiments.track (so both
 * give the same numbers bit for bit). The controller is called
 * through a function pointer (afm_pirc_step of the control library), so this file
 * needs only MuJoCo.
 */
#include <math.h>
#include <stddef.h>

#include <mujoco/mujoco.h>

#include "afm_loop.h"

int afm_loop_run(const mjModel* m, mjData* d, const afm_loop_plant* p, afm_ctrl_step_fn step,
                 void* ctrl, double* rc_out, const afm_loop_law* law, double measured0,
                 const double* x_cmd, const double* y_cmd, int n, double* z_out,
                 double* e_out, double* y_out, double* meas_out, int* fail_tick) {
  const int nm = p->nmeas + 1;  /* time first, then the sensors */
  double y = measured0 - law->offset;
  for (int i = 0; i < n; i++) {
    *fail_tick = i;
    const double e = law->reference[i] - y;
    const double z = law->z0 + law->sign * step(ctrl, e, rc_out);
    z_out[i] = z;
    e_out[i] = e;
    y_out[i] = y;
    /* as Plant.step: NaN fails every comparison */
    if (!(p->z_lo <= z && z <= p->z_hi)) return AFM_LOOP_COMMAND;
    d->ctrl[p->z_act] = z;  /* before the scanner's checks, as Plant.step */
    if (x_cmd && !(p->x_lo <= x_cmd[i] && x_cmd[i] <= p->x_hi)) return AFM_LOOP_COMMAND;
    if (y_cmd && !(p->y_lo <= y_cmd[i] && y_cmd[i] <= p->y_hi)) return AFM_LOOP_COMMAND;
    if (x_cmd) d->ctrl[p->x_act] = x_cmd[i];
    if (y_cmd) d->ctrl[p->y_act] = y_cmd[i];
    const double t_end = d->time + (p->steps_per_tick - 0.5) * m->opt.timestep;
    for (int s = 0; s < p->steps_per_tick; s++) mj_step(m, d);
    /* sensors at the new state (mj_step leaves them one MuJoCo step behind) */
    mj_fwdPosition(m, d);
    mj_sensorPos(m, d);
    double* row = meas_out + (ptrdiff_t)i * nm;
    row[0] = d->time;
    for (int j = 0; j < p->nmeas; j++) row[j + 1] = d->sensordata[p->meas[j]];
    /* every field, as Plant.step checks them (one may overflow alone) */
    for (int j = 1; j < nm; j++)
      if (!isfinite(row[j])) return AFM_LOOP_DIVERGED;
    if (d->time < t_end) return AFM_LOOP_RESET;
    y = row[1 + law->field] - law->offset;
  }
  *fail_tick = n;
  return AFM_LOOP_OK;
}
