"""Samples: height maps that become the model's heightfield.

A :class:`HeightMap` is a grid of heights in metres over a rectangle centred on
the sample holder; row 0 is at -y, column 0 at -x (MuJoCo's heightfield order).
"""

from __future__ import annotations

import errno
import math
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class HeightMap:
    """Sample topography.

    heights_m: (nrow, ncol) heights in metres, >= 0 (the lowest point is 0).
    half_x_m, half_y_m: half extents of the grid in x and y, metres.
    name: a short label for reports.
    """

    heights_m: np.ndarray
    half_x_m: float
    half_y_m: float
    name: str = "sample"

    def __post_init__(self) -> None:
        h = np.asarray(self.heights_m, dtype=float)
        if h.ndim != 2 or h.shape[0] < 2 or h.shape[1] < 2:
            raise ValueError(f"heights_m must be a 2-D grid of at least 2 x 2, got shape {h.shape}")
        if not np.all(np.isfinite(h)):
            raise ValueError("heights_m contains NaN or infinite values")
        if not (self.half_x_m > 0 and self.half_y_m > 0):
            raise ValueError(
                f"half extents must be > 0 m, got {self.half_x_m!r} x {self.half_y_m!r}"
            )
        object.__setattr__(self, "heights_m", h - h.min())

    @property
    def pixel_x_m(self) -> float:
        return 2 * self.half_x_m / (self.heights_m.shape[1] - 1)

    @property
    def pixel_y_m(self) -> float:
        return 2 * self.half_y_m / (self.heights_m.shape[0] - 1)

    @property
    def elevation_m(self) -> float:
        """Largest height, metres (MuJoCo's hfield size[2])."""
        return float(self.heights_m.max())

    def x_m(self) -> np.ndarray:
        return np.linspace(-self.half_x_m, self.half_x_m, self.heights_m.shape[1])

    def y_m(self) -> np.ndarray:
        return np.linspace(-self.half_y_m, self.half_y_m, self.heights_m.shape[0])

    def normalized(self) -> np.ndarray:
        """Heights scaled to [0, 1] by the elevation, float32 (MuJoCo's storage)."""
        e = self.elevation_m
        if e == 0.0:
            return np.zeros(self.heights_m.shape, dtype=np.float32)
        return (self.heights_m / e).astype(np.float32)


def line_profile(v_m: np.ndarray, height_m: float, half_width_m: float, sidewall_rad: float,
                 edge_radius_m: float) -> np.ndarray:
    """Height (m) of a raised line at distance v_m (>= 0) from its centre: a trapezoid
    whose half-width at mid-height is half_width_m, walls sidewall_rad from the
    vertical, and every corner (convex at the top, concave at the foot) rounded by an
    arc of radius edge_radius_m tangent to both sides."""
    v = np.abs(np.asarray(v_m, dtype=float))
    h, t = height_m, math.tan(sidewall_rad)
    top, foot = half_width_m - 0.5 * h * t, half_width_m + 0.5 * h * t  # the corners
    # the wall, as a height: h at top, 0 at foot (vertical walls: a step at half_width_m)
    if sidewall_rad > 0:
        z = np.clip((foot - v) / t, 0.0, h)
    else:
        z = np.where(v < half_width_m, h, 0.0)
    r = edge_radius_m
    if r > 0:
        turn = 0.5 * math.pi - sidewall_rad         # the wall's angle from the horizontal
        d = r * math.tan(0.5 * turn)                # corner to tangent point, along each side
        s = math.sin(sidewall_rad)
        # top: centre (top - d, h - r), from the flat's tangent point to the wall's
        a = (v >= top - d) & (v <= top + d * s)
        z = np.where(a, h - r + np.sqrt(np.clip(r * r - (v - (top - d)) ** 2, 0, None)), z)
        # foot: centre (foot + d, r), from the wall's tangent point to the floor's
        b = (v >= foot - d * s) & (v <= foot + d)
        z = np.where(b, r - np.sqrt(np.clip(r * r - (v - (foot + d)) ** 2, 0, None)), z)
    return z


