/* afmsim FMUs: the interface between a model (plant or controller) and the FMI layers.
 *
 * One model per shared library. The FMI 3.0 layer (fmi3.c) and the FMI 2.0 layer
 * (fmi2.c) are thin: they keep the FMI state machine and convert types, and call
 * only the functions below. The variable table is the single description of the
 * model's interface: the layers check value references, types and causalities
 * against it, and afmsim.fmu writes modelDescription.xml from it (reading the start
 * values from a fresh instance, so that they always match what the FMU reports).
 */
#ifndef AFMSIM_AFM_FMU_H_
#define AFMSIM_AFM_FMU_H_

#include <stddef.h>

#ifdef __cplusplus
extern "C" {
#endif

typedef enum { AFM_FLOAT64 = 0, AFM_INT32 = 1, AFM_BOOLEAN = 2, AFM_STRING = 3 } afm_type;
typedef enum {
  AFM_INDEPENDENT = 0,  /* time */
  AFM_PARAMETER = 1,    /* fixed: set before initialization ends */
  AFM_INPUT = 2,        /* set at any communication point */
  AFM_OUTPUT = 3,
} afm_causality;

typedef struct {
  unsigned vr;
  const char* name;
  afm_type type;
  afm_causality causality;
  const char* unit;         /* "" for none */
  const char* description;
} afm_var;

/* status codes of the model functions */
enum { AFM_OK = 0, AFM_WARNING = 1, AFM_ERROR = 3 };

/* log sink of an instance: status (AFM_*), a category name, the message */
typedef void (*afm_log_fn)(void* env, int status, const char* category, const char* message);

typedef struct afm_model afm_model;

/* exported by each model library (afmsim.fmu reads them through ctypes) */
const char* afm_model_identifier(void);   /* the FMU's modelIdentifier */
const char* afm_model_token(void);        /* instantiation token / GUID */
const char* afm_model_description(void);
int afm_model_nvars(void);
const afm_var* afm_model_vars(void);
/* 1 if communication steps may vary (the plant: any whole number of MuJoCo steps),
 * 0 if every step must be the DefaultExperiment's (the controller: one sample) */
int afm_model_variable_step(void);
/* start time, stop time and communication step of the DefaultExperiment */
void afm_model_default_experiment(double* start, double* stop, double* step);

/* resource_dir: a native path (with or without the trailing '/'). NULL on failure
 * (logged). */
afm_model* afm_model_new(const char* resource_dir, afm_log_fn log, void* env);
void afm_model_free(afm_model* m);

/* Getters and setters by value reference; the layers have checked the vr's type.
 * Setters refuse NaN and out-of-range values with AFM_ERROR and a logged message. */
int afm_model_get_float64(afm_model* m, unsigned vr, double* value);
int afm_model_set_float64(afm_model* m, unsigned vr, double value);
int afm_model_get_int32(afm_model* m, unsigned vr, int* value);
int afm_model_set_int32(afm_model* m, unsigned vr, int value);
int afm_model_get_boolean(afm_model* m, unsigned vr, int* value);
int afm_model_set_boolean(afm_model* m, unsigned vr, int value);
/* the string stays valid until the next call on the instance */
int afm_model_get_string(afm_model* m, unsigned vr, const char** value);
int afm_model_set_string(afm_model* m, unsigned vr, const char* value);
/* the allowed range of a Float64 variable (for min/max in the model description);
 * returns 0 and fills lo, hi if it has one, else -1 */
int afm_model_range(afm_model* m, unsigned vr, double* lo, double* hi);

/* End of initialization: build the model from the parameters, hold it at rest at
 * the inputs' values, at time start_time. */
int afm_model_initialize(afm_model* m, double start_time);
/* One communication step from t (must be the model's time) of length h > 0. */
int afm_model_step(afm_model* m, double t, double h);
double afm_model_time(const afm_model* m);
/* back to the state after afm_model_new */
int afm_model_reset(afm_model* m);
/* 1 when an error inside the model (a failed step) stopped it: it steps again only after
 * a state retrieved before is restored (afm_model_load) or after a reset; else 0 */
int afm_model_failed(const afm_model* m);

/* The complete state (after initialization) as a self-describing byte string. Its size
 * is known (and a state may be loaded) after an error stopped the model, as FMI's
 * restore after an Error needs; it is saved only while the model runs. */
size_t afm_model_state_size(afm_model* m);
int afm_model_save(afm_model* m, void* buffer, size_t size);
int afm_model_load(afm_model* m, const void* buffer, size_t size);

/* shared helpers (afm_fmu_common.c) */
const afm_var* afm_find_var(unsigned vr);
const char* afm_var_name(unsigned vr);  /* "?" when there is none */

/* FMU states an instance handed out, in a list, so that a pointer it did not hand out
 * is told apart (and never dereferenced) */
typedef struct afm_state {
  struct afm_state* next;
  size_t size;
  unsigned char data[];
} afm_state;
void afm_state_free_all(afm_state** list);

/* What the FMI 2.0 and 3.0 state functions share: each checks the handles it is given
 * against the instance's list, logs why it refuses (fn: the function's name in the
 * layer's spelling) and returns AFM_OK or AFM_ERROR. A handle's address (FMUState*)
 * that lies inside a state of the list is a state passed by value where its address is
 * expected: refused, touching no state. stopped: the instance is in FMI's error state,
 * where no state is saved (one retrieved before may be restored). */
typedef struct {
  afm_model* model;
  afm_state** list;
  afm_log_fn log;
  void* env;
} afm_states;
int afm_states_get(const afm_states* st, void** handle, int stopped, const char* fn);
int afm_states_set(const afm_states* st, void* handle, const char* fn);
int afm_states_free(const afm_states* st, void** handle, const char* fn);
int afm_states_size(const afm_states* st, void* handle, size_t* size, const char* fn);
int afm_states_serialize(const afm_states* st, void* handle, void* out, size_t size,
                         const char* fn);
/* reuse: an owned state of the right size at *handle is overwritten (FMI 2.0) */
int afm_states_deserialize(const afm_states* st, const void* in, size_t size, void** handle,
                           int reuse, const char* fn);
/* 0 if a get (set = 0) or a set of vr as type is allowed in the current state
 * (initialized: initialization has ended; stopped: terminated or failed), else -1 with
 * the reason in why */
int afm_check_access(unsigned vr, afm_type type, int set, int initialized, int stopped,
                     const char* const type_names[4], char* why, size_t n);
void afm_logf(afm_log_fn log, void* env, int status, const char* fmt, ...)
    __attribute__((format(printf, 4, 5)));

#ifdef __cplusplus
}
#endif

#endif  /* AFMSIM_AFM_FMU_H_ */
