"""Scenarios of the reference paper, run on the plant. Each returns plain results and
never prints.

Stage tracking (Section VI-A): a square-wave z reference with the probe far from
the sample, PI against PI + repetitive controller, designed by afmsim.design.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from afmsim import control, loop
from afmsim.design import Z0_M, StageDesign
from afmsim.plant import Plant

# isort: split
# kept for compatibility (users' code): the stage's design moved to afmsim.design
from afmsim.design import NbReading, design_for_stage, identify_stage, identify_stage_data, read_nb  # noqa: E501, F401


def square_wave(f_hz: float, amplitudes_m: list[float] | np.ndarray, dt: float) -> np.ndarray:
    """Square wave of frequency f_hz, one period per amplitude (peak-to-peak), about 0:
    +a/2 in the first half period, -a/2 in the second."""
    n = int(round(1 / (f_hz * dt)))
    if n < 2:
        raise ValueError(f"f_hz={f_hz!r} is too high for the sample time {dt!r} s")
    half = np.where(np.arange(n) < n // 2, 0.5, -0.5)
    return np.concatenate([a * half for a in amplitudes_m])


@dataclass
class TrackingResult:
    """One tracking run: time (s), reference, stage position and command (m)."""

    name: str
    period: int
    time_s: np.ndarray
    reference_m: np.ndarray
    position_m: np.ndarray
    command_m: np.ndarray
    meta: dict = field(default_factory=dict)

    @property
    def error_m(self) -> np.ndarray:
        return self.reference_m - self.position_m

    def _per_period(self) -> np.ndarray:
        n = self.error_m.size // self.period
        return self.error_m[:n * self.period].reshape(n, self.period)

    @property
    def rms_per_period_m(self) -> np.ndarray:
        return np.sqrt(np.mean(self._per_period() ** 2, axis=1))

    @property
    def mean_abs_per_period_m(self) -> np.ndarray:
        return np.mean(np.abs(self._per_period()), axis=1)


def track(plant: Plant, ctrl: control.PIRC, reference_m: np.ndarray, period: int,
          name: str, z0_m: float = Z0_M,
          progress: Callable[[int], None] | None = None,
          compiled: bool = True) -> TrackingResult:
    """Run the stage in closed loop on a reference about z0_m, one command per servo tick:
    e = r - y from the stage sensor, z command = z0_m + controller output. compiled runs
    500 ticks per call in C (afmsim.loop); False steps the plant from Python, with the
    same numbers bit for bit."""
    ctrl.reset()
    if ctrl.rc_enabled:
        ctrl.set_rc(False)
        ctrl.set_rc(True)
    m = plant.reset(z0_m)
    n = reference_m.size
    y = np.empty(n)
    z = np.empty(n)
    for k0 in range(0, n, 500):
        k1 = min(k0 + 500, n)
        if compiled:
            run = loop.run_tracking(plant, ctrl, reference_m[k0:k1], z0_m, m.stage_z_m)
            y[k0:k1] = run.measured_m
            z[k0:k1] = run.z_command_m
            m = run.last
        else:
            for k in range(k0, k1):
                y[k] = m.stage_z_m - z0_m
                z[k] = z0_m + ctrl.update(reference_m[k] - y[k])
                m = plant.step(z[k])
        if progress:
            progress(k1 - k0)
    t = np.arange(n) * plant.servo_period_s
    return TrackingResult(name, period, t, reference_m, y, z,
                          {"kp": ctrl.kp, "ki": ctrl.ki, "rc": ctrl.rc_enabled,
                           "nq": ctrl.nq, "nb": ctrl.nb})


def tracking_experiments(plant: Plant, design: StageDesign, periods: int = 6,
                         progress: Callable[[int], None] | None = None
                         ) -> dict[str, TrackingResult]:
    """The paper's stage experiments: 100 nm square waves at 1 Hz and 7 Hz, PI against
    PI + RC; and 1 Hz square waves whose amplitude jumps 5 -> 80 nm and 80 -> 5 nm."""
    dt = plant.servo_period_s
    travel = plant.travel_m["stage_z"]
    out = {}
    cases = [(f"{f:g} Hz", f, [100e-9] * periods) for f in (1.0, 7.0)]
    half = periods // 2
    cases += [("5 -> 80 nm", 1.0, [5e-9] * half + [80e-9] * (periods - half)),
              ("80 -> 5 nm", 1.0, [80e-9] * half + [5e-9] * (periods - half))]
    for label, f, amps in cases:
        n = int(round(1 / (f * dt)))
        ref = square_wave(f, amps, dt)
        for rc in (False, True):
            name = f"{label}, {'PI+RC' if rc else 'PI'}"
            ctrl = design.controller(n, rc, travel[0] - Z0_M, travel[1] - Z0_M)
            out[name] = track(plant, ctrl, ref, n, name, progress=progress)
    return out


def total_ticks(plant: Plant, periods: int = 6) -> int:
    dt = plant.servo_period_s
    per = [int(round(1 / (f * dt))) * periods for f in (1.0, 7.0, 1.0, 1.0)]
    return 2 * sum(per)
