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
  VR_SAMPLE = 201,
  /* the plugins' parameters (fmu_plant_params.c): VR_TABLE0 + AFM_TABLE_ROWS x the table
   * (AFM_TABLE_*) + the row */
  VR_TABLE0 = 1000,
};

/* the plugins' parameter tables the FMU exposes, and the rows each may have at most */
enum { AFM_TABLE_PROBE = 0, AFM_TABLE_SERVO = 1, AFM_NTABLE = 2 };
#define AFM_TABLE_ROWS 64
/* the longest choice a String parameter holds, with its terminator */
#define AFM_CHOICE_LEN 32

/* one parameter's value: a number (Float64, Int32) or a choice, and whether the MJCF
 * sets it */
typedef struct {
  double num;
  char text[AFM_CHOICE_LEN];
  unsigned char given;
} afm_param_value;
/* (hidden: tables of this library, not symbols for the host process) */
/* the actuators, joints and sensors of z, x, y */
extern const char* const kAxes[3] __attribute__((visibility("hidden")));

typedef struct {
  afm_param_value par[AFM_NTABLE][AFM_TABLE_ROWS];  /* by table and row */
  char sample[16];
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

/* fmu_plant_params.c (hidden: functions of this library, not symbols for the host) */
#define AFM_HIDDEN __attribute__((visibility("hidden")))
/* the row the FMU exposes as row i of table t, or NULL; the row of a value reference */
AFM_HIDDEN const afm_probe_param_row* afm_param_row(int t, int i);
AFM_HIDDEN const afm_probe_param_row* afm_param_of(unsigned vr, int* t, int* i);
/* the parameters' variables into out (room for AFM_NTABLE x AFM_TABLE_ROWS); their count */
AFM_HIDDEN int afm_param_vars(afm_var* out);
/* whether every table's rows fit AFM_TABLE_ROWS */
AFM_HIDDEN int afm_param_tables_fit(void);
/* the start values from the compiled MJCF into p->defaults; the rows set into *xml
 * (replaced; NULL and AFM_ERROR where it cannot) */
AFM_HIDDEN int afm_param_read(afm_model* p, const mjModel* m);
AFM_HIDDEN int afm_param_xml(afm_model* p, char** xml);
AFM_HIDDEN char* afm_xml_set_config(const char* xml, const char* instance, const char* key,
                                    const char* value);

#endif  /* AFMSIM_FMU_PLANT_H_ */
