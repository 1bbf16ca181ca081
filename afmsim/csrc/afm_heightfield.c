/* afmsim: the sample's height under the tip: the heightfield dilated by the tip's
 * apex sphere or its sphere-capped cone (see afm_physics.h). */
#include "afm_physics.h"

#include <float.h>
#include <math.h>

/* ------------------------------------------------------------------------ */
/* tip-dilated heightfield                                                   */

static double hf_z(const afm_hfield* hf, int r, int c) {
  return (double)hf->data[r * hf->ncol + c] * hf->scale_z;
}

static int clampi(int v, int lo, int hi) { return v < lo ? lo : (v > hi ? hi : v); }

/* height of the triangulated surface at (x, y), (x, y) inside the grid */
static double surface_height(const afm_hfield* hf, double x, double y) {
  const double dx = 2.0 * hf->half_x / (hf->ncol - 1), dy = 2.0 * hf->half_y / (hf->nrow - 1);
  double fx = (x + hf->half_x) / dx, fy = (y + hf->half_y) / dy;
  int c = clampi((int)floor(fx), 0, hf->ncol - 2), r = clampi((int)floor(fy), 0, hf->nrow - 2);
  double u = fx - c, v = fy - r;
  double z00 = hf_z(hf, r, c), z10 = hf_z(hf, r, c + 1);
  double z01 = hf_z(hf, r + 1, c), z11 = hf_z(hf, r + 1, c + 1);
  if (u >= v) return z00 + u * (z10 - z00) + v * (z11 - z10);  /* lower-right triangle */
  return z00 + v * (z01 - z00) + u * (z11 - z01);                 /* upper-left triangle */
}

/* centre height of a sphere of radius R resting on segment p0-p1 above (x, y) */
static double edge_contact(const double p0[3], const double p1[3], double x, double y, double r2,
                           double best) {
  double e[3] = {p1[0] - p0[0], p1[1] - p0[1], p1[2] - p0[2]};
  double len = sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2]);
  e[0] /= len; e[1] /= len; e[2] /= len;
  double wx = x - p0[0], wy = y - p0[1];
  double alpha = wx * e[0] + wy * e[1];
  double a = 1.0 - e[2] * e[2];
  double disc = alpha * alpha * e[2] * e[2] - a * (wx * wx + wy * wy - alpha * alpha - r2);
  if (disc < 0.0) return best;
  double s = (alpha * e[2] + sqrt(disc)) / a;
  double t = alpha + e[2] * s;  /* foot of the perpendicular along the edge */
  if (t < 0.0 || t > len) return best;
  double h = p0[2] + s;
  return h > best ? h : best;
}

/* centre height of a sphere tangent to the face (a, b, c) above (x, y), if the
 * tangent point lies inside the face */
static double face_contact(const double a[3], const double b[3], const double c[3], double x,
                           double y, double radius, double best) {
  double e1[3] = {b[0] - a[0], b[1] - a[1], b[2] - a[2]};
  double e2[3] = {c[0] - a[0], c[1] - a[1], c[2] - a[2]};
  double n[3] = {e1[1] * e2[2] - e1[2] * e2[1], e1[2] * e2[0] - e1[0] * e2[2],
                 e1[0] * e2[1] - e1[1] * e2[0]};
  double nn = sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2]);
  if (n[2] < 0.0) nn = -nn;
  n[0] /= nn; n[1] /= nn; n[2] /= nn;
  double h = a[2] + (radius - n[0] * (x - a[0]) - n[1] * (y - a[1])) / n[2];
  if (h <= best) return best;
  /* tangent point, in barycentric coordinates of the face's projection */
  double px = x - radius * n[0] - a[0], py = y - radius * n[1] - a[1];
  double det = e1[0] * e2[1] - e1[1] * e2[0];
  double l1 = (px * e2[1] - py * e2[0]) / det;
  double l2 = (e1[0] * py - e1[1] * px) / det;
  const double tol = 1e-12;
  if (l1 < -tol || l2 < -tol || l1 + l2 > 1.0 + tol) return best;
  return h;
}

