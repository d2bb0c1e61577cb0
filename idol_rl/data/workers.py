"""Parallel maps for the data builders (``generate``, ``cache``, ``features``) that never outlive their caller.

``concurrent.futures.ProcessPoolExecutor`` as a context manager waits, on an error or an
interrupt in the caller, for every queued task: a killed ``idol-rl generate`` left its
workers running for over a minute. :func:`ordered_map` uses a spawned
:class:`multiprocessing.pool.Pool` instead, whose exit terminates the workers at once.
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Callable, Iterable, Iterator
from typing import Any


def ordered_map(fn: Callable[[Any], Any], tasks: Iterable[Any], workers: int, chunksize: int = 1) -> Iterator[Any]:
    """``map(fn, tasks)`` in ``workers`` spawned processes (spawn: highway-env and torch are not
    fork-safe together, and torchrl sets spawn anyway), results in task order as they come.
    Closing the iterator early, or an exception in the caller or a worker, terminates the
    workers."""
    return process_map(fn, tasks, workers, chunksize=chunksize, ordered=True)


def process_map(fn: Callable[[Any], Any], tasks: Iterable[Any], workers: int, *, chunksize: int = 1,
                ordered: bool = True) -> Iterator[Any]:
    """:func:`ordered_map`, or with ``ordered=False`` the results in the order they finish."""
    pool = mp.get_context("spawn").Pool(workers)
    try:
        yield from (pool.imap if ordered else pool.imap_unordered)(fn, tasks, chunksize=chunksize)
        pool.close()
        pool.join()
    finally:
        pool.terminate()