#: grating()'s heightfield: pixel and half width (m)
GRATING_PIXEL_M, GRATING_HALF_M = 2e-9, 6e-6
#: rotated_grating()'s: coarser, on a smaller field (the rotated lines vary along y too)
ROTATED_PIXEL_M, ROTATED_HALF_M = 10e-9, 4e-6


def grating(
    pitch_m: float = 3.0e-6,
    step_height_m: float = 82.5e-9,
    duty: float = 0.5,
    angle_rad: float = 0.0,
    half_x_m: float = GRATING_HALF_M,
    half_y_m: float = GRATING_HALF_M,
    pixel_m: float = GRATING_PIXEL_M,
    sidewall_rad: float = 0.0,
    edge_radius_m: float = 0.0,
) -> HeightMap:
    """Calibration grating: raised lines, `duty` of each pitch wide at mid-height.

    A raised line is centred on x = 0 (for angle 0). With sidewall_rad = 0 and
    edge_radius_m = 0 the profile is rectangular, its edges at +-duty * pitch / 2;
    otherwise it is a trapezoid with walls sidewall_rad from the vertical and corners
    rounded by edge_radius_m (:func:`line_profile`). With angle 0 the profile does not
    depend on y and the grid has only two rows.
    """
    if not pitch_m > 0:
        raise ValueError(f"pitch_m must be > 0, got {pitch_m!r}")
    if not step_height_m >= 0:
        raise ValueError(f"step_height_m must be >= 0, got {step_height_m!r}")
    if not 0 < duty < 1:
        raise ValueError(f"duty must be in (0, 1), got {duty!r}")
    if not pixel_m > 0:
        raise ValueError(f"pixel_m must be > 0, got {pixel_m!r}")
    if not 0 <= sidewall_rad < 0.5 * math.pi:
        raise ValueError(f"sidewall_rad={sidewall_rad!r} must be in [0, pi/2) (from the "
                         "vertical)")
    run = step_height_m * math.tan(sidewall_rad)  # the wall's horizontal extent
    narrow = min(duty, 1 - duty) * pitch_m
    if run >= narrow:
        raise ValueError(f"walls {math.degrees(sidewall_rad):g} deg from the vertical run "
                         f"{run:g} m, more than the narrower of line and gap ({narrow:g} m)")
    if not edge_radius_m >= 0:
        raise ValueError(f"edge_radius_m must be >= 0, got {edge_radius_m!r}")
    if edge_radius_m > 0:
        turn = 0.5 * math.pi - sidewall_rad
        d = edge_radius_m * math.tan(0.5 * turn)
        wall = step_height_m / math.cos(sidewall_rad)
        if 2 * d > wall or 2 * d > narrow - run:
            raise ValueError(f"edges rounded by {edge_radius_m:g} m do not fit: their arcs need "
                             f"{2 * d:g} m of each wall ({wall:g} m) and of each flat "
                             f"({narrow - run:g} m)")
    ncol = int(round(2 * half_x_m / pixel_m)) + 1
    x = np.linspace(-half_x_m, half_x_m, ncol)
    if angle_rad == 0.0:
        y = np.array([-half_y_m, half_y_m])
    else:
        nrow = int(round(2 * half_y_m / pixel_m)) + 1
        y = np.linspace(-half_y_m, half_y_m, nrow)
    xx, yy = np.meshgrid(x, y)
    u = xx * np.cos(angle_rad) + yy * np.sin(angle_rad)
    name = f"grating {pitch_m * 1e6:g} um"
    if sidewall_rad == 0.0 and edge_radius_m == 0.0:
        phase = np.mod(u / pitch_m + duty / 2, 1.0)
        h = np.where(phase < duty, step_height_m, 0.0)
        return HeightMap(h, half_x_m, half_y_m, name=name)
    v = np.abs(np.mod(u / pitch_m + 0.5, 1.0) - 0.5) * pitch_m  # from the nearest line centre
    h = line_profile(v, step_height_m, 0.5 * duty * pitch_m, sidewall_rad, edge_radius_m)
    if sidewall_rad > 0:
        name += f", walls {math.degrees(sidewall_rad):g} deg"
    if edge_radius_m > 0:
        name += f", edges r {edge_radius_m * 1e9:g} nm"
    return HeightMap(h, half_x_m, half_y_m, name=name)


