"""Issue 30's FMU and plant-state cases: a restore after an Error, a state passed by value
to FreeFMUState, controller configurations whose checks overflowed, restored states with
finite but absurd values, and the finite sentinels of get_state.

Each FMU case runs in a process of its own (tests/fmu_hardening.py, tests/fmu_tamper.py),
so that a crash of the host is a failed test and not the end of the run.
"""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from afmsim import _native
from afmsim import fmu as afmfmu
from afmsim.control import PIRC
from afmsim.plant import Plant

HERE = Path(__file__).parent
Z_TAP = 9.8815e-6   # about 0.7 of the free amplitude on the grating line
HEADER = 72         # bytes of the plant FMU state's header, before mjSTATE_INTEGRATION
RC_LIMIT = 2**25    # the longest RC period, samples (afm_control.h)


def _script(name: str, *args: str) -> tuple[str, str]:
    """The verdict line of tests/<name> run on args in a process of its own, and what the
    FMU logged (stderr, and stdout where FMPy's FMI 2.0 logger writes); a crash of the
    host (a signal) fails the test."""
    r = subprocess.run([sys.executable, str(HERE / name), *map(str, args)],
                       capture_output=True, text=True, timeout=300, cwd=HERE)
    assert r.returncode == 0, (args, r.returncode, r.stderr[-2000:])
    return r.stdout.strip().splitlines()[-1], r.stdout + r.stderr


def _probe_layout(plant: Plant) -> dict[str, int]:
    """Indices in get_state() of the probe's scalar slots and demodulator stages."""
    return {"modal": plant.state_index("modal"), "scalars": plant.state_index("theta"),  # slot 0
            "lockin": plant.state_index("lockin"), "rms": plant.state_index("rms")}


# ---------------------------------------------------------------- restore after an Error

@pytest.mark.parametrize("model", afmfmu.MODELS)
@pytest.mark.parametrize("fmi", afmfmu.FMI_VERSIONS)
def test_restore_after_an_error_steps_again(fmus, model, fmi):
    """FMI 2.0 (2.1.3, fmi2Error) and 3.0 (fmi3Error) let the importer restore a state
    retrieved before an Error. A step that fails inside the model (an unstable plant, an
    overflowing controller error) puts the instance in the error state: no step and no
    GetFMUState there, but SetFMUState of an earlier state, as retrieved or serialized
    and deserialized in the error state, is accepted and the steps after it repeat, bit
    for bit, those run from it before the error. (They used to be refused: "not
    initialized or the state is truncated".)"""
    verdict, log = _script("fmu_hardening.py", fmus[model, fmi], "restore-after-error")
    assert verdict == "restored", log[-2000:]
    assert "unstable" in log if model == "plant" else "diverged" in log


# ---------------------------------------------------------------- FreeFMUState by value

@pytest.mark.parametrize("model", afmfmu.MODELS)
@pytest.mark.parametrize("fmi", afmfmu.FMI_VERSIONS)
def test_free_of_a_state_passed_by_value_touches_no_other(fmus, model, fmi):
    """FreeFMUState given a state itself where the address of the variable holding it is
    expected, with three states alive: refused with an Error and a message, and every
    state is still intact, settable and freeable. (It used to free the next state in the
    instance's list, return OK, and lose the older ones: 12 KB lost under valgrind.)"""
    verdict, log = _script("fmu_hardening.py", fmus[model, fmi], "free-by-value")
    assert verdict == "refused, intact", log[-2000:]
    assert "address of a state variable is expected" in log


# ---------------------------------------------------------------- controller checks

