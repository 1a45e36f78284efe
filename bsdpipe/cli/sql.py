"""``bsdpipe sql``: run an analytics query; ``bsdpipe shell``: DuckDB with the warehouse views."""

from __future__ import annotations

import argparse
import code
import csv
import decimal
import io
import math
import os
import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import Any

from bsdpipe.cli import command
from bsdpipe.core.errors import InputError
from bsdpipe.store import layout


def _kv(items: list[str] | None, what: str) -> dict[str, str]:
    out: dict[str, str] = {}
    for it in items or []:
        if "=" not in it:
            raise InputError(f"{what} {it!r}: expected KEY=VALUE.")
        k, v = it.split("=", 1)
        k = k.strip()
        if not k:
            raise InputError(f"{what} {it!r}: empty key; expected KEY=VALUE.")
        if k in out:
            raise InputError(f"{what}: {k!r} given twice.")
        out[k] = v
    return out


def _version(args: argparse.Namespace):
    from bsdpipe.analytics import resolve_version

    return resolve_version(warehouse=args.warehouse, city=args.city, name=args.version)


def _fmt(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        return f"{v:.6g}"
    if isinstance(v, (list, tuple)):
        return ",".join(_fmt(x) for x in v)
    return str(v)


def text_table(columns: list[str], rows: list[dict[str, Any]], max_rows: int | None = None) -> str:
    shown = rows if max_rows is None else rows[:max_rows]
    cells = [[_fmt(r[c]) for c in columns] for r in shown]
    widths = [max([len(c)] + [len(row[i]) for row in cells]) for i, c in enumerate(columns)]
    num = [all(_isnum(r[c]) for r in shown if r[c] is not None) for c in columns]
    def line(vals):
        return "  ".join(v.rjust(w) if n else v.ljust(w) for v, w, n in zip(vals, widths, num)).rstrip()
    out = [line(columns), line(["-" * w for w in widths])] + [line(r) for r in cells]
    if max_rows is not None and len(rows) > max_rows:
        out.append(f"... {len(rows) - max_rows} more rows (use --format csv or --out FILE)")
    return "\n".join(out)


def _lit(v: Any) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "true" if v else "false"
    return str(v)


def _plain(v: Any) -> Any:
    """JSON-able scalars: DuckDB HUGEINT/DECIMAL arrive as Decimal."""
    if isinstance(v, decimal.Decimal):
        return int(v) if v == v.to_integral_value() else float(v)
    return v


def _isnum(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _csv(columns: list[str], rows: list[dict[str, Any]]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    for r in rows:
        w.writerow(["" if r[c] is None else r[c] for c in columns])
    return buf.getvalue().rstrip("\n")


def sql_handler(args: argparse.Namespace) -> Any:
    from bsdpipe.analytics import list_queries, run_sql

    if args.list:
        return {"queries": [q.to_dict() for q in list_queries()]}
    if not args.query:
        raise InputError("bsdpipe sql: give a query NAME or FILE.sql (see `bsdpipe sql --list`).")
    if args.format == "parquet" and not args.out:
        raise InputError("bsdpipe sql: --format parquet needs --out FILE.parquet.")
    for flag, path, eg in (("--out", args.out, "result.csv"), ("--plot", args.plot, "figure.png")):
        if path and Path(path).is_dir():
            raise InputError(f"bsdpipe sql: {flag} {path} is a folder; give a file path, "
                             f"e.g. {flag} {Path(path) / eg}.")
    params = _kv(args.param, "--param")
    extra = _kv(args.estimates, "--estimates")
    v = _version(args)
    res = run_sql(args.query, v, params, extra_estimates=extra)
    rows = [{k: _plain(x) for k, x in r.items()} for r in res.rows()]
    if args.plot:
        from bsdpipe.analytics import plot_result

        plot_result(res, args.plot)
    result: dict[str, Any] = {
        "query": res.query.name, "description": res.query.description,
        "city": args.city, "version": v.name, "version_path": str(v.path),
        "params": res.params, "columns": res.columns, "row_count": len(rows),
        "format": args.format, "map_data": "(c) OpenStreetMap contributors, ODbL 1.0",
    }
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = layout.scratch_file(out)
        try:
            if args.format == "parquet":
                from bsdpipe.store import parquet_meta

                parquet_meta.write_table(res.table, tmp, "sql", manifest=v.manifest(),
                                         extra={"query": res.query.name, "params": res.params})
            elif args.format == "csv":
                tmp.write_text(_csv(res.columns, rows) + "\n")
            else:
                tmp.write_text(text_table(res.columns, rows) + "\n")
            os.replace(tmp, out)
        finally:  # a failed write (or rename) leaves no scratch file beside the output
            tmp.unlink(missing_ok=True)
        result["out"] = str(out)
    else:
        result["rows"] = rows
    if args.plot:
        result["plot"] = str(args.plot)
    return result


def sql_render(result: dict[str, Any]) -> str:
    if "queries" in result:
        lines = []
        for q in result["queries"]:
            lines.append(f"{q['name']:<24} {q['description']}")
            for p in q["params"]:
                d = "required" if p["required"] else f"default {_lit(p['default'])}"
                lines.append(f"{'':<26}--param {p['name']}=<{p['type']}> ({d}) {p['help']}")
        return "\n".join(lines)
    head = (f"-- {result['query']} on {result['city']}/{result['version']} "
            f"params {result['params']}: {result['row_count']} rows")
    tail = f"\nfigure: {result['plot']}" if result.get("plot") else ""
    if "out" in result:
        return f"{head}\nwrote {result['out']} ({result['format']}){tail}"
    if result["format"] == "csv":
        return _csv(result["columns"], result["rows"])
    return (f"{head}\n{text_table(result['columns'], result['rows'], max_rows=200)}\n"
            f"-- map data {result['map_data']}{tail}")


def shell_handler(args: argparse.Namespace) -> Any:
    import sys

    from bsdpipe.analytics import connect, stages_named, view_statements
    from bsdpipe.cli._sqlshell import repl, run_script

    v = _version(args)
    extra = _kv(args.estimates, "--estimates")
    if args.print_init:
        return {"city": args.city, "version": v.name, "init_sql": view_statements(v, extra)}
    piped = args.sql_command is not None or not sys.stdin.isatty()
    if piped and not args.python:
        # SQL from -c or standard input, run in-process by the installed duckdb package;
        # the files of the stages it names are checked first
        text = args.sql_command if args.sql_command is not None else sys.stdin.read()
        con = connect(v, extra, check=stages_named(text))
        try:
            errors = run_script(con, text, sys.stdout, sys.stderr, args.mode)
        finally:
            con.close()
        if errors:
            raise InputError(f"{errors} statement(s) failed (the 'Error:' lines above); the "
                             "views and macros are listed by `bsdpipe shell --print-init`.")
        return None
    exe = shutil.which("duckdb")
    if exe and not args.python and not args.builtin:
        stmts = view_statements(v, extra)
        with tempfile.NamedTemporaryFile("w", suffix=".sql", delete=False) as f:
            f.write("\n".join(stmts) + "\n")
            init = f.name
        try:
            rc = subprocess.call([exe, "-init", init])
        finally:
            os.unlink(init)
        return {"city": args.city, "version": v.name, "shell": exe, "exit_status": rc}
    con = connect(v, extra)
    views = [r[0] for r in con.execute(
        "select view_name from duckdb_views() where not internal order by 1").fetchall()]
    if not args.python:
        banner = (f"bsdpipe shell (DuckDB {duckdb_version()}): {args.city}/{v.name}\n"
                  f"views: {', '.join(views)}\nmacros: bsd_pack, turns_pack, route_bucket, "
                  "route_hamming, route_nodes, bsd_code, bsd_str; end statements with ';', "
                  ".quit leaves.\nmap data (c) OpenStreetMap contributors, ODbL 1.0")
        errors = repl(con, banner, sys.stdout, sys.stderr, args.mode)
        return {"city": args.city, "version": v.name, "shell": "builtin", "errors": errors}
    banner = (f"bsdpipe shell: {args.city}/{v.name} ({v.path})\n"
              f"views: {', '.join(views)}\n"
              "con = DuckDB connection; q('select ...') prints a query; "
              "run('bsd_histogram', estimates=...) runs an analytics query; Ctrl-D quits.\n"
              "map data (c) OpenStreetMap contributors, ODbL 1.0")

    def q(sql: str, **params: Any):
        return con.sql(sql, params=params or None).pl()

    def run(name: str, **params: Any):
        from bsdpipe.analytics import run_sql

        return run_sql(name, v, params, con=con).to_polars()

    code.interact(banner=banner, local={"con": con, "q": q, "run": run, "version": v},
                  exitmsg="")
    return {"city": args.city, "version": v.name, "shell": "python"}


def duckdb_version() -> str:
    import duckdb

    return duckdb.__version__


def shell_render(result: dict[str, Any]) -> str:
    if "init_sql" in result:
        return "\n".join(result["init_sql"])
    return f"shell on {result['city']}/{result['version']} closed"


def register(sub) -> None:
    p = command(sub, "sql", sql_handler,
                "run an analytics query (sql/analytics/NAME.sql or FILE.sql) on a city's "
                "warehouse and print a table", sql_render)
    p.add_argument("query", nargs="?", metavar="FILE|NAME", help="query name or .sql file")
    p.add_argument("--list", action="store_true", help="list the analytics queries")
    p.add_argument("--city", help="city name (its `current` version is read)")
    p.add_argument("--version", help="read this published version (vNNNN) instead of current")
    p.add_argument("--param", action="append", metavar="K=V", help="query parameter (repeatable)")
    p.add_argument("--estimates", action="append", metavar="NAME=FILE",
                   help="add an estimates table from a Parquet file (node_id, bsd)")
    p.add_argument("--format", choices=("table", "csv", "parquet"), default="table")
    p.add_argument("--out", metavar="FILE", help="write the result to FILE")
    p.add_argument("--plot", metavar="FILE.png",
                   help="also draw the result (bsd_histogram: Figure 4, hamming_histogram: Figure 8)")

    s = command(sub, "shell", shell_handler,
                "SQL over a city's warehouse: views (nodes, edges, routes, roads, buildings, "
                "...) and macros (bsd_pack, turns_pack, route_bucket, route_nodes, ...). SQL "
                "piped on stdin or given with -c runs in-process and prints its results; on a "
                "terminal the duckdb CLI opens if installed, else a built-in SQL prompt",
                shell_render)
    s.add_argument("--city", required=True, help="city name")
    s.add_argument("--version", help="published version (vNNNN) instead of current")
    s.add_argument("--estimates", action="append", metavar="NAME=FILE",
                   help="add an estimates table from a Parquet file")
    s.add_argument("-c", "--command", dest="sql_command", metavar="SQL",
                   help="run these statements and exit")
    s.add_argument("--mode", choices=("table", "csv", "json", "line"), default="table",
                   help="output of piped / -c / built-in SQL (default table)")
    s.add_argument("--builtin", action="store_true",
                   help="built-in SQL prompt even if a duckdb executable is on PATH")
    s.add_argument("--python", action="store_true",
                   help="Python REPL with `con` (a DuckDB connection with the views)")
    s.add_argument("--print-init", action="store_true",
                   help="print the CREATE VIEW statements instead of opening a shell")
