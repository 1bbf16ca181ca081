"""The sphere-capped cone tip: its dilation of the sample, exact, against independent
computations; and the trapezoid gratings it is meant for."""

import math

import numpy as np
import pytest
from scipy.optimize import minimize_scalar

from afmsim import _native, samples


def profile(rho, R, theta):
    """The tip's lower surface above its apex: the sphere, then the tangent flank."""
    if rho <= R * math.cos(theta):
        return R - math.sqrt(max(R * R - rho * rho, 0.0))
    return rho / math.tan(theta) + R * (1 - 1 / math.sin(theta))


def brute_force_image(z, hx, hy, x, y, R, theta):
    """max over the whole triangulated surface of z(p) - profile(|p - (x, y)|), element
    by element with no pruning: every vertex; every edge by a bounded scalar maximiser
    (the objective is concave along a segment); every face at the point where the tip's
    slope equals the face's (the flank's slope is the constant cot(theta), so a face
    less steep than that meets the sphere, one steeper meets the tip on its edges)."""
    nr, nc = z.shape
    xs, ys = np.linspace(-hx, hx, nc), np.linspace(-hy, hy, nr)

    def P(r, c):
        return np.array([xs[c], ys[r], z[r, c]])

    best = max(P(r, c)[2] - profile(math.hypot(xs[c] - x, ys[r] - y), R, theta)
               for r in range(nr) for c in range(nc))
    edges = []
    for r in range(nr):
        for c in range(nc):
            if c + 1 < nc:
                edges.append((P(r, c), P(r, c + 1)))
            if r + 1 < nr:
                edges.append((P(r, c), P(r + 1, c)))
            if r + 1 < nr and c + 1 < nc:
                edges.append((P(r, c), P(r + 1, c + 1)))
    for p0, p1 in edges:
        def neg(s, p0=p0, p1=p1):
            p = p0 + s * (p1 - p0)
            return -(p[2] - profile(math.hypot(p[0] - x, p[1] - y), R, theta))
        best = max(best, -minimize_scalar(neg, bounds=(0, 1), method="bounded",
                                          options={"xatol": 1e-13}).fun)
    k = 1 / math.tan(theta)
    for r in range(nr - 1):
        for c in range(nc - 1):
            for a, b, cc in ((P(r, c), P(r, c + 1), P(r + 1, c + 1)),
                             (P(r, c), P(r + 1, c + 1), P(r + 1, c))):
                M = np.array([[b[0] - a[0], cc[0] - a[0]], [b[1] - a[1], cc[1] - a[1]]])
                g = np.linalg.solve(M.T, np.array([b[2] - a[2], cc[2] - a[2]]))
                gn = float(np.hypot(*g))
                if gn >= k:
                    continue
                rho = R * gn / math.sqrt(1 + gn * gn)  # the sphere's slope there is gn
                q = np.array([x, y]) + (g / gn * rho if gn > 0 else 0.0)
                lam = np.linalg.solve(M, q - a[:2])
                if lam.min() < -1e-12 or lam.sum() > 1 + 1e-12:
                    continue
                best = max(best, a[2] + g @ (q - a[:2]) - profile(rho, R, theta))
    return best


@pytest.mark.parametrize("kind", ["rough", "random walk"])
def test_cone_dilation_matches_brute_force_minkowski(kind):
    """Random heightfields (2 nm pixels, slopes far steeper than any flank), random tip
    positions, several radii and half-angles (R = 0: a sharp cone): the plugin's exact
    lookup, with and without its block bounds, against the element-by-element maximum."""
    rng = np.random.default_rng(7 if kind == "rough" else 8)
    nr, nc, pix = 9, 11, 2e-9
    h = (rng.uniform(0, 25e-9, (nr, nc)) if kind == "rough"
         else np.cumsum(rng.normal(0, 4e-9, (nr, nc)), axis=1))
    hm = samples.HeightMap(h, (nc - 1) * pix / 2, (nr - 1) * pix / 2)
    data = hm.normalized()
    scale = hm.elevation_m
    z = data.astype(float) * scale  # the float32 heights the plugin sees
    for R, deg in ((7e-9, 20.0), (3e-9, 10.0), (0.0, 35.0), (7e-9, 60.0)):
        th = math.radians(deg)
        x = rng.uniform(-0.8, 0.8, 4) * hm.half_x_m
        y = rng.uniform(-0.8, 0.8, 4) * hm.half_y_m
        # in nm, where the maximiser's tolerances are well scaled
        want = [brute_force_image(z * 1e9, hm.half_x_m * 1e9, hm.half_y_m * 1e9, xi * 1e9,
                                  yi * 1e9, R * 1e9, th) * 1e-9
                for xi, yi in zip(x, y, strict=True)]
        for block in (0, 2, 16):
            got = _native.dilated_heights(data, hm.half_x_m, hm.half_y_m, scale, x, y, R, th,
                                          block=block)
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)


