"""Files shipped with the package: the SQL queries (``bsdpipe/sql``, the repository's ``sql/``
folder, installed as package data) and the repository root of a source checkout."""

from __future__ import annotations

import functools
from pathlib import Path

from bsdpipe.core.errors import WarehouseError

PACKAGE_DIR = Path(__file__).resolve().parents[1]
SQL_DIR = PACKAGE_DIR / "sql"


def repo_root() -> Path:
    """The folder above the package: the repository root in a source checkout."""
    return PACKAGE_DIR.parent


def sql_dir(group: str) -> Path:
    """``sql/<group>`` (``"search"`` or ``"analytics"``) as shipped with the package."""
    return SQL_DIR / group


def sql_path(name: str) -> Path:
    """Path of ``sql/<name>`` (e.g. ``"search/candidates.sql"``)."""
    p = SQL_DIR / name
    if not p.is_file():
        raise WarehouseError(f"SQL file sql/{name} not found in the installed package "
                             f"({SQL_DIR}); reinstall bsdpipe.")
    return p


@functools.cache
def load_sql(name: str) -> str:
    """Text of ``sql/<name>`` (cached per process)."""
    return sql_path(name).read_text()
