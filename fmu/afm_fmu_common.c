/* What the FMI layers and the models share: the variable lookup, the access rules of
 * the FMI state machine, formatted logging, and the FMU states an instance owns. */
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "afm_fmu.h"

const afm_var* afm_find_var(unsigned vr) {
  const afm_var* v = afm_model_vars();
  for (int i = 0; i < afm_model_nvars(); i++) if (v[i].vr == vr) return &v[i];
  return NULL;
}

const char* afm_var_name(unsigned vr) {
  const afm_var* v = afm_find_var(vr);
  return v ? v->name : "?";
}

int afm_check_access(unsigned vr, afm_type type, int set, int initialized, int stopped,
                     const char* const type_names[4], char* why, size_t n) {
  const afm_var* v = afm_find_var(vr);
  if (!v) {
    snprintf(why, n, "no variable has value reference %u", vr);
    return -1;
  }
  if (v->type != type) {
    snprintf(why, n, "%s (vr %u) is a %s, not a %s", v->name, vr, type_names[v->type],
             type_names[type]);
    return -1;
  }
  if (!set) return 0;
  if (v->causality == AFM_OUTPUT || v->causality == AFM_INDEPENDENT) {
    snprintf(why, n, "%s is an %s and cannot be set", v->name,
             v->causality == AFM_OUTPUT ? "output" : "independent variable");
    return -1;
  }
  if (stopped) {
    snprintf(why, n, "cannot set %s after termination or an error (restore a state "
             "retrieved before, or reset)", v->name);
    return -1;
  }
  if (v->causality == AFM_PARAMETER && initialized) {
    snprintf(why, n, "%s is a fixed parameter: set it before initialization ends", v->name);
    return -1;
  }
  return 0;
}

void afm_logf(afm_log_fn log, void* env, int status, const char* fmt, ...) {
  if (!log) return;
  char buf[1024];
  va_list ap;
  va_start(ap, fmt);
  vsnprintf(buf, sizeof(buf), fmt, ap);
  va_end(ap);
  log(env, status, status == AFM_ERROR ? "logStatusError" : "logStatusWarning", buf);
}

/* ---------------------------------------------------------------- FMU states */

static int owned(const afm_state* list, const afm_state* s) {
  for (const afm_state* p = list; p; p = p->next) if (p == s) return 1;
  return 0;
}

/* 1 if p points into a state of the list (its header or its data) */
static int inside(const afm_state* list, const void* p) {
  const unsigned char* q = (const unsigned char*)p;
  for (const afm_state* s = list; s; s = s->next)
    if (q >= (const unsigned char*)s && q < s->data + s->size) return 1;
  return 0;
}

static afm_state* state_new(afm_state** list, size_t size) {
  afm_state* s = (afm_state*)malloc(sizeof(afm_state) + size);
  if (!s) return NULL;
  s->size = size;
  s->next = *list;
  *list = s;
  return s;
}

/* s must be owned */
static void state_free(afm_state** list, afm_state* s) {
  for (afm_state** p = list; *p; p = &(*p)->next) {
    if (*p == s) {
      *p = s->next;
      free(s);
      return;
    }
  }
}

void afm_state_free_all(afm_state** list) {
  while (*list) {
    afm_state* next = (*list)->next;
    free(*list);
    *list = next;
  }
}

#define REFUSE(st, ...)                                         \
  do {                                                          \
    afm_logf((st)->log, (st)->env, AFM_ERROR, __VA_ARGS__);     \
    return AFM_ERROR;                                           \
  } while (0)

/* refuses a handle's address that is NULL or lies inside a state (a state passed by
 * value: reading through it would take a state's link for a handle) */
static int check_address(const afm_states* st, void** handle, const char* fn) {
  if (!handle) REFUSE(st, "%s: NULL pointer", fn);
  if (inside(*st->list, handle))
    REFUSE(st, "%s: given a state where the address of a state variable is expected; no "
           "state was touched", fn);
  return AFM_OK;
}

int afm_states_get(const afm_states* st, void** handle, int stopped, const char* fn) {
  if (check_address(st, handle, fn) != AFM_OK) return AFM_ERROR;
  if (stopped)
    REFUSE(st, "%s: an error stopped the instance, its state is not one to save (restore "
           "a state retrieved before, or reset)", fn);
  size_t n = afm_model_state_size(st->model);
  if (n == 0) REFUSE(st, "%s: no state: the model cannot be built with these parameters", fn);
  /* a pointer this instance did not hand out is taken for NULL (never written through:
   * some importers pass an uninitialised one); an owned one is overwritten, or replaced
   * where its size no longer fits */
  afm_state* s = (afm_state*)*handle;
  if (s && (!owned(*st->list, s) || s->size != n)) {
    if (owned(*st->list, s)) state_free(st->list, s);
    s = NULL;
  }
  if (!s) s = state_new(st->list, n);
  if (!s) REFUSE(st, "%s: out of memory for a state of %zu bytes", fn, n);
  *handle = s;
  return afm_model_save(st->model, s->data, n);
}

int afm_states_set(const afm_states* st, void* handle, const char* fn) {
  afm_state* s = (afm_state*)handle;
  if (!s || !owned(*st->list, s)) REFUSE(st, "%s: not a state of this instance", fn);
  return afm_model_load(st->model, s->data, s->size);
}

int afm_states_free(const afm_states* st, void** handle, const char* fn) {
  if (!handle) return AFM_OK;  /* nothing to free */
  if (check_address(st, handle, fn) != AFM_OK) return AFM_ERROR;
  afm_state* s = (afm_state*)*handle;
  if (!s) return AFM_OK;
  if (!owned(*st->list, s)) REFUSE(st, "%s: not a state of this instance", fn);
  state_free(st->list, s);
  *handle = NULL;
  return AFM_OK;
}

int afm_states_size(const afm_states* st, void* handle, size_t* size, const char* fn) {
  afm_state* s = (afm_state*)handle;
  if (!s || !owned(*st->list, s)) REFUSE(st, "%s: not a state of this instance", fn);
  if (!size) REFUSE(st, "%s: NULL pointer", fn);
  *size = s->size;
  return AFM_OK;
}

int afm_states_serialize(const afm_states* st, void* handle, void* out, size_t size,
                         const char* fn) {
  afm_state* s = (afm_state*)handle;
  if (!s || !owned(*st->list, s)) REFUSE(st, "%s: not a state of this instance", fn);
  if (!out) REFUSE(st, "%s: NULL buffer", fn);
  if (size < s->size) REFUSE(st, "%s: %zu bytes, %zu needed", fn, size, s->size);
  memcpy(out, s->data, s->size);
  return AFM_OK;
}

int afm_states_deserialize(const afm_states* st, const void* in, size_t size, void** handle,
                           int reuse, const char* fn) {
  if (!in) REFUSE(st, "%s: NULL pointer", fn);
  if (check_address(st, handle, fn) != AFM_OK) return AFM_ERROR;
  /* checked against this instance's layout here, and in full by afm_model_load on use */
  size_t n = afm_model_state_size(st->model);
  if (size != n)
    REFUSE(st, "%s: %zu bytes is not a state of this instance (%zu)", fn, size, n);
  afm_state* s = reuse ? (afm_state*)*handle : NULL;
  if (!s || !owned(*st->list, s) || s->size != size) s = state_new(st->list, size);
  if (!s) REFUSE(st, "%s: out of memory for a state of %zu bytes", fn, size);
  memcpy(s->data, in, size);
  *handle = s;
  return AFM_OK;
}
