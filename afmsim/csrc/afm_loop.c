/* afmsim: the closed loop of a scan line in C.
 *
 * One call runs n servo ticks of a built-in controller on the plant: each tick the
 * error of a measured signal against its reference, the controller's command, the
 * plant's servo tick (afm_plant.c, which Plant.step calls too), in exactly the order and
 * arithmetic of the Python loops over Plant.step in afmsim.scan and
 * afmsim.experiments.track (so both give the same numbers bit for bit). The controller
 * is called through a function pointer (afm_pirc_step of the control library), so this
 * file needs only MuJoCo.
 */
#include <stddef.h>

#include <mujoco/mujoco.h>

#include "afm_loop.h"

int afm_loop_run(const mjModel* m, mjData* d, const afm_plant_layout* p,
                 afm_ctrl_step_fn step, void* ctrl, double* rc_out, const afm_loop_law* law,
                 double measured0, const double* x_cmd, const double* y_cmd, int n,
                 double* z_out, double* e_out, double* y_out, double* meas_out,
                 int* fail_tick) {
  const int nm = p->nmeas + 1;  /* time first, then the sensors */
  const int set = (x_cmd ? AFM_PLANT_SET_X : 0) | (y_cmd ? AFM_PLANT_SET_Y : 0);
  double y = measured0 - law->offset;
  for (int i = 0; i < n; i++) {
    *fail_tick = i;
    const double e = law->reference[i] - y;
    const double z = law->z0 + law->sign * step(ctrl, e, rc_out);
    z_out[i] = z;
    e_out[i] = e;
    y_out[i] = y;
    double* row = meas_out + (ptrdiff_t)i * nm;
    int which;
    const int rc = afm_plant_tick(m, d, p, p->steps_per_tick, z, x_cmd ? x_cmd[i] : 0.0,
                                  y_cmd ? y_cmd[i] : 0.0, set, row, &which);
    if (rc != AFM_PLANT_OK) return rc;
    y = row[1 + law->field] - law->offset;
  }
  *fail_tick = n;
  return AFM_PLANT_OK;
}
