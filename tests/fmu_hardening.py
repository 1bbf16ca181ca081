"""FMU cases of issue 30, each in a process of its own (a crash of the host is then a
failed test, not the end of the run): restoring a state after an Error, a state passed
by value to FreeFMUState, and configurations refused at initialization.

    python fmu_hardening.py FMU CASE [ARG...]

Prints one line, the verdict (the FMU's messages go to stderr):
restore-after-error  'restored' when a step failed inside the model, GetFMUState was
                     then refused, and SetFMUState of a state retrieved before (as it
                     was, and serialized then deserialized in the error state) was
                     accepted each time and the steps after it gave, bit for bit, what
                     they gave from that state before the error; else what differed.
free-by-value        'refused, intact' when FreeFMUState given a state (not its address)
                     with three states alive returned Error, and each state could still
                     be serialized, set and freed; else what happened.
init NAME=VALUE...   'refused' when initialization with these parameters returned
                     Error, else 'ok' (after one step).
"""

from __future__ import annotations

import ctypes
import sys

from fmu_runner import FmpyFMU

Z_TAP = 9.8815e-6  # about 0.7 of the free amplitude on the grating line
AMPLITUDE = 36e-9  # the controller's input in its runs: near the setpoint


def _log(env, status, category, message) -> None:
    print(message.decode(), file=sys.stderr)


class Case:
    """One instance of the FMU under test, with the state calls of its FMI version."""

    def __init__(self, path: str) -> None:
        self.a = FmpyFMU(path, "hardening", log=_log)
        f = self.a.fmu
        self.plant = "stage_z_m" in self.a.vr
        v3 = self.a.fmi3
        self.get_state = f.getFMUState if v3 else f.getFMUstate
        self.set_state = f.setFMUState if v3 else f.setFMUstate
        self.free_state = f.freeFMUState if v3 else f.freeFMUstate
        self.serialize = f.serializeFMUState if v3 else f.serializeFMUstate
        self.deserialize = f.deserializeFMUState if v3 else f.deSerializeFMUstate
        self.raw_free = f.fmi3FreeFMUState if v3 else f.fmi2FreeFMUstate
        self.out = "lockin_amplitude_m" if self.plant else "z_command_m"
        self.k = 0

    def init(self, **params: float) -> None:
        f, vr = self.a.fmu, self.a.vr
        if self.a.fmi3:
            f.enterInitializationMode(startTime=0.0)
        else:
            f.setupExperiment(startTime=0.0)
            f.enterInitializationMode()
        for name, value in params.items():
            if isinstance(value, int):
                (f.setInt32 if self.a.fmi3 else f.setInteger)([vr[name]], [value])
            else:
                self.a.set(name, value)
        f.exitInitializationMode()

    def run(self, n: int) -> list[float]:
        """n steps at the nominal inputs; the output after each."""
        rows = []
        for _ in range(n):
            if self.plant:
                self.a.set("z_command_m", Z_TAP)
            else:
                self.a.set("amplitude_m", AMPLITUDE)
            self.a.step(self.k)
            self.k += 1
            rows.append(self.a.get(self.out)[0])
        return rows

    def fail_a_step(self) -> bool:
        """An input the FMU accepts that makes the model fail inside a step: a drive
        that makes the plant unstable, an amplitude whose error overflows for the
        controller (whose setpoint is 1e308 in this case)."""
        if self.plant:
            self.a.set("drive_amplitude_m", 2e9)
        else:
            self.a.set("amplitude_m", -1e308)
        try:
            self.a.step(self.k)
        except Exception:
            return True
        return False

    def refused(self, call, *args) -> bool:
        try:
            call(*args)
        except Exception:
            return True
        return False


def restore_after_error(c: Case) -> str:
    c.init(**({"z_command_m": Z_TAP} if c.plant else {"setpoint_m": 1e308}))
    c.run(20)
    k0, state = c.k, c.get_state()
    blob = c.serialize(state)
    before = c.run(10)
    for how in ("as retrieved", "deserialized in the error state"):
        if not c.fail_a_step():
            return f"the step did not fail ({how})"
        if not c.refused(c.get_state):
            return "GetFMUState was accepted in the error state"
        if not c.refused(c.a.step, c.k):
            return "a step was accepted in the error state"
        try:
            c.set_state(state if how == "as retrieved" else c.deserialize(blob))
        except Exception as e:
            return f"SetFMUState refused ({how}): {e}"
        c.k = k0
        after = c.run(10)
        if after != before:
            return f"the steps after the restore differ ({how}): {after} != {before}"
    return "restored"


def free_by_value(c: Case) -> str:
    c.init(**({"z_command_m": Z_TAP} if c.plant else {}))
    states, blobs = [], []
    for _ in range(3):
        c.run(3)
        states.append(c.get_state())
        blobs.append(c.serialize(states[-1]))
    newest = states[-1]
    # the state itself where the address of the variable that holds it is expected
    by_value = ctypes.cast(ctypes.c_void_p(newest.value), ctypes.POINTER(ctypes.c_void_p))
    if not c.refused(c.raw_free, c.a.fmu.component, by_value):
        return "FreeFMUState of a state passed by value returned OK"
    for s, blob in zip(states, blobs, strict=True):
        if c.serialize(s) != blob:
            return "a state changed"
        c.set_state(s)
        c.free_state(s)
    return "refused, intact"


def init_with(c: Case, args: list[str]) -> str:
    params: dict[str, float] = {}
    for arg in args:
        name, value = arg.split("=")
        params[name] = int(value) if name.startswith("rc_") else float(value)
    try:
        c.init(**params)
    except Exception:
        return "refused"
    c.run(1)
    return "ok"


def main() -> int:
    path, case = sys.argv[1], sys.argv[2]
    c = Case(path)
    if case == "restore-after-error":
        print(restore_after_error(c))
    elif case == "free-by-value":
        print(free_by_value(c))
    elif case == "init":
        print(init_with(c, sys.argv[3:]))
    else:
        raise SystemExit(f"unknown case {case}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
