import os

import pytest

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


@pytest.fixture(scope="session")
def plant_cls():
    from afmsim import Plant

    return Plant


@pytest.fixture(scope="session")
def fmus(tmp_path_factory):
    """The four FMUs, built once per session by `afmsim fmu build`:
    {(model, fmi version): path}."""
    from afmsim import cli
    from afmsim import fmu as afmfmu

    out = tmp_path_factory.mktemp("fmus")
    assert cli.main(["fmu", "build", "--out", str(out)]) == 0
    return {(m, v): out / afmfmu.fmu_name(m, v)
            for m in afmfmu.MODELS for v in afmfmu.FMI_VERSIONS}
