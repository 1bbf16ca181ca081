"""The closed loop as a system: the SSP (controller FMU on plant FMU, FMI 2.0) run by
FMPy's SSP master, and the container FMU holding both, run by FMPy, against the same
schedule on the Python plant, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest
from fmpy import simulate_fmu
from fmpy.ssp.simulation import simulate_ssp
from fmpy.validation import validate_fmu
from test_fmu import default_scan_loop  # tests/ is on the path (pytest's rootdir mode)

from afmsim import fmu as afmfmu

STEPS = 500  # 0.1 s: the loop engages from where the schedule starts it and taps
COLUMNS = ("controller.z_command_m", "plant.lockin_amplitude_m", "plant.stage_z_m",
           "plant.mean_force_n", "plant.peak_force_n")


def jacobi_loop(steps: int, plant_start_z: float | None) -> np.ndarray:
    """Both FMUs step on the values of the previous step (FMPy's SSP master and the
    container): at step k the controller reads the amplitude after plant step k-1 and
    plant step k runs on the command of controller step k-1. plant_start_z: the z the
    plant is initialized at and its first command (None: the controller's initial
    output z0, as the container initializes it; the SSP master starts both of its
    connections at 0). The controller is the controller FMU's default design."""
    plant, ctrl, a_set, z0 = default_scan_loop()
    z_in = z0 if plant_start_z is None else plant_start_z
    m = plant.reset(z_in)
    amp_in = m.lockin_amplitude_m if plant_start_z is None else 0.0
    rows = []
    for _ in range(steps):
        z_out = z0 - ctrl.update(a_set - amp_in)
        m = plant.step(z_in)
        rows.append([z_out, m.lockin_amplitude_m, m.stage_z_m, m.mean_force_n,
                     m.peak_force_n])
        amp_in, z_in = m.lockin_amplitude_m, z_out
    return np.array(rows)


@pytest.fixture(scope="module")
def fmi2(fmus):
    return {m: fmus[m, "2.0"] for m in afmfmu.MODELS}


def test_ssp_in_fmpy_is_the_jacobi_loop(fmi2, tmp_path):
    ssp = afmfmu.build_ssp(tmp_path, fmi2, stop_s=STEPS * 2e-4)
    r = simulate_ssp(str(ssp), stop_time=STEPS * 2e-4 - 1e-4, step_size=2e-4)
    got = np.column_stack([r[c] for c in COLUMNS])
    expected = jacobi_loop(STEPS, 0.0)
    assert got.shape == expected.shape
    np.testing.assert_array_equal(got, expected)
    a_set = 0.7 * 52e-9
    assert abs(got[-1, 1] / a_set - 1) < 1e-3 and got[-1, 3] > 1e-9  # engaged, tapping


def test_container_fmu_is_the_jacobi_loop(fmi2, tmp_path):
    path = afmfmu.build_container(tmp_path, fmi2)
    assert validate_fmu(str(path)) == []
    r = simulate_fmu(str(path), stop_time=STEPS * 2e-4, step_size=2e-4,
                     output_interval=2e-4)
    got = np.column_stack([r[c] for c in COLUMNS])[1:]  # the rows after each step
    expected = jacobi_loop(STEPS, None)
    assert got.shape == expected.shape
    np.testing.assert_array_equal(got, expected)
    a_set = 0.7 * 52e-9
    assert abs(got[-1, 1] / a_set - 1) < 1e-3 and got[-1, 3] > 1e-9
