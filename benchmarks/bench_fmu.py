"""Overhead of stepping the plant through its FMU against the in-process Python plant.

The benchmark of bench_plant.py (steady tapping on a grating line, the scanner moving
along the line) run side by side: the Python Plant, and the plant FMU (FMI 3.0 and
2.0) given the same commands each servo tick and read back (all 16 outputs), once
through FMPy's Python methods (what a Python master pays) and once through the FMI C
functions with the ctypes arrays made once (what the FMU itself costs). Repetitions
alternate between the runs so that the machine's noise falls on all of them; the
median wall time per tick is compared.

    python benchmarks/bench_fmu.py [--seconds 0.2] [--repeats 5]
"""

from __future__ import annotations

import argparse
import ctypes
import os
import statistics
import tempfile
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from fmpy import extract, read_model_description  # noqa: E402
from fmpy.fmi2 import FMU2Slave  # noqa: E402
from fmpy.fmi3 import FMU3Slave  # noqa: E402

from afmsim import Plant  # noqa: E402
from afmsim import fmu as afmfmu  # noqa: E402
from afmsim.plant import measurement_fields  # noqa: E402

Z = 9.8815e-6  # about 0.7 of the free amplitude on a grating line
SPEED = 3e-6   # m/s
T = 2e-4
OUTPUTS = measurement_fields()  # the plant FMU outputs every field of the row


def y_of(i: int) -> float:
    return -1.5e-6 + SPEED * (i + 1) * T


def python_run(n: int) -> float:
    plant = Plant()
    plant.reset(Z, 0.0, y_of(-1))
    t0 = time.perf_counter()
    for i in range(n):
        plant.step(Z, 0.0, y_of(i))
    return (time.perf_counter() - t0) / n


class FmuRun:
    """The FMU through FMPy's Python methods (raw=False), or through its C functions
    with the ctypes arrays made once (raw=True: what the FMU itself costs); fidelity: its
    parameter of that name (None: the model's, full)."""

    def __init__(self, path: str, raw: bool = False, fidelity: str | None = None) -> None:
        self.raw, self.fidelity = raw, fidelity
        self.md = read_model_description(path)
        # unzipped beside the FMU, in the caller's temporary folder that removes both
        self.dir = extract(path, tempfile.mkdtemp(dir=os.path.dirname(path)))
        self.fmi3 = self.md.fmiVersion.startswith("3")
        self.vr = {v.name: v.valueReference for v in self.md.modelVariables}

    def __call__(self, n: int) -> float:
        cls = FMU3Slave if self.fmi3 else FMU2Slave
        f = cls(guid=self.md.guid, unzipDirectory=self.dir,
                modelIdentifier=self.md.coSimulation.modelIdentifier, instanceName="bench")
        f.instantiate()
        ins = [self.vr["z_command_m"], self.vr["x_command_m"], self.vr["y_command_m"]]
        outs = [self.vr[o] for o in OUTPUTS]
        if self.fmi3:
            f.enterInitializationMode(startTime=0.0)
            set_, get = f.setFloat64, f.getFloat64
        else:
            f.setupExperiment(startTime=0.0)
            f.enterInitializationMode()
            set_, get = f.setReal, f.getReal
        set_(ins, [Z, 0.0, y_of(-1)])
        if self.fidelity:
            f.setString([self.vr["fidelity"]], [self.fidelity])
        f.exitInitializationMode()
        if self.raw:
            dt = self._raw(f, ins, outs, n)
        else:
            t0 = time.perf_counter()
            for i in range(n):
                set_(ins, [Z, 0.0, y_of(i)])
                f.doStep(i * T, T)
                get(outs)
            dt = (time.perf_counter() - t0) / n
        f.terminate()
        f.freeInstance()
        return dt


    def _raw(self, f, ins, outs, n: int) -> float:
        vin = (ctypes.c_uint * len(ins))(*ins)
        vout = (ctypes.c_uint * len(outs))(*outs)
        x = (ctypes.c_double * len(ins))()
        y = (ctypes.c_double * len(outs))()
        c = f.component
        if self.fmi3:
            flags = [ctypes.c_bool() for _ in range(3)]
            last = ctypes.c_double()
            refs = [ctypes.byref(b) for b in flags] + [ctypes.byref(last)]
            set_, step, get = f.fmi3SetFloat64, f.fmi3DoStep, f.fmi3GetFloat64
            t0 = time.perf_counter()
            for i in range(n):
                x[0], x[2] = Z, y_of(i)
                set_(c, vin, len(ins), x, len(ins))
                step(c, i * T, T, True, *refs)
                get(c, vout, len(outs), y, len(outs))
        else:
            set_, step, get = f.fmi2SetReal, f.fmi2DoStep, f.fmi2GetReal
            t0 = time.perf_counter()
            for i in range(n):
                x[0], x[2] = Z, y_of(i)
                set_(c, vin, len(ins), x)
                step(c, i * T, T, True)
                get(c, vout, len(outs), y)
        return (time.perf_counter() - t0) / n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=0.2, help="simulated s per repetition")
    ap.add_argument("--repeats", type=int, default=5, help="repetitions of each (default 5)")
    args = ap.parse_args()
    n = max(1, int(round(args.seconds / T)))
    with tempfile.TemporaryDirectory() as tmp:
        p3 = str(afmfmu.build_fmu("plant", "3.0", tmp))
        p2 = str(afmfmu.build_fmu("plant", "2.0", tmp))
        runs = {"python Plant": python_run,
                "FMI 3.0, FMPy methods": FmuRun(p3),
                "FMI 2.0, FMPy methods": FmuRun(p2),
                "FMI 3.0, C calls": FmuRun(p3, raw=True),
                "FMI 2.0, C calls": FmuRun(p2, raw=True)}
        times: dict[str, list[float]] = {k: [] for k in runs}
        for _ in range(args.repeats):
            for name, fn in runs.items():
                times[name].append(fn(n))
    base = statistics.median(times["python Plant"])
    print(f"{'plant stepped by':28s} {'us / tick':>10s} {'vs Python':>10s}")
    for name, ts in times.items():
        med = statistics.median(ts)
        print(f"{name:28s} {med * 1e6:10.1f} {med / base - 1:+10.1%}")
    print(f"({n} ticks per repetition, {args.repeats} repetitions, medians)")


if __name__ == "__main__":
    main()
