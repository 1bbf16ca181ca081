/* afmsim: reproducible noise: counter-based standard normals and the cantilever's
 * exact thermal increments (see afm_physics.h). */
#include "afm_physics.h"

#include <math.h>
#include <string.h>

#ifndef M_PI
#define M_PI 3.14159265358979323846
#endif

/* ------------------------------------------------------------------------ */
/* noise: SplitMix64 (Steele, Lea, Flood 2014) as a counter-based generator   */

static uint64_t splitmix64(uint64_t z) {
  z += 0x9E3779B97F4A7C15ull;
  z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
  z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
  return z ^ (z >> 31);
}

/* Standard normals by the ziggurat method (Marsaglia and Tsang 2000, "The ziggurat
 * method for generating random variables", J. Stat. Softw. 5(8)), 256 layers of equal
 * area V under f(x) = exp(-x^2 / 2) for |x|:
 * - layer 0 is the base: the rectangle of width V / f(r) under f(r), standing for
 *   itself and the tail beyond r;
 * - layer i >= 1 spans heights f(x_i) to f(x_{i+1}) with width x_i (x_1 = r,
 *   f(x_{i+1}) = f(x_i) + V / x_i, x_256 = 0).
 * A draw takes the layer and the sign from 9 bits of one 64-bit word and a point
 * x = u w_i from its top 52 (u in [0, 1)). It is kept where x lies within the layer
 * above's width, inside the curve (about 98 % of draws: one word, one multiplication).
 * Else a wedge's point is kept if it lies under f (a second word), and the base's is
 * drawn from the tail (Marsaglia 1964). The counter-based words keep it a pure function
 * of (seed, counter). Measured side by side on this project's machine: 13 to 20 ns a
 * pair, against 40 to 58 for the polar method before it (a logarithm, a square root and
 * a division a pair, and 21 % of tries rejected); numpy's ziggurat (libnpyrandom, called
 * through its bit generator's function pointers) took 37. */
#define ZIG_LAYERS 256
#define ZIG_R 3.6541528853610088 /* Marsaglia and Tsang's r for 256 layers */

static double zig_width[ZIG_LAYERS];      /* w_i * 2^-52: x = j zig_width[i] */
static uint64_t zig_inner[ZIG_LAYERS];   /* j < zig_inner[i]: x lies inside the curve */
static double zig_height[ZIG_LAYERS + 1]; /* f(w_i); f(w_256) = 1 */

/* The tables are a pure function of r (libm's exp, log and erfc); computed once as the
 * library loads, before any instance (Python plant or FMU) can draw. */
__attribute__((constructor)) static void zig_tables(void) {
  const double r = ZIG_R, fr = exp(-0.5 * r * r);
  const double v = r * fr + sqrt(0.5 * M_PI) * erfc(r / sqrt(2.0));  /* the layers' area */
  double w[ZIG_LAYERS + 1];
  w[0] = v / fr;
  w[1] = r;
  zig_height[0] = fr;
  zig_height[1] = fr;
  for (int i = 1; i < ZIG_LAYERS - 1; i++) {
    zig_height[i + 1] = zig_height[i] + v / w[i];
    w[i + 1] = sqrt(-2.0 * log(zig_height[i + 1]));
  }
  w[ZIG_LAYERS] = 0.0;
  zig_height[ZIG_LAYERS] = 1.0;
  for (int i = 0; i < ZIG_LAYERS; i++) {
    zig_width[i] = w[i] * 0x1.0p-52;
    zig_inner[i] = (uint64_t)(w[i + 1] / w[i] * 0x1.0p52);
  }
}

static inline uint64_t counter_word(uint64_t key, uint64_t counter) {
  return splitmix64(key + counter * 0x9E3779B97F4A7C15ull);
}

/* The rare draws: a wedge (layer i >= 1) or the tail (layer 0). Returned in registers,
 * with the counter after them: |x|, or -1 where rejected. */
typedef struct {
  double x;
  uint64_t counter;
} zig_draw;

