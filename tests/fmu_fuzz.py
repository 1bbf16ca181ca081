"""A random sequence of FMI calls on one FMU instance, in a process of its own (so
that a crash is a failed test): `python fmu_fuzz.py FMU OPS_JSON`. Every call that
returns an error status is caught; the script prints 'survived' if the host lived
through the whole sequence. Used by tests/test_fuzz.py and benchmarks/fuzz.py.

OPS_JSON: a list of [name, args...]: enter_init, exit_init, step (ticks), get_state,
set_state (index), free_state (index), serialize (index), deserialize (index, edits:
[[byte offset, float64 value], ...] and an optional truncation), reset, terminate,
set (variable, value).
"""

from __future__ import annotations

import json
import struct
import sys

from fmu_runner import STEP_S, FmpyFMU


def main() -> int:
    path, ops = sys.argv[1], json.loads(sys.argv[2])
    a = FmpyFMU(path, "fuzz")
    f = a.fmu
    fmi3 = a.fmi3
    states: list = []
    blobs: list[bytes] = []
    t = [0.0]
    for op in ops:
        name, args = op[0], op[1:]
        try:
            if name == "enter_init":
                if fmi3:
                    f.enterInitializationMode(startTime=0.0)
                else:
                    f.setupExperiment(startTime=0.0)
                    f.enterInitializationMode()
            elif name == "exit_init":
                f.exitInitializationMode()
            elif name == "step":
                f.doStep(t[0], args[0] * STEP_S)
                t[0] += args[0] * STEP_S
            elif name == "get_state":
                states.append(f.getFMUState() if fmi3 else f.getFMUstate())
            elif name == "set_state" and states:
                (f.setFMUState if fmi3 else f.setFMUstate)(states[args[0] % len(states)])
            elif name == "free_state" and states:
                s = states.pop(args[0] % len(states))
                (f.freeFMUState if fmi3 else f.freeFMUstate)(s)
            elif name == "serialize" and states:
                s = states[args[0] % len(states)]
                blobs.append((f.serializeFMUState if fmi3 else f.serializeFMUstate)(s))
            elif name == "deserialize" and blobs:
                blob = bytearray(blobs[args[0] % len(blobs)])
                for off, value in args[1]:
                    off %= max(len(blob) - 7, 1)
                    blob[off:off + 8] = struct.pack("<d", value)
                if len(args) > 2 and args[2]:
                    blob = blob[:args[2] % (len(blob) + 1)]
                states.append((f.deserializeFMUState if fmi3 else f.deSerializeFMUstate)(
                    bytes(blob)))
            elif name == "reset":
                f.reset()
                t[0] = 0.0
            elif name == "terminate":
                f.terminate()
            elif name == "set" and args[0] in a.vr:
                a.set(args[0], args[1])
        except Exception:  # an error status: the FMU said no, the host lives on
            pass
    f.freeInstance()
    print("survived")
    return 0


if __name__ == "__main__":
    sys.exit(main())
