import os

import pytest

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


@pytest.fixture(scope="session")
def plant_cls():
    from afmsim import Plant

    return Plant