double afm_dilated_height(const afm_hfield* hf, double x, double y, double radius) {
  if (x < -hf->half_x) x = -hf->half_x;
  if (x > hf->half_x) x = hf->half_x;
  if (y < -hf->half_y) y = -hf->half_y;
  if (y > hf->half_y) y = hf->half_y;
  if (radius <= 0.0) return surface_height(hf, x, y);

  const double dx = 2.0 * hf->half_x / (hf->ncol - 1), dy = 2.0 * hf->half_y / (hf->nrow - 1);
  int c0 = clampi((int)floor((x - radius + hf->half_x) / dx), 0, hf->ncol - 2);
  int c1 = clampi((int)floor((x + radius + hf->half_x) / dx), 0, hf->ncol - 2);
  int r0 = clampi((int)floor((y - radius + hf->half_y) / dy), 0, hf->nrow - 2);
  int r1 = clampi((int)floor((y + radius + hf->half_y) / dy), 0, hf->nrow - 2);

  /* flat neighbourhood: the sphere rests on the plane */
  const float ref = hf->data[r0 * hf->ncol + c0];
  int flat = 1;
  for (int r = r0; r <= r1 + 1 && flat; r++)
    for (int c = c0; c <= c1 + 1; c++)
      if (hf->data[r * hf->ncol + c] != ref) { flat = 0; break; }
  if (flat) return (double)ref * hf->scale_z;

  const double r2 = radius * radius;
  double best = -DBL_MAX;
#define VTX(P, R, C) double P[3] = {-hf->half_x + (C) * dx, -hf->half_y + (R) * dy, hf_z(hf, R, C)}
  for (int r = r0; r <= r1 + 1; r++) {
    for (int c = c0; c <= c1 + 1; c++) {
      VTX(p, r, c);
      double rho2 = (p[0] - x) * (p[0] - x) + (p[1] - y) * (p[1] - y);
      if (rho2 <= r2) {
        double h = p[2] + sqrt(r2 - rho2);
        if (h > best) best = h;
      }
      if (c <= c1) { VTX(q, r, c + 1); best = edge_contact(p, q, x, y, r2, best); }
      if (r <= r1) { VTX(q, r + 1, c); best = edge_contact(p, q, x, y, r2, best); }
      if (r <= r1 && c <= c1) {
        VTX(p10, r, c + 1);
        VTX(p11, r + 1, c + 1);
        VTX(p01, r + 1, c);
        best = edge_contact(p, p11, x, y, r2, best);
        best = face_contact(p, p10, p11, x, y, radius, best);
        best = face_contact(p, p11, p01, x, y, radius, best);
      }
    }
  }
#undef VTX
  if (best == -DBL_MAX) return surface_height(hf, x, y);
  return best - radius;
}

/* the sphere-capped cone: cot of the half-angle, the flank's intercept (its height
 * above the apex extrapolated to rho = 0) and where it meets the sphere */
typedef struct {
  double radius, cot, intercept, rho_t, z_t;
} cone_geom;

static cone_geom cone_of(double radius, double half_angle) {
  const double st = sin(half_angle), ct = cos(half_angle);
  cone_geom g = {radius, ct / st, radius * (1.0 - 1.0 / st), radius * ct, radius * (1.0 - st)};
  return g;
}

static double cone_profile(const cone_geom* g, double rho) {
  if (rho <= g->rho_t) return g->radius - sqrt(g->radius * g->radius - rho * rho);
  return rho * g->cot + g->intercept;
}

double afm_cone_profile(double rho, double radius, double half_angle) {
  cone_geom g = cone_of(radius, half_angle);
  return cone_profile(&g, rho);
}

/* apex height of the cone's flank touching segment p0-p1 at an inner point, if it
 * does: along the segment (horizontal parameter s, slope m) the apex height
 * p0z + m s - cot rho(s) - intercept is concave and stationary where
 * (s - alpha) / rho = m / cot, at rho = dp cot / sqrt(cot^2 - m^2), where it equals
 * p0z + m alpha - dp sqrt(cot^2 - m^2) - intercept (dp: the apex's horizontal distance
 * from the segment's line, alpha: its foot). A segment as steep as the flank or
 * steeper has no such point (its ends are the vertices' business), nor has one whose
 * stationary point lies on the sphere (the sphere's search covers it). */
static double cone_edge(const cone_geom* g, const double p0[3], const double p1[3], double x,
                        double y, double best) {
  double ex = p1[0] - p0[0], ey = p1[1] - p0[1];
  const double len = sqrt(ex * ex + ey * ey);
  ex /= len;
  ey /= len;
  const double m = (p1[2] - p0[2]) / len;
  if (fabs(m) >= g->cot) return best;
  const double wx = x - p0[0], wy = y - p0[1];
  const double alpha = wx * ex + wy * ey;
  const double dp2 = wx * wx + wy * wy - alpha * alpha;
  const double dp = dp2 > 0.0 ? sqrt(dp2) : 0.0;
  const double root = sqrt(g->cot * g->cot - m * m);
  if (dp * g->cot < g->rho_t * root) return best;  /* rho < rho_t: on the sphere */
  const double s = alpha + dp * m / root;
  if (s < 0.0 || s > len) return best;
  const double h = p0[2] + m * alpha - dp * root - g->intercept;
  return h > best ? h : best;
}

static double cone_vertex(const cone_geom* g, const double p[3], double x, double y,
                          double best) {
  const double h = p[2] - cone_profile(g, hypot(p[0] - x, p[1] - y));
  return h > best ? h : best;
}

void afm_hfield_nblocks(const afm_hfield* hf, int block, int* nbrow, int* nbcol) {
  *nbrow = (hf->nrow - 1 + block - 1) / block;
  *nbcol = (hf->ncol - 1 + block - 1) / block;
}

