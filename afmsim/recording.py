"""rerun recordings of runs (the only module that imports rerun).

A scan recording holds the run's parameters, its servo-rate signals (sent in
columns per line on a ``sim_time`` timeline in integer nanoseconds and a ``tick``
sequence), the topography, error and force images as they build line by line
(fixed colour ranges in physical units), and the final metrics.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


class ScanRecorder:
    """Writes one .rrd file for one scan; use as a context manager."""

    def __init__(self, path: str | Path, parameters: dict,
                 height_range_m: tuple[float, float] | float,
                 force_range_n: tuple[float, float], error_range_m: tuple[float, float]):
        """height_range_m: (lo, hi) in m, or a span in m placed at the first line's
        lowest point (the absolute height depends on where the engage ends)."""
        import rerun as rr

        self._rr = rr
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.rec = rr.RecordingStream("afmsim", make_default=False)
        self.rec.save(str(self.path))
        self.ranges = {"height": height_range_m, "force": force_range_n, "error": error_range_m}
        self.rec.log("run/parameters", rr.TextDocument(json.dumps(parameters, indent=2,
                                                                  default=str),
                                                       media_type="text/markdown"),
                     static=True)
        self._tick = 0

    def __enter__(self) -> ScanRecorder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def line(self, line: int, t0_s: float, dt_s: float, signals: dict[str, np.ndarray],
             images: dict[str, np.ndarray]) -> None:
        """Signals of one finished line (arrays of equal length, SI) and the images so far."""
        rr = self._rr
        n = len(next(iter(signals.values())))
        t_ns = np.round((t0_s + dt_s * np.arange(n)) * 1e9).astype(np.int64)
        ticks = self._tick + np.arange(n)
        self._tick += n
        idx = [rr.TimeColumn("sim_time", duration=t_ns.astype("timedelta64[ns]")),
               rr.TimeColumn("tick", sequence=ticks)]
        for name, v in signals.items():
            self.rec.send_columns(f"signals/{name}", indexes=idx,
                                  columns=rr.Scalars.columns(scalars=np.asarray(v, float)))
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
            self.rec.log(f"images/{name}", rr.DepthImage(img, meter=1.0,
                                                         depth_range=[0.0, hi - lo]))

    def metrics(self, summary: dict[str, float]) -> None:
        self.rec.log("run/metrics", self._rr.TextDocument(json.dumps(summary, indent=2)),
                     static=True)

    def close(self) -> None:
        self.rec.disconnect()


def record_curves(path: str | Path, title: str, f_hz: np.ndarray,
                  curves: dict[str, np.ndarray], images: dict[str, Path] | None = None,
                  parameters: dict | None = None) -> Path:
    """A recording of frequency-domain curves (Bode magnitude and phase, R(w), S, T):
    each curve is a scalar series over a ``frequency_mHz`` sequence timeline; PNG
    figures of the run are attached as images."""
    import rerun as rr

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream("afmsim", make_default=False)
    rec.save(str(path))
    if parameters:
        rec.log("run/parameters", rr.TextDocument(json.dumps(parameters, indent=2,
                                                             default=str)), static=True)
    idx = [rr.TimeColumn("frequency_mHz", sequence=np.round(np.asarray(f_hz) * 1e3)
                         .astype(np.int64))]
    for name, v in curves.items():
        rec.send_columns(f"{title}/{name}", indexes=idx,
                         columns=rr.Scalars.columns(scalars=np.asarray(v, float)))
    for name, png in (images or {}).items():
        rec.log(f"figures/{name}", rr.EncodedImage(path=str(png)), static=True)
    rec.disconnect()
    return path


class TrackRecorder:
    """One recording of the tracking experiments: per run, reference, position, command
    and error on the sim_time timeline (runs under tracking/<name>/)."""

    def __init__(self, path: str | Path, parameters: dict):
        import rerun as rr

        self._rr = rr
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.rec = rr.RecordingStream("afmsim", make_default=False)
        self.rec.save(str(self.path))
        self.rec.log("run/parameters", rr.TextDocument(json.dumps(parameters, indent=2,
                                                                  default=str)), static=True)

    def __enter__(self) -> TrackRecorder:
        return self

    def __exit__(self, *exc) -> None:
        self.rec.disconnect()

    def run(self, r) -> None:
        rr = self._rr
        t_ns = np.round(r.time_s * 1e9).astype(np.int64).astype("timedelta64[ns]")
        idx = [rr.TimeColumn("sim_time", duration=t_ns)]
        key = r.name.replace(" ", "_").replace(",", "").replace(">", "to").replace("+", "")
        for name, v in (("reference_m", r.reference_m), ("position_m", r.position_m),
                        ("command_m", r.command_m), ("error_m", r.error_m)):
            self.rec.send_columns(f"tracking/{key}/{name}", indexes=idx,
                                  columns=rr.Scalars.columns(scalars=np.asarray(v, float)))

    def figures(self, pngs: dict[str, Path]) -> None:
        for name, png in pngs.items():
            self.rec.log(f"figures/{name}", self._rr.EncodedImage(path=str(png)), static=True)