@pytest.mark.parametrize("fmi", afmfmu.FMI_VERSIONS)
@pytest.mark.parametrize("params, names", [
    # rc_nq + rc_nb wrapped negative in C int and passed nq + nb < period
    (("rc_period=100", "rc_nq=2147483000", "rc_nb=1000"),
     ("rc_nq = 2147483000", "rc_nq + rc_nb < rc_period")),
    (("rc_period=100", "rc_nq=50", "rc_nb=2147483600"),
     ("rc_nb = 2147483600", "rc_nq + rc_nb < rc_period")),
    # reserved 16 GiB, and GetFMUState failed with "out of memory" (the size overflowed)
    (("rc_period=2147483647", "rc_nq=0", "rc_nb=0"),
     ("rc_period = 2147483647", f"limit of {RC_LIMIT}")),
    ((f"rc_period={RC_LIMIT + 1}",), (f"rc_period = {RC_LIMIT + 1}", f"limit of {RC_LIMIT}")),
    # the output limits z_offset - z_max and z_offset - z_min collapse to one value
    (("z_offset_m=1e12",), ("z_offset_m = 1e+12 m", "round to one value")),
])
def test_overflowing_controller_configurations_are_refused_at_initialization(
        fmus, fmi, params, names):
    verdict, log = _script("fmu_hardening.py", fmus["controller", fmi], "init", *params)
    assert verdict == "refused", log[-2000:]
    for name in names:
        assert name in log, (name, log[-2000:])
    assert "out of memory" not in log


@pytest.mark.parametrize("fmi", afmfmu.FMI_VERSIONS)
def test_the_longest_rc_period_runs(fmus, fmi):
    """The limit itself is accepted: a 256 MiB memory, initialized and stepped."""
    verdict, log = _script("fmu_hardening.py", fmus["controller", fmi], "init",
                           f"rc_period={RC_LIMIT}", "rc_nq=1", "rc_nb=1")
    assert verdict == "ok", log[-2000:]


def test_python_controller_refuses_the_same_periods():
    """afmsim.control.PIRC runs the same C code: a period beyond its limit is refused
    there too, naming the limit (not a bare MemoryError or a ctypes overflow)."""
    q = b = None
    from afmsim.control import DiscreteFilter

    q = DiscreteFilter(np.array([1.0]), np.array([1.0]), 2e-4, name="q")
    b = DiscreteFilter(np.array([1.0]), np.array([1.0]), 2e-4, name="b")
    for period in (RC_LIMIT + 1, 2**31, 2**40):
        with pytest.raises(ValueError, match=f"period={period} samples is beyond the limit "
                                             f"of {RC_LIMIT}"):
            PIRC(1.0, 1.0, 2e-4, -1.0, 1.0, q, b, period, 1, 1)
    with pytest.raises(ValueError, match="nq \\+ nb < period"):
        PIRC(1.0, 1.0, 2e-4, -1.0, 1.0, q, b, 100, 2**31 - 10, 20)


# ---------------------------------------------------------------- absurd restored states

@pytest.fixture(scope="module")
def layout() -> dict[str, int]:
    return _probe_layout(Plant())


@pytest.mark.parametrize("fmi", afmfmu.FMI_VERSIONS)
def test_restored_absurd_demodulator_values_are_refused(fmus, fmi, layout):
    """A lock-in stage of 1e300 passed the state check, and the steps after returned OK
    with lockin_amplitude_m = +inf. The demodulators' stages are low-passes of unit DC gain of
    the deflection (times cos or sin) and of its square, so no cantilever's state holds
    more than 1 m there, nor a negative mean square: such states are refused. The
    unchanged slot (0 written) runs."""
    path = fmus["plant", fmi]
    cases = {layout["lockin"]: ("1e300", "-2", "1.0000001"), layout["rms"]: ("-1e-30", "1e300")}
    for index, values in cases.items():
        off = str(HEADER + 8 * index)
        for value in values:
            verdict, log = _script("fmu_tamper.py", path, "slot", off, value)
            assert verdict == "refused", (index, value, log[-1500:])
            assert "filter value" in log
        assert _script("fmu_tamper.py", path, "slot", off, "0")[0] == "ok"


@pytest.mark.parametrize("fmi", afmfmu.FMI_VERSIONS)
def test_no_step_returns_ok_with_an_output_not_finite(fmus, fmi, layout):
    """Finite values pass the state check where no clear bound exists, and some overflow
    an output: the servo period's impulse of 1.7e308 N s gives a mean force of
    1.7e308 / 0.2 ms = inf (the step returned OK with it), a modal coordinate of 1.7e308
    a deflection MuJoCo finds unstable. The step after such a state returns Error,
    naming the output, never OK with an output not finite."""
    path = fmus["plant", fmi]
    impulse = str(HEADER + 8 * (layout["scalars"] + _native.state_slot("acc_impulse")))
    verdict, log = _script("fmu_tamper.py", path, "slot", impulse, "1.7e308")
    assert verdict == "step-error", log[-1500:]
    assert "diverged" in log and "mean_force_n = inf" in log
    modal = str(HEADER + 8 * layout["modal"])
    verdict, log = _script("fmu_tamper.py", path, "slot", modal, "1.7e308")
    assert verdict in ("refused", "step-error"), log[-1500:]


