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
    from afmsim.scan import recorded_scan

    path = tmp_path_factory.mktemp("rec") / "scan.rrd"
    plant = Plant()
    cfg = ScanConfig(lines=2, size_m=3e-6, height_m=1e-6, pixels=32)
    r = recorded_scan(plant, cfg, path, {"test": True}, design=design_for_stage(plant),
                      profiles=0)
    return path, r, r.meta["ticks_per_line"], plant.servo_period_s


def batches(path, entity, field=None):
    """The record batches logged at entity (those with the field, if named)."""
    chunks = rerun_chunk.RrdReader(path).store().stream().to_chunks()
    out = [c.to_record_batch() for c in chunks if str(c.entity_path) == entity]
    return [b for b in out if field is None or b.schema.get_field_index(field) >= 0]


def test_recording_verifies(recorded):
    path = recorded[0]
    rerun = Path(sys.executable).with_name("rerun")
    v = subprocess.run([str(rerun), "rrd", "verify", str(path)], capture_output=True, text=True)
    assert v.returncode == 0, v.stderr


def test_signals_read_back_as_logged(recorded):
    path, r, n, T = recorded
    rbs = batches(path, "/signals/amplitude_nm", "sim_time")
    t = np.concatenate([b.column(b.schema.get_field_index("sim_time")).cast("int64")
                        .to_numpy() for b in rbs])
    v = np.concatenate([np.concatenate(b.column(b.schema.get_field_index("Scalars:scalars"))
                                       .to_pylist()) for b in rbs])
    assert t.size == 2 * n                               # every tick of both lines
    assert np.all(np.diff(np.sort(t)) == round(T * 1e9))  # integer ns, one servo period
    order = np.argsort(t)
    assert np.array_equal(v[order][-n:], r.profile["amplitude_m"] * 1e9)  # shown in nm


def _images(path, entity):
    """(line, RGBA array) of each image logged at entity."""
    out = []
    for b in batches(path, entity, "line"):
        lines = b.column(b.schema.get_field_index("line")).cast("int64").to_pylist()
        bufs = b.column(b.schema.get_field_index("Image:buffer")).to_pylist()
        fmts = b.column(b.schema.get_field_index("Image:format")).to_pylist()
        for ln, buf, fmt in zip(lines, bufs, fmts, strict=True):
            if buf is None:
                continue
            while isinstance(buf, list) and buf and isinstance(buf[0], list):
                buf = buf[0]
            f = fmt[0]
            out.append((ln, np.frombuffer(bytes(buf), np.uint8).reshape(f["height"],
                                                                         f["width"], 4)))
    return out


def test_final_image_is_the_scan_result_drawn_plus_y_up(recorded):
    """The image after the last line is the scan's height, levelled, from its lowest
    level, through the heights' palette, with the last line (+y) in the top rows."""
    from afmsim import imaging
    from afmsim.recording import display_repeats

    path, r, n, T = recorded
    rows = _images(path, "/images/height_sensor_m/trace/image")
    assert sorted(ln for ln, _ in rows) == list(range(r.config.lines))  # one per line
    last_line, img = max(rows, key=lambda x: x[0])
    h = r.trace["height_sensor_m"]
    v, lo, hi = imaging.shown("height_sensor_m", h)
    assert lo == 0.0 and hi > 0.5 * 82.5  # nm, relative to the lowest level
    rr, cc = display_repeats(*h.shape, (r.config.size_m, r.config.height_m))
    want = np.repeat(np.repeat(imaging.colours("afmhot", v[::-1], lo, hi), rr, 0), cc, 1)
    assert np.array_equal(img, want)
    top = imaging.colours("afmhot", v[-1:], lo, hi)
    assert np.array_equal(img[0], np.repeat(top[0], cc, 0))  # the last line on top
    # the first line alone: the second row is no data (transparent), drawn at the bottom
    first = min(rows, key=lambda x: x[0])[1]
    assert np.all(first[:rr, :, 3] == 0) and np.all(first[rr:, :, 3] == 255)


def test_long_lines_keep_their_peaks(tmp_path):
    """Beyond max_points ticks a line, each run of ticks keeps its least and largest
    value: a one-tick spike in 10 000 ticks is in the recording."""
    from afmsim.recording import ScanRecorder

    v = np.zeros(10_000)
    v[6_789] = 5e-9
    path = tmp_path / "peaks.rrd"
    with ScanRecorder(path, {}, max_points=200) as rec:
        rec.line(0, 0.0, 1e-4, {"error_m": v}, {})
    vals = np.concatenate([np.concatenate(b.column(b.schema.get_field_index(
        "Scalars:scalars")).to_pylist()) for b in batches(path, "/signals/error_nm",
                                                        "sim_time")])
    assert vals.size <= 202 and vals.max() == pytest.approx(5.0)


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
    for name in ("height_sensor_m/trace", "error_m/retrace", "peak_force_n/trace"):
        fmt = [f for b in batches(out / "scan.rrd", f"/images/{name}/image")
               for f in b.column(b.schema.get_field_index("Image:format")).to_pylist()]
        assert fmt and all(f[0]["width"] == 16 and f[0]["height"] == 16 for f in fmt), fmt


def test_parameter_tables_give_each_name_one_meaning():
    """A name ending in _m holds metres: where the table shows it in nm, the name loses
    its suffix and the unit column says nm (so no "size_m" reads 3000)."""
    from afmsim.recording import markdown_table

    md = markdown_table({"size_m": 3e-6, "speed_m_s": 2.1e-5, "lines": 4, "center_m": (0.0, 1e-7)})
    assert md.splitlines()[2:] == ["| size | 3000 | nm |", "| speed | 2.1e-05 | m/s |",
                                   "| lines | 4 |  |", "| center | 0, 100 | nm |"]
