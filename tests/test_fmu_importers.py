"""Independent importers run the FMUs: ecos (controller FMU connected to plant FMU,
FMI 3.0 and 2.0) and libcosim (FMI 2.0), each in a process of its own, against the
same loops on the Python plant."""

from __future__ import annotations

import numpy as np
import pytest
from test_fmu import STEPS, Z_TAP, python_closed_loop, python_open_loop, run_isolated

from afmsim import fmu as afmfmu


@pytest.fixture(scope="module")
def jacobi_loop() -> np.ndarray:
    return python_closed_loop(STEPS, jacobi=True)


@pytest.mark.parametrize("fmi", afmfmu.FMI_VERSIONS)
def test_ecos_runs_controller_and_plant(fmus, fmi, jacobi_loop, tmp_path):
    """ecos connects the controller FMU's z command to the plant FMU's input and the
    plant's amplitude back: no Python in the loop. ecos copies outputs to inputs after
    all models stepped (so the plant runs one tick behind the controller); the
    Python loop with that same schedule gives the same trajectory bit for bit."""
    got = run_isolated("ecos", fmus["plant", fmi], fmus["controller", fmi], STEPS,
                       tmp_path / "ecos.npy")
    assert got.shape == jacobi_loop.shape
    np.testing.assert_array_equal(got, jacobi_loop)


def test_libcosim_runs_the_plant(fmus, tmp_path):
    """libcosim (FMI 2.0; time in integer nanoseconds) with the command set by its
    override manipulator before each step: the Python plant's open-loop trajectory."""
    n = 400
    got = run_isolated("libcosim", fmus["plant", "2.0"], n, Z_TAP, tmp_path / "lc.npy")
    np.testing.assert_array_equal(got[:, 1:], python_open_loop(n))
