"""Property-based fuzzing (hypothesis): whatever a user or an importer hands afmsim ends
in a result or in its specific error, never in a crash, a traceback or a hang.

CI runs a bounded number of examples; benchmarks/fuzz.py runs many more (it sets
AFMSIM_FUZZ_EXAMPLES). FMU cases each run in a subprocess, so that a crash of the host
is a failure and not the end of the run.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from afmsim import cli, samples
from afmsim.plant import PROBE_KEYS, Plant

SCALE = int(os.environ.get("AFMSIM_FUZZ_EXAMPLES", "1"))


def examples(n: int):
    return settings(max_examples=n * SCALE, deadline=None, derandomize=SCALE == 1,
                    suppress_health_check=[HealthCheck.function_scoped_fixture,
                                           HealthCheck.too_slow])


# ---------------------------------------------------------------- height maps

EXTENSIONS = (".npy", ".png", ".tif", ".tiff", ".PNG", ".txt", "")


@examples(150)
@given(data=st.binary(max_size=4096), ext=st.sampled_from(EXTENSIONS),
       prefix=st.sampled_from([b"", b"\x93NUMPY\x01\x00", b"\x89PNG\r\n\x1a\n", b"II*\x00"]))
def test_any_bytes_under_any_extension(tmp_path, data, ext, prefix):
    path = tmp_path / f"map{ext}"
    path.write_bytes(prefix + data)
    try:
        hm = samples.load_height_map(path, 1e-8, 1e-9)
    except ValueError as e:
        assert str(path) in str(e) or "map" in str(e)
    else:
        assert np.isfinite(hm.heights_m).all() and hm.heights_m.min() == 0


@examples(100)
@given(a=hnp.arrays(dtype=st.one_of(hnp.floating_dtypes(), hnp.integer_dtypes(),
                                    hnp.complex_number_dtypes(), hnp.boolean_dtypes(),
                                    hnp.unicode_string_dtypes(max_len=3)),
                    shape=hnp.array_shapes(min_dims=0, max_dims=3, max_side=6)))
def test_any_npy_array(tmp_path, a):
    path = tmp_path / "map.npy"
    np.save(path, a)
    try:
        hm = samples.load_height_map(path, 1e-8)
    except ValueError:
        real = a.dtype.kind in "iuf"  # booleans (a mask) are not heights
        ok_shape = a.ndim == 2 and min(a.shape) >= 2
        assert not (real and ok_shape and np.isfinite(a.astype(float)).all())
    else:
        assert hm.heights_m.shape == a.shape


# ---------------------------------------------------------------- plant overrides

NUMBERS = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10, 10**9),
                    st.sampled_from([0, -1, 1e-30, 1e30, 0.5, 4, 8, 1e-9]))
VALUES = st.one_of(NUMBERS, st.text(max_size=8), st.lists(NUMBERS, max_size=4),
                   st.none(), st.booleans(), st.lists(st.one_of(NUMBERS, st.none()), max_size=3),
                   st.sampled_from(["dmt", "jkr", "cone", "sphere", "fast", "reference"]))


@examples(40)
@given(overrides=st.dictionaries(st.sampled_from(sorted(PROBE_KEYS) + ["junk", "Tip_radius"]),
                                 VALUES, max_size=3))
def test_probe_overrides(overrides):
    """A Plant builds, or refuses with a ValueError naming the key; one step then runs or
    says that it diverged."""
    try:
        plant = Plant(probe=overrides)
    except ValueError as e:
        assert any(k in str(e) for k in overrides) or "plant" in str(e), str(e)
        return
    try:
        plant.step(5e-6)
    except (ValueError, FloatingPointError):
        pass


@examples(20)
@given(stiffness=NUMBERS, damping=NUMBERS, timestep=st.sampled_from([2e-5, 1e-5, 3e-5, 0.0]))
def test_mjcf_overrides(stiffness, damping, timestep):
    def edit(spec):
        j = spec.joint("stage_z")
        j.stiffness = [float(stiffness), 0, 0]
        j.damping = [float(damping), 0, 0]
        spec.option.timestep = timestep

    try:
        plant = Plant(edit=edit)
    except ValueError:  # refused by MuJoCo's compiler or the plugin, in one message
        return
    try:
        for _ in range(3):
            plant.step(5e-6)
    except (ValueError, FloatingPointError):
        pass


# ---------------------------------------------------------------- CLI

class _Reached(Exception):
    """The arguments passed every check: the run itself would start here."""


SCAN_OPTIONS = {
    "--speed": NUMBERS, "--size": NUMBERS, "--height": NUMBERS,
    "--lines": st.integers(-3, 10**6), "--pixels": st.integers(-3, 10**6),
    "--setpoint": NUMBERS, "--angle": NUMBERS, "--pitch": NUMBERS,
    "--sidewall-angle": NUMBERS, "--edge-radius": NUMBERS, "--cone-angle": NUMBERS,
    "--tip-radius": NUMBERS, "--tip-shape": st.sampled_from(["cone", "sphere", "box"]),
    "--indentation-limit": NUMBERS, "--nq": st.integers(-5, 10**5),
    "--nb": st.integers(-5, 10**5), "--q-cutoff": NUMBERS, "--q-order": st.integers(-2, 40),
    "--sample": st.sampled_from(["grating", "flat", "missing.npy", "x.png"]),
    "--controller": st.sampled_from(["pi", "pirc", "lqr"]),
}


@examples(60)
@given(opts=st.dictionaries(st.sampled_from(sorted(SCAN_OPTIONS)), st.none(), max_size=5),
       data=st.data())
def test_scan_arguments(opts, data, tmp_path, monkeypatch, capsys):
    import afmsim.design

    def reached(*a, **k):
        raise _Reached

    monkeypatch.setattr(afmsim.design, "design_for_scan", reached)
    capsys.readouterr()  # the fixture is shared by the examples: start from nothing
    argv = ["scan", "--out", str(tmp_path / "out"), "--rrd", "none"]
    for opt in opts:
        v = data.draw(SCAN_OPTIONS[opt])
        argv += [opt, repr(v) if isinstance(v, float) else str(v)]
    try:
        rc = cli.main(argv)
    except SystemExit as e:  # argparse: an option's value of the wrong type
        assert e.code == 2
        return
    except _Reached:
        return
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith("afmsim: error: "), (argv, err)


# ---------------------------------------------------------------- FMUs

FUZZ = Path(__file__).with_name("fmu_fuzz.py")
VARS = ["z_command_m", "x_command_m", "drive_amplitude_m", "q", "tip_radius",
        "cone_half_angle", "amplitude_m", "setpoint_m", "servo_period_s", "kp"]
OPS = st.one_of(
    st.tuples(st.sampled_from(["enter_init", "exit_init", "get_state", "reset",
                               "terminate"])),
    st.tuples(st.just("step"), st.integers(1, 3)),
    st.tuples(st.sampled_from(["set_state", "free_state", "serialize"]), st.integers(0, 3)),
    st.tuples(st.just("deserialize"), st.integers(0, 3),
              st.lists(st.tuples(st.integers(0, 20000), NUMBERS.map(float)), max_size=3),
              st.integers(0, 20000)),
    st.tuples(st.just("set"), st.sampled_from(VARS), NUMBERS.map(float)),
)
#: a start that reaches step mode, so that the states the edits hit are real ones
START = [["enter_init"], ["exit_init"], ["step", 2], ["get_state"], ["serialize", 0]]


@pytest.mark.parametrize("model", ["plant", "controller"])
def test_fmi_call_sequences_and_states(fmus, model):
    counts = os.environ.get("AFMSIM_FUZZ_COUNTS")  # benchmarks/fuzz.py's tally

    @examples(6)
    @given(ops=st.lists(OPS, min_size=1, max_size=12))
    def run(ops):
        seq = START + [list(o) for o in ops]
        if counts:
            with open(counts, "a") as f:
                f.write(f"{model} {len(seq)}\n")
        for fmi in ("3.0", "2.0"):
            r = subprocess.run([sys.executable, str(FUZZ), str(fmus[model, fmi]),
                                json.dumps(seq, allow_nan=True)], capture_output=True,
                               text=True, timeout=300, cwd=FUZZ.parent)
            assert r.returncode == 0 and r.stdout.strip().endswith("survived"), (
                fmi, seq, r.returncode, r.stderr[-1500:])

    run()

