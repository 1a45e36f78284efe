"""The cores of one machine shared between the route pass tasks running on it, in separate
processes (the workers of a local cluster) or threads.

A pass task runs with a calling thread that always works and helper threads that work only
while a core is free: while fewer pass tasks run on this machine than it has cores. Every
running task holds a marker file (:func:`running`) in a per-user folder of the machine's
temporary directory; a helper checks the count before each item it takes (a search chunk, a
partition to sort and write) and waits while the cores are taken. So two one-core workers
each running a two-thread pass keep two threads on the two cores instead of four (four
searching threads on two cores used 1.22x the CPU of two for the same search, stitched 100x
London: docs/RESULTS.md), and a pass running alone (the last one, or while the other worker
starts its next task) still gets both cores.
"""

from __future__ import annotations

import contextlib
import itertools
import os
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

#: seconds a waiting helper thread sleeps between checks of the running passes
POLL_S = 0.05

_SERIAL = itertools.count()


def folder() -> Path:
    """The per-user folder of the running passes' markers on this machine."""
    return Path(tempfile.gettempdir()) / f"bsdpipe-passes-{os.getuid()}"


def cores() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


@contextlib.contextmanager
def running() -> Iterator[None]:
    """Mark a pass task running on this machine (a marker file named by its process, thread
    and a counter) for the duration of the block."""
    d = folder()
    d.mkdir(parents=True, exist_ok=True)
    f = d / f"{os.getpid()}-{threading.get_ident()}-{next(_SERIAL)}"
    f.touch()
    try:
        yield
    finally:
        f.unlink(missing_ok=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def running_count() -> int:
    """Pass tasks running on this machine now (markers of processes that died are removed)."""
    n = 0
    try:
        names = os.listdir(folder())
    except FileNotFoundError:
        return 0
    for name in names:
        try:
            pid = int(name.split("-", 1)[0])
        except ValueError:
            continue
        if _alive(pid):
            n += 1
        else:
            (folder() / name).unlink(missing_ok=True)
    return n


def core_free() -> bool:
    """Whether fewer pass tasks run on this machine than it has cores."""
    return running_count() < cores()


def map_shared(fn: Callable[[Any], Any], items: Sequence[Any], threads: int,
               may_help: Callable[[], bool] = core_free) -> tuple[list[Any], int]:
    """``[fn(x) for x in items]``, worked by the calling thread and ``threads - 1`` helper
    threads; a helper takes its next item only while ``may_help()``. Returns the results (in
    item order) and how many items the helpers did."""
    if threads <= 1 or len(items) <= 1:
        return [fn(x) for x in items], 0
    out: list[Any] = [None] * len(items)
    lock = threading.Lock()
    state = {"next": 0, "stop": False, "helped": 0}

    def take() -> int | None:
        with lock:
            k = state["next"]
            if state["stop"] or k >= len(items):
                state["stop"] = True
                return None
            state["next"] = k + 1
            return k

    def helper() -> None:
        while not state["stop"]:
            if not may_help():
                time.sleep(POLL_S)
                continue
            k = take()
            if k is None:
                return
            out[k] = fn(items[k])
            with lock:
                state["helped"] += 1

    with ThreadPoolExecutor(threads - 1) as ex:
        helpers = [ex.submit(helper) for _ in range(threads - 1)]
        try:
            while (k := take()) is not None:
                out[k] = fn(items[k])
        finally:
            with lock:
                state["stop"] = True
        for h in helpers:
            h.result()
    return out, state["helped"]
