"""``bsdpipe bench NAME``: benchmarks (medians of several runs, engines side by side)."""

from __future__ import annotations

import importlib
import pkgutil


def register(sub) -> None:
    p = sub.add_parser("bench", help="benchmarks: graph, build, search, ...",
                       description="Run a benchmark; results are medians of several runs.")
    bsub = p.add_subparsers(dest="bench", metavar="NAME")
    from bsdpipe import benchmarks

    for mod in sorted(pkgutil.iter_modules(benchmarks.__path__), key=lambda m: m.name):
        module = importlib.import_module(f"{benchmarks.__name__}.{mod.name}")
        if hasattr(module, "register"):
            module.register(bsub)