def rotated_grating(angle_rad: float = math.pi / 4, **kw) -> HeightMap:
    """grating(**kw) rotated by angle_rad (default 45 deg: the images' sample) on a
    heightfield of ROTATED_HALF_M half width and ROTATED_PIXEL_M pixels."""
    return grating(angle_rad=angle_rad, half_x_m=ROTATED_HALF_M, half_y_m=ROTATED_HALF_M,
                   pixel_m=ROTATED_PIXEL_M, **kw)


def flat(half_x_m: float = 6e-6, half_y_m: float = 6e-6) -> HeightMap:
    """A flat sample."""
    return HeightMap(np.zeros((2, 2)), half_x_m, half_y_m, name="flat")


def step(
    height_m: float, edge_x_m: float = 0.0, half_x_m: float = 1e-6, pixel_m: float = 1e-9
) -> HeightMap:
    """A single step edge along y: 0 for x < edge_x_m, height_m above it."""
    ncol = int(round(2 * half_x_m / pixel_m)) + 1
    x = np.linspace(-half_x_m, half_x_m, ncol)
    h = np.where(x >= edge_x_m, height_m, 0.0)
    return HeightMap(np.vstack([h, h]), half_x_m, half_x_m, name="step")


def sinusoid(amplitude_m: float = 20e-9, period_m: float = 1e-6, angle_rad: float = 0.0,
             half_x_m: float = 3e-6, half_y_m: float = 3e-6, pixel_m: float = 5e-9) -> HeightMap:
    """A sinusoidal surface a (1 + sin(2 pi u / period)), u along angle_rad."""
    if not (period_m > 0 and amplitude_m >= 0 and pixel_m > 0):
        raise ValueError("period_m and pixel_m must be > 0 and amplitude_m >= 0")
    ncol = int(round(2 * half_x_m / pixel_m)) + 1
    x = np.linspace(-half_x_m, half_x_m, ncol)
    y = (np.array([-half_y_m, half_y_m]) if angle_rad == 0.0 else
         np.linspace(-half_y_m, half_y_m, int(round(2 * half_y_m / pixel_m)) + 1))
    xx, yy = np.meshgrid(x, y)
    u = xx * np.cos(angle_rad) + yy * np.sin(angle_rad)
    return HeightMap(amplitude_m * (1 + np.sin(2 * np.pi * u / period_m)), half_x_m, half_y_m,
                     name="sinusoid")


def rough(rms_m: float = 5e-9, correlation_m: float = 100e-9, seed: int = 0,
          half_x_m: float = 2e-6, half_y_m: float = 0.5e-6, pixel_m: float = 5e-9) -> HeightMap:
    """A random rough surface: Gaussian heights of RMS rms_m with a Gaussian
    autocorrelation of length correlation_m (m), white noise filtered in Fourier space,
    drawn from seed (the same seed, the same surface)."""
    if not (rms_m >= 0 and correlation_m > 0 and pixel_m > 0):
        raise ValueError(f"rms_m={rms_m!r} must be >= 0, correlation_m={correlation_m!r} and "
                         f"pixel_m={pixel_m!r} > 0")
    ncol = int(round(2 * half_x_m / pixel_m)) + 1
    nrow = int(round(2 * half_y_m / pixel_m)) + 1
    white = np.random.default_rng(seed).standard_normal((nrow, ncol))
    kx = np.fft.fftfreq(ncol, pixel_m)
    ky = np.fft.fftfreq(nrow, pixel_m)
    # the Gaussian autocorrelation exp(-r^2 / l^2) has the spectrum exp(-(pi l k)^2)
    gain = np.exp(-0.5 * (np.pi * correlation_m) ** 2 * (kx[None, :] ** 2 + ky[:, None] ** 2))
    h = np.fft.ifft2(np.fft.fft2(white) * gain).real
    h = h - h.mean()
    sd = float(np.sqrt(np.mean(h * h)))
    return HeightMap(h * (rms_m / sd if sd > 0 else 0.0), half_x_m, half_y_m,
                     name=f"rough {rms_m * 1e9:g} nm rms, l {correlation_m * 1e9:g} nm")


