"""afmsim.parallel: what a worker process hands back to the parent besides its result."""

import functools
import warnings

import pytest

from afmsim import parallel


def test_a_workers_warnings_come_back_to_the_parent_once():
    """A warning raised in a spawned worker is recorded there, not printed raw by it, and
    comes back as its message and category, which the parent gives once in its own form."""
    warn = functools.partial(warnings.warn, "tip worn", RuntimeWarning)
    with parallel.spawn_pool(1) as pool:
        result, caught = pool.apply(parallel.with_warnings, (warn,))
    assert result is None
    assert caught == [("tip worn", RuntimeWarning)]
    with pytest.warns(RuntimeWarning, match="tip worn") as given:
        parallel.warn_again(caught)
    assert len(given) == 1
