"""rerun recordings of runs (the only module that imports rerun).

A scan recording holds the run's parameters, its servo-rate signals (sent in
columns per line on a ``sim_time`` timeline in integer nanoseconds and a ``tick``
sequence), the topography, error and force images as they build line by line
(fixed colour ranges in physical units), and the final metrics.
"""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path

import numpy as np


def _spawn_viewer(rec) -> bool:
    """Start a live viewer (the rerun executable installed beside this Python); on
    failure say why and go on with the file alone."""
    import os
    import shutil
    import sys

    here = str(Path(sys.executable).parent)
    if shutil.which("rerun") is None and Path(here, "rerun").is_file():
        os.environ["PATH"] = here + os.pathsep + os.environ.get("PATH", "")
    try:
        rec.spawn(connect=False)
    except Exception as e:  # no viewer executable, or it cannot start
        print(f"afmsim: warning: no live viewer ({e}); writing the recording only",
              file=sys.stderr)
        return False
    return True


#: unit suffixes of afmsim's names, and how a table shows them: (suffix, unit, scale)
_UNITS = (("_m_s", "m/s", 1.0), ("_n_m", "N/m", 1.0), ("_rad", "rad", 1.0), ("_hz", "Hz", 1.0),
          ("_s", "s", 1.0), ("_n", "nN", 1e9), ("_m", "nm", 1e9), ("_j", "J", 1.0))


def _value(key: str, v) -> tuple[str, str]:
    """(value text, unit) of one entry: numbers to 4 significant digits, in nm and nN
    where the name ends in _m or _n."""
    if isinstance(v, bool) or v is None:
        return str(v), ""
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        for suffix, unit, scale in _UNITS:
            if key.endswith(suffix):
                return f"{float(v) * scale:.4g}", unit
        return (f"{v:.4g}" if isinstance(v, float) else str(v)), ""
    if isinstance(v, (list, tuple)) and all(isinstance(x, (int, float)) for x in v):
        return ", ".join(f"{x:.4g}" for x in v), ""
    return str(v).replace("|", "/"), ""


def markdown_table(entries: dict, title: str = "") -> str:
    """A flat or nested dict as Markdown tables (one per nested group), values with units;
    empty and None entries (unset options) are left out."""
    flat, groups = [], []
    for k, v in entries.items():
        if isinstance(v, dict):
            groups.append((k, v))
        elif v not in (None, ""):
            flat.append((k, *_value(k, v)))
    out = [f"## {title}", ""] if title else []
    if flat:
        out += ["| name | value | unit |", "|---|---|---|"]
        out += [f"| {k} | {v} | {u} |" for k, v, u in flat]
        out.append("")
    for k, v in groups:
        out.append(markdown_table(v, k))
    return "\n".join(out)


def _open(path: Path, spawn: bool, parameters: dict | None = None):
    """A recording stream saved to path (and shown in a live viewer if spawn), with the
    run's parameters logged as a static text document."""
    import rerun as rr

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream("afmsim", make_default=False)
    try:
        if spawn and _spawn_viewer(rec):
            rec.set_sinks(rr.GrpcSink(), rr.FileSink(str(path)))  # the viewer and the file
        else:
            rec.save(str(path))
    except RuntimeError as e:
        raise _write_error(path, e) from None
    if parameters is not None:
        rec.log("run/parameters", rr.TextDocument(markdown_table(parameters),
                                                  media_type="text/markdown"), static=True)
    return rec


def _write_error(path: Path, e: RuntimeError) -> RuntimeError:
    """rerun's failure to write a recording (its words name no file), said with the path."""
    why = str(e).rpartition("Failed to write: ")[2]
    return RuntimeError(f"the recording could not be written to {path}: {why}")


def _close(rec, path: Path) -> None:
    """Finish a recording: what rerun still holds is written, or the path and why not said."""
    try:
        rec.disconnect()
    except RuntimeError as e:
        raise _write_error(path, e) from None


