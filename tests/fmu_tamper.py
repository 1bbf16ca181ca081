"""Tampered and foreign FMU states, each case in a process of its own (a crash of the
host is then a failed test, not the end of the run).

    python fmu_tamper.py FMU CASE [ARG]

Prints one line: 'refused' (an Error status came back), 'ok' (accepted, and the next
steps ran with finite outputs), 'step-error' (accepted, and a step after it returned
Error) or 'nan' (accepted, a step returned OK with an output not finite: never allowed).
CASE: slot OFFSET VALUE (the double at byte OFFSET of the serialized state set to
VALUE), bytes HEX (a whole serialized state), foreign-get, foreign-free, foreign-set,
preinit (a state set right after instantiation, then initialization and steps).
"""

from __future__ import annotations

import ctypes
import math
import struct
import sys

from fmpy import read_model_description
from fmu_runner import FmpyFMU


def _log(env, status, category, message) -> None:
    print(message.decode(), file=sys.stderr)


def main() -> int:
    path, case = sys.argv[1], sys.argv[2]
    a = FmpyFMU(path, "tamper", log=_log)
    plant = "stage_z_m" in a.vr
    get = a.fmu.getFMUState if a.fmi3 else a.fmu.getFMUstate
    set_ = a.fmu.setFMUState if a.fmi3 else a.fmu.setFMUstate
    ser = a.fmu.serializeFMUState if a.fmi3 else a.fmu.serializeFMUstate
    des = a.fmu.deserializeFMUState if a.fmi3 else a.fmu.deSerializeFMUstate
    outputs = [v.name for v in read_model_description(path).modelVariables
               if v.causality == "output"]

    def run(n: int, k0: int = 0) -> str:
        for k in range(k0, k0 + n):
            if not plant:
                a.set("amplitude_m", 36e-9)
            try:
                a.step(k)
            except Exception:
                return "step-error"
            if not all(math.isfinite(v) for v in a.get(*outputs)):
                return "nan"
        return "ok"

    if case == "preinit":
        b = FmpyFMU(path, "source")
        b.init(**({"z_command_m": 9.8815e-6} if plant else {}))
        for k in range(20):
            b.step(k)
        bget = b.fmu.getFMUState if b.fmi3 else b.fmu.getFMUstate
        bser = b.fmu.serializeFMUState if b.fmi3 else b.fmu.serializeFMUstate
        state = des(bser(bget()))
        try:
            set_(state)
        except Exception:
            print("refused")
            return 0
        a.init()
        print(run(5, 20))
        return 0
    a.init(**({"z_command_m": 9.8815e-6} if plant else {}))
    run(20)
    blob = bytearray(ser(get()))
    try:
        if case == "slot":
            off, value = int(sys.argv[3]), float(sys.argv[4])
            blob[off:off + 8] = struct.pack("<d", value)
            set_(des(bytes(blob)))
        elif case == "bytes":
            set_(des(bytes.fromhex(sys.argv[3])))
        elif case == "foreign-get":
            fake = ctypes.c_void_p(id(blob))  # a pointer the instance never handed out
            fn = a.fmu.fmi3GetFMUState if a.fmi3 else a.fmu.fmi2GetFMUstate
            fn(a.fmu.component, ctypes.byref(fake))  # taken as NULL: a new state
            set_(fake)
            print(run(5, 20))
            return 0
        elif case == "foreign-free":
            fake = ctypes.c_void_p(id(blob))
            fn = a.fmu.fmi3FreeFMUState if a.fmi3 else a.fmu.fmi2FreeFMUstate
            fn(a.fmu.component, ctypes.byref(fake))
        elif case == "foreign-set":
            set_(ctypes.c_void_p(id(blob)))
        else:
            raise SystemExit(f"unknown case {case}")
    except Exception:
        print("refused")
        return 0
    print(run(5, 20))
    return 0


if __name__ == "__main__":
    sys.exit(main())
