"""afmsim.parallel: what a worker process hands back to the parent besides its result."""

import functools
import multiprocessing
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


def test_a_ctrl_c_while_the_workers_start_is_not_lost(monkeypatch):
    """SIGINT is ignored while the pool's processes start (so that they inherit it
    ignored); a Ctrl-C in that moment is held and raised when the pool stands, and the
    pool is terminated, rather than dropped with the scans going on."""
    import os
    import signal

    started = []
    real_pool = parallel.CONTEXT.Pool

    def pool_hit_by_ctrl_c(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGINT)  # as a terminal's Ctrl-C, during the start
        started.append(real_pool(*args, **kwargs))
        return started[-1]

    monkeypatch.setattr(parallel.CONTEXT, "Pool", pool_hit_by_ctrl_c)
    # Python's own handler, as on a terminal (pytest run as a background job inherits
    # SIGINT ignored)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt):
            parallel.spawn_pool(2)
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
        assert signal.SIGINT not in signal.pthread_sigmask(signal.SIG_BLOCK, set())
    finally:
        signal.signal(signal.SIGINT, previous)
    (pool,) = started
    pool.join()  # terminated: its processes are gone
    assert not multiprocessing.active_children()
