"""Worker processes for runs that do not depend on each other (tune's scans, reproduce's
scans and images, scan --compare), one kind of pool for all three: spawned, not forked,
since the parent may hold threads (rerun's) that a fork would copy in whatever state they
are in; and deaf to Ctrl-C from birth, so that the parent alone decides what an
interruption keeps. A Dask cluster instead (tune's and bench's --scheduler): dask_client."""

from __future__ import annotations

import multiprocessing
import signal
import threading
import warnings
from collections.abc import Callable
from multiprocessing.pool import Pool
from typing import TypeVar

T = TypeVar("T")

CONTEXT = multiprocessing.get_context("spawn")  # for the workers' queues and events too


def spawn_pool(workers: int, initializer: Callable | None = None,
               initargs: tuple = ()) -> Pool:
    """A pool of `workers` spawned processes. SIGINT is ignored while they start: an
    ignored signal stays ignored across exec, and Python leaves it so, whereas a handler
    set by the initializer comes only after the worker's imports (a Ctrl-C in between
    would print its traceback)."""
    if threading.current_thread() is not threading.main_thread():
        return CONTEXT.Pool(workers, initializer=initializer, initargs=initargs)
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        return CONTEXT.Pool(workers, initializer=initializer, initargs=initargs)
    finally:
        signal.signal(signal.SIGINT, previous)


def dask_client(scheduler: str, timeout_s: float = 10.0):
    """A dask.distributed Client of the scheduler at that address (tcp://host:port);
    ValueError in one line where Dask is missing (naming the extra that installs it)
    or no scheduler answers within timeout_s."""
    try:
        from dask.distributed import Client
    except ImportError:
        raise ValueError("a Dask scheduler needs the cluster extra: pip install "
                         "'afmsim[cluster]'") from None
    try:
        return Client(scheduler, timeout=timeout_s)
    except (OSError, TimeoutError) as e:
        raise ValueError(f"no Dask scheduler answers at {scheduler} (waited "
                         f"{timeout_s:g} s: {e})") from None


def with_warnings(fn: Callable[[], T]) -> tuple[T, list[tuple[str, type]]]:
    """fn() in a worker, its warnings recorded rather than shown (a worker would print
    them raw, with its file and line), as (message, category) for the parent to give."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = fn()
    return result, [(str(w.message), w.category) for w in caught]


def warn_again(caught: list[tuple[str, type]]) -> None:
    """The warnings a worker recorded (with_warnings), given in the parent: each in the
    parent's own form, as its caller's."""
    for message, category in caught:
        warnings.warn(message, category, stacklevel=3)
