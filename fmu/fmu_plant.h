/* afmsim plant FMU, inside: the value references, the instance and its settings, shared
 * by fmu_plant.c (building, stepping, state) and fmu_plant_vars.c (the variable table
 * and its getters and setters). */
#ifndef AFMSIM_FMU_PLANT_H_
#define AFMSIM_FMU_PLANT_H_

#include <mujoco/mujoco.h>

#include "afm_fmu.h"
#include "afm_plant.h"
#include "afm_probe_params.h"

/* value references */
enum {
  VR_TIME = 0,
  /* inputs */
  VR_Z = 1, VR_X = 2, VR_Y = 3, VR_DRIVE = 4,
  /* outputs: VR_STAGE_Z + the field of the plant core's measurement row (afm_plant.h,
   * afmsim_measurement: the stage and scanner sensors, then the probe's outputs) */
  VR_STAGE_Z = 10,
  VR_OUT_END = VR_STAGE_Z + AFM_PLANT_NMEAS,
  /* Float64 parameters: VR_PAR0 + the row of the probe's parameter table
   * (afm_probe_params.h) for each NUMBER row but free_amplitude (the drive input) */
  VR_PAR0 = 100,
  VR_SAMPLE = 201, VR_SEED = 202,
  /* String parameters: VR_STR0 + the row of each CHOICE row but mode (the FMU runs the
   * fast mode: the reference mode's joint is built in Python) */
  VR_STR0 = 300,
};

/* the rows of the probe's parameter table, and whether row i is a Float64 parameter */
#define NPAR AFM_PROBE_NPARAM
int afm_fmu_is_parameter(int i) __attribute__((visibility("hidden")));
int afm_fmu_is_choice(int i) __attribute__((visibility("hidden")));
/* the longest choice a String parameter holds, with its terminator */
#define AFM_CHOICE_LEN 32
/* (hidden: tables of this library, not symbols for the host process) */
/* the actuators, joints and sensors of z, x, y */
extern const char* const kAxes[3] __attribute__((visibility("hidden")));

typedef struct {
  double par[NPAR];       /* by table row; 0 where the MJCF leaves the row to the plugin */
  unsigned char given[NPAR];  /* whether the MJCF sets the row */
  char choice[NPAR][AFM_CHOICE_LEN];  /* CHOICE rows: the MJCF's, or the first choice */
  char sample[16];
  int seed;
  double in[4];           /* z, x, y commands, drive amplitude */
} settings;

struct afm_model {
  afm_log_fn log;
  void* env;
  char* resdir;           /* with a trailing '/' */
  char* xml;              /* resources/afm.xml */
  settings defaults, cur;
  double lo[3], hi[3];    /* command ranges of z, x, y (from the MJCF) */
  mjModel* m;
  mjData* d;
  int initialized;
  int preloaded;  /* 1: built before initialization to size a state; 2: given one there */
  long long nstep;        /* MuJoCo steps since initialization */
  double start_time, timestep;
  double drive_applied;   /* drive amplitude in the plugin state */
  afm_plant_layout layout;  /* the plant core's (afm_plant.h), as afmsim.Plant's */
  double row[1 + AFM_PLANT_NMEAS];  /* the last tick's measurement row */
  int nstate;
};

#define logf_(p, status, ...) afm_logf((p)->log, (p)->env, status, __VA_ARGS__)

#endif  /* AFMSIM_FMU_PLANT_H_ */
