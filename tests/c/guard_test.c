/* Unit test of the plant FMU's MuJoCo error guard (fmu/fmu_plant.c, included with the
 * rest of the plant's sources so that its static guard() can be called): a mju_error
 * raised inside a guarded call comes back as AFM_ERROR with the message logged and the
 * host's handlers restored, and the process goes on to build and step a plant.
 * argv[1]: a resources folder. */
#include "../../fmu/afm_fmu_common.c"
#include "../../fmu/fmu_plant.c"
#include "../../fmu/fmu_plant_vars.c"
#include "../../fmu/fmu_plant_params.c"
#include "afm_plugin.h"

static char logged[2048];

static void log_fn(void* env, int status, const char* category, const char* message) {
  (void)env; (void)category;
  if (status == AFM_ERROR) snprintf(logged, sizeof(logged), "%s", message);
}

static int host_errors = 0;
static void host_error(const char* msg) {
  (void)msg;
  host_errors++;
}

static int raise_error(afm_model* p, void* arg) {
  (void)p;
  mju_error("afmsim test: %s", (const char*)arg);
  return AFM_OK;  /* not reached */
}

#define CHECK(c) do { if (!(c)) { printf("FAILED: %s\n", #c); return 1; } } while (0)

int main(int argc, char** argv) {
  CHECK(argc == 2);
  mju_user_error = host_error;
  afm_model probe;
  memset(&probe, 0, sizeof(probe));
  probe.log = log_fn;
  probe.initialized = 1;
  int rc = guard(&probe, raise_error, "boom");
  CHECK(rc == AFM_ERROR);
  CHECK(strstr(logged, "afmsim test: boom") != NULL);
  CHECK(probe.initialized == -1);          /* the model refuses to go on */
  CHECK(mju_user_error == host_error);     /* the host's handler is back */
  CHECK(host_errors == 0);                 /* and was not called */
  printf("guard ok\n");

  afm_model* p = afm_model_new(argv[1], log_fn, NULL);
  CHECK(p != NULL);
  CHECK(afm_model_set_float64(p, VR_Z, 9.8815e-6) == AFM_OK);
  CHECK(afm_model_initialize(p, 0.0) == AFM_OK);
  for (int k = 0; k < 10; k++) CHECK(afm_model_step(p, k * 2e-4, 2e-4) == AFM_OK);
  double a = 0;
  CHECK(afm_model_get_float64(p, VR_STAGE_Z + AFM_NAXIS + OUT_LOCKIN_AMPLITUDE, &a) == AFM_OK &&
        a > 1e-9);
  CHECK(mju_user_error == host_error);
  afm_model_free(p);
  printf("plant ok\n");
  return 0;
}