def bars(heights_m: tuple[float, ...] = (20e-9, 50e-9, 100e-9), width_m: float = 0.5e-6,
         half_x_m: float = 2e-6, pixel_m: float = 2e-9) -> HeightMap:
    """Raised bars of the given heights (m) along x, each width_m wide and width_m
    apart, the row centred on x = 0: steps of several heights up and down."""
    if not (heights_m and all(h >= 0 for h in heights_m) and width_m > 0):
        raise ValueError(f"heights_m={heights_m!r} must be >= 0 and width_m={width_m!r} > 0")
    if (2 * len(heights_m) - 1) * width_m > 2 * half_x_m:
        raise ValueError(f"{len(heights_m)} bars of {width_m:g} m do not fit in "
                         f"{2 * half_x_m:g} m")
    ncol = int(round(2 * half_x_m / pixel_m)) + 1
    x = np.linspace(-half_x_m, half_x_m, ncol)
    start = -(2 * len(heights_m) - 1) * width_m / 2
    h = np.zeros(ncol)
    for i, hi in enumerate(heights_m):
        lo = start + 2 * i * width_m
        h[(x >= lo) & (x < lo + width_m)] = hi
    return HeightMap(np.vstack([h, h]), half_x_m, half_x_m,
                     name="bars " + ", ".join(f"{v * 1e9:g}" for v in heights_m) + " nm")


#: the largest height map load_height_map reads by default (pixels): 5000 x 5000, 100 MB as
#: MuJoCo's float32 heightfield; larger maps need max_pixels raised on purpose
MAX_PIXELS = 25_000_000


#: how the loader's messages name its parameters (the command line passes its flags)
PARAMETER_NAMES = {"pixel_m": "pixel_m", "height_scale_m": "height_scale_m",
                   "max_pixels": "max_pixels"}


def load_height_map(path: str | Path, pixel_m: float, height_scale_m: float | None = None,
                    max_pixels: int = MAX_PIXELS, channel: str | int = 0,
                    names: dict[str, str] | None = None) -> HeightMap:
    """A user's height map: .npy of real heights in metres (not booleans), a float32 or
    float64 TIFF of heights in metres (times height_scale_m where given), a 16-bit grey PNG or TIFF
    whose counts times height_scale_m (m per count) are the heights, or a channel of a
    Gwyddion .gwy file (by title or index; heights in m, its own pixel size). 8-bit and
    colour images are refused. Pixel size pixel_m (m, .npy and images); the map is centred
    on the sample holder, row 0 at -y. Maps of more than max_pixels pixels are refused
    before they are decoded. names: what the messages call the parameters."""
    name = PARAMETER_NAMES | (names or {})
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(errno.ENOENT, "height map not found", str(path))
    if not (math.isfinite(pixel_m) and pixel_m > 0):
        raise ValueError(f"{name['pixel_m']} {pixel_m!r} m must be > 0")
    if height_scale_m is not None and not (math.isfinite(height_scale_m)
                                           and height_scale_m > 0):
        raise ValueError(f"{name['height_scale_m']} {height_scale_m!r} must be > 0 "
                         "(m per count)")
    suffix = path.suffix.lower()
    pixel_y_m = pixel_m
    try:
        if suffix == ".gwy":
            from afmsim import gwy

            h, pixel_m, pixel_y_m, unit = gwy.read_channel(path, channel)
            if unit != "m":
                raise ValueError(f"channel {channel!r} is in {unit!r}, not heights in m")
            _check_shape(h.shape, max_pixels, name)
        elif suffix == ".npy":
            h = _read_npy(path, max_pixels, name)
        elif suffix in (".png", ".tif", ".tiff"):
            h, counts = _read_image(path, max_pixels, name)
            if counts and height_scale_m is None:
                raise ValueError(f"its pixels are counts: give {name['height_scale_m']} "
                                 "(m per count)")
            h = h * height_scale_m if height_scale_m is not None else h
        else:
            raise ValueError("unknown height map format (use .npy, .png, .tif or .gwy)")
    except (OSError, ValueError, EOFError, SyntaxError, struct.error) as e:
        raise ValueError(f"cannot read height map {path}: {e}") from None
    h = np.flipud(h) if suffix in (".png", ".tif", ".tiff") else h  # row 0 at +y there
    ny, nx = h.shape
    try:
        return HeightMap(h, (nx - 1) * pixel_m / 2, (ny - 1) * pixel_y_m / 2, name=path.stem)
    except ValueError as e:
        raise ValueError(f"height map {path}: {e}") from None


