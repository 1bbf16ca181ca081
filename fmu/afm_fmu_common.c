/* What the FMI layers and the models share: the variable lookup, the access rules of
 * the FMI state machine, and formatted logging. */
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>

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
    snprintf(why, n, "cannot set %s after termination or an error (reset first)", v->name);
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

int afm_state_owned(const afm_state* list, const afm_state* s) {
  for (const afm_state* p = list; p; p = p->next) if (p == s) return 1;
  return 0;
}

afm_state* afm_state_new(afm_state** list, size_t size) {
  afm_state* s = (afm_state*)malloc(sizeof(afm_state) + size);
  if (!s) return NULL;
  s->size = size;
  s->next = *list;
  *list = s;
  return s;
}

void afm_state_free(afm_state** list, afm_state* s) {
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
