"""Progress display for long steps: a single stderr line, updated in place on a terminal,
logged every few seconds otherwise. Library code calls ``progress(iterable, total, desc)``.

A front end may install a terminal renderer with ``set_renderer(r)`` (the CLI installs a
``rich`` progress bar): on a terminal, ``r.start(p)`` / ``r.update(p)`` / ``r.stop(p)`` are
called instead of the in-place line; off a terminal the log lines stay."""

from __future__ import annotations

import logging
import sys
import time
from typing import Iterable, Iterator, TypeVar

T = TypeVar("T")
log = logging.getLogger("bsdpipe.core.progress")
_enabled = True
_renderer = None


def set_enabled(flag: bool) -> None:
    global _enabled
    _enabled = flag


def set_renderer(renderer) -> None:
    """Terminal renderer with start(p), update(p), stop(p) (None: the built-in line)."""
    global _renderer
    _renderer = renderer


class Progress:
    def __init__(self, total: int | None, desc: str, every_s: float = 2.0):
        self.total, self.desc, self.every_s = total, desc, every_s
        self.n = 0
        self.t0 = self.last = time.perf_counter()
        self.tty = sys.stderr.isatty()
        self.renderer = _renderer if (_enabled and self.tty) else None
        if self.renderer is not None:
            self.renderer.start(self)

    def update(self, k: int = 1) -> None:
        self.n += k
        now = time.perf_counter()
        if self.renderer is not None:
            self.renderer.update(self)
            return
        if _enabled and now - self.last >= (0.2 if self.tty else self.every_s):
            self.last = now
            self._show(now)

    def _show(self, now: float, end: bool = False) -> None:
        el = now - self.t0
        if self.total:
            pct = 100.0 * self.n / self.total
            msg = f"{self.desc}: {self.n}/{self.total} ({pct:5.1f}%) {el:6.1f}s"
        else:
            msg = f"{self.desc}: {self.n} {el:6.1f}s"
        if self.tty:
            sys.stderr.write("\r" + msg + ("\n" if end else ""))
            sys.stderr.flush()
        else:
            log.info(msg)

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.stop(self)
            self.renderer = None
            return
        if _enabled and (self.tty or time.perf_counter() - self.t0 > self.every_s):
            self._show(time.perf_counter(), end=True)


def progress(it: Iterable[T], total: int | None = None, desc: str = "") -> Iterator[T]:
    if total is None and hasattr(it, "__len__"):
        total = len(it)  # type: ignore[arg-type]
    p = Progress(total, desc)
    try:
        for x in it:
            yield x
            p.update()
    finally:
        p.close()