int afm_hfield_block_max(const afm_hfield* hf, int block, float* out) {
  if (block < 1) return -1;
  int nbr, nbc;
  afm_hfield_nblocks(hf, block, &nbr, &nbc);
  for (int br = 0; br < nbr; br++) {
    for (int bc = 0; bc < nbc; bc++) {
      float v = hf->data[br * block * hf->ncol + bc * block];
      const int r1 = clampi(br * block + block, 0, hf->nrow - 1);
      const int c1 = clampi(bc * block + block, 0, hf->ncol - 1);
      for (int r = br * block; r <= r1; r++)
        for (int c = bc * block; c <= c1; c++)
          if (hf->data[r * hf->ncol + c] > v) v = hf->data[r * hf->ncol + c];
      out[br * nbc + bc] = v;
    }
  }
  return 0;
}

/* the cone against the vertices and edges of cells [r0, r1] x [c0, c1]; each cell owns
 * its (r, c) vertex and the edges leaving it to +x, +y and the diagonal, and the cells
 * on the grid's last row and column also the elements on its far edges */
static double cone_cells(const afm_hfield* hf, const cone_geom* g, int r0, int r1, int c0,
                         int c1, double x, double y, double best) {
  const double dx = 2.0 * hf->half_x / (hf->ncol - 1), dy = 2.0 * hf->half_y / (hf->nrow - 1);
#define VTX(P, R, C) const double P[3] = {-hf->half_x + (C) * dx, -hf->half_y + (R) * dy, \
                                          hf_z(hf, R, C)}
  for (int r = r0; r <= r1; r++) {
    for (int c = c0; c <= c1; c++) {
      VTX(p, r, c);
      VTX(px, r, c + 1);
      VTX(py, r + 1, c);
      VTX(pxy, r + 1, c + 1);
      best = cone_vertex(g, p, x, y, best);
      best = cone_edge(g, p, px, x, y, best);
      best = cone_edge(g, p, py, x, y, best);
      best = cone_edge(g, p, pxy, x, y, best);
      if (c == hf->ncol - 2) {
        best = cone_vertex(g, px, x, y, best);
        best = cone_edge(g, px, pxy, x, y, best);
      }
      if (r == hf->nrow - 2) {
        best = cone_vertex(g, py, x, y, best);
        best = cone_edge(g, py, pxy, x, y, best);
      }
      if (c == hf->ncol - 2 && r == hf->nrow - 2) best = cone_vertex(g, pxy, x, y, best);
    }
  }
#undef VTX
  return best;
}

double afm_dilated_height_cone(const afm_hfield* hf, double x, double y, double radius,
                               double half_angle) {
  if (x < -hf->half_x) x = -hf->half_x;
  if (x > hf->half_x) x = hf->half_x;
  if (y < -hf->half_y) y = -hf->half_y;
  if (y > hf->half_y) y = hf->half_y;
  /* the sphere lies inside the tip: its contact height is a lower bound, and exact
   * wherever the first contact is on the sphere */
  double best = afm_dilated_height(hf, x, y, radius);
  const cone_geom g = cone_of(radius, half_angle);
  /* a point at height z can touch the flank first only where cone_profile(rho) < z - best */
  const double rise = hf->scale_z - best;
  if (rise <= g.z_t) return best;
  const double reach = (rise - g.intercept) / g.cot;
  const double dx = 2.0 * hf->half_x / (hf->ncol - 1), dy = 2.0 * hf->half_y / (hf->nrow - 1);
  const int c0 = clampi((int)floor((x - reach + hf->half_x) / dx), 0, hf->ncol - 2);
  const int c1 = clampi((int)floor((x + reach + hf->half_x) / dx), 0, hf->ncol - 2);
  const int r0 = clampi((int)floor((y - reach + hf->half_y) / dy), 0, hf->nrow - 2);
  const int r1 = clampi((int)floor((y + reach + hf->half_y) / dy), 0, hf->nrow - 2);
  if (!hf->block_max || hf->block < 1) return cone_cells(hf, &g, r0, r1, c0, c1, x, y, best);

  const int b = hf->block;
  int nbr, nbc;
  afm_hfield_nblocks(hf, b, &nbr, &nbc);
  for (int br = r0 / b; br <= r1 / b; br++) {
    const int rr0 = br * b > r0 ? br * b : r0, rr1 = br * b + b - 1 < r1 ? br * b + b - 1 : r1;
    const double ylo = -hf->half_y + rr0 * dy, yhi = -hf->half_y + (rr1 + 1) * dy;
    const double ey = y < ylo ? ylo - y : (y > yhi ? y - yhi : 0.0);
    for (int bc = c0 / b; bc <= c1 / b; bc++) {
      const int cc0 = bc * b > c0 ? bc * b : c0;
      const int cc1 = bc * b + b - 1 < c1 ? bc * b + b - 1 : c1;
      const double xlo = -hf->half_x + cc0 * dx, xhi = -hf->half_x + (cc1 + 1) * dx;
      const double ex = x < xlo ? xlo - x : (x > xhi ? x - xhi : 0.0);
      const double top = (double)hf->block_max[br * nbc + bc] * hf->scale_z;
      if (top - cone_profile(&g, hypot(ex, ey)) <= best) continue;
      best = cone_cells(hf, &g, rr0, rr1, cc0, cc1, x, y, best);
    }
  }
  return best;
}
