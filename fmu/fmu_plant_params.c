/* afmsim plant FMU: its parameters, generated from the plugins' parameter tables (the
 * probe's, afm_probe_params.h, and the stage servo's, afm_servo_params.h): which rows are
 * FMU variables and under which name, their start values from the MJCF, and the MJCF
 * they build. A NUMBER row is a Float64, an INTEGER an Int32, a CHOICE a String; a LIST
 * or a NAME is not a parameter. */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "afm_servo_params.h"
#include "fmu_plant.h"

typedef struct {
  const afm_probe_param_row* (*row)(int i);
  const char* instance;  /* the MJCF's plugin instance */
  const char* prefix;    /* of the FMU's names: the probe's are its own */
  int absent_is_zero;    /* the plugin takes 0 for a row the MJCF leaves out */
} table;

static const table kTables[AFM_NTABLE] = {
  {afmsim_probe_param, "probe", "", 0},
  {afmsim_servo_param, "zservo", "stage.", 1},
};

/* The row of table t that the FMU exposes as row i, or NULL: free_amplitude is the drive
 * input, and the FMU runs the probe's fast mode (the reference mode's joint is built in
 * Python); lists and names are not parameters. */
const afm_probe_param_row* afm_param_row(int t, int i) {
  const afm_probe_param_row* r = kTables[t].row(i);
  if (!r || r->kind == AFM_PARAM_LIST || r->kind == AFM_PARAM_NAME) return NULL;
  if (t == AFM_TABLE_PROBE && (!strcmp(r->name, "free_amplitude") || !strcmp(r->name, "mode")))
    return NULL;
  return r;
}

/* the row of vr, with its table and index */
const afm_probe_param_row* afm_param_of(unsigned vr, int* t, int* i) {
  if (vr < VR_TABLE0 || vr >= VR_TABLE0 + AFM_NTABLE * AFM_TABLE_ROWS) return NULL;
  *t = (int)(vr - VR_TABLE0) / AFM_TABLE_ROWS;
  *i = (int)(vr - VR_TABLE0) % AFM_TABLE_ROWS;
  return afm_param_row(*t, *i);
}

static afm_type type_of(int kind) {
  return kind == AFM_PARAM_NUMBER ? AFM_FLOAT64
                                  : kind == AFM_PARAM_INTEGER ? AFM_INT32 : AFM_STRING;
}

int afm_param_vars(afm_var* out) {
  static char names[AFM_NTABLE][AFM_TABLE_ROWS][64];
  int n = 0;
  for (int t = 0; t < AFM_NTABLE; t++) {
    for (int i = 0; i < AFM_TABLE_ROWS; i++) {
      const afm_probe_param_row* r = afm_param_row(t, i);
      if (!r) continue;
      snprintf(names[t][i], sizeof(names[t][i]), "%s%s", kTables[t].prefix, r->name);
      out[n++] = (afm_var){VR_TABLE0 + (unsigned)(AFM_TABLE_ROWS * t + i), names[t][i],
                           type_of(r->kind), AFM_PARAMETER, r->unit, r->doc};
    }
  }
  return n;
}

/* a table's rows fit its value references */
int afm_param_tables_fit(void) {
  for (int t = 0; t < AFM_NTABLE; t++)
    if (kTables[t].row(AFM_TABLE_ROWS)) return 0;
  return 1;
}

static int read_row(afm_model* p, const mjModel* m, int inst, int t, int i) {
  const afm_probe_param_row* r = afm_param_row(t, i);
  afm_param_value* v = &p->defaults.par[t][i];
  const char* s = inst < 0 ? NULL : mj_getPluginConfig(m, inst, r->name);
  v->given = s && *s;
  if (r->kind == AFM_PARAM_CHOICE) {  /* the plugin's default is the first choice */
    if (v->given) snprintf(v->text, AFM_CHOICE_LEN, "%s", s);
    else snprintf(v->text, AFM_CHOICE_LEN, "%.*s", (int)strcspn(r->choices, " "), r->choices);
    return AFM_OK;
  }
  char* end = NULL;
  v->num = v->given ? strtod(s, &end) : 0.0;
  if (v->given && end == s) {
    logf_(p, AFM_ERROR, "resources/afm.xml: %s config '%s' is not a number", kTables[t].instance,
          r->name);
    return AFM_ERROR;
  }
  const int zero_refused = r->lower > 0 || (r->lower == 0 && r->lower_open);
  if (!v->given && !kTables[t].absent_is_zero && !zero_refused) {
    logf_(p, AFM_ERROR, "resources/afm.xml: probe config '%s' is missing (0 is one of its "
          "values, so the parameter's start cannot stand for the plugin's default)", r->name);
    return AFM_ERROR;
  }
  return AFM_OK;
}

