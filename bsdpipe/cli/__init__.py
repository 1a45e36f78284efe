"""``bsdpipe`` command line: one entry point, one module per command group.

Each module in ``bsdpipe/cli/`` defines ``register(subparsers)`` that adds its commands; a
command's handler takes the parsed args and returns a JSON-able result (dict/list) that is
printed as text, or as JSON with ``--json``. Errors from the library (``BsdpipeError``) are
printed as one line on stderr and exit with status 2; nothing is half-written because
every stage writes atomically.
"""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import os
import pkgutil
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from bsdpipe.core.errors import BsdpipeError
from bsdpipe.core.jsonio import to_jsonable

log = logging.getLogger("bsdpipe")


def common(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Options every command takes."""
    parser.add_argument("--warehouse", type=Path,
                        default=Path(os.environ.get("BSDPIPE_WAREHOUSE", "warehouse")),
                        help="warehouse root folder (default: $BSDPIPE_WAREHOUSE or ./warehouse)")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress at debug level")
    parser.add_argument("-q", "--quiet", action="store_true",
                        help="only warnings and errors on stderr, no progress display; on "
                        "stdout a summary line instead of the tables")
    parser.add_argument("--log-format", choices=("text", "json"), default="text",
                        help="stderr log lines as text (default) or one JSON object per line")
    return parser


def command(sub: argparse._SubParsersAction, name: str, handler: Callable[[argparse.Namespace], Any],
            help: str, render: Callable[[Any], str] | None = None) -> argparse.ArgumentParser:
    p = sub.add_parser(name, help=help, description=help)
    common(p)
    p.set_defaults(_handler=handler, render_build=render)
    return p


def precision_arg(p) -> None:
    """``--precision`` of a multi-task model's forward pass (``vision.fused.PRECISIONS``)."""
    p.add_argument("--precision", choices=["fp32", "bf16"], default="fp32",
                   help="a multi-task model's forward pass: fp32 (default) or bf16 (CPU "
                   "autocast: 1.5-2x faster here, about 1.5 %% of the decisions change)")


def _default_render(result: Any) -> str:
    if isinstance(result, str):
        return result
    return json.dumps(result, indent=2, default=str)


def _quiet_text(render: Callable[..., str] | None, result: Any) -> str | None:
    """With -q: the command's own short form (a renderer taking ``quiet``), else the first
    line of its text (the headline, without the tables under it)."""
    import inspect

    if render is not None and "quiet" in inspect.signature(render).parameters:
        return render(result, quiet=True)
    if render is None:  # a JSON dump has no headline
        return None
    text = render(result)
    return text.splitlines()[0] if text else None


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line usage error (exit status 2), like the library's errors."""

    def error(self, message: str):  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see `{self.prog} --help`)\n")