def _check_shape(shape: tuple, max_pixels: int, name: dict[str, str]) -> None:
    if len(shape) != 2:
        raise ValueError(f"a height map is 2-D, this one has shape {shape}")
    if shape[0] < 2 or shape[1] < 2:
        raise ValueError(f"a height map needs at least 2 x 2 pixels, got {shape}")
    if shape[0] * shape[1] > max_pixels:
        raise ValueError(f"{shape[1]} x {shape[0]} pixels exceed the limit of {max_pixels} "
                         f"(raise it with {name['max_pixels']})")


def _read_npy(path: Path, max_pixels: int, name: dict[str, str]) -> np.ndarray:
    """A .npy of real numbers, its header checked before the data are read."""
    with open(path, "rb") as f:
        try:
            version = np.lib.format.read_magic(f)
            read = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                    else np.lib.format.read_array_header_2_0)
            shape, _, dtype = read(f)
        except ValueError as e:
            raise ValueError(f"not a .npy file ({e})") from None
        if dtype.hasobject:
            raise ValueError("the .npy holds Python objects, not numbers")
        if dtype.kind == "b":
            raise ValueError("the .npy holds booleans (a mask?), not heights in m")
        if dtype.kind not in "iuf":
            raise ValueError(f"heights must be real numbers, the .npy holds {dtype}")
        _check_shape(tuple(shape), max_pixels, name)
    h = np.load(path, allow_pickle=False)
    return h.astype(float)


#: image modes read as heights: float (m) and integer counts (m per count given)
_FLOAT_MODES, _COUNT_MODES = ("F",), ("I;16", "I;16B", "I;16L", "I")


def _read_image(path: Path, max_pixels: int, name: dict[str, str]) -> tuple[np.ndarray, bool]:
    """The pixels as floats, and whether they are counts (16-bit) rather than metres."""
    from PIL import Image

    # PIL's own guard against decompression bombs is replaced by max_pixels, checked
    # from the header before any pixel is decoded
    guard = Image.MAX_IMAGE_PIXELS
    Image.MAX_IMAGE_PIXELS = None
    try:
        try:
            im = Image.open(path)  # reads the header only
        except Image.UnidentifiedImageError:
            if path.suffix.lower() not in (".tif", ".tiff"):
                raise
            return _read_float64_tiff(path, max_pixels, name), False
        with im:
            _check_shape((im.size[1], im.size[0]), max_pixels, name)
            if im.mode not in _FLOAT_MODES + _COUNT_MODES:
                raise ValueError(f"an image of mode {im.mode} holds no heights: give 16-bit "
                                 f"grey counts (with {name['height_scale_m']}) or a float32 "
                                 "or float64 TIFF of heights in m")
            return np.asarray(im, dtype=float), im.mode in _COUNT_MODES
    finally:
        Image.MAX_IMAGE_PIXELS = guard


def _tiff_tags(f, order: str) -> dict[int, tuple]:
    """The SHORT and LONG tags of a TIFF's first directory (those a strip layout uses)."""
    f.seek(struct.unpack(order + "I", f.read(4))[0])
    (n,) = struct.unpack(order + "H", f.read(2))
    tags = {}
    for _ in range(n):
        tag, kind, count, value = struct.unpack(order + "HHI4s", f.read(12))
        if kind not in (3, 4) or count > 1_000_000:
            continue
        item = "H" if kind == 3 else "I"
        size = struct.calcsize(item) * count
        if size > 4:  # the values lie elsewhere; the field holds their offset
            here = f.tell()
            f.seek(struct.unpack(order + "I", value)[0])
            value = f.read(size)
            f.seek(here)
        tags[tag] = struct.unpack(order + item * count, value[:size])
    return tags


