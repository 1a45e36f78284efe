"""An in-process SQL shell over a DuckDB connection (``bsdpipe shell`` without a duckdb CLI).

``run_script(con, text, out, err, mode)`` runs every statement of ``text`` (split by DuckDB's
own parser) and prints the rows of each statement that returns rows, like ``duckdb < file``;
``repl(con, ...)`` reads statements from the terminal until ``.quit`` or end of input.
Dot commands: ``.tables``, ``.mode table|csv|json|line``, ``.help``, ``.quit``.
A failing statement prints ``Error: <one line>`` on ``err`` and the script goes on; the
number of failures is returned.
"""

from __future__ import annotations

import csv
import decimal
import io
import json
from typing import Any, TextIO

import duckdb

MODES = ("table", "csv", "json", "line")
_QUIET = {"CREATE", "CREATE_FUNC", "DROP", "SET", "VARIABLE_SET", "ALTER", "TRANSACTION",
          "LOAD", "ATTACH", "DETACH", "PREPARE", "VACUUM", "ANALYZE"}


def _plain(v: Any) -> Any:
    if isinstance(v, decimal.Decimal):
        return int(v) if v == v.to_integral_value() else float(v)
    if isinstance(v, (bytes, bytearray, memoryview)):
        return f"<{len(bytes(v))} bytes>"
    return v


def _cell(v: Any) -> str:
    if v is None:
        return "NULL"
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def format_rows(columns: list[str], rows: list[tuple], mode: str) -> str:
    rows = [tuple(_plain(x) for x in r) for r in rows]
    if mode == "csv":
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(columns)
        w.writerows([["" if x is None else x for x in r] for r in rows])
        return buf.getvalue().rstrip("\n")
    if mode == "json":
        return json.dumps([dict(zip(columns, r)) for r in rows], default=str)
    if mode == "line":
        width = max((len(c) for c in columns), default=0)
        return "\n\n".join("\n".join(f"{c:>{width}} = {_cell(x)}" for c, x in zip(columns, r))
                           for r in rows)
    cells = [[_cell(x) for x in r] for r in rows]
    widths = [max([len(c)] + [len(r[i]) for r in cells]) for i, c in enumerate(columns)]
    num = [all(isinstance(r[i], (int, float)) and not isinstance(r[i], bool)
               for r in rows if r[i] is not None) for i in range(len(columns))]

    def line(vals: list[str]) -> str:
        return " | ".join(v.rjust(w) if n else v.ljust(w) for v, w, n in zip(vals, widths, num))

    out = [line(columns), "-+-".join("-" * w for w in widths)] + [line(r) for r in cells]
    out.append(f"({len(rows)} row{'s' if len(rows) != 1 else ''})")
    return "\n".join(out)


def _complete(lines: list[str]) -> bool:
    """True when the SQL lines so far end at a statement boundary (or hold only comments)."""
    body = "\n".join(ln for ln in lines if not ln.lstrip().startswith("--")).strip()
    return not body or body.endswith(";")


class Shell:
    def __init__(self, con: duckdb.DuckDBPyConnection, out: TextIO, err: TextIO,
                 mode: str = "table"):
        self.con, self.out, self.err, self.mode = con, out, err, mode
        self.errors = 0

    def _fail(self, msg: str) -> None:
        self.errors += 1
        self.err.write("Error: " + " ".join(str(msg).split()) + "\n")

    def dot(self, line: str) -> bool:
        """Run a dot command; False for .quit."""
        cmd, *arg = line.strip().split()
        if cmd in (".quit", ".exit"):
            return False
        if cmd == ".tables":
            names = [r[0] for r in self.con.execute(
                "select table_name from duckdb_tables() where not internal union all "
                "select view_name from duckdb_views() where not internal order by 1").fetchall()]
            self.out.write("  ".join(names) + "\n")
        elif cmd == ".mode" and arg and arg[0] in MODES:
            self.mode = arg[0]
        elif cmd == ".help":
            self.out.write(".tables  .mode table|csv|json|line  .quit\n")
        else:
            self._fail(f"unknown dot command {line.strip()!r}; try .help")
        return True

    def statement(self, sql: str, kind: str) -> None:
        try:
            cur = self.con.execute(sql)
            if kind in _QUIET or cur.description is None:
                return
            cols = [d[0] for d in cur.description]
            rows = cur.fetchall()
        except duckdb.Error as e:
            self._fail(e)
            return
        self.out.write(format_rows(cols, rows, self.mode) + "\n")

    def script(self, text: str) -> bool:
        """Run dot-command lines and SQL statements in order; False once .quit is read."""
        sql: list[str] = []

        def flush() -> None:
            body = "\n".join(sql).strip()
            sql.clear()
            if not body:
                return
            try:
                stmts = duckdb.extract_statements(body)
            except duckdb.Error as e:
                self._fail(e)
                return
            for s in stmts:
                self.statement(s.query, s.type.name)

        for line in text.splitlines():
            if line.lstrip().startswith(".") and _complete(sql):
                flush()
                if not self.dot(line):
                    return False
                continue
            sql.append(line)
        flush()
        return True


def run_script(con: duckdb.DuckDBPyConnection, text: str, out: TextIO, err: TextIO,
               mode: str = "table") -> int:
    sh = Shell(con, out, err, mode)
    sh.script(text)
    return sh.errors


def repl(con: duckdb.DuckDBPyConnection, banner: str, out: TextIO, err: TextIO,
         mode: str = "table") -> int:
    """Read statements (ending with ';') from the terminal; .quit or Ctrl-D ends."""
    try:
        import readline  # noqa: F401  (line editing and history for input())
    except ImportError:  # pragma: no cover
        pass
    sh = Shell(con, out, err, mode)
    out.write(banner + "\n")
    buf: list[str] = []
    while True:
        try:
            line = input("D " if not buf else "· ")
        except EOFError:
            out.write("\n")
            break
        except KeyboardInterrupt:
            buf.clear()
            out.write("\n")
            continue
        if not buf and line.lstrip().startswith("."):
            if not sh.dot(line):
                break
            continue
        buf.append(line)
        if line.rstrip().endswith(";"):
            text = "\n".join(buf)
            buf.clear()
            if not sh.script(text):
                break
        out.flush()
    return sh.errors