/* The start values: the MJCF's, or where it leaves a row to the plugin, 0 for a number
 * (the plugin's default, which only a row that cannot be 0 may leave out, unless the
 * plugin's default is 0) and the first choice for a choice. */
int afm_param_read(afm_model* p, const mjModel* m) {
  for (int t = 0; t < AFM_NTABLE; t++) {
    const int inst = mj_name2id(m, mjOBJ_PLUGIN, kTables[t].instance);
    if (inst < 0 && t == AFM_TABLE_PROBE) {
      logf_(p, AFM_ERROR, "resources/afm.xml has no plugin instance '%s'", kTables[t].instance);
      return AFM_ERROR;
    }
    for (int i = 0; i < AFM_TABLE_ROWS; i++)
      if (afm_param_row(t, i) && read_row(p, m, inst, t, i) != AFM_OK) return AFM_ERROR;
  }
  return AFM_OK;
}

static char* splice(const char* xml, size_t head, size_t cut, const char* text) {
  size_t nt = strlen(text), tail = strlen(xml + head + cut);
  char* out = (char*)malloc(head + nt + tail + 1);
  if (!out) return NULL;
  memcpy(out, xml, head);
  memcpy(out + head, text, nt);
  memcpy(out + head + nt, xml + head + cut, tail + 1);
  return out;
}

/* Set the value="..." of <config key="key"> inside the plugin instance of xml, adding the
 * element where the MJCF leaves the key out. Returns a new string, or NULL when the
 * instance is not there (or out of memory). */
char* afm_xml_set_config(const char* xml, const char* instance, const char* key,
                         const char* value) {
  char pat[96];
  snprintf(pat, sizeof(pat), "<instance name=\"%s\"", instance);
  const char* inst = strstr(xml, pat);
  const char* open_end = inst ? strchr(inst, '>') : NULL;
  if (!open_end) return NULL;
  const char* end = strstr(inst, "</instance>");
  snprintf(pat, sizeof(pat), "key=\"%s\"", key);
  const char* k = strstr(inst, pat);
  if (!k || (end && k > end)) {
    char element[256];
    snprintf(element, sizeof(element), "<config key=\"%s\" value=\"%s\"/>", key, value);
    return splice(xml, (size_t)(open_end + 1 - xml), 0, element);
  }
  const char* tag_end = strstr(k, "/>");
  const char* v = strstr(k, "value=\"");
  if (!v || !tag_end || v > tag_end) return NULL;
  v += strlen("value=\"");
  const char* q = strchr(v, '"');
  if (!q) return NULL;
  return splice(xml, (size_t)(v - xml), (size_t)(q - v), value);
}

/* Each row into *xml (replaced) where the MJCF sets it or it was given another value than
 * the start (a row the MJCF leaves out at its start stays the plugin's default). */
int afm_param_xml(afm_model* p, char** xml) {
  char value[64];
  for (int t = 0; t < AFM_NTABLE; t++) {
    for (int i = 0; i < AFM_TABLE_ROWS; i++) {
      const afm_probe_param_row* r = afm_param_row(t, i);
      const afm_param_value* v = &p->cur.par[t][i];
      if (!r || (!v->given && (r->kind == AFM_PARAM_CHOICE
                                   ? !strncmp(v->text, r->choices, strcspn(r->choices, " ")) &&
                                         v->text[strcspn(r->choices, " ")] == '\0'
                                   : v->num == 0.0)))
        continue;  /* left to the plugin's default */
      if (r->kind == AFM_PARAM_CHOICE) snprintf(value, sizeof(value), "%s", v->text);
      else snprintf(value, sizeof(value), "%.17g", v->num);
      char* next = afm_xml_set_config(*xml, kTables[t].instance, r->name, value);
      free(*xml);
      *xml = next;
      if (!next) {
        logf_(p, AFM_ERROR, "resources/afm.xml has no plugin instance '%s' to set %s in",
              kTables[t].instance, r->name);
        return AFM_ERROR;
      }
    }
  }
  return AFM_OK;
}
