"""The co-simulation FMUs: standard checks, self-containment, the same trajectory as
the Python plant, FMU states, several instances, and errors that return a status.

The FMUs are built once per session by `afmsim fmu build`. Runs that must prove the
FMUs self-contained go through tests/fmu_runner.py in a process of their own that
imports neither mujoco nor afmsim.
"""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave
from fmpy.fmi3 import FMU3Slave
from fmpy.validation import validate_fmu

from afmsim import fmu as afmfmu
from afmsim.design import design_for_scan
from afmsim.parameters import PROBE_KEYS
from afmsim.plant import Plant
from afmsim.raster import ScanConfig, operating_point

HERE = Path(__file__).parent
RUNNER = HERE / "fmu_runner.py"
sys.path.insert(0, str(HERE))
import fmu_runner  # noqa: E402

STEPS = 2000          # closed loops: engage, then tapping with the RC on from tick 1500
Z_TAP = 9.8815e-6     # about 0.7 of the free amplitude on the grating line
# the libraries of glibc itself
GLIBC = {"libc.so.6", "libm.so.6", "libdl.so.2", "libpthread.so.0", "librt.so.1",
         "ld-linux-x86-64.so.2"}


def run_isolated(*args) -> np.ndarray:
    """fmu_runner.py in a fresh process (no mujoco, no afmsim imported)."""
    out = Path(args[-1])
    env = {k: v for k, v in os.environ.items() if k not in ("LD_LIBRARY_PATH", "LD_PRELOAD")}
    # ecos needs libtbb.so.12 (the tbb wheel installs it under the environment's lib/)
    env["LD_LIBRARY_PATH"] = str(Path(sys.prefix) / "lib")
    r = subprocess.run([sys.executable, str(RUNNER), *map(str, args)], capture_output=True,
                       text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return np.load(out)


def _signals(m) -> list[float]:
    return [m.stage_z_m, m.lockin_amplitude_m, m.lockin_phase_rad, m.mean_force_n,
            m.peak_force_n]


def default_scan_loop():
    """The default plant and the controller FMU's default design as afmsim.scan builds
    them: (plant, controller, setpoint, z0)."""
    plant = Plant()
    cfg = ScanConfig()
    n, a_set, z0 = operating_point(plant, cfg)
    design = design_for_scan(plant, cfg)
    lo, hi = plant.travel_m["stage_z"]
    return plant, design.controller(n, False, z0 - hi, z0 - lo), a_set, z0


def python_closed_loop(steps: int, jacobi: bool = False) -> np.ndarray:
    """The loop of afmsim.scan on the Python plant, with the controller FMU's default
    design: rows of the command computed at each tick and the plant's signals.

    jacobi: plant step k runs on the command of tick k-1 (ecos' master algorithm)."""
    plant, ctrl, a_set, z0 = default_scan_loop()
    m = plant.reset(z0)
    rows = [[z0, *_signals(m)]]
    z_prev = z0
    for k in range(steps):
        if k == fmu_runner.RC_ON_TICK:
            ctrl.set_rc(True)
        z = z0 - ctrl.update(a_set - m.lockin_amplitude_m)
        m = plant.step(z_prev if jacobi else z)
        rows.append([z, *_signals(m)])
        z_prev = z
    return np.array(rows)


@pytest.fixture(scope="session")
def reference_loop() -> np.ndarray:
    return python_closed_loop(STEPS)


# ---------------------------------------------------------------- checkers

@pytest.mark.parametrize("model", afmfmu.MODELS)
@pytest.mark.parametrize("fmi", afmfmu.FMI_VERSIONS)
def test_fmpy_validate(fmus, model, fmi):
    assert validate_fmu(str(fmus[model, fmi])) == []


@pytest.mark.parametrize("model", afmfmu.MODELS)
@pytest.mark.parametrize("fmi", afmfmu.FMI_VERSIONS)
def test_fmutool_check(fmus, model, fmi):
    tool = Path(sys.executable).with_name("fmutool")
    r = subprocess.run([str(tool), "-input", str(fmus[model, fmi]), "-check"],
                       capture_output=True, text=True, timeout=300)
    text = r.stdout + r.stderr
    assert r.returncode == 0, text
    assert f"compliant with FMI-{fmi}" in text, text
    assert f"No semantic error against the FMI-{fmi[0]} standard" in text, text


def _dynamic(path: Path) -> tuple[list[str], list[str]]:
    out = subprocess.run(["readelf", "-d", str(path)], capture_output=True, text=True,
                         check=True).stdout
    needed = [ln.split("[")[1].rstrip("]") for ln in out.splitlines() if "(NEEDED)" in ln]
    runpath = [ln.split("[")[1].rstrip("]") for ln in out.splitlines()
               if "(RUNPATH)" in ln or "(RPATH)" in ln]
    return needed, runpath


@pytest.mark.parametrize("model", afmfmu.MODELS)
@pytest.mark.parametrize("fmi", afmfmu.FMI_VERSIONS)
def test_binaries_self_contained(fmus, model, fmi, tmp_path):
    """RUNPATH exactly $ORIGIN; every library needed is glibc or bundled beside it."""
    shutil.unpack_archive(fmus[model, fmi], tmp_path, "zip")
    bins = tmp_path / "binaries" / afmfmu.PLATFORM[fmi]
    files = sorted(bins.iterdir())
    assert (bins / f"afmsim_{model}.so") in files
    for f in files:
        needed, runpath = _dynamic(f)
        if f.name.startswith("libmujoco"):
            assert set(needed) <= GLIBC, (f.name, needed)
            continue
        assert runpath == ["$ORIGIN"], (f.name, runpath)
        for lib in needed:
            assert lib in GLIBC or (bins / lib).is_file(), (f.name, lib)
    if model == "plant":
        assert {"libmujoco.so.4.0.1", "libafmsim_probe.so." + _version()} <= {
            f.name for f in files}
    assert (tmp_path / "resources").is_dir()


def _version() -> str:
    from importlib.metadata import version

    return version("afmsim")


def test_build_is_deterministic(fmus, tmp_path):
    """Same inputs, same archive (fixed member order and times, reproducible binaries)."""
    again = afmfmu.build_fmu("plant", "3.0", tmp_path)
    assert again.read_bytes() == fmus["plant", "3.0"].read_bytes()


def test_start_values_are_the_models(fmus):
    """modelDescription start values come from the MJCF and the default design."""
    md = read_model_description(str(fmus["plant", "3.0"]))
    start = {v.name: v.start for v in md.modelVariables}
    plant = Plant()
    assert float(start["f0"]) == float(plant.config["f0"])
    assert float(start["q"]) == float(plant.config["q"])
    assert float(start["drive_amplitude_m"]) == float(plant.config["free_amplitude"])
    assert start["force_model"] == plant.config["force_model"]
    assert start["tip_shape"] == plant.config["tip_shape"] == "cone"
    assert float(start["cone_half_angle"]) == float(plant.config["cone_half_angle"])
    z = next(v for v in md.modelVariables if v.name == "z_command_m")
    assert (float(z.min), float(z.max)) == plant.travel_m["stage_z"]
    cmd = read_model_description(str(fmus["controller", "2.0"]))
    cstart = {v.name: v.start for v in cmd.modelVariables}
    n, a_set, z0 = operating_point(plant, ScanConfig())
    assert int(cstart["rc_period"]) == n
    assert float(cstart["setpoint_m"]) == a_set and float(cstart["z_offset_m"]) == z0


# ---------------------------------------------------------------- trajectories

@pytest.mark.parametrize("fmi", afmfmu.FMI_VERSIONS)
def test_closed_loop_in_fmpy_matches_python(fmus, fmi, reference_loop, tmp_path):
    """Controller FMU and plant FMU in FMPy, in a process without mujoco or afmsim,
    against afmsim.scan's loop on the Python plant: bit-identical (same C code, same
    MuJoCo, same operations in the same order)."""
    got = run_isolated("fmpy", fmus["plant", fmi], fmus["controller", fmi], STEPS,
                       tmp_path / "fmpy.npy")
    assert got.shape == reference_loop.shape
    np.testing.assert_array_equal(got, reference_loop)
    # the loop engaged and taps: amplitude at the setpoint, repulsive mean force
    a_set = operating_point(Plant(), ScanConfig())[1]
    assert abs(got[fmu_runner.RC_ON_TICK, 2] / a_set - 1) < 1e-3
    assert got[fmu_runner.RC_ON_TICK, 4] > 1e-9


def test_fmu_loaded_before_the_python_plant(fmus, tmp_path):
    """An FMU loaded first brings its plugin copy; afmsim.Plant then uses that copy
    (one registration) and both give the same trajectory."""
    rows = run_isolated("fmu-then-plant", fmus["plant", "3.0"], 300, Z_TAP,
                        tmp_path / "ftp.npy")
    np.testing.assert_array_equal(rows[:, :5], rows[:, 5:])


# ---------------------------------------------------------------- in-process FMI calls

class Instance(fmu_runner.FmpyFMU):
    """A plant FMU instance in this process, with its own tick counter."""

    def __init__(self, path: Path, name: str = "plant", log=None) -> None:
        super().__init__(path, name, log)
        self.k = 0

    def init(self, **values) -> None:
        super().init(**values)
        self.k = 0

    def advance(self, z: float, ticks: int = 1) -> list[float]:
        """Command z, one step of ticks servo periods; the signals after it."""
        self.set("z_command_m", z)
        self.step(self.k, ticks)
        self.k += ticks
        return self.get(*fmu_runner.SIGNALS)

    def run(self, start: int, n: int) -> np.ndarray:
        return np.array([self.advance(fmu_runner.open_loop_command(k, Z_TAP))
                         for k in range(start, start + n)])

    def get_state(self):
        return self.fmu.getFMUState() if self.fmi3 else self.fmu.getFMUstate()

    def set_state(self, state) -> None:
        (self.fmu.setFMUState if self.fmi3 else self.fmu.setFMUstate)(state)

    def serialize(self, state) -> bytes:
        return (self.fmu.serializeFMUState if self.fmi3 else self.fmu.serializeFMUstate)(state)

    def deserialize(self, blob: bytes):
        return (self.fmu.deserializeFMUState if self.fmi3
                else self.fmu.deSerializeFMUstate)(blob)

    def free(self) -> None:
        self.fmu.terminate()
        self.fmu.freeInstance()


def python_open_loop(n: int) -> np.ndarray:
    plant = Plant()
    plant.reset(Z_TAP)
    rows = []
    for k in range(n):
        m = plant.step(fmu_runner.open_loop_command(k, Z_TAP))
        rows.append(_signals(m))
    return np.array(rows)


@pytest.mark.parametrize("fmi", afmfmu.FMI_VERSIONS)
def test_state_save_serialize_and_reset_replay(fmus, fmi):
    a = Instance(fmus["plant", fmi])
    a.init(z_command_m=Z_TAP)
    first = a.run(0, 150)
    np.testing.assert_array_equal(first, python_open_loop(150))
    state = a.get_state()
    blob = a.serialize(state)
    cont = a.run(150, 100)
    # restore and replay
    a.set_state(state)
    a.k = 150
    np.testing.assert_array_equal(a.run(150, 100), cont)
    # the serialized state restored into a second instance
    b = Instance(fmus["plant", fmi], name="second")
    b.init(z_command_m=Z_TAP)
    b.set_state(b.deserialize(blob))
    b.k = 150
    np.testing.assert_array_equal(b.run(150, 100), cont)
    # truncated or corrupt states are refused with an error, and the instance goes on
    with pytest.raises(Exception, match="status 3"):
        b.deserialize(blob[:-8])
    with pytest.raises(Exception, match="status 3"):
        b.set_state(b.deserialize(bytes(len(blob))))
    b.k = 250
    b.run(250, 5)
    # reset: the run from the start is the first run again
    a.fmu.reset()
    a.init(z_command_m=Z_TAP)
    np.testing.assert_array_equal(a.run(0, 150), first)
    a.free()
    b.free()


def test_instances_are_independent(fmus):
    """Two instances (one FMI 3.0, one FMI 2.0 copy) stepped interleaved with different
    commands each give what they give alone."""
    a = Instance(fmus["plant", "3.0"], "a")
    b = Instance(fmus["plant", "2.0"], "b")
    a.init(z_command_m=Z_TAP)
    b.init(z_command_m=5e-6)
    ra, rb = [], []
    for k in range(120):
        ra.append(a.advance(fmu_runner.open_loop_command(k, Z_TAP)))
        rb.append(b.advance(5e-6 + 1e-9 * k))
    np.testing.assert_array_equal(np.array(ra), python_open_loop(120))
    alone = Instance(fmus["plant", "3.0"], "alone")
    alone.init(z_command_m=5e-6)
    np.testing.assert_array_equal(np.array(rb),
                                  np.array([alone.advance(5e-6 + 1e-9 * k) for k in range(120)]))
    for x in (a, b, alone):
        x.free()


def test_variable_steps_and_rounding_jitter(fmus):
    """A 0.4 ms step is two 0.2 ms steps bit for bit; a step of 0.009999999999999998 s
    (an importer's 0.01) is accepted as 500 MuJoCo steps."""
    a = Instance(fmus["plant", "3.0"], "a")
    b = Instance(fmus["plant", "3.0"], "b")
    a.init(z_command_m=Z_TAP)
    b.init(z_command_m=Z_TAP)
    for _ in range(20):
        b.advance(Z_TAP)
        rb = b.advance(Z_TAP)
        ra = a.advance(Z_TAP, 2)
        assert ra == rb
    t0 = a.k * fmu_runner.STEP_S
    a.set("z_command_m", Z_TAP)
    a.fmu.doStep(t0, 0.009999999999999998)
    assert a.get("time")[0] == pytest.approx(t0 + 0.01, abs=1e-15)
    a.free()
    b.free()


def test_errors_return_a_status_and_a_message(fmus):
    """NaN and out-of-travel inputs, a wrong start time, steps <= 0 or not a multiple of
    the timestep, parameters after initialization: Error with a logged message, and
    the instance goes on stepping."""
    messages = []

    def log(env, status, category, message):
        messages.append(message.decode())

    a = Instance(fmus["plant", "3.0"], log=log)
    a.init(z_command_m=Z_TAP)
    good = a.advance(Z_TAP)
    cases = [
        (lambda: a.set("z_command_m", math.nan), "z_command_m = nan is not finite"),
        (lambda: a.set("z_command_m", 1.0), "beyond the stage_z travel [0, 2e-05] m"),
        (lambda: a.set("x_command_m", -1e-3), "beyond the scanner_x travel"),
        (lambda: a.fmu.doStep(1.0, 2e-4), "but the plant is at t = 0.0002 s"),
        (lambda: a.fmu.doStep(2e-4, 0.0), "communication step 0 s must be > 0"),
        (lambda: a.fmu.doStep(2e-4, -1e-4), "must be > 0"),
        (lambda: a.fmu.doStep(2e-4, 3e-5), "not a whole multiple of the MuJoCo timestep"),
        (lambda: a.set("q", 10.0), "q is a fixed parameter"),
        (lambda: a.fmu.setString([a.vr["force_model"]], ["soft"]), "force_model"),
    ]
    for call, text in cases:
        messages.clear()
        with pytest.raises(Exception, match="status 3"):
            call()
        assert any(text in m for m in messages), (text, messages)
    # nothing was applied: the next step continues the trajectory
    assert good == python_open_loop(1)[0].tolist()
    assert a.advance(fmu_runner.open_loop_command(1, Z_TAP)) == python_open_loop(2)[1].tolist()
    a.free()


def test_string_parameters_take_the_table_choices(fmus):
    """force_model and tip_shape accept exactly the choices of the probe's parameter table
    (PROBE_KEYS), and a refusal lists them."""
    messages = []

    def log(env, status, category, message):
        messages.append(message.decode())

    a = Instance(fmus["plant", "3.0"], log=log)
    for key, options in [("force_model", "dmt, hertz, lj, jkr"), ("tip_shape", "sphere, cone")]:
        for value in options.split(", "):
            assert PROBE_KEYS[key][2](value) is None
            a.fmu.setString([a.vr[key]], [value])
        for value in ["soft", options.split(", ")[0][:-1], options.split(", ")[0] + "x"]:
            messages.clear()
            with pytest.raises(Exception, match="status 3"):
                a.fmu.setString([a.vr[key]], [value])
            assert f"{key} = '{value}' is not one of {options}" in messages, messages
    a.fmu.freeInstance()


def test_invalid_parameter_is_reported_by_the_plugin(fmus):
    messages = []

    def log(env, status, category, message):
        messages.append(message.decode())

    a = Instance(fmus["plant", "3.0"], log=log)
    with pytest.raises(Exception, match="status 3"):
        a.init(q=0.2)
    assert any("q=0.2 must be > 0.5" in m for m in messages), messages
    # after reset the instance builds with valid parameters
    a.fmu.reset()
    a.init(z_command_m=Z_TAP)
    assert a.advance(Z_TAP)[1] > 0
    a.fmu.freeInstance()


def test_parameters_take_effect(fmus):
    """sample = flat removes the grating's 82.5 nm line under the tip; a stiffer
    cantilever changes the trajectory."""
    grating = Instance(fmus["plant", "3.0"], "g")
    grating.init(z_command_m=5e-6)
    flat = Instance(fmus["plant", "3.0"], "f")
    flat.init(z_command_m=5e-6, sample="flat")
    grating.advance(5e-6)
    flat.advance(5e-6)
    h_g = grating.get("surface_height_m")[0] - grating.get("stage_z_m")[0]
    h_f = flat.get("surface_height_m")[0] - flat.get("stage_z_m")[0]
    assert h_g - h_f == pytest.approx(82.5e-9, rel=1e-6)
    stiff = Instance(fmus["plant", "2.0"], "s")
    stiff.init(z_command_m=Z_TAP, k=84.0)
    assert stiff.run(0, 20)[-1, 1] != python_open_loop(20)[-1, 1]
    for x in (grating, flat, stiff):
        x.free()


@pytest.mark.parametrize("tip", [{"tip_shape": "sphere"}, {"cone_half_angle": 0.2},
                                 {"tip_shape": "cone", "cone_half_angle": 0.6}])
def test_tip_parameters_match_the_python_plant(fmus, tip):
    """10 nm off a line's edge the cone's flank raises the surface under the apex: the
    FMU's tip parameters give the Python plant's surface there, bit for bit."""
    x = -(0.75e-6 + 10e-9)  # the scanner moves the sample: the tip is over x = 0.76 um
    f = Instance(fmus["plant", "3.0"], "tip")
    f.init(z_command_m=5e-6, x_command_m=x, **tip)
    f.advance(5e-6)
    got = f.get("surface_height_m")[0] - f.get("stage_z_m")[0]
    f.free()
    probe = {"tip_shape": tip.get("tip_shape", "cone")}
    if "cone_half_angle" in tip:
        probe["cone_half_angle"] = tip["cone_half_angle"]
    plant = Plant(probe=probe)
    plant.reset(5e-6, x, 0.0)
    m = plant.step(5e-6, x, 0.0)
    assert got == m.surface_height_m - m.stage_z_m
    assert (got > 1e-9) == (probe["tip_shape"] == "cone")  # the sphere stays on the floor


def test_controller_refuses_an_unstable_filter(fmus, tmp_path):
    md = read_model_description(str(fmus["controller", "3.0"]))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    messages = []

    def log(env, status, category, message):
        messages.append(message.decode())

    f = FMU3Slave(guid=md.guid, unzipDirectory=extract(str(fmus["controller", "3.0"]), tmp_path),
                  modelIdentifier="afmsim_controller", instanceName="c")
    f.instantiate(logMessage=log)
    f.enterInitializationMode()
    f.setString([vr["q_sos"]], ["1 0 0 1 -2.1 1.2"])
    with pytest.raises(Exception, match="status 3"):
        f.exitInitializationMode()
    assert any("q_sos section 0 is unstable" in m for m in messages), messages
    f.freeInstance()


def test_mujoco_error_becomes_a_status(tmp_path):
    """The guard around every MuJoCo call: a mju_error inside it returns AFM_ERROR with
    the message, restores the host's handlers, and the process goes on to build and
    step a plant (tests/c/guard_test.c, compiled against the package's FMU binaries)."""

    cc = shutil.which("cc") or shutil.which("gcc")
    assert cc, "a C compiler is needed (the package build needs one too)"
    mj = Path(mujoco.__file__).parent
    libmujoco = sorted(mj.glob("libmujoco.so.*"))[-1]
    bins = afmfmu.binaries_dir()
    exe = tmp_path / "guard_test"
    root = HERE.parent
    subprocess.run([cc, "-std=c11", "-D_GNU_SOURCE", "-O1", f"-I{root / 'fmu'}",
                    f"-I{root / 'afmsim' / 'csrc'}", f"-I{mj / 'include'}",
                    str(HERE / "c" / "guard_test.c"), "-o", str(exe),
                    str(bins / f"libafmsim_probe.so.{_version()}"), str(libmujoco), "-lm",
                    f"-Wl,-rpath,{bins}:{mj}"], check=True)
    res = tmp_path / "resources"
    afmfmu._write_resources("plant", res)
    r = subprocess.run([str(exe), str(res)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "guard ok" in r.stdout and "plant ok" in r.stdout, r.stdout


@pytest.mark.parametrize("form", ["encoded", "trailing-slash", "localhost", "single-slash"])
def test_fmi2_resource_uri_forms(fmus, tmp_path, form):
    """FMI 2.0 importers pass the resources as a file URI in several spellings; a
    folder name with a space and a percent sign must survive all of them."""
    from ctypes import byref

    from fmpy.fmi2 import defaultCallbacks, fmi2CoSimulation

    folder = tmp_path / "unpacked 100% here"
    shutil.unpack_archive(fmus["plant", "2.0"], folder, "zip")
    res = folder / "resources"
    uri = {"encoded": res.as_uri(), "trailing-slash": res.as_uri() + "/",
           "localhost": "file://localhost" + res.as_uri()[len("file://"):],
           "single-slash": "file:" + str(res)}[form]
    md = read_model_description(str(fmus["plant", "2.0"]))
    f = FMU2Slave(guid=md.guid, unzipDirectory=str(folder), modelIdentifier="afmsim_plant",
                  instanceName="uri")
    f.callbacks = defaultCallbacks
    f.component = f.fmi2Instantiate(b"uri", fmi2CoSimulation, md.guid.encode(), uri.encode(),
                                    byref(f.callbacks), False, False)
    assert f.component, uri
    f.setupExperiment(startTime=0.0)
    f.enterInitializationMode()
    f.exitInitializationMode()
    f.doStep(0.0, 2e-4)
    f.terminate()
    f.freeInstance()


def test_fmi2_get_state_into_a_foreign_pointer(fmus):
    """FMI4j passes an uninitialised non-NULL pointer to fmi2GetFMUstate: a pointer the
    instance did not hand out is treated as NULL (a new state), never written through."""
    from ctypes import byref, c_void_p

    a = Instance(fmus["plant", "2.0"])
    a.init(z_command_m=Z_TAP)
    a.run(0, 20)
    junk = c_void_p(0x1234)
    assert a.fmu.fmi2GetFMUstate(a.fmu.component, byref(junk)) == 0
    assert junk.value not in (None, 0x1234)
    cont = a.run(20, 30)
    a.set_state(junk)
    a.k = 20
    np.testing.assert_array_equal(a.run(20, 30), cont)
    a.free()


# ---------------------------------------------------------------- tampered states

def _tamper(fmu_path: Path, *case: str) -> str:
    """fmu_tamper.py's verdict on one case, run in a process of its own: a crash of the
    host (a signal) fails the test with its return code."""
    r = subprocess.run([sys.executable, str(Path(__file__).with_name("fmu_tamper.py")),
                        str(fmu_path), *case], capture_output=True, text=True, timeout=120,
                       cwd=Path(__file__).parent)
    assert r.returncode == 0, (case, r.returncode, r.stderr[-2000:])
    return r.stdout.strip().splitlines()[-1]


def _plant_offsets() -> dict[str, int]:
    """Byte offsets in a serialized plant state (a 72-byte header, then
    mjSTATE_INTEGRATION, whose plugin states come last) of slots a tampered state
    would use to write out of bounds."""
    plant = Plant()
    return {"servo ring index": 72 + 8 * (plant.state_index("servo") + 2),
            "burst counter": 72 + 8 * plant.state_index("burst_count"),
            "step in the servo period": 72 + 8 * plant.state_index("step"),
            "modal coordinate": 72 + 8 * plant.state_index("modal")}


@pytest.mark.parametrize("fmi", afmfmu.FMI_VERSIONS)
def test_tampered_plant_states_are_refused(fmus, fmi):
    """A well-formed state (right header and size) with a slot out of its range or not
    finite is refused with an Error, never run (it used to crash the host)."""
    invalid = {"servo ring index": ("2e9", "-1", "nan", "0.5"),
               "burst counter": ("-1e6", "nan", "0.5", "1e300"),  # 2e9 is a valid count
               "step in the servo period": ("10", "-1", "nan"),
               "modal coordinate": ("nan", "inf")}  # any finite displacement can run
    for name, off in _plant_offsets().items():
        for value in invalid[name]:
            assert _tamper(fmus["plant", fmi], "slot", str(off), value) == "refused", (name,
                                                                                     value)
        assert _tamper(fmus["plant", fmi], "slot", str(off), "0") == "ok", name


@pytest.mark.parametrize("fmi", afmfmu.FMI_VERSIONS)
def test_tampered_controller_states_are_refused(fmus, fmi):
    """The RC's tick count (the fourth double after the 72-byte header) negative,
    fractional or NaN, or the PI's integral NaN: refused."""
    for off, value in ((72 + 24, "-1e12"), (72 + 24, "0.5"), (72 + 24, "nan"),
                       (72, "nan"), (72 + 8, "3")):
        assert _tamper(fmus["controller", fmi], "slot", str(off), value) == "refused"


@pytest.mark.parametrize("model", afmfmu.MODELS)
@pytest.mark.parametrize("fmi", afmfmu.FMI_VERSIONS)
def test_foreign_state_pointers_and_states_before_initialization(fmus, model, fmi):
    """A state pointer the instance never handed out: GetFMUState takes it for NULL and
    hands out a new state, FreeFMUState and SetFMUState refuse it. A state set right
    after instantiation (fmusim's --initial-fmu-state-file) is accepted, and
    initialization keeps it."""
    path = fmus[model, fmi]
    assert _tamper(path, "foreign-get") == "ok"
    assert _tamper(path, "foreign-free") == "refused"
    assert _tamper(path, "foreign-set") == "refused"
    assert _tamper(path, "preinit") == "ok"


def test_plant_set_state_refuses_a_tampered_state():
    plant = Plant()
    plant.reset(Z_TAP)
    plant.step(Z_TAP)
    good = plant.get_state()
    bad = good.copy()
    bad[plant.state_index("servo") + 2] = 2e9  # its ring index
    with pytest.raises(ValueError, match="ring index"):
        plant.set_state(bad)
    np.testing.assert_array_equal(plant.get_state(), good)  # kept its state
    bad = good.copy()
    bad[1] = np.nan
    with pytest.raises(ValueError, match="not finite"):
        plant.set_state(bad)


LOAD_CYCLES = r'''
import ctypes, _ctypes, gc, os, re, sys
d = sys.argv[1]
token = re.search(r'instantiationToken="([^"]*)"',
                  open(os.path.join(d, "modelDescription.xml")).read()).group(1)
lib = os.path.join(d, "binaries", "x86_64-linux", "afmsim_plant.so")
class MallInfo2(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in
                "arena ordblks smblks hblks hblkhd usmblks fsmblks uordblks fordblks keepcost"
                .split()]
libc = ctypes.CDLL(None)
libc.mallinfo2.restype = MallInfo2
def measure():
    # Python's own garbage (the ctypes wrappers of each cycle) goes first, so that what
    # remains is what the library kept: heap in use (glibc), resident set, mappings
    gc.collect()
    m = libc.mallinfo2()
    rss = next(int(line.split()[1]) for line in open("/proc/self/status")
               if line.startswith("VmRSS"))
    return (m.uordblks + m.hblkhd) / 1024, rss, len(open("/proc/self/maps").readlines())
def cycle():
    h = ctypes.CDLL(lib, mode=os.RTLD_LOCAL | os.RTLD_NOW)
    h.fmi3InstantiateCoSimulation.restype = ctypes.c_void_p
    h.fmi3InstantiateCoSimulation.argtypes = ([ctypes.c_char_p] * 3 + [ctypes.c_bool] * 4
                                              + [ctypes.c_void_p, ctypes.c_size_t]
                                              + [ctypes.c_void_p] * 3)
    c = h.fmi3InstantiateCoSimulation(b"x", token.encode(), (d + "/resources/").encode(),
                                      False, False, False, False, None, 0, None, None, None)
    assert c
    h.fmi3FreeInstance.argtypes = [ctypes.c_void_p]
    h.fmi3FreeInstance(c)
    handle = h._handle
    del h
    _ctypes.dlclose(handle)
for _ in range(5):
    cycle()
h0, r0, m0 = measure()
n, window = 40, 10
rss = [r0]
for _ in range(n // window):
    for _ in range(window):
        cycle()
    rss.append(measure()[1])
h1, r1, m1 = measure()
# the resident set's least growth over four windows of 10 cycles: a leak grows in every
# window, the allocator's one-time steps (up to 0.3 MB, in one window or another) do not
growth = min(b - a for a, b in zip(rss, rss[1:]))
print((h1 - h0) / n, growth / window, m1 - m0)
'''


def test_load_instantiate_free_unload_does_not_grow(fmus, tmp_path):
    """40 cycles of loading the plant FMU's library, instantiating, freeing and unloading
    it keep the process's memory flat. Each cycle used to keep about 100 KB of heap:
    MuJoCo's plugin table and first-model allocations, which a reloaded libmujoco makes
    anew. The heap in use is the exact measure (here about 0.1 KB per cycle, Python's
    own); the resident set also counts the allocator's fragmentation (0.3 KB here, once
    24 KB per cycle in CI when Python's garbage of each cycle was not yet collected), read
    as its least growth over four windows of 10 cycles, since the allocator's one-time
    steps (0.27 MB under pytest in some working folders, at one cycle or another) fall in
    one window, where a leak grows in each; and no mapping may be left behind by an
    unload."""
    d = tmp_path / "plant"
    extract(str(fmus["plant", "3.0"]), str(d))
    r = subprocess.run([sys.executable, "-c", LOAD_CYCLES, str(d)], capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    heap_kb, rss_kb, mappings = (float(v) for v in r.stdout.split())
    assert heap_kb < 5.0, (heap_kb, rss_kb)  # KB per cycle, against 100 KB before the fix
    assert rss_kb < 20.0, (heap_kb, rss_kb)
    assert mappings <= 0