static zig_draw zig_outer(uint64_t key, uint64_t counter, int layer, double x) {
  zig_draw d = {-1.0, counter};
  if (layer == 0) {
    for (;;) {  /* the tail beyond r: t = -ln(u1) / r until -2 ln(u2) > t^2 */
      const double u1 = ((double)(counter_word(key, d.counter++) >> 11) + 1.0) * 0x1.0p-53;
      const double u2 = ((double)(counter_word(key, d.counter++) >> 11) + 1.0) * 0x1.0p-53;
      const double t = -log(u1) / ZIG_R;
      if (-2.0 * log(u2) > t * t) {
        d.x = ZIG_R + t;
        return d;
      }
    }
  }
  const double u = (double)(counter_word(key, d.counter++) >> 11) * 0x1.0p-53;
  const double y = zig_height[layer] + u * (zig_height[layer + 1] - zig_height[layer]);
  if (y < exp(-0.5 * x * x)) d.x = x;
  return d;
}

static inline double zig_normal(uint64_t key, uint64_t* counter) {
  for (;;) {
    const uint64_t b = counter_word(key, (*counter)++);
    const int layer = (int)(b & 0xFF);
    const uint64_t j = b >> 12;
    double x = (double)j * zig_width[layer];
    if (!(j < zig_inner[layer])) {
      const zig_draw d = zig_outer(key, *counter, layer, x);
      *counter = d.counter;
      if (d.x < 0.0) continue;
      x = d.x;
    }
    /* the sign bit set without a branch (a random branch mispredicts half the time) */
    uint64_t bits;
    memcpy(&bits, &x, sizeof bits);
    bits ^= (b & 0x100) << 55;
    memcpy(&x, &bits, sizeof x);
    return x;
  }
}

/* (the callers count in a local copy of *counter: stores through the pointer could
 * alias the tables, and the reloads would serialise the draws) */
void afm_normal_fill(uint64_t seed, uint64_t* counter, int n, double* z) {
  const uint64_t key = splitmix64(seed);
  uint64_t ctr = *counter;
  for (int i = 0; i < n; i++) z[i] = zig_normal(key, &ctr);
  *counter = ctr;
}

double afm_normal(uint64_t seed, uint64_t counter) {
  uint64_t key = splitmix64(seed);
  uint64_t b1 = splitmix64(key + 2 * counter * 0x9E3779B97F4A7C15ull);
  uint64_t b2 = splitmix64(key + (2 * counter + 1) * 0x9E3779B97F4A7C15ull);
  double u1 = ((double)(b1 >> 11) + 1.0) * 0x1.0p-53;  /* (0, 1] */
  double u2 = (double)(b2 >> 11) * 0x1.0p-53;          /* [0, 1) */
  return sqrt(-2.0 * log(u1)) * cos(2.0 * M_PI * u2);  /* Box-Muller */
}

void afm_cantilever_noise(afm_cantilever* c, double kT) {
  for (int n = 0; n < c->nmodes; n++) {
    const double m = c->mass[n], k = m * c->omega[n] * c->omega[n];
    const double sq = kT / k, sv = kT / m;
    const double* e = c->e_full[n];
    const double s11 = sq - (e[0] * e[0] * sq + e[1] * e[1] * sv);
    const double s21 = -(e[0] * e[2] * sq + e[1] * e[3] * sv);
    const double s22 = sv - (e[2] * e[2] * sq + e[3] * e[3] * sv);
    const double l11 = s11 > 0.0 ? sqrt(s11) : 0.0;
    const double l21 = l11 > 0.0 ? s21 / l11 : 0.0;
    const double r = s22 - l21 * l21;
    c->noise_chol[n][0] = l11;
    c->noise_chol[n][1] = l21;
    c->noise_chol[n][2] = r > 0.0 ? sqrt(r) : 0.0;
  }
}

void afm_cantilever_noise_draw(const afm_cantilever* c, uint64_t seed, uint64_t* counter,
                               double* w) {
  const uint64_t key = splitmix64(seed);
  uint64_t ctr = *counter;
  for (int n = 0; n < c->nmodes; n++) {
    const double z1 = zig_normal(key, &ctr), z2 = zig_normal(key, &ctr);
    const double* l = c->noise_chol[n];
    w[2 * n] = l[0] * z1;
    w[2 * n + 1] = l[1] * z1 + l[2] * z2;
  }
  *counter = ctr;
}

void afm_cantilever_add_noise(const afm_cantilever* c, double* x, uint64_t seed,
                              uint64_t* counter) {
  double w[2 * AFM_MAX_MODES];
  afm_cantilever_noise_draw(c, seed, counter, w);
  for (int n = 0; n < 2 * c->nmodes; n++) x[n] += w[n];
}
