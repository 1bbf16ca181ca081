"""The imaged surface is the tip-dilated one (the apex sphere; the cone: test_tip)."""

import math

import numpy as np
import pytest

from afmsim import samples, step

R = 7e-9
H = 20e-9  # a step higher than the tip radius: the image drops at x_edge - R


def surface_at(plant, x):
    """Surface under the tip when the tip is over sample coordinate x. The scanner
    moves the sample, so the tip sits over the sample point minus the scanner's x."""
    plant.reset(9.0e-6, -x, 0.0)
    return plant.step(9.0e-6, -x, 0.0).surface_height_m - 9.0e-6


@pytest.fixture(scope="module")
def edge_plant():
    from afmsim import Plant

    return Plant(sample=step(H, edge_x_m=0.0, half_x_m=100e-9, pixel_m=1e-9),
                 probe={"tip_shape": "sphere"})


def test_step_edge_is_dilated_by_the_sphere(edge_plant):
    """A vertical step edge at x_e scanned by a sphere of radius R images as
    h - R + sqrt(R^2 - (x - x_e)^2) for x_e - R < x < x_e, h beyond, 0 before."""
    hm = edge_plant.sample
    xe = hm.x_m()[np.argmax(hm.heights_m[0] > 0)]  # the step's top corner
    for x in np.linspace(xe - R + 1.5e-9, xe + 3e-9, 25):
        expected = H if x >= xe else H - R + math.sqrt(R * R - (x - xe) ** 2)
        assert abs(surface_at(edge_plant, x) - expected) < 1e-15
    # well before the edge (beyond the one-pixel flank): the flat bottom
    for x in (xe - 12e-9, xe - 10e-9, xe - 9e-9):
        assert abs(surface_at(edge_plant, x)) < 1e-15


def test_dilation_matches_brute_force_on_a_rough_surface():
    """Against max over grid vertices of s(x + u) - tip(u): the exact lookup is never
    below it (it also sees edges and faces) and within one pixel slope of it."""
    from afmsim import Plant

    rng = np.random.default_rng(1)
    n = 81
    heights = np.cumsum(rng.normal(0, 0.4e-9, (n, n)), axis=1)
    hm = samples.HeightMap(heights, 40e-9, 40e-9)
    plant = Plant(sample=hm, probe={"tip_shape": "sphere"})
    xs = np.linspace(-20e-9, 20e-9, 17)
    brute = samples.dilate(hm, R, xs)
    exact = np.array([surface_at(plant, x) for x in xs])
    assert np.all(exact >= brute - 1e-15)
    assert np.max(exact - brute) < 1e-9
