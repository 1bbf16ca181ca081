"""Gwyddion files (.gwy, Gwyddion's native format) through the gwyfile library.

A scan's images are written as one file, one channel per image (trace and retrace),
each with its physical size, offsets and SI units, the scan's parameters as the
channel's metadata (every value a string, typed as one: gwyfile would write a
one-character value as a character code, which reads back as a number and cannot be
saved again), its palette, its colour range where it has one (an error symmetric
about 0) and `realsquare` set (pixels drawn at their physical aspect: a 32 x 128 image
is not a 4:1 strip). Gwyddion shows row 0 at the top (the largest y), so rows are
stored from +y down; read_channel turns them back (row 0 at -y, afmsim's order).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class Channel:
    """One image: values (rows from -y to +y), its unit (SI symbol, e.g. 'm', 'N',
    'deg') and its title; palette: one of Gwyddion's gradients by name; symmetric: the
    colour range fixed to +-the largest |value| (an error about 0), else Gwyddion's
    full range; offset: what was subtracted from the values (heights made relative to
    their lowest level), said in the metadata."""

    title: str
    data: np.ndarray
    unit: str
    palette: str = "Gray"
    symmetric: bool = False
    offset: float = 0.0


def write(path: str | Path, channels: list[Channel], x_range_m: tuple[float, float],
          y_range_m: tuple[float, float], meta: Mapping[str, object] | None = None) -> Path:
    """Write the channels, all over the same rectangle [x0, x1] x [y0, y1] (m, the
    centres of the first and last pixels), to a .gwy file. Rows that are all NaN (lines
    not scanned yet: the last ones) are left out and the rectangle shrinks with them;
    other NaNs are written as the channel's mean and counted in the metadata."""
    from gwyfile.objects import GwyContainer, GwyDataField, GwySIUnit

    path = Path(path)
    c = GwyContainer()
    strmeta = {str(k): _text(v) for k, v in (meta or {}).items()}
    for i, ch in enumerate(channels):
        a = np.asarray(ch.data, dtype=float)
        if a.ndim != 2 or a.shape[1] < 1:
            raise ValueError(f"channel {ch.title!r}: a 2-D image is needed, got {a.shape}")
        rows = ~np.all(np.isnan(a), axis=1)
        a = a[rows]
        if a.shape[0] == 0:
            continue
        m = dict(strmeta)
        bad = np.isnan(a)
        if bad.any():
            m["afmsim: NaN pixels filled with the mean"] = str(int(bad.sum()))
            a = np.where(bad, np.nanmean(a), a)
        ny, nx = a.shape
        nlines = int(rows.size)
        dx = (x_range_m[1] - x_range_m[0]) / (nx - 1) if nx > 1 else 1e-9
        dy = (y_range_m[1] - y_range_m[0]) / (nlines - 1) if nlines > 1 else 0.0
        if not dy > 0:  # the same line again and again: square pixels
            dy = dx
            m["afmsim: rows"] = "the same line scanned again, one row per pass"
        # the scanned rows are the first ny of the nlines (from -y); Gwyddion's y axis
        # points down the image, so its y is afmsim's -y, from the top row's edge
        y_top = y_range_m[0] + (ny - 1) * dy
        field = GwyDataField(np.ascontiguousarray(a[::-1]), xreal=nx * dx, yreal=ny * dy,
                             xoff=x_range_m[0] - dx / 2, yoff=-(y_top + dy / 2),
                             si_unit_xy=GwySIUnit(unitstr="m"),
                             si_unit_z=GwySIUnit(unitstr=ch.unit))
        if ch.offset:
            m["afmsim: offset subtracted"] = f"{ch.offset:.9g} {ch.unit}"
        _channel_keys(c, i, field, ch, float(np.max(np.abs(a))))
        meta_c = GwyContainer()
        for k, v in m.items():
            meta_c[k] = v
            meta_c.typecodes[k] = "s"
        c[f"/{i}/meta"] = meta_c
    if not any(k.endswith("/data") for k in c.keys()):
        raise ValueError("no channel has a scanned row to write")
    tmp = path.with_name(path.name + ".part")
    c.tofile(str(tmp))
    tmp.replace(path)
    return path


def _channel_keys(c, i: int, field, ch: Channel, largest: float) -> None:
    """Channel i's data, title, palette, square pixels and colour range in container c,
    each with its type (so that a file read back saves again unchanged)."""
    c[f"/{i}/data"] = field
    keys = {f"/{i}/data/title": (ch.title, "s"), f"/{i}/base/palette": (ch.palette, "s"),
            f"/{i}/data/realsquare": (True, "b")}
    if ch.symmetric and largest > 0:  # range-type 1: GWY_LAYER_BASIC_RANGE_FIXED
        keys |= {f"/{i}/base/range-type": (1, "i"), f"/{i}/base/min": (-largest, "d"),
                 f"/{i}/base/max": (largest, "d")}
    for k, (v, code) in keys.items():
        c[k] = v
        c.typecodes[k] = code


def _text(v: object) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def channels(path: str | Path) -> list[str]:
    """Titles of the image channels of a .gwy file, in channel-number order."""
    c = _load(path)
    return [t for _, t in sorted(_titles(c))]


def read_channel(path: str | Path, channel: str | int = 0
                 ) -> tuple[np.ndarray, float, float, str]:
    """One channel of a .gwy file, by title or by its position in channels(): values
    (rows from -y to +y), pixel sizes along x and y (m) and the value unit."""
    c = _load(path)
    found = sorted(_titles(c))
    if not found:
        raise ValueError(f"{path}: no image channel in the file")
    if isinstance(channel, int) or (isinstance(channel, str) and channel.isdigit()):
        k = int(channel)
        if not 0 <= k < len(found):
            raise ValueError(f"{path}: channel {k} out of range: {len(found)} channels "
                             f"({', '.join(t for _, t in found)})")
        num = found[k][0]
    else:
        names = {t: n for n, t in found}
        if channel not in names:
            raise ValueError(f"{path}: no channel {channel!r}; it has "
                             f"{', '.join(t for _, t in found)}")
        num = names[channel]
    f = c[f"/{num}/data"]
    data = np.asarray(f.data, dtype=float)
    if data.ndim != 2:
        raise ValueError(f"{path}: channel {num} is not a 2-D image")
    ny, nx = data.shape
    unit = f.si_unit_z.unitstr if f.si_unit_z is not None else ""
    xy = f.si_unit_xy.unitstr if f.si_unit_xy is not None else "m"
    if xy not in ("m", ""):
        raise ValueError(f"{path}: lateral unit {xy!r}; afmsim reads metres")
    return data[::-1].copy(), float(f.xreal) / nx, float(f.yreal) / ny, unit


def _load(path: str | Path):
    import gwyfile

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"Gwyddion file not found: {path}")
    try:
        return gwyfile.load(str(path))
    except Exception as e:  # the library raises a variety of errors on bad bytes
        raise ValueError(f"{path}: not a readable Gwyddion file ({type(e).__name__}: {e})"
                         ) from None


def _titles(c) -> list[tuple[int, str]]:
    out = []
    for k in c.keys():
        if k.endswith("/data/title"):
            try:
                out.append((int(k[1:-len("/data/title")]), str(c[k])))
            except ValueError:
                continue
    return out
