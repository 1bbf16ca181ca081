"""Runs afmsim's FMUs in independent importers, in a process of its own.

The process imports neither mujoco nor afmsim (unless the mode says so), so the
FMUs run on what they bundle. Each mode writes an array of the plant's signals,
one row per communication point: z command, stage z, amplitude, phase, mean and
peak force.

    python fmu_runner.py fmpy PLANT.fmu CONTROLLER.fmu STEPS OUT.npy
    python fmu_runner.py ecos PLANT.fmu CONTROLLER.fmu STEPS OUT.npy
    python fmu_runner.py libcosim PLANT_FMI2.fmu STEPS OUT.npy
    python fmu_runner.py fmu-then-plant PLANT.fmu STEPS OUT.npy
"""

from __future__ import annotations

import math
import sys
import tempfile

import numpy as np

SIGNALS = ("stage_z_m", "lockin_amplitude_m", "lockin_phase_rad", "mean_force_n",
           "peak_force_n")
STEP_S = 2e-4
#: closed loops: the repetitive add-on is switched on before this tick (after engage)
RC_ON_TICK = 1500


def open_loop_command(k: int, z0: float) -> float:
    """The command sequence of the open-loop runs: 5 nm at 100 Hz about z0."""
    return z0 + 5e-9 * math.sin(2 * math.pi * k / 50)


class FmpyFMU:
    """An FMU run through FMPy's low-level classes (FMI 2.0 or 3.0). log: FMI 3.0's
    logMessage callback (FMPy's default logger for FMI 2.0). The FMU is unzipped into
    a temporary folder removed with the object or at the process's exit: FMPy's own
    extract() leaves its folder behind (8 MB each, hundreds a suite run)."""

    def __init__(self, path: str, name: str, log=None) -> None:
        from fmpy import extract, read_model_description
        from fmpy.fmi2 import FMU2Slave
        from fmpy.fmi3 import FMU3Slave

        md = read_model_description(str(path))
        self.fmi3 = md.fmiVersion.startswith("3")
        self.vr = {v.name: v.valueReference for v in md.modelVariables}
        cls = FMU3Slave if self.fmi3 else FMU2Slave
        self.unzipped = tempfile.TemporaryDirectory(prefix="afmsim-test-fmu-")
        self.fmu = cls(guid=md.guid, unzipDirectory=extract(str(path), self.unzipped.name),
                       modelIdentifier=md.coSimulation.modelIdentifier, instanceName=name)
        if self.fmi3:
            self.fmu.instantiate(logMessage=log)
        else:
            self.fmu.instantiate()

    def init(self, **values: float | str) -> None:
        """Initialization at t = 0 with the given parameters and inputs."""
        if self.fmi3:
            self.fmu.enterInitializationMode(startTime=0.0)
        else:
            self.fmu.setupExperiment(startTime=0.0)
            self.fmu.enterInitializationMode()
        for k, v in values.items():
            if isinstance(v, str):
                self.fmu.setString([self.vr[k]], [v])
            else:
                self.set(k, v)
        self.fmu.exitInitializationMode()

    def set(self, name: str, value: float) -> None:
        (self.fmu.setFloat64 if self.fmi3 else self.fmu.setReal)([self.vr[name]], [value])

    def set_bool(self, name: str, value: bool) -> None:
        self.fmu.setBoolean([self.vr[name]], [value])

    def get(self, *names: str) -> list[float]:
        return (self.fmu.getFloat64 if self.fmi3 else self.fmu.getReal)(
            [self.vr[n] for n in names])

    def step(self, k: int, ticks: int = 1) -> None:
        """doStep from tick k over ticks servo periods (the communication point from a
        step counter, as a master would)."""
        self.fmu.doStep(k * STEP_S, ticks * STEP_S)


def run_fmpy(plant_path: str, ctrl_path: str, steps: int) -> np.ndarray:
    """Closed loop, controller then plant at each tick (as afmsim.scan): at tick k the
    controller reads the amplitude after plant step k-1 and its command drives plant
    step k."""
    ctrl = FmpyFMU(ctrl_path, "controller")
    ctrl.init()
    z0 = ctrl.get("z_command_m")[0]
    plant = FmpyFMU(plant_path, "plant")
    plant.init(z_command_m=z0)
    rows = [[z0, *plant.get(*SIGNALS)]]
    for k in range(steps):
        if k == RC_ON_TICK:
            ctrl.set_bool("rc_enabled", True)
        ctrl.set("amplitude_m", plant.get("lockin_amplitude_m")[0])
        ctrl.step(k)
        z = ctrl.get("z_command_m")[0]
        plant.set("z_command_m", z)
        plant.step(k)
        rows.append([z, *plant.get(*SIGNALS)])
    return np.array(rows)


