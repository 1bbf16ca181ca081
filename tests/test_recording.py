"""Scan recordings read back: entities, sample counts, time spacing, and the image."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

rerun_chunk = pytest.importorskip("rerun.chunk")


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    from afmsim import Plant
    from afmsim.design import design_for_stage
    from afmsim.raster import ScanConfig
    from afmsim.recording import ScanRecorder
    from afmsim.scan import scan

    path = tmp_path_factory.mktemp("rec") / "scan.rrd"
    plant = Plant()
    cfg = ScanConfig(lines=2, size_m=1.5e-6, pixels=32)
    rec = ScanRecorder(path, {"test": True}, height_range_m=200e-9, force_range_n=(0, 5e-8),
                       error_range_m=(-2e-8, 2e-8))
    rec.model3d(plant.model)
    T = plant.servo_period_s
    n = int(round(2 * cfg.size_m / cfg.speed_m_s / T))

    def on_line(line, sig, images):
        rec.line(line, line * n * T, T, {"amplitude_m": sig["amplitude_m"]},
                 {"height_m": images["height_sensor_m"], "mean_force_n": images["mean_force_n"],
                  "error_m": images["error_m"]})
        rec.poses(plant.model, plant.data)

    r = scan(plant, cfg, design=design_for_stage(plant), on_line=on_line)
    rec.metrics(r.summary)
    rec.close()
    return path, r, n, T, rec.ranges["height"][0]


def batches(path, entity):
    chunks = rerun_chunk.RrdReader(path).store().stream().to_chunks()
    return [c.to_record_batch() for c in chunks if str(c.entity_path) == entity]


def test_recording_verifies(recorded):
    path = recorded[0]
    rerun = Path(sys.executable).with_name("rerun")
    v = subprocess.run([str(rerun), "rrd", "verify", str(path)], capture_output=True, text=True)
    assert v.returncode == 0, v.stderr


def test_signals_read_back_as_logged(recorded):
    path, r, n, T, _ = recorded
    rbs = batches(path, "/signals/amplitude_nm")
    t = np.concatenate([b.column(b.schema.get_field_index("sim_time")).cast("int64")
                        .to_numpy() for b in rbs])
    v = np.concatenate([np.concatenate(b.column(b.schema.get_field_index("Scalars:scalars"))
                                       .to_pylist()) for b in rbs])
    assert t.size == 2 * n                               # every tick of both lines
    assert np.all(np.diff(np.sort(t)) == round(T * 1e9))  # integer ns, one servo period
    order = np.argsort(t)
    assert np.array_equal(v[order][-n:], r.profile["amplitude_m"] * 1e9)  # shown in nm


def test_final_image_equals_the_scan_result(recorded):
    path, r, n, T, lo = recorded
    # the image logged after the last line (the store does not keep chunks in order)
    rows = []
    for b in batches(path, "/images/height_m"):
        lines = b.column(b.schema.get_field_index("line")).cast("int64").to_pylist()
        bufs = b.column(b.schema.get_field_index("DepthImage:buffer")).to_pylist()
        rows += [(ln, buf) for ln, buf in zip(lines, bufs, strict=True) if buf is not None]
    assert sorted(ln for ln, _ in rows) == list(range(r.config.lines))  # one per line
    last_line, raw = max(rows, key=lambda x: x[0])
    assert last_line == r.config.lines - 1
    while isinstance(raw, list) and raw and isinstance(raw[0], list):
        raw = raw[0]
    buf = np.frombuffer(bytes(raw), dtype=np.float32)
    lines, pixels = r.trace["height_sensor_m"].shape
    rows = max(1, pixels // (2 * lines))  # each line drawn as rows, for a readable aspect
    img = buf.reshape(lines * rows, pixels)
    expected = (r.trace["height_sensor_m"] - lo).astype(np.float32)
    assert np.array_equal(img, np.repeat(expected, rows, axis=0))


def test_model_geometry_is_in_the_recording(recorded):
    path = recorded[0]
    store = rerun_chunk.RrdReader(path).store().stream().to_chunks()
    entities = {str(c.entity_path) for c in store}
    assert "/model/stage/sample" in entities and "/model/cantilever_base/chip" in entities
    assert "/model/stage" in entities                   # poses over time


def test_images_are_drawn_at_the_scanned_rectangles_aspect():
    """The viewer's pixels are square: a 64-line image of 128 pixels over 3 x 3 um is
    drawn with each line as 2 rows (square, not 2:1 wide), over 3 x 1 um as 2 rows per
    line and 3 columns per pixel (3:1 as scanned); more lines than pixels over a square
    widen the pixels instead. A pitch ratio of no small fraction (4 lines over 0.2 um:
    32/15) is drawn at the nearest of denominator up to 8 (17/8, 0.4 % off). The same
    line again (no extent along y) keeps rows enough for an image half as tall as it is
    wide."""
    from afmsim.recording import display_repeats

    for lines, pixels, size, rel in ((64, 128, (3e-6, 3e-6), 1e-12),
                                     (64, 128, (3e-6, 1e-6), 1e-12),
                                     (256, 128, (3e-6, 3e-6), 1e-12),
                                     (4, 128, (3e-6, 0.2e-6), 0.005)):
        rows, cols = display_repeats(lines, pixels, size)
        drawn = (lines * rows) / (pixels * cols)  # height over width, as drawn
        assert drawn == pytest.approx(size[1] / size[0], rel=rel), (lines, pixels, size)
    assert display_repeats(4, 128, (3e-6, 0.0)) == display_repeats(4, 128, None) == (16, 1)


def test_scan_command_draws_its_image_square_over_a_square(tmp_path):
    """afmsim scan over 1.5 x 1.5 um in 2 lines of 16 pixels records its images 16 x 16
    (each line drawn as 8 rows), as the rectangle it scanned."""
    out = tmp_path / "scan"
    subprocess.run([sys.executable, "-m", "afmsim.cli", "scan", "--lines", "2", "--pixels",
                    "16", "--size", "1.5e-6", "--height", "1.5e-6", "--out", str(out)],
                   check=True, capture_output=True, cwd=tmp_path)
    for name in ("height_m", "error_m", "mean_force_n"):
        fmt = [f for b in batches(out / "scan.rrd", f"/images/{name}")
               for f in b.column(b.schema.get_field_index("DepthImage:format")).to_pylist()]
        assert fmt and all(f[0]["width"] == 16 and f[0]["height"] == 16 for f in fmt), fmt
