"""Count the library's raise statements (outside bsdpipe/cli) whose message names a CLI flag
(``--word``); with ``--commands`` also those that name one only inside a backquoted
``bsdpipe ...`` command suggestion. The library names inputs by key (`` `osm` ``,
``experiment.world.q``); the CLI maps keys back to flags (``bsdpipe.cli.input_flags``,
``bsdpipe.cli._experiment.flag_names``).

Usage: python bench/flag_errors.py [PACKAGE_DIR] [--list] [--commands]
"""

from __future__ import annotations

import ast
import re
import sys
from pathlib import Path

FLAG = re.compile(r"(?<![\w-])--[a-z][a-z0-9-]*")
COMMAND = re.compile(r"`(?:bsdpipe|pip) [^`]*`")  # a command to run, not a flag of this one


def hits(root: Path, commands: bool) -> list[tuple[str, int, list[str]]]:
    out = []
    for p in sorted(root.rglob("*.py")):
        if "cli" in p.relative_to(root).parts:
            continue
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.Raise) and node.exc is not None:
                text = "".join(c.value for c in ast.walk(node.exc)
                               if isinstance(c, ast.Constant) and isinstance(c.value, str))
                if not commands:
                    text = COMMAND.sub("", text)
                found = sorted(set(FLAG.findall(text)))
                if found:
                    out.append((str(p), node.lineno, found))
    return out


def main() -> None:
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    root = Path(args[0]) if args else Path(__file__).resolve().parents[1] / "bsdpipe"
    found = hits(root, "--commands" in sys.argv)
    if "--list" in sys.argv:
        for f, line, flags in found:
            print(f"{f}:{line}: {' '.join(flags)}")
    print(f"{len(found)} raise statements name a CLI flag")


if __name__ == "__main__":
    main()
