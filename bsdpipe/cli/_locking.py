"""``--no-wait`` and the city writer lock for commands that write a city."""

from __future__ import annotations

import argparse
import shutil
from collections.abc import Callable
from typing import Any


def hold_city_lock(p: argparse.ArgumentParser, what: str, create: bool = True) -> None:
    """Make the parser's handler run holding ``<warehouse>/<city>/.lock`` (``--no-wait``: fail
    at once when another writer holds it, instead of waiting with a message). ``create=False``:
    a command that needs an existing city does not create its folder just to lock it."""
    p.add_argument("--no-wait", action="store_true",
                   help="fail at once if another process is writing this city (default: wait)")
    inner: Callable[[argparse.Namespace], Any] = p.get_default("_handler")

    def handler(args: argparse.Namespace) -> Any:
        from bsdpipe.store.warehouse import Warehouse

        city = Warehouse(args.warehouse).city(args.city)  # checks the slug first
        if not create and not city.path.is_dir():
            return inner(args)  # nothing to lock: the command reports the missing city
        existed, root_existed = city.path.is_dir(), city.root.is_dir()
        with city.lock(what, wait=not args.no_wait):
            try:
                return inner(args)
            finally:  # a failed first write leaves no folder that only holds the lock file
                if not existed and city.path.is_dir() and \
                        not [q for q in city.path.iterdir() if q.name != ".lock"]:
                    shutil.rmtree(city.path, ignore_errors=True)
                    if not root_existed and city.root.is_dir() and not any(city.root.iterdir()):
                        city.root.rmdir()

    p.set_defaults(_handler=handler)
