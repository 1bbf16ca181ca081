"""How a scan's images are shown, as a microscopist reads them: one place for the
recording, the figures and the report.

Each channel has a palette, a display unit and a way to range it: heights are levelled
on their lowest level (a least-squares plane through its pixels) and shown relative to
it, the amplitude error symmetric about 0, the phase in degrees, forces from 0.
Ranges come from the pixels scanned (percentiles, so that one spike does not flatten
the rest; peak channels use their maximum: a peak is what they show). Images are
lines x pixels with row 0 at -y; unscanned pixels are NaN (no data).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Style:
    """A channel's look: its title, matplotlib colour map, display unit and the scale
    from SI to it, and its range: "height" (levelled, from its lowest level),
    "symmetric" (about 0), "span" (its own low to high) or "peak" (0 to its maximum)."""

    title: str
    cmap: str
    unit: str
    scale: float
    ranging: str


#: the styles of a scan's channels, by the scan's image names (afmsim.scan.IMAGES)
STYLES = {
    "height_sensor_m": Style("height (z sensor)", "afmhot", "nm", 1e9, "height"),
    "height_command_m": Style("height (z command)", "afmhot", "nm", 1e9, "height"),
    "true_height_m": Style("true height (tip-dilated)", "afmhot", "nm", 1e9, "height"),
    "error_m": Style("amplitude error", "RdBu_r", "nm", 1e9, "symmetric"),
    "amplitude_m": Style("amplitude", "gray", "nm", 1e9, "span"),
    "phase_rad": Style("phase", "twilight_shifted", "deg", 180 / np.pi, "span"),
    "mean_force_n": Style("mean force (true)", "inferno", "nN", 1e9, "peak"),
    "peak_force_n": Style("peak force (true, largest in the pixel)", "inferno", "nN", 1e9,
                          "peak"),
    "peak_indentation_m": Style("peak indentation (largest in the pixel)", "inferno", "nm",
                                1e9, "peak"),
}


def _plane(img: np.ndarray, use: np.ndarray) -> np.ndarray:
    """The least-squares plane through img's pixels where use (a straight line along x
    while they lie in one row), over the whole image."""
    rows, cols = np.nonzero(use)
    terms = [np.ones(rows.size), cols.astype(float)]
    tilt_y = np.unique(rows).size > 1
    if tilt_y:
        terms.append(rows.astype(float))
    coef, *_ = np.linalg.lstsq(np.stack(terms, axis=1), img[use], rcond=None)
    plane = coef[0] + coef[1] * np.arange(img.shape[1])[None, :] + np.zeros(img.shape)
    if tilt_y:
        plane = plane + coef[2] * np.arange(img.shape[0])[:, None]
    return plane


LOWEST_SHARE = 20  # percent of the pixels taken as the lowest level


def level(img: np.ndarray) -> np.ndarray:
    """img levelled on its lowest level: less the least-squares plane through its lowest
    LOWEST_SHARE % of pixels, found again after a first levelling (a plane through all
    pixels would tilt a sample whose one half is raised); NaNs stay NaN."""
    img = np.asarray(img, dtype=float)
    ok = np.isfinite(img)
    if ok.sum() < 3:
        return img - (np.nanmin(img) if ok.any() else 0.0)
    v = img
    for _ in range(2):
        low = ok & (v <= np.percentile(v[ok], LOWEST_SHARE))
        if low.sum() < 3:
            break
        v = img - _plane(img, low)
    return v


def shown(name: str, img: np.ndarray) -> tuple[np.ndarray, float, float]:
    """A channel's image as shown: in its display unit, levelled and relative to its
    lowest level where a height, and its colour range (lo, hi) in that unit."""
    st = STYLES[name]
    v = np.asarray(img, dtype=float)
    if st.ranging == "height":
        v = level(v)
    v = v * st.scale
    ok = v[np.isfinite(v)]
    if ok.size == 0:
        return v, 0.0, 1.0
    if st.ranging == "height":
        v = v - np.percentile(ok, 0.5)
        ok = v[np.isfinite(v)]
        lo, hi = 0.0, float(np.percentile(ok, 99.5))
    elif st.ranging == "symmetric":
        lo = -(hi := float(np.percentile(np.abs(ok), 99.5)))
    elif st.ranging == "peak":
        lo, hi = 0.0, float(np.max(ok))
    else:
        lo, hi = (float(p) for p in np.percentile(ok, (0.5, 99.5)))
    if not hi > lo:  # a flat channel: a range about its value
        lo, hi = lo - 0.5, hi + 0.5
    return v, lo, hi


def colours(cmap: str, v: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """RGBA bytes of v through the colour map over [lo, hi]; NaN (no data) transparent."""
    from matplotlib import colormaps

    lut = (colormaps[cmap].resampled(256)(np.arange(256)) * 255).astype(np.uint8)
    ok = np.isfinite(v)
    k = np.clip(((np.where(ok, v, lo) - lo) / (hi - lo) * 255).round(), 0, 255).astype(int)
    rgba = lut[k]
    rgba[~ok] = 0
    return rgba


def nice_length(span: float) -> float:
    """A round length (1, 2 or 5 times a power of ten) near a fifth of span."""
    target = span / 5
    p = 10 ** np.floor(np.log10(target))
    return float(max((m * p for m in (1, 2, 5) if m * p <= target), default=p))
