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
    from afmsim import experiments as ex
    from afmsim.recording import ScanRecorder
    from afmsim.scan import ScanConfig, scan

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

    r = scan(plant, cfg, design=ex.design_for_stage(plant), on_line=on_line)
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
