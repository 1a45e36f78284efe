"""How the CLI talks to a person or a program: log format, quiet mode, progress display.

- ``--log-format text`` (default): ``HH:MM:SS LEVEL logger: message`` on stderr;
  ``--log-format json``: one JSON object per line ({"time", "level", "logger", "message"} plus
  "exc" for a traceback), for log collectors.
- ``--quiet``: warnings and errors only, and no progress display.
- Progress: on a terminal a ``rich`` progress bar (description, bar, count, elapsed); off a
  terminal the library's plain log lines every few seconds.
"""

from __future__ import annotations

import datetime as _dt
import json
import logging
import sys
from typing import Any


class JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        doc: dict[str, Any] = {
            "time": _dt.datetime.fromtimestamp(record.created, _dt.UTC).isoformat(
                timespec="milliseconds"),
            "level": record.levelname, "logger": record.name, "message": record.getMessage()}
        if record.exc_info:
            doc["exc"] = self.formatException(record.exc_info)
        return json.dumps(doc, default=str)


class RichProgress:
    """``bsdpipe.core.progress`` renderer: one rich progress bar per running step."""

    def __init__(self) -> None:
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
        )

        self._bar = Progress(TextColumn("{task.description}"), BarColumn(),
                             MofNCompleteColumn(), TimeElapsedColumn(),
                             console=Console(stderr=True), transient=False)
        self._tasks: dict[int, Any] = {}

    def start(self, p) -> None:
        if not self._tasks:
            self._bar.start()
        self._tasks[id(p)] = self._bar.add_task(p.desc or "working", total=p.total)

    def update(self, p) -> None:
        t = self._tasks.get(id(p))
        if t is not None:
            self._bar.update(t, completed=p.n)

    def stop(self, p) -> None:
        t = self._tasks.pop(id(p), None)
        if t is not None:
            self._bar.update(t, completed=p.n, total=p.total or p.n)
        if not self._tasks:
            self._bar.stop()


def configure(verbose: bool = False, quiet: bool = False, log_format: str = "text") -> None:
    """Set up logging and progress for one CLI run."""
    from bsdpipe.core import progress

    level = logging.DEBUG if verbose else logging.WARNING if quiet else logging.INFO
    handler = logging.StreamHandler(sys.stderr)
    if log_format == "json":
        handler.setFormatter(JsonFormatter())
    else:
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s",
                                               datefmt="%H:%M:%S"))
    handler._bsdpipe_cli = True  # type: ignore[attr-defined]
    root = logging.getLogger()
    for h in list(root.handlers):  # replace only the handler an earlier run installed
        if getattr(h, "_bsdpipe_cli", False):
            root.removeHandler(h)
    root.addHandler(handler)
    root.setLevel(level)
    logging.getLogger("bsdpipe").setLevel(level)  # the options win over $BSDPIPE_LOG_LEVEL
    progress.set_enabled(not quiet)
    progress.set_renderer(RichProgress() if (not quiet and sys.stderr.isatty()
                                              and log_format == "text") else None)
