"""Python threads over ``nogil`` numba kernels: the project's one way to run a compiled loop on
several cores.

A kernel compiled ``nogil`` runs outside the GIL, so Python threads each calling it on a part
of the work run in parallel. One serial build of each loop then serves every thread count: a
``parallel=True`` build costs seconds more to compile (and starts numba's own thread pool),
and launching its threads costs the same ~0.1 ms a call as handing parts to a waiting pool.
"""

from __future__ import annotations

import itertools
import os
import threading
from concurrent.futures import ThreadPoolExecutor

_pool_lock = threading.Lock()
_pool: ThreadPoolExecutor | None = None


def _forget_pool() -> None:
    """In a forked child the parent's pool threads do not exist: start a new pool there."""
    global _pool, _pool_lock
    _pool, _pool_lock = None, threading.Lock()


os.register_at_fork(after_in_child=_forget_pool)


def over_ranges(fn, n: int, threads: int, grain: int = 0) -> None:
    """Run ``fn(lo, hi)`` over [0, n) on up to ``threads`` threads at once: the calling thread
    and a shared pool's.

    ``grain`` 0 cuts [0, n) into one contiguous range per thread (a scan keeping one running
    top-k per thread); otherwise each thread takes the next ``grain`` items until none are left,
    so a thread slowed by uneven work or by another process on its core takes fewer. ``fn``
    must release the GIL for the parts to run at once (a ``nogil`` kernel). Exceptions
    propagate, after every part has ended."""
    threads = max(1, min(int(threads), -(-n // grain) if grain else n))
    if threads == 1:
        if n:
            fn(0, n)
        return
    global _pool
    with _pool_lock:
        if _pool is None or _pool._max_workers < threads - 1:
            _pool = ThreadPoolExecutor(threads - 1, thread_name_prefix="bsdpipe-kernel")
        pool = _pool
    if grain:
        pieces = itertools.count()  # next() is atomic under the GIL

        def work(_):
            while (lo := next(pieces) * grain) < n:
                fn(lo, min(n, lo + grain))
    else:
        cuts = [n * i // threads for i in range(threads + 1)]

        def work(i):
            fn(cuts[i], cuts[i + 1])
    futures = [pool.submit(work, i) for i in range(1, threads)]
    try:
        work(0)
    finally:
        for f in futures:
            f.result()
