"""Allocator settings under which the streamed stages' memory stays flat in the area.

A stage that works a block at a time frees what it allocated for a block before the next, but
two allocators kept the freed memory, so that peak RSS still rose with the number of
blocks (the map stage at 9x Vancouver's area, in-process profile: 348 MB with both as they
come, 266 MB with the settings below made at the stage's start; set by the environment at
process start instead, 287 MB with the first alone and 223 MB with both; docs/RESULTS.md):

- glibc raises its mmap threshold each time a large block allocated by ``mmap`` is freed
  (up to 32 MB), so that later blocks of that size come from the heap, which fragments and
  is not handed back. :func:`fixed_mmap_threshold` sets the threshold (``mallopt``), which
  also stops the raising: every allocation above 128 KiB is mapped and unmapped on free.
- Arrow's default pool (mimalloc / jemalloc) keeps freed pages in per-thread caches.
  :func:`bounded_heap` has Arrow allocate from the system allocator while the stage runs.

Neither changes a result. Where the environment sets ``MALLOC_MMAP_THRESHOLD_`` or outside
glibc, the threshold is left as it is."""

from __future__ import annotations

import os
import sys
from collections.abc import Iterator
from contextlib import contextmanager

#: glibc ``mallopt`` parameter and the value :func:`fixed_mmap_threshold` sets
_M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD = 128 << 10


def fixed_mmap_threshold() -> bool:
    """Set glibc's mmap threshold to :data:`MMAP_THRESHOLD` for this process (not where the
    environment sets ``MALLOC_MMAP_THRESHOLD_`` or outside glibc); whether it is set."""
    import ctypes

    if not sys.platform.startswith("linux") or "MALLOC_MMAP_THRESHOLD_" in os.environ:
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):  # not glibc
        return False
    return bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD))


@contextmanager
def bounded_heap() -> Iterator[None]:
    """The fixed mmap threshold, and Arrow's system memory pool until the block exits (the
    pool it had before is restored)."""
    import pyarrow as pa

    fixed_mmap_threshold()
    before = pa.default_memory_pool()
    pa.set_memory_pool(pa.system_memory_pool())
    try:
        yield
    finally:
        pa.set_memory_pool(before)


def release_unused() -> None:
    """Arrow's default pool hands the memory it keeps after frees back to the system (a
    purge of mimalloc's / jemalloc's caches; Parquet reads and writes allocate from that
    pool whatever :func:`bounded_heap` sets). For a stage that works a block at a time, called
    between blocks, so that what one block freed does not stay resident beside the next."""
    import pyarrow as pa

    pa.default_memory_pool().release_unused()


def small_page_array(shape: tuple[int, ...], dtype):
    """A zeroed array in its own anonymous mapping of ordinary (4 KiB) pages.

    numpy asks the kernel for transparent huge pages on every large allocation
    (``madvise(MADV_HUGEPAGE)``); where the kernel's THP ``defrag`` setting is ``madvise`` (a
    common default), the first touch of such a buffer then waits on direct memory compaction
    whenever the page cache has fragmented memory: 5.5 s of system time for a 2.1 GB buffer
    on this machine in one trial, 0.8 s in another, against 1.0 s with ordinary pages every
    time. The route passes' multi-GB buffers (filled once, reused for every pass) come from
    here. The mapping is unmapped when the array is freed."""
    import mmap

    import numpy as np

    dt = np.dtype(dtype)
    n = int(np.prod(shape, dtype=np.int64)) * dt.itemsize
    if n == 0:
        return np.zeros(shape, dt)
    return np.frombuffer(mmap.mmap(-1, n), dtype=dt).reshape(shape)