def test_python_plant_refuses_absurd_states_and_diverging_steps(layout):
    """The Python plant shares the check: a lock-in stage of 1e300 is refused (it used to
    be taken, the next step reporting amplitude +inf), and the plant keeps its state; a
    step whose outputs are not all finite raises the diverged FloatingPointError."""
    plant = Plant()
    plant.reset(Z_TAP)
    plant.step(Z_TAP)
    good = plant.get_state()
    bad = good.copy()
    bad[layout["lockin"]] = 1e300
    with pytest.raises(ValueError, match="lock-in filter value"):
        plant.set_state(bad)
    np.testing.assert_array_equal(plant.get_state(), good)
    bad = good.copy()
    bad[layout["scalars"] + _native.state_slot("acc_impulse")] = 1.7e308
    plant.set_state(bad)  # finite: taken, but its mean force overflows
    with pytest.raises(FloatingPointError, match="diverged"):
        plant.step(Z_TAP)


# ---------------------------------------------------------------- finite sentinels

def test_get_state_is_finite_and_the_extrema_start_at_dbl_max(layout):
    """get_state() held -inf and +inf in three slots (the running peak force and smallest
    gap, and the last period's smallest gap before one ended) though restored states are
    checked finite; they start at -DBL_MAX and DBL_MAX now, which any finite force or gap
    replaces as an infinity would (the default scan and the FMU-vs-Plant runs are
    bit-identical: tests/test_fmu.py, tests/test_scan.py). min_gap_m reads DBL_MAX until
    the first servo period ends."""
    plant = Plant()
    m0 = plant.reset(Z_TAP)
    assert np.isfinite(plant.get_state()).all()
    assert m0.min_gap_m == sys.float_info.max and m0.peak_indentation_m == 0.0
    s = plant.get_state()
    slot = layout["scalars"]
    assert s[slot + _native.state_slot("acc_fmax")] == -sys.float_info.max
    assert s[slot + _native.state_slot("acc_gmin")] == sys.float_info.max
    for _ in range(3):
        m = plant.step(Z_TAP)
        assert np.isfinite(plant.get_state()).all()
    assert abs(m.min_gap_m) < 1e-6 and math.isfinite(m.peak_force_n)  # a gap, or an indentation
    plant.set_state(s)  # the sentinels pass the (finite) check


def test_compiled_and_python_loops_stop_at_the_same_overflowing_tick(layout):
    """The compiled loop (afm_loop.c) checked only the deflection and the three sensors,
    as Plant.step did: from a state whose impulse overflows the mean force, Plant.step now
    raises, and the compiled line must raise the same error at the same tick, with the
    plant where the Python loop left it."""
    from afmsim import loop
    from afmsim.control import PIRC

    states, errors = [], []
    for compiled in (False, True):
        plant = Plant()
        plant.reset(Z_TAP)
        for _ in range(3):
            plant.step(Z_TAP)
        s = plant.get_state()
        s[layout["scalars"] + _native.state_slot("acc_impulse")] = 1.7e308
        plant.set_state(s)
        ctrl = PIRC(0.0, 0.0, plant.servo_period_s)  # holds z: the loop's own arithmetic
        x = np.zeros(5)
        with pytest.raises(FloatingPointError, match="diverged") as err:
            if compiled:
                loop.run_line(plant, ctrl, 0.0, Z_TAP, 0.0, x, x)
            else:
                for xi in x:
                    plant.step(Z_TAP - ctrl.update(0.0), xi, xi)
        errors.append(str(err.value))
        states.append(plant.get_state())
    assert errors[0] == errors[1]
    np.testing.assert_array_equal(states[0], states[1])