def test_cone_image_of_a_vertical_step_is_the_arc_then_the_flank(plant_cls):
    """A step of height H (a one-pixel ramp, steeper than the flank) is met at its top
    corner: the image is H - t(x_e - x), the sphere's arc R - sqrt(R^2 - rho^2) out to
    rho = R cos(theta), then the straight flank rho cot(theta) + R (1 - 1/sin(theta)),
    down to the floor at rho = (H + R (1/sin(theta) - 1)) tan(theta); H beyond x_e."""
    H, R, th = 20e-9, 7e-9, math.radians(20.0)
    plant = plant_cls(sample=samples.step(H, edge_x_m=0.0, half_x_m=100e-9, pixel_m=1e-9),
                      probe={"tip_shape": "cone", "cone_half_angle": th})
    hm = plant.sample
    xe = hm.x_m()[np.argmax(hm.heights_m[0] > 0)]
    reach = (H + R * (1 / math.sin(th) - 1)) * math.tan(th)
    assert reach > R  # the flank, not the sphere, sets the image's foot
    for x in np.linspace(xe - reach - 3e-9, xe + 2e-9, 41):
        expected = H if x >= xe else max(0.0, H - profile(xe - x, R, th))
        plant.reset(9.0e-6, -x, 0.0)
        got = plant.step(9.0e-6, -x, 0.0).surface_height_m - 9.0e-6
        assert abs(got - expected) < 1e-15, (x - xe, got, expected)


def test_sphere_tip_is_the_sphere_lookup_bit_for_bit(plant_cls):
    """tip_shape sphere is the unchanged sphere lookup; the cone is never below it (the
    sphere lies inside the tip) and equal to it on the flats and the tops."""
    hm = samples.grating(half_x_m=1e-6, half_y_m=1e-6)
    x = np.linspace(-0.9e-6, 0.9e-6, 301)
    sphere = samples.tip_image(hm, x, 0.0, 7e-9, "sphere")
    plant = plant_cls(sample=hm, probe={"tip_shape": "sphere"})
    for xi, want in zip(x[::10], sphere[::10], strict=True):
        plant.reset(9.0e-6, -xi, 0.0)
        assert plant.step(9.0e-6, -xi, 0.0).surface_height_m - 9.0e-6 == pytest.approx(
            want, abs=1e-15)
    direct = _native.dilated_heights(hm.normalized(), hm.half_x_m, hm.half_y_m,
                                     hm.elevation_m, x, 0.0, 7e-9, None)
    assert np.array_equal(direct, sphere)
    cone = samples.tip_image(hm, x, 0.0, 7e-9, "cone", math.radians(20))
    assert np.all(cone >= sphere)
    far = np.abs(np.abs(x) - 0.75e-6) > 40e-9  # away from the walls
    assert np.array_equal(cone[far], sphere[far])
    assert np.max(cone - sphere) > 10e-9  # the flank widens the image at the walls


def test_sloped_sidewalls_image_as_a_cone_of_that_angle():
    """Dilation is associative: a vertical-walled grating seen by a sharp cone of
    half-angle a images as walls sloped by a (from the same top corner) seen by a
    point. At a = 45 deg the sloped wall spans whole pixels, so both are exact."""
    a, H = math.radians(45.0), 82.5e-9
    kw = {"half_x_m": 1e-6, "half_y_m": 1e-6, "pixel_m": 0.5e-9}
    vertical = samples.grating(**kw)
    x = vertical.x_m()
    x_top = x[(x > 0) & (vertical.heights_m[0] > 0)].max()
    sloped = samples.grating(duty=2 * (x_top + H / 2 * math.tan(a)) / 3e-6, sidewall_rad=a,
                             **kw)
    xs = np.linspace(x_top - 20e-9, x_top + H + 20e-9, 241)
    cone = samples.tip_image(vertical, xs, 0.0, 0.0, "cone", a)
    wall = samples.tip_image(sloped, xs, 0.0, 0.0, "sphere")
    # the heights are stored as float32 in [0, 1]: rounded by at most H 2^-24
    np.testing.assert_allclose(cone, wall, rtol=0, atol=H * 2.0**-24)
    assert cone.max() == pytest.approx(H) and cone.min() == 0.0


def test_trapezoid_profile():
    """Walls a from the vertical fall at cot(a) per metre between the corners, the
    mid-height width is duty * pitch, rounded corners stay tangent (no step), and
    nonsense is refused."""
    a, r = math.radians(15.0), 10e-9
    hm = samples.grating(sidewall_rad=a, edge_radius_m=r, half_x_m=1e-6, half_y_m=1e-6,
                         pixel_m=0.5e-9)
    x, h = hm.x_m(), hm.heights_m[0]
    mid = (h > 0.3 * 82.5e-9) & (h < 0.7 * 82.5e-9) & (x > 0)
    slope = np.polyfit(x[mid], h[mid], 1)[0]
    assert slope == pytest.approx(-1 / math.tan(a), rel=1e-9)
    x_half = np.interp(-82.5e-9 / 2, -h[x > 0], x[x > 0])
    assert x_half == pytest.approx(0.75e-6, abs=1e-12)
    assert np.max(np.abs(np.diff(h))) <= 0.5e-9 / math.tan(a) * (1 + 1e-9)
    with pytest.raises(ValueError, match="sidewall_rad"):
        samples.grating(sidewall_rad=math.radians(95))
    with pytest.raises(ValueError, match="walls 89 deg"):
        samples.grating(sidewall_rad=math.radians(89))
    with pytest.raises(ValueError, match="edges rounded by 1e-06 m do not fit"):
        samples.grating(edge_radius_m=1e-6)


def test_tip_parameters_are_checked(plant_cls):
    with pytest.raises(ValueError, match="tip_shape"):
        plant_cls(probe={"tip_shape": "pyramid"})
    with pytest.raises(ValueError, match="cone_half_angle"):
        plant_cls(probe={"cone_half_angle": 1.6})