def display_name(name: str) -> tuple[str, float]:
    """The name and scale a signal is shown with: heights of the stage in um, other
    lengths in nm, forces in nN (afmsim's SI names end in _m and _n)."""
    if name in ("z_command_m", "stage_z_m"):
        return name[:-2] + "_um", 1e6
    if name.endswith("_m"):
        return name[:-2] + "_nm", 1e9
    if name.endswith("_n"):
        return name[:-2] + "_nN", 1e9
    return name, 1.0


MAX_DRAWN = 2048  # rows or columns of an image as drawn


def display_repeats(lines: int, pixels: int,
                    scan_size_m: tuple[float, float] | None) -> tuple[int, int]:
    """Rows drawn per line and columns per pixel that show a lines x pixels image of
    the scanned rectangle scan_size_m (along x, along y) at its aspect: the viewer's
    pixels are square, so their ratio is the line pitch over the pixel pitch, as the
    nearest fraction of denominator up to 8 (the image at most MAX_DRAWN rows tall or
    columns wide). Without an extent along y (the same line again), rows enough to make
    it at least half as tall as it is wide."""
    if scan_size_m is None or not scan_size_m[1] > 0:
        return max(1, pixels // (2 * lines)), 1
    ratio = Fraction((scan_size_m[1] / lines) / (scan_size_m[0] / pixels))
    f = ratio.limit_denominator(8)
    if f == 0:
        f = Fraction(1, 8)
    return (max(1, min(f.numerator, MAX_DRAWN // lines)),
            max(1, min(f.denominator, MAX_DRAWN // pixels)))


class ScanRecorder:
    """Writes one .rrd file for one scan; use as a context manager."""

    def __init__(self, path: str | Path, parameters: dict,
                 height_range_m: tuple[float, float] | float,
                 force_range_n: tuple[float, float], error_range_m: tuple[float, float],
                 spawn: bool = False, max_points: int = 2000,
                 scan_size_m: tuple[float, float] | None = None):
        """height_range_m: (lo, hi) in m, or a span in m placed at the first line's
        lowest point (the absolute height depends on where the engage ends).
        max_points: per-tick signals kept per line (decimated beyond).
        scan_size_m: the scanned rectangle (along x, along y), so that the images are
        drawn at its aspect; None, or 0 along y (the same line again), draws each line
        as rows enough to make the image at least half as tall as it is wide."""
        import rerun as rr

        self._rr = rr
        self.path = Path(path)
        self.rec = _open(self.path, spawn, parameters)
        self.ranges = {"height": height_range_m, "force": force_range_n, "error": error_range_m}
        self.rec.send_blueprint(scan_blueprint(self.ranges))
        self._tick = 0
        self.max_points = max(2, int(max_points))
        self.scan_size_m = scan_size_m

    def model3d(self, model) -> None:
        """The plant's geometry from the MjModel, in body frames (static)."""
        log_model(self.rec, model)

    def poses(self, model, data) -> None:
        """Body poses at the current time (after a line)."""
        log_poses(self.rec, model, data)

    def __enter__(self) -> ScanRecorder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def line(self, line: int, t0_s: float, dt_s: float, signals: dict[str, np.ndarray],
             images: dict[str, np.ndarray],
             burst: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        """Signals of one finished line (arrays of equal length, SI), the images so far,
        and optionally a burst of the raw deflection (times in s, values in m)."""
        rr = self._rr
        n = len(next(iter(signals.values())))
        if burst is not None:
            # the plant's clock also counts the engage: the burst ends with the line
            b_t = np.asarray(burst[0], dtype=float)
            b_t = b_t - b_t[-1] + t0_s + dt_s * (n - 1) if b_t.size else b_t
            bt = np.round(b_t * 1e9).astype(np.int64)
            self.rec.send_columns("signals/deflection_burst_nm",
                                  indexes=[rr.TimeColumn("sim_time",
                                                         duration=bt.astype("timedelta64[ns]"))],
                                  columns=rr.Scalars.columns(
                                      scalars=np.asarray(burst[1], float) * 1e9))
        # long lines are decimated to max_points per line (the images and the profile
        # files keep every tick); the last tick of each line is always kept
        step = max(1, -(-n // self.max_points))
        keep = np.unique(np.r_[np.arange(0, n, step), n - 1])
        t_ns = np.round((t0_s + dt_s * keep) * 1e9).astype(np.int64)
        ticks = self._tick + keep
        self._tick += n
        idx = [rr.TimeColumn("sim_time", duration=t_ns.astype("timedelta64[ns]")),
               rr.TimeColumn("tick", sequence=ticks)]
        for name, v in signals.items():
            shown, scale = display_name(name)
            self.rec.send_columns(f"signals/{shown}", indexes=idx,
                                  columns=rr.Scalars.columns(
                                      scalars=np.asarray(v, float)[keep] * scale))
        self.rec.set_time("sim_time", duration=np.timedelta64(int(t_ns[-1]), "ns"))
        self.rec.set_time("line", sequence=line)
        for name, key in (("height_m", "height"), ("mean_force_n", "force"),
                          ("error_m", "error")):
            img = np.asarray(images[name], dtype=np.float64)
            if not isinstance(self.ranges[key], tuple):
                low = float(np.nanmin(img))
                self.ranges[key] = (low, low + float(self.ranges[key]))
            lo, hi = self.ranges[key]
            img = np.where(np.isfinite(img), img - lo, 0.0).astype(np.float32)
            rows, cols = display_repeats(img.shape[0], img.shape[1], self.scan_size_m)
            img = np.repeat(np.repeat(img, rows, axis=0), cols, axis=1)
            self.rec.log(f"images/{name}", rr.DepthImage(img, meter=1.0,
                                                         depth_range=[0.0, hi - lo]))

    def profile(self, line: int, png: bytes) -> None:
        """A figure of one line against the scan position (PNG bytes), on the line
        timeline (at the line's end on sim_time, as its images)."""
        self.rec.log("profiles/line", self._rr.EncodedImage(contents=png,
                                                           media_type="image/png"))

    def metrics(self, summary: dict[str, float]) -> None:
        self.rec.log("run/metrics", self._rr.TextDocument(markdown_table(summary, "metrics"),
                                                          media_type="text/markdown"),
                     static=True)

    def close(self) -> None:
        _close(self.rec, self.path)


def record_curves(path: str | Path, title: str, f_hz: np.ndarray,
                  curves: dict[str, np.ndarray], images: dict[str, Path] | None = None,
                  parameters: dict | None = None, spawn: bool = False) -> Path:
    """A recording of frequency-domain curves (Bode magnitude and phase, R(w), S, T):
    each curve is a scalar series over a ``frequency_mHz`` sequence timeline; PNG
    figures of the run are attached as images."""
    import rerun as rr

    path = Path(path)
    rec = _open(path, spawn, parameters)
    idx = [rr.TimeColumn("frequency_mHz", sequence=np.round(np.asarray(f_hz) * 1e3)
                         .astype(np.int64))]
    for name, v in curves.items():
        rec.send_columns(f"{title}/{name}", indexes=idx,
                         columns=rr.Scalars.columns(scalars=np.asarray(v, float)))
    for name, png in (images or {}).items():
        rec.log(f"figures/{name}", rr.EncodedImage(path=str(png)), static=True)
    _close(rec, path)
    return path


class TrackRecorder:
    """One recording of the tracking experiments: per run, reference, position, command
    and error on the sim_time timeline (runs under tracking/<name>/)."""

    def __init__(self, path: str | Path, parameters: dict, spawn: bool = False):
        import rerun as rr

        self._rr = rr
        self.path = Path(path)
        self.rec = _open(self.path, spawn, parameters)

    def __enter__(self) -> TrackRecorder:
        return self

    def __exit__(self, *exc) -> None:
        _close(self.rec, self.path)

    def run(self, r) -> None:
        rr = self._rr
        t_ns = np.round(r.time_s * 1e9).astype(np.int64).astype("timedelta64[ns]")
        idx = [rr.TimeColumn("sim_time", duration=t_ns)]
        key = r.name.replace(" ", "_").replace(",", "").replace(">", "to").replace("+", "")
        for name, v in (("reference_nm", r.reference_m), ("position_nm", r.position_m),
                        ("command_nm", r.command_m), ("error_nm", r.error_m)):
            self.rec.send_columns(f"tracking/{key}/{name}", indexes=idx,
                                  columns=rr.Scalars.columns(
                                      scalars=np.asarray(v, float) * 1e9))

    def figures(self, pngs: dict[str, Path]) -> None:
        for name, png in pngs.items():
            self.rec.log(f"figures/{name}", self._rr.EncodedImage(path=str(png)), static=True)


def _span(r, scale: float, unit: str) -> str:
    if isinstance(r, tuple):
        return f"{r[0] * scale:.3g} .. {r[1] * scale:.3g} {unit}"
    return f"a span of {r * scale:.3g} {unit}"


def scan_blueprint(ranges: dict | None = None):
    """The layout a scan recording opens with: signals left, images (with their colour
    ranges in the names) and the 3D model right."""
    import rerun.blueprint as rrb

    r = ranges or {}
    names = {k: f"{label} ({_span(r[k], 1e9, unit)})" if k in r else label
             for k, label, unit in (("height", "topography", "nm"), ("error", "error", "nm"),
                                    ("force", "mean force", "nN"))}

    return rrb.Blueprint(rrb.Horizontal(
        rrb.Vertical(
            rrb.TimeSeriesView(origin="/signals/amplitude_nm", name="amplitude (nm)"),
            rrb.TimeSeriesView(origin="/signals/error_nm", name="amplitude error (nm)"),
            rrb.TimeSeriesView(origin="/signals/z_command_um", name="z command (um)"),
            rrb.TimeSeriesView(origin="/signals/mean_force_nN", name="mean force (nN)"),
        ),
        rrb.Vertical(
            rrb.Horizontal(rrb.Spatial2DView(origin="/images/height_m", name=names["height"]),
                           rrb.Spatial2DView(origin="/images/error_m", name=names["error"]),
                           rrb.Spatial2DView(origin="/images/mean_force_n",
                                             name=names["force"])),
            rrb.Horizontal(
                rrb.Spatial3DView(origin="/model",
                                  name=f"plant (um; the sample's relief x{RELIEF:g})"),
                rrb.Spatial2DView(origin="/profiles", name="the line against x (um)")),
            rrb.Horizontal(rrb.TextDocumentView(origin="/run/parameters", name="parameters"),
                           rrb.TextDocumentView(origin="/run/metrics", name="metrics")),
        ),
    ), collapse_panels=True)


#: the 3D view is in micrometres (the plant is micrometre-sized: in metres the viewer's
#: camera cannot frame it) ...
UM = 1e6
#: ... and the sample's relief is drawn RELIEF times deeper below its top, so that
#: nanometre steps show on a 12 um sample while the tip still meets its top
RELIEF = 10.0


def _hfield_mesh(model, h: int, max_side: int = 200):
    nrow, ncol = int(model.hfield_nrow[h]), int(model.hfield_ncol[h])
    sx, sy, sz = (float(v) for v in model.hfield_size[h][:3])
    data = model.hfield_data[model.hfield_adr[h]:model.hfield_adr[h] + nrow * ncol]
    z = np.asarray(data, dtype=np.float32).reshape(nrow, ncol) * sz
    z = z.max() + RELIEF * (z - z.max())
    ri = np.unique(np.linspace(0, nrow - 1, min(nrow, max_side)).astype(int))
    ci = np.unique(np.linspace(0, ncol - 1, min(ncol, max_side * 10)).astype(int))
    z = z[np.ix_(ri, ci)]
    x = -sx + 2 * sx * ci / (ncol - 1)
    y = -sy + 2 * sy * ri / (nrow - 1)
    xx, yy = np.meshgrid(x, y)
    verts = np.stack([xx.ravel(), yy.ravel(), z.ravel()], axis=1) * UM
    nr, nc = z.shape
    i = np.arange(nr - 1)[:, None] * nc + np.arange(nc - 1)[None, :]
    i = i.ravel()
    tris = np.concatenate([np.stack([i, i + 1, i + nc + 1], 1),
                           np.stack([i, i + nc + 1, i + nc], 1)])
    return verts, tris


def log_model(rec, model) -> None:
    """Geoms of the MjModel under model/<body>/<geom>, in their body's frame, in um (the
    heightfield's relief exaggerated RELIEF times below its top)."""
    import mujoco
    import rerun as rr

    for g in range(model.ngeom):
        geom = model.geom(g)
        body = model.body(int(model.geom_bodyid[g]))
        path = f"model/{body.name or 'world'}/{geom.name or g}"
        pos = [float(v) * UM for v in model.geom_pos[g]]
        q = [float(v) for v in model.geom_quat[g]]  # w x y z
        rgba = (np.asarray(model.geom_rgba[g]) * 255).astype(np.uint8)
        t = rr.Transform3D(translation=pos, quaternion=rr.Quaternion(xyzw=[q[1], q[2], q[3], q[0]]))
        size = [float(v) * UM for v in model.geom_size[g]]
        kind = int(model.geom_type[g])
        if kind == mujoco.mjtGeom.mjGEOM_BOX:
            shape = rr.Boxes3D(half_sizes=[size], colors=[rgba])
        elif kind == mujoco.mjtGeom.mjGEOM_CYLINDER:
            shape = rr.Cylinders3D(lengths=[2 * size[1]], radii=[size[0]], colors=[rgba])
        elif kind == mujoco.mjtGeom.mjGEOM_HFIELD:
            v, f = _hfield_mesh(model, int(model.geom_dataid[g]))
            shape = rr.Mesh3D(vertex_positions=v, triangle_indices=f, albedo_factor=rgba)
        else:
            continue
        rec.log(path, t, static=True)
        rec.log(path, shape, static=True)


def log_poses(rec, model, data) -> None:
    """World poses of the moving bodies (translations; the stage has no rotation)."""
    import rerun as rr

    for b in range(1, model.nbody):
        body = model.body(b)
        if model.body_dofnum[b] == 0 and model.body_parentid[b] == 0:
            rec.log(f"model/{body.name}", rr.Transform3D(
                translation=[float(v) * UM for v in data.xpos[b]]), static=True)
            continue
        rec.log(f"model/{body.name}", rr.Transform3D(
            translation=[float(v) * UM for v in data.xpos[b]]))


def record_series(path: str | Path, t_s: np.ndarray, signals: dict[str, np.ndarray],
                  parameters: dict | None = None,
                  burst: tuple[np.ndarray, np.ndarray] | None = None,
                  sequence: str | None = None, spawn: bool = False) -> Path:
    """A recording of scalar series on the sim_time timeline (t_s in s, as integer ns),
    or on a sequence timeline named `sequence` (t_s then holds integers)."""
    import rerun as rr

    path = Path(path)
    rec = _open(path, spawn, parameters)
    if sequence:
        idx = [rr.TimeColumn(sequence, sequence=np.asarray(t_s, dtype=np.int64))]
    else:
        ns = np.round(np.asarray(t_s) * 1e9).astype(np.int64).astype("timedelta64[ns]")
        idx = [rr.TimeColumn("sim_time", duration=ns)]
    for name, v in signals.items():
        shown, scale = display_name(name)
        rec.send_columns(f"signals/{shown}", indexes=idx,
                         columns=rr.Scalars.columns(scalars=np.asarray(v, float) * scale))
    if burst is not None:
        bt = np.round(np.asarray(burst[0]) * 1e9).astype(np.int64).astype("timedelta64[ns]")
        rec.send_columns("signals/deflection_burst_nm",
                         indexes=[rr.TimeColumn("sim_time", duration=bt)],
                         columns=rr.Scalars.columns(scalars=np.asarray(burst[1], float) * 1e9))
    _close(rec, path)
    return path
