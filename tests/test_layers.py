"""The library's import layers: no cycles among bsdpipe modules, lower rooms never import
upper ones (docs/CONTRACTS.md), no private name imported across modules, no module over 700
lines, and the SQL files shipped inside the package."""

from __future__ import annotations

import ast
import functools
from pathlib import Path

import pytest

import bsdpipe

# under xdist one worker runs this module: every module is parsed once (``nodes_of``)
pytestmark = pytest.mark.xdist_group("layers")

PKG = Path(bsdpipe.__file__).resolve().parent
#: rooms from the ground up; a room may import its own modules and those of lower rooms
LAYERS = [
    ("core",),
    ("store",),
    ("ingest",),
    ("stages",),
    ("search",),
    ("localise",),
    ("evaluate",),
    ("vision",),
    ("analytics", "build", "update", "summaries", "export"),
    ("view",),
    ("cli", "benchmarks", "__main__"),
]
RANK = {room: i for i, rooms in enumerate(LAYERS) for room in rooms}


def modules() -> dict[str, Path]:
    out = {}
    for p in PKG.rglob("*.py"):
        rel = p.relative_to(PKG).with_suffix("")
        parts = [x for x in rel.parts if x != "__init__"]
        out[".".join(["bsdpipe", *parts])] = p
    return out


@functools.lru_cache(maxsize=None)
def nodes_of(path: Path) -> tuple[ast.AST, ...]:
    """Every node of a module's syntax tree (parsed once per test process)."""
    return tuple(ast.walk(ast.parse(path.read_text())))


def imports_of(path: Path, mod: str, mods: dict[str, Path]) -> list[tuple[str, list[str], int]]:
    """(imported bsdpipe module, names taken, line) for every import, lazy ones included."""
    out = []
    for node in nodes_of(path):
        if isinstance(node, ast.Import):
            out += [(a.name, [], node.lineno) for a in node.names if a.name.startswith("bsdpipe")]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module \
                and node.module.startswith("bsdpipe"):
            names = [a.name for a in node.names]
            subs = [f"{node.module}.{n}" for n in names if f"{node.module}.{n}" in mods]
            out.append((node.module, [n for n in names if f"{node.module}.{n}" not in mods],
                        node.lineno))
            out += [(s, [], node.lineno) for s in subs]
    return out


def room(mod: str) -> str:
    parts = mod.split(".")
    return parts[1] if len(parts) > 1 else ""


def test_no_relative_imports_and_no_prefect():
    for p in modules().values():
        rel = [n.lineno for n in nodes_of(p) if isinstance(n, ast.ImportFrom) and n.level]
        assert not rel, f"{p}: relative imports at lines {rel}; import bsdpipe.<room>.<module>"
        for n in nodes_of(p):
            names = ([a.name for a in n.names] if isinstance(n, ast.Import) else
                     [n.module or ""] if isinstance(n, ast.ImportFrom) else [])
            assert not any(x.split(".")[0] == "prefect" for x in names), \
                f"{p}:{n.lineno}: the library never imports prefect (flows/ do)"


def test_lower_rooms_never_import_upper_ones():
    mods = modules()
    bad = []
    for mod, p in mods.items():
        for target, _, line in imports_of(p, mod, mods):
            a, b = room(mod), room(target)
            if a in RANK and b in RANK and RANK[b] > RANK[a]:
                bad.append(f"{p.relative_to(PKG.parent)}:{line} ({a}) imports {target} ({b})")
    assert not bad, "imports from a lower room to a higher one:\n" + "\n".join(bad)


def test_no_import_cycles():
    mods = modules()
    graph = {m: set() for m in mods}
    for mod, p in mods.items():
        for target, _, _ in imports_of(p, mod, mods):
            while target not in mods and "." in target:
                target = target.rsplit(".", 1)[0]
            if target in mods and target != mod:
                graph[mod].add(target)
    # a package face (__init__) importing its own submodules is its job, not a cycle
    for m in graph:
        graph[m] = {t for t in graph[m] if not (mods[t].name == "__init__.py"
                                                 and m.startswith(t + "."))}
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for t in sorted(graph[m]):
            if state.get(t) == 1:
                cycle = stack[stack.index(t):] + [t]
                raise AssertionError("import cycle: " + " -> ".join(cycle))
            if t not in state:
                visit(t)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)


def test_no_private_names_across_modules():
    mods = modules()
    bad = []
    for mod, p in mods.items():
        for target, names, line in imports_of(p, mod, mods):
            priv = [n for n in names if n.startswith("_")]
            if priv and target != mod:
                bad.append(f"{p.relative_to(PKG.parent)}:{line}: {priv} from {target}")
    assert not bad, "private names used from another module:\n" + "\n".join(bad)


def test_module_sizes():
    big = {str(p.relative_to(PKG.parent)): n for p in PKG.rglob("*.py")
           if (n := len(p.read_text().splitlines())) > 700}
    assert not big, f"modules over 700 lines: {big}"


def test_sql_files_ship_with_the_package():
    from bsdpipe.core.resources import SQL_DIR, load_sql

    assert (SQL_DIR / "search" / "candidates.sql").is_file()
    assert "bit_count" in load_sql("search/candidates.sql")
    assert len(list((SQL_DIR / "analytics").glob("*.sql"))) >= 5
