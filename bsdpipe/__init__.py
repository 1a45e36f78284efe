"""bsdpipe: image-based localisation in 2-D maps with binary semantic descriptors.

``$BSDPIPE_LOG_LEVEL`` (e.g. ``INFO``), when set, is the level of the ``bsdpipe`` loggers in
any process that imports the package (orchestrator workers included), so that their records
reach handlers that a host application attached (e.g. Prefect's extra loggers).
"""

import logging as _logging
import os as _os

if _os.environ.get("BSDPIPE_LOG_LEVEL"):
    try:
        _logging.getLogger("bsdpipe").setLevel(_os.environ["BSDPIPE_LOG_LEVEL"].strip().upper())
    except ValueError:
        _logging.getLogger("bsdpipe").warning(
            "BSDPIPE_LOG_LEVEL=%r is not a logging level (DEBUG, INFO, WARNING, ERROR); ignored",
            _os.environ["BSDPIPE_LOG_LEVEL"])