def run_ecos(plant_path: str, ctrl_path: str, steps: int) -> np.ndarray:
    """Closed loop in ecos: controller FMU connected to plant FMU, no Python between.

    ecos steps every model and then copies outputs to inputs (a Jacobi scheme), so
    plant step k runs on the command computed at tick k-1: one tick more delay than
    run_fmpy's loop (tests/test_fmu_importers.py models it)."""
    from ecospy import EcosSimulation, EcosSimulationStructure
    from ecospy.lib import EcosLib

    EcosLib.set_log_level("warn")
    with EcosSimulationStructure() as ss:
        ss.add_model("ctrl", ctrl_path)
        ss.add_model("plant", plant_path)
        ss.make_real_connection("plant::lockin_amplitude_m", "ctrl::amplitude_m")
        ss.make_real_connection("ctrl::z_command_m", "plant::z_command_m")
        with EcosSimulation(structure=ss, step_size=STEP_S) as sim:
            sim.init()
            names = ["plant::z_command_m"] + [f"plant::{s}" for s in SIGNALS]
            rows = [[sim.get_real(n) for n in names]]
            for k in range(steps):
                if k == RC_ON_TICK:
                    sim.set_bool("ctrl::rc_enabled", True)
                sim.step(1)
                rows.append([sim.get_real(n) for n in names])
            sim.terminate()
    return np.array(rows)


def run_libcosim(plant_path: str, steps: int, z0: float) -> np.ndarray:
    """Open loop in libcosim (FMI 2.0): the command set before each step by its
    override manipulator, the outputs read by its last-value observer."""
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimManipulator import CosimManipulator
    from libcosimpy.CosimObserver import CosimObserver
    from libcosimpy.CosimSlave import CosimLocalSlave

    ex = CosimExecution.from_step_size(step_size=int(round(STEP_S * 1e9)))
    idx = ex.add_local_slave(CosimLocalSlave(fmu_path=plant_path, instance_name="plant"))
    vr = {v.name.decode(): v.reference for v in ex.slave_variables(idx)}
    ex.real_initial_value(idx, vr["z_command_m"], open_loop_command(0, z0))
    obs = CosimObserver.create_last_value()
    ex.add_observer(obs)
    manip = CosimManipulator.create_override()
    ex.add_manipulator(manip)
    outs = [vr[s] for s in SIGNALS]
    rows = []
    for k in range(steps):
        z = open_loop_command(k, z0)
        manip.slave_real_values(idx, [vr["z_command_m"]], [z])
        if not ex.step(1):
            raise RuntimeError(f"libcosim step {k} failed")
        rows.append([z, *obs.last_real_values(idx, outs)])
    return np.array(rows)


def run_fmu_then_plant(plant_path: str, steps: int, z0: float) -> np.ndarray:
    """The FMU loaded first, then afmsim's Python plant in the same process: both
    must run (one copy of the plugin, registered once) and agree."""
    fmu = FmpyFMU(plant_path, "plant")
    fmu.init(z_command_m=open_loop_command(0, z0))
    from afmsim.plant import Plant

    plant = Plant()
    plant.reset(open_loop_command(0, z0))
    rows = []
    for k in range(steps):
        z = open_loop_command(k, z0)
        fmu.set("z_command_m", z)
        fmu.step(k)
        m = plant.step(z)
        rows.append([*fmu.get(*SIGNALS), *(getattr(m, n) for n in (
            "stage_z_m", "lockin_amplitude_m", "lockin_phase_rad", "mean_force_n",
            "peak_force_n"))])
    return np.array(rows)


def main(argv: list[str]) -> None:
    mode = argv[0]
    if mode in ("fmpy", "ecos"):
        rows = (run_fmpy if mode == "fmpy" else run_ecos)(argv[1], argv[2], int(argv[3]))
        out = argv[4]
    elif mode == "libcosim":
        rows = run_libcosim(argv[1], int(argv[2]), float(argv[3]))
        out = argv[4]
    elif mode == "fmu-then-plant":
        rows = run_fmu_then_plant(argv[1], int(argv[2]), float(argv[3]))
        out = argv[4]
    else:
        raise SystemExit(f"unknown mode {mode!r}")
    np.save(out, rows)


if __name__ == "__main__":
    main(sys.argv[1:])