class _VersionAction(argparse.Action):
    """``--version``: the installed package's version, looked up only when asked for."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS,
                 help="show the program's version and exit"):
        super().__init__(option_strings=option_strings, dest=dest, default=default, nargs=0,
                         help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        from bsdpipe.store.parquet_meta import package_version

        sys.stdout.write(f"bsdpipe {package_version()} (Python {sys.version.split()[0]})\n")
        parser.exit()


#: the module under ``bsdpipe/cli/`` that registers each command: ``bsdpipe CMD ...`` imports
#: only that module (a test checks the table against every module's registrations); any other
#: first word (``--help``, no command, a typo) builds the parser of every module
COMMANDS = {
    "artifacts": "artifacts", "estimates": "artifacts", "models": "artifacts",
    "bench": "bench", "build": "build", "cities": "cities", "cityscale": "cityscale",
    "evaluate": "evaluate", "localise": "evaluate", "export": "export", "extended": "extended",
    "graph": "graph", "locate": "locate", "render-routes": "locate", "robust": "robust",
    "routes": "routes", "run": "run", "search": "search", "shell": "sql", "sql": "sql",
    "stitch": "stitch", "verify": "verify", "view": "view", "classify": "vision",
    "ingest-panoramas": "vision", "render": "vision", "train": "vision",
    "vision-figure": "vision", "render-oracle": "vision",
    "estimate-routes": "vision",
}


def command_modules() -> list[str]:
    """Every module of ``bsdpipe/cli/`` that can register commands."""
    pkg = importlib.import_module(__name__)
    return sorted(m.name for m in pkgutil.iter_modules(pkg.__path__) if not m.name.startswith("_"))


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The command line parser: with ``argv`` whose first word is a command of
    :data:`COMMANDS`, only that command's module is registered (a one-shot command does not
    import the others); otherwise every module."""
    parser = _Parser(
        prog="bsdpipe",
        description="Localise a camera in a city by reading the map: binary semantic descriptors "
                    "over OpenStreetMap (map data (c) OpenStreetMap contributors, ODbL 1.0).",
    )
    parser.add_argument("--version", action=_VersionAction)
    parser.add_argument("-q", "--quiet", dest="quiet_top", action="store_true",
                        help="as -q after the command: warnings and errors only, no tables")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    first = argv[0] if argv else None
    names = [COMMANDS[first]] if first in COMMANDS else command_modules()
    for name in names:
        module = importlib.import_module(f"{__name__}.{name}")
        if hasattr(module, "register"):
            module.register(sub)
    return parser


def input_flags(msg: str, parser: argparse.ArgumentParser, argv: list[str]) -> str:
    """A library error names its inputs by key, in backquotes (`` `osm` ``, `` `truth` ``);
    each key that is an option of the command typed becomes the flag (``--osm``)."""
    import re

    p = parser
    words = iter(argv)
    while True:
        subs = [a for a in p._actions if isinstance(a, argparse._SubParsersAction)]
        if not subs:
            break
        nxt = next((w for w in words if w in subs[0].choices), None)
        if nxt is None:
            break
        p = subs[0].choices[nxt]
    flags = {}
    for a in p._actions:
        longs = [o for o in a.option_strings if o.startswith("--")]
        if longs:
            flags.setdefault(a.dest, longs[0])
    return re.sub(r"`([a-z][a-z0-9_]*)`", lambda m: flags.get(m.group(1), m.group(0)), msg)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    if not getattr(args, "_handler", None):
        parser.print_help()
        return 1
    from bsdpipe.cli._output import configure

    args.quiet = args.quiet or args.quiet_top
    configure(args.verbose, args.quiet, args.log_format)
    try:
        result = args._handler(args)
    except BsdpipeError as e:
        e = input_flags(str(e), parser, argv)
        if args.log_format == "json":
            log.error("bsdpipe %s: error: %s", args.command, e)
        else:
            print(f"bsdpipe {args.command}: error: {e}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # e.g. `bsdpipe sql ... | head`
        sys.stderr.close()
        return 0
    except OSError as e:  # the file system said no (not a folder, permissions, disk full)
        if args.verbose:
            raise
        where = f" ({e.filename})" if e.filename else ""
        print(f"bsdpipe {args.command}: error: {e.strerror or e}{where}; check the path "
              "(--warehouse, input files), its permissions and the free disk space.",
              file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"bsdpipe {args.command}: interrupted; published data is unchanged.", file=sys.stderr)
        return 130
    if result is None:  # the command wrote its own output (e.g. piped SQL)
        return 0
    try:
        if args.json:
            print(json.dumps(to_jsonable(result, strict=True), indent=2, default=str, allow_nan=False))
        elif args.quiet:  # a summary line instead of the tables
            line = _quiet_text(args.render_build, result)
            if line:
                print(line)
        else:
            print((args.render_build or _default_render)(result))
    except BrokenPipeError:
        sys.stderr.close()
    return int(getattr(args, "_exit_code", 0))  # e.g. `verify` on a damaged version: 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
