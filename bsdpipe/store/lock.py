"""A per-city writer lock and the rules for cleaning scratch left by other processes.

Every command that writes a city (build, routes build, graph import, panorama ingest, publish)
holds an exclusive OS file lock (``fcntl.flock``) on ``<city>/.lock`` for as long as it writes.
A second writer waits (logging who holds it) or, with ``wait=False``, fails at once. The OS
releases the lock when its holder dies (``kill -9`` included), so a dead holder never blocks.
The lock is re-entrant within one process (a build that publishes takes it once).

Scratch names carry the writer's pid (``.tmp-<stage>-<pid>-<n>``, ``.<file>.tmp-<pid>``);
:func:`may_clean` allows removing one only if it is this process's own or its pid is dead.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import logging
import os
import re
import threading
import time
from collections.abc import Iterator
from pathlib import Path

from bsdpipe.core.errors import WarehouseError

log = logging.getLogger(__name__)

LOCK_FILE = ".lock"

_held: dict[str, list] = {}  # resolved lock path -> [fd, depth]
_guard = threading.RLock()


class LockBusy(WarehouseError):
    """Another live process holds the city's writer lock (and the caller chose not to wait)."""


def pid_alive(pid: int) -> bool:
    """True if a process with this pid exists (signal 0 probes without signalling)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


# ``.tmp-routes-123-4``, ``.old-graph-123-4``, ``.inprogress-shard-0001-of-0004-123-140`` (pid,
# then a counter / thread id), ``.manifest.json.tmp-123``, ``.current.tmp-123`` (pid last).
_PID_THEN_N = re.compile(r"-(\d+)-(\d+)$")
_PID_LAST = re.compile(r"\.tmp-(\d+)$")


def scratch_pid(name: str) -> int | None:
    """The writer pid recorded in a scratch name, or None if the name carries none."""
    m = _PID_LAST.search(name)
    if m:
        return int(m[1])
    m = _PID_THEN_N.search(name)
    if m:
        return int(m[1])
    return None


def may_clean(name: str) -> bool:
    """A scratch entry may be removed by this process: it is ours, or its writer is dead.
    A name without a pid is never removed by a cleaner (its owner is unknown)."""
    pid = scratch_pid(name)
    if pid is None:
        return False
    return pid == os.getpid() or not pid_alive(pid)


def lock_path(city_path: str | Path) -> Path:
    return Path(city_path) / LOCK_FILE


def holder(city_path: str | Path) -> dict | None:
    """What the lock file says about its last holder (pid, command, since), if anything."""
    try:
        return json.loads(lock_path(city_path).read_text() or "null")
    except (OSError, ValueError):
        return None


@contextlib.contextmanager
def city_lock(city_path: str | Path, what: str = "write", wait: bool = True,
              poll_s: float = 0.2, timeout_s: float | None = None) -> Iterator[Path]:
    """Hold the exclusive writer lock of the city folder ``city_path`` (created if absent)."""
    p = lock_path(city_path)
    p.parent.mkdir(parents=True, exist_ok=True)
    key = str(p.resolve())
    with _guard:
        ent = _held.get(key)
        if ent is not None:  # re-entrant within the process
            ent[1] += 1
    if ent is not None:
        try:
            yield p
        finally:
            with _guard:
                ent[1] -= 1
        return
    t0 = time.monotonic()
    warned = False
    while True:
        p.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(p, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            h = holder(city_path) or {}
            who = (f"pid {h.get('pid')} ({h.get('what')}, since {h.get('since')})"
                   if h else "another process")
            if not wait:
                os.close(fd)
                raise LockBusy(
                    f"{p.parent}: the city is being written by {who}; wait for it to finish "
                    "or rerun without `no_wait` to queue behind it.") from None
            if timeout_s is not None and time.monotonic() - t0 > timeout_s:
                os.close(fd)
                raise LockBusy(f"{p.parent}: still locked by {who} after {timeout_s:.0f}s; "
                               "try again later.") from None
            if not warned:
                log.warning("%s: waiting for the writer lock held by %s", p.parent, who)
                warned = True
            os.close(fd)
            time.sleep(poll_s)
            continue
        # the holder before us may have removed the lock file (with the city folder):
        # a lock on an unlinked file locks nothing, so take the one at the path again
        try:
            same = os.fstat(fd).st_ino == os.stat(p).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    if warned:
        log.info("%s: writer lock taken after %.1fs", p.parent, time.monotonic() - t0)
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps({"pid": os.getpid(), "what": what,
                                  "since": time.strftime("%Y-%m-%dT%H:%M:%S")}).encode(), 0)
        with _guard:
            _held[key] = [fd, 1]
        try:
            yield p
        finally:
            with _guard:
                _held.pop(key, None)
            with contextlib.suppress(OSError):
                os.ftruncate(fd, 0)
    finally:
        os.close(fd)  # closing the descriptor releases the flock


def held_by_me(city_path: str | Path) -> bool:
    with _guard:
        return str(lock_path(city_path).resolve()) in _held
