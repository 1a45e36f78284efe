"""A logging filter that keeps input errors to their one-line message.

A :class:`~bsdpipe.core.errors.BsdpipeError` says what was wrong with the input and what to do;
its traceback only hides that line. Engines that log every failure with ``exc_info`` (a
workflow runner's task and flow loggers, say) can be given this filter so that such records
keep their message and lose the traceback; every other exception keeps its traceback.
"""

from __future__ import annotations

import logging

from bsdpipe.core.errors import BsdpipeError


class InputErrorsOneLine(logging.Filter):
    """Drop the traceback of records whose exception is a BsdpipeError (the record stays)."""

    def filter(self, record: logging.LogRecord) -> bool:
        exc = record.exc_info[1] if isinstance(record.exc_info, tuple) else None
        if isinstance(exc, BsdpipeError):
            record.exc_info = None
            record.exc_text = None
        return True


def one_line_input_errors(*logger_names: str) -> None:
    """Attach :class:`InputErrorsOneLine` to the named loggers (once each)."""
    for name in logger_names:
        lg = logging.getLogger(name)
        if not any(isinstance(f, InputErrorsOneLine) for f in lg.filters):
            lg.addFilter(InputErrorsOneLine())