def _read_float64_tiff(path: Path, max_pixels: int, name: dict[str, str]) -> np.ndarray:
    """An uncompressed grey float64 TIFF in strips (PIL reads float32 ones only), its
    size checked before its pixels are read."""
    with open(path, "rb") as f:
        order = {b"II": "<", b"MM": ">"}.get(f.read(2))
        if order is None or struct.unpack(order + "H", f.read(2))[0] != 42:
            raise ValueError("not a TIFF file")
        try:
            tags = _tiff_tags(f, order)
        except struct.error:
            raise ValueError("the TIFF ends inside its directory") from None
        one = {t: tags.get(t, (d,))[0] for t, d in ((256, None), (257, None), (258, 1),
                                                     (259, 1), (277, 1), (339, 1))}
        if (one[258], one[339], one[277], one[259]) != (64, 3, 1, 1) or None in one.values():
            raise ValueError("not an image PIL reads nor an uncompressed grey float64 TIFF")
        if 273 not in tags or 279 not in tags:
            raise ValueError("a float64 TIFF in tiles, not strips")
        width, height = one[256], one[257]
        _check_shape((height, width), max_pixels, name)
        need, data = width * height * 8, bytearray()
        for offset, count in zip(tags[273], tags[279], strict=False):
            f.seek(offset)
            data += f.read(min(count, need - len(data)))
        if len(data) < need:
            raise ValueError(f"its strips hold {len(data)} bytes of the {need} its size needs")
    return np.frombuffer(bytes(data), dtype=order + "f8").reshape(height, width).astype(float)


def write_mujoco_bin(hm: HeightMap, path: str | Path) -> None:
    """Write MuJoCo's binary heightfield format: int32 nrow, int32 ncol, float32 data."""
    data = hm.normalized()
    with open(path, "wb") as f:
        f.write(struct.pack("<ii", data.shape[0], data.shape[1]))
        f.write(data.astype("<f4").tobytes())


def dilate(hm: HeightMap, tip_radius_m: float, x_m: np.ndarray, y_m: float = 0.0) -> np.ndarray:
    """Reference tip dilation along a line, by brute force over the grid vertices.

    image(x) = max_u [s(x + u) - tip(u)], tip(u) = R - sqrt(R^2 - |u|^2)
    (Villarrubia 1997). Vertices only: a check for the plugin's exact version on
    surfaces whose steps are sharper than the tip.
    """
    gx, gy = np.meshgrid(hm.x_m(), hm.y_m())
    out = np.empty(len(x_m))
    r2 = tip_radius_m**2
    for i, x in enumerate(np.asarray(x_m, dtype=float)):
        rho2 = (gx - x) ** 2 + (gy - y_m) ** 2
        mask = rho2 <= r2
        out[i] = np.max(hm.heights_m[mask] + np.sqrt(r2 - rho2[mask])) - tip_radius_m
    return out


def tip_image(hm: HeightMap, x_m: np.ndarray, y_m: np.ndarray | float, tip_radius_m: float,
              tip_shape: str, cone_half_angle_rad: float | None = None) -> np.ndarray:
    """The sample as the tip images it (m), by the probe plugin's exact computation:
    image(x) = max_u [s(x + u) - tip(u)] for the apex sphere (tip_shape 'sphere') or the
    sphere-capped cone ('cone', of cone_half_angle_rad), over the map's triangulated
    surface (float32 heights, as MuJoCo stores them). The tip's values are the caller's
    (Plant.probe_constants, Plant.layout): no default stands in for the model's."""
    from afmsim import _native

    if tip_shape not in ("sphere", "cone"):
        raise ValueError(f"tip_shape={tip_shape!r} is not one of sphere, cone")
    if tip_shape == "cone" and not (cone_half_angle_rad is not None
                                    and 0 < cone_half_angle_rad < 0.5 * math.pi):
        raise ValueError(f"cone_half_angle_rad={cone_half_angle_rad!r} must be in (0, pi/2)")
    return _native.dilated_heights(hm.normalized(), hm.half_x_m, hm.half_y_m,
                                   max(hm.elevation_m, 1e-12), x_m, y_m, tip_radius_m,
                                   cone_half_angle_rad if tip_shape == "cone" else None)
