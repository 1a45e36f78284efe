"""CPU and page faults of a command's process tree, sampled from ``/proc`` (Linux): a thread
that every ``interval`` seconds reads user / system seconds and minor faults of the root
process and of every descendant, so a benchmark can split a run's CPU between the processes
(e.g. a Dask flow's own process, its worker processes, a Prefect server) and in time (before,
during and after the route passes). A process's last sample is taken at most ``interval``
before it exits.

    with ProcTreeSampler(proc.pid) as s:
        proc.wait()
    s.processes()   # {pid: {"cmd": ..., "start": epoch, "samples": [[t, user, sys, faults]]}}
"""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

_TCK = os.sysconf("SC_CLK_TCK")


def _boot_time() -> float:
    for line in Path("/proc/stat").read_text().splitlines():
        if line.startswith("btime"):
            return float(line.split()[1])
    return 0.0


def _stat(pid: int) -> list[str] | None:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None


def _cmd(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()[:300]
    except OSError:
        return ""


class ProcTreeSampler:
    def __init__(self, root: int, interval: float = 1.0):
        self.root, self.interval = root, interval
        self._procs: dict[int, dict] = {}
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._btime = _boot_time()

    def _children(self) -> dict[int, list[int]]:
        kids: dict[int, list[int]] = {}
        for d in os.listdir("/proc"):
            if d.isdigit():
                f = _stat(int(d))
                if f is not None:
                    kids.setdefault(int(f[1]), []).append(int(d))
        return kids

    def sample(self) -> None:
        kids = self._children()
        todo, now = [self.root], time.time()
        while todo:
            pid = todo.pop()
            todo += kids.get(pid, [])
            f = _stat(pid)
            if f is None:
                continue
            p = self._procs.get(pid)
            if p is None:
                p = self._procs[pid] = {"cmd": _cmd(pid), "ppid": int(f[1]),
                                        "start": round(self._btime + int(f[19]) / _TCK, 2),
                                        "samples": []}
            p["samples"].append([round(now, 2), int(f[11]) / _TCK, int(f[12]) / _TCK,
                                 int(f[7])])

    def _run(self) -> None:
        while not self._stop.is_set():
            self.sample()
            self._stop.wait(self.interval)

    def __enter__(self) -> ProcTreeSampler:
        self._t.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._t.join()

    def processes(self) -> dict[int, dict]:
        return self._procs


def at(samples: list[list[float]], t: float) -> list[float]:
    """The last sample taken at or before ``t`` ([t, user, sys, faults]; zeros before the
    first)."""
    best = [t, 0.0, 0.0, 0]
    for s in samples:
        if s[0] > t:
            break
        best = s
    return best
