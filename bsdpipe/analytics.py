"""SQL analytics over a warehouse version: DuckDB views over its Parquet + query files.

Views (created for the stages the version has; all paths are the version's own folder, so a
connection keeps reading the version it opened even while a rebuild publishes a new one):

    locations, nodes, edges         graph/*.parquet
    junctions                       map/junctions.parquet
    roads, buildings                map/roads.parquet, map/buildings.parquet (GeoParquet:
                                    ``geometry`` is GEOMETRY in the map's metric CRS)
    routes                          routes/length=N/bucket=B/part-*.parquet, hive columns
                                    length INTEGER, bucket INTEGER
    estimates                       every estimates table, with a `name` column
                                    (columns name, node_id, bsd); empty if there are none
    estimates_<name>                one estimates table with all its columns
    route_lengths                   length, n_buckets, rows (from the manifest)

Macros (``sql/macros/*.sql``, created after the views; see each file's header):
``bsd_code('0101')``, ``bsd_str(5)``, ``bsd_pack('0000,0101,...')`` -> {d0, d1, d2, n},
``turns_pack('0100')`` -> tp, ``route_hamming(d0, d1, d2, q)``, ``splitmix64(x)``,
``route_bucket(tp, n)`` and the table macro ``route_nodes(start, path, n)``.

Query files: ``sql/analytics/<name>.sql``, one query each. Line 1 is ``-- <description>``;
parameters are declared in the header as ``-- param NAME: TYPE [= DEFAULT] -- help`` and used
as ``$NAME`` (bound, never formatted into the SQL). Types: integer, ubigint, double, boolean,
varchar, and two that expand into several bound values:

    bsdseq   a route descriptor "0000,0101,..." (or a list of ints 0..15) ->
             $NAME_d0, $NAME_d1, $NAME_d2 (UBIGINT, step i in bits [4i, 4i+4)), $NAME_len
    turns    a turn pattern "0100" (char i = turn between steps i and i+1, or a list of bools)
             -> $NAME_tp (UBIGINT, bit i = turn i; NULL if not given), $NAME_len
"""

from __future__ import annotations

import logging
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import duckdb
import numpy as np
import pyarrow as pa

from bsdpipe.core.errors import InputError, SchemaError, WarehouseError
from bsdpipe.core.resources import sql_dir
from bsdpipe.store import layout
from bsdpipe.store.warehouse import Version, Warehouse

log = logging.getLogger(__name__)

TYPES = ("integer", "ubigint", "double", "boolean", "varchar", "bsdseq", "turns")
_PARAM = re.compile(
    r"^--\s*param\s+([a-z_][a-z0-9_]*)\s*:\s*([a-z]+)\s*(?:=\s*(\S+))?\s*(?:--\s*(.*))?$")
_USE = re.compile(r"\$([A-Za-z_][A-Za-z0-9_]*)")
_VIEW_OF_STAGE = {"locations": "graph", "nodes": "graph", "edges": "graph", "junctions": "map",
                  "routes": "routes", "estimates": "estimates"}
MAX_STEPS = 48  # 192-bit descriptor
U64 = (1 << 64) - 1


def query_dirs() -> list[Path]:
    return [d for d in (sql_dir("analytics"),) if d.is_dir()]


@dataclass(frozen=True)
class Param:
    name: str
    type: str
    default: Any = None
    required: bool = True
    help: str = ""

    def bound_names(self) -> list[str]:
        if self.type == "bsdseq":
            return [f"{self.name}_d0", f"{self.name}_d1", f"{self.name}_d2", f"{self.name}_len"]
        if self.type == "turns":
            return [f"{self.name}_tp", f"{self.name}_len"]
        return [self.name]

    def describe(self) -> str:
        d = "required" if self.required else f"default {self.default!r}"
        return f"{self.name} ({self.type}, {d}){': ' + self.help if self.help else ''}"


@dataclass(frozen=True)
class Query:
    name: str
    path: Path
    description: str
    params: tuple[Param, ...]
    sql: str

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "path": str(self.path), "description": self.description,
                "params": [{"name": p.name, "type": p.type, "required": p.required,
                            "default": p.default, "help": p.help} for p in self.params]}


@dataclass
class QueryResult:
    query: Query
    version: Version
    params: dict[str, Any]
    table: pa.Table
    bound: dict[str, Any] = field(default_factory=dict)

    @property
    def columns(self) -> list[str]:
        return self.table.column_names

    def rows(self) -> list[dict[str, Any]]:
        return self.table.to_pylist()

    def to_polars(self):
        import polars as pl

        return pl.from_arrow(self.table)


# -- query files -----------------------------------------------------------------------------
def list_queries() -> list[Query]:
    seen: dict[str, Query] = {}
    for d in query_dirs():
        for p in sorted(d.glob("*.sql")):
            if p.stem not in seen:
                seen[p.stem] = parse_query_file(p)
    return [seen[k] for k in sorted(seen)]


def load_query(name_or_file: str | Path) -> Query:
    """A query by name (``bsd_histogram``) or by path to a ``.sql`` file."""
    s = str(name_or_file)
    if s.endswith(".sql") or "/" in s:
        p = Path(s)
        if not p.is_file():
            raise InputError(f"SQL file {p}: no such file; pass an existing .sql file or a query "
                             "name from `bsdpipe sql --list`.")
        return parse_query_file(p)
    for d in query_dirs():
        p = d / f"{s}.sql"
        if p.is_file():
            return parse_query_file(p)
    names = [q.name for q in list_queries()]
    raise InputError(f"analytics query {s!r} not found; known: {', '.join(names)} "
                     "(`bsdpipe sql --list`), or pass a path to a .sql file.")


def parse_query_file(path: Path) -> Query:
    text = path.read_text()
    lines = text.splitlines()
    if not lines or not lines[0].startswith("--"):
        raise InputError(f"SQL file {path}: line 1 must be a '-- description' comment.")
    desc = lines[0].lstrip("-").strip()
    desc = desc[len("description:"):].strip() if desc.lower().startswith("description:") else desc
    params: list[Param] = []
    for ln in lines[1:]:
        if not ln.startswith("--"):
            if ln.strip():
                break
            continue
        if not re.match(r"^--\s*param\b", ln):
            continue
        m = _PARAM.match(ln.strip())
        if not m:
            raise InputError(f"SQL file {path}: cannot parse parameter line {ln!r}; write "
                             "'-- param NAME: TYPE [= DEFAULT] -- help'.")
        name, typ, default, help_ = m.groups()
        if typ not in TYPES:
            raise InputError(f"SQL file {path}: parameter {name!r} has unknown type {typ!r}; "
                             f"types: {', '.join(TYPES)}.")
        if default is None:
            params.append(Param(name, typ, None, True, help_ or ""))
        else:
            val = None if default.lower() == "null" else _convert(name, typ, default, str(path))
            params.append(Param(name, typ, val, False, help_ or ""))
    # every $x used must be declared, every declared parameter used
    body = "\n".join(ln for ln in lines if not ln.lstrip().startswith("--"))
    used = set(_USE.findall(body))
    declared = {b for p in params for b in p.bound_names()}
    undeclared = sorted(used - declared)
    if undeclared:
        raise InputError(f"SQL file {path}: uses ${', $'.join(undeclared)} without a "
                         "'-- param' declaration.")
    unused = [p.name for p in params if not used & set(p.bound_names())]
    if unused:
        raise InputError(f"SQL file {path}: declared parameter(s) {unused} are never used.")
    return Query(path.stem, path.resolve(), desc, tuple(params), text)


# -- parameter conversion --------------------------------------------------------------------
def _type_error(query: str, name: str, typ: str, value: Any, expect: str) -> InputError:
    return InputError(f"analytics query {query}: parameter {name!r} ({typ}) expects {expect}, "
                      f"got {value!r} ({type(value).__name__}).")


def _convert(name: str, typ: str, value: Any, query: str) -> Any:
    """Check and convert one parameter value (Python value, or a string from the CLI)."""
    if value is None:
        return None
    try:
        import numpy as np

        if isinstance(value, np.generic):
            value = value.item()
    except ImportError:  # pragma: no cover
        pass
    if typ in ("integer", "ubigint"):
        if isinstance(value, str) and re.fullmatch(r"[+-]?\d+", value.strip()):
            value = int(value.strip())
        if isinstance(value, bool) or not isinstance(value, int):
            raise _type_error(query, name, typ, value, "an integer")
        if typ == "ubigint" and not 0 <= value <= U64:
            raise _type_error(query, name, typ, value, "an integer in 0..2^64-1")
        if typ == "integer" and not -(1 << 63) <= value < (1 << 63):
            raise _type_error(query, name, typ, value, "a 64-bit integer")
        return value
    if typ == "double":
        if isinstance(value, str):
            try:
                value = float(value)
            except ValueError:
                raise _type_error(query, name, typ, value, "a number") from None
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise _type_error(query, name, typ, value, "a number")
        return float(value)
    if typ == "boolean":
        if isinstance(value, str):
            v = value.strip().lower()
            if v in ("true", "1", "yes", "on"):
                return True
            if v in ("false", "0", "no", "off"):
                return False
        if isinstance(value, bool):
            return value
        raise _type_error(query, name, typ, value, "true or false")
    if typ == "varchar":
        if not isinstance(value, str):
            raise _type_error(query, name, typ, value, "a string")
        return value
    if typ == "bsdseq":
        return _bsdseq(query, name, value)
    if typ == "turns":
        return _turns(query, name, value)
    raise InputError(f"analytics query {query}: parameter {name!r}: unknown type {typ!r}.")


def _bsdseq(query: str, name: str, value: Any) -> tuple[int, ...]:
    expect = "a route descriptor such as '0000,0101,1000' (4-bit FBLR patterns) or a list of ints 0..15"
    if isinstance(value, str):
        items = [x for x in re.split(r"[,\s]+", value.strip()) if x]
        if not items or not all(re.fullmatch(r"[01]{4}", x) for x in items):
            raise _type_error(query, name, "bsdseq", value, expect)
        out = tuple(int(x, 2) for x in items)
    elif isinstance(value, (list, tuple)):
        out = []
        for x in value:
            if isinstance(x, str) and re.fullmatch(r"[01]{4}", x):
                out.append(int(x, 2))
            elif isinstance(x, int) and not isinstance(x, bool) and 0 <= x <= 15:
                out.append(int(x))
            else:
                raise _type_error(query, name, "bsdseq", value, expect)
        out = tuple(out)
    else:
        raise _type_error(query, name, "bsdseq", value, expect)
    if not 1 <= len(out) <= MAX_STEPS:
        raise _type_error(query, name, "bsdseq", value, f"1..{MAX_STEPS} steps")
    return out


def _turns(query: str, name: str, value: Any) -> tuple[bool, ...]:
    expect = "a turn pattern such as '0100' (one 0/1 per step transition) or a list of bools"
    if isinstance(value, str):
        v = value.strip()
        if v in ("", "-"):
            return ()
        if not re.fullmatch(r"[01]+", v):
            raise _type_error(query, name, "turns", value, expect)
        return tuple(c == "1" for c in v)
    if isinstance(value, (list, tuple)) and all(
            isinstance(x, bool) or (isinstance(x, int) and x in (0, 1)) for x in value):
        return tuple(bool(x) for x in value)
    raise _type_error(query, name, "turns", value, expect)


def pack_descriptor(bsds: tuple[int, ...]) -> tuple[int, int, int]:
    """Step i's BSD at bits [4i, 4i+4) of a 192-bit integer -> (d0, d1, d2) words (ints)."""
    from bsdpipe.stages.routes import pack

    return tuple(int(w[0]) for w in pack(np.asarray(bsds, dtype=np.int64)))


def pack_turns(turns: tuple[bool, ...]) -> int:
    from bsdpipe.stages.routes import turn_pattern

    return int(turn_pattern(np.asarray(turns, dtype=bool))[0])


def bind_params(query: Query, params: Mapping[str, Any] | None) -> tuple[dict[str, Any], dict[str, Any]]:
    """Check ``params`` against the query's declarations; return (given, bound values)."""
    params = dict(params or {})
    known = {p.name: p for p in query.params}
    unknown = sorted(set(params) - set(known))
    if unknown:
        listing = "; ".join(p.describe() for p in query.params) or "none"
        raise InputError(f"analytics query {query.name}: unknown parameter(s) {unknown}; "
                         f"it takes: {listing}.")
    values: dict[str, Any] = {}
    for p in query.params:
        given = params.get(p.name)
        if isinstance(given, str) and given.strip().lower() == "null":
            given = None  # `--param NAME=null` from the CLI
        if p.name in params and given is None and p.required:
            raise InputError(f"analytics query {query.name}: parameter {p.name!r} is required "
                             f"and cannot be null ({p.describe()}).")
        if p.name in params:
            values[p.name] = _convert(p.name, p.type, given, query.name)
        elif p.required:
            raise InputError(f"analytics query {query.name}: parameter {p.name!r} is required "
                             f"({p.describe()}); pass `param` {p.name}=VALUE.")
        else:
            values[p.name] = p.default
    seqs = [p for p in query.params if p.type == "bsdseq" and values[p.name] is not None]
    bound: dict[str, Any] = {}
    for p in query.params:
        v = values[p.name]
        if p.type == "bsdseq":
            d = pack_descriptor(v) if v is not None else (None, None, None)
            bound.update({f"{p.name}_d0": d[0], f"{p.name}_d1": d[1], f"{p.name}_d2": d[2],
                          f"{p.name}_len": len(v) if v is not None else None})
        elif p.type == "turns":
            if v is not None and len(seqs) == 1 and len(v) != len(values[seqs[0].name]) - 1:
                n = len(values[seqs[0].name])
                raise InputError(
                    f"analytics query {query.name}: parameter {p.name!r} has {len(v)} turn(s), "
                    f"the {n}-step descriptor {seqs[0].name!r} needs {n - 1}.")
            bound.update({f"{p.name}_tp": pack_turns(v) if v is not None else None,
                          f"{p.name}_len": len(v) if v is not None else None})
        else:
            bound[p.name] = v
    shown = {k: ("".join("1" if t else "0" for t in v) if isinstance(v, tuple) and known[k].type == "turns"
                 else ",".join(f"{b:04b}" for b in v) if isinstance(v, tuple) else v)
             for k, v in values.items()}
    return shown, bound


# -- connection and views --------------------------------------------------------------------
def _lit(p: Path) -> str:
    return "'" + str(p).replace("'", "''") + "'"


def _ident(name: str) -> str:
    return re.sub(r"[^a-z0-9_]", "_", name.lower())


def estimates_tables(version: Version) -> dict[str, Path]:
    """The city's estimates artifacts (``artifacts/estimates/<name>/estimates.parquet``, as
    ``bsdpipe classify`` and ``bsdpipe estimates import`` write them) and, from older builds,
    ``estimates/<name>.parquet`` files (or ``estimates/<name>/`` folders of Parquet) inside
    the version; a name in both is the artifact."""
    from bsdpipe.store import artifacts

    out: dict[str, Path] = {}
    try:
        area = artifacts.Artifacts.of(version)
        names = area.names("estimates")
    except InputError:  # a version folder outside a city's folder: no artifact area
        names = []
    for name in names:
        f = area.path("estimates", name) / layout.ESTIMATES_FILE
        if f.is_file():
            out[name] = f
    d = version.stage_path("estimates")
    if not d.is_dir():
        return out
    for p in sorted(d.iterdir()):
        if p.name.startswith("."):
            continue
        if p.is_file() and p.suffix == ".parquet":
            out.setdefault(p.stem, p)
        elif p.is_dir() and any(p.glob("*.parquet")):
            out.setdefault(p.name.removesuffix(".parquet"), p)
    return out


#: the views (and table macros) over each stage's files
STAGE_VIEWS = {"graph": ("locations", "nodes", "edges", "route_csr", "route_nodes"),
               "map": ("junctions", "roads", "buildings"), "routes": ("routes",)}


def stages_named(sql: str) -> set[str]:
    """The stages whose views a SQL text names (what :func:`connect` checks for it)."""
    words = set(re.findall(r"[a-z_][a-z0-9_]*", sql.lower()))
    return {s for s, views in STAGE_VIEWS.items() if words & set(views)}


def view_statements(version: Version, extra_estimates: Mapping[str, str | Path] | None = None,
                    check: set[str] | None = None) -> list[str]:
    """``CREATE VIEW`` statements for the stages present in ``version`` (for the shell too).
    DuckDB reads the files without verifying them, so the files of the stages in ``check``
    (default: graph, map and routes) are compared with the manifest first."""
    from bsdpipe.store import integrity

    check = set(STAGE_VIEWS) if check is None else check
    stmts: list[str] = []
    g = version.stage_path("graph")
    integrity.check_read(*(version.stage_path(s) for s in ("graph", "map") if s in check))
    for name in ("locations", "nodes", "edges"):
        if (g / f"{name}.parquet").is_file():
            stmts.append(f"CREATE OR REPLACE VIEW {name} AS SELECT * FROM read_parquet({_lit(g / f'{name}.parquet')});")
    for name in ("junctions", "roads", "buildings"):
        f = version.stage_path("map") / f"{name}.parquet"
        if f.is_file():
            stmts.append(f"CREATE OR REPLACE VIEW {name} AS SELECT * FROM read_parquet({_lit(f)});")
    r = version.stage_path("routes")
    if r.is_dir():
        integrity.check_routes(version.path, version.manifest(),
                               version.manifest_path.stat().st_mtime_ns)
        if "routes" in check:
            integrity.check_read(r)
    if layout.has_route_files(r):
        pattern = layout.all_routes_glob(r)
        stmts.append(
            f"CREATE OR REPLACE VIEW routes AS SELECT * FROM read_parquet({_lit(pattern)}, "
            "hive_partitioning = true, hive_types = {'length': INTEGER, 'bucket': INTEGER});")
    tables = dict(estimates_tables(version))
    for k, v in (extra_estimates or {}).items():
        p = Path(v)
        if not p.exists():
            raise InputError(f"estimates table {k}={p}: no such file; pass NAME=FILE.parquet.")
        tables[k] = p
    seen: dict[str, str] = {}
    for name in sorted(tables):
        other = seen.setdefault(_ident(name), name)
        if other != name:
            raise InputError(
                f"estimates tables {other!r} and {name!r} would both be the SQL view "
                f"estimates_{_ident(name)}; rename one (letters, digits and '_' only).")
    parts = []
    for name, p in sorted(tables.items()):
        src = _lit(p / "*.parquet") if p.is_dir() else _lit(p)
        view = f"estimates_{_ident(name)}"
        stmts.append(f"CREATE OR REPLACE VIEW {view} AS SELECT * FROM read_parquet({src});")
        quoted = "'" + name.replace("'", "''") + "'"
        parts.append(f"SELECT {quoted} AS name, node_id::INTEGER AS node_id, bsd::UTINYINT AS bsd FROM {view}")
    if not parts:
        parts = ["SELECT NULL::VARCHAR AS name, NULL::INTEGER AS node_id, NULL::UTINYINT AS bsd WHERE false"]
    stmts.append("CREATE OR REPLACE VIEW estimates AS " + " UNION ALL ".join(parts) + ";")
    return stmts + macro_statements(version)


def macro_statements(version: Version) -> list[str]:
    """``route_lengths`` (length, n_buckets, rows: integers from the manifest) and the macros
    of ``sql/macros/`` (``route_nodes`` only when the version has a graph)."""
    info = (version.stage_info("routes") or {}).get("lengths") or {}
    rows = [(int(k), int(e["n_buckets"]), int(e["rows"])) for k, e in sorted(
        info.items(), key=lambda kv: int(kv[0]))]
    values = ", ".join(f"({a}, {b}, {c})" for a, b, c in rows) or "(NULL, NULL, NULL)"
    stmts = [f"CREATE OR REPLACE VIEW route_lengths AS SELECT * FROM (VALUES {values}) "
             f"AS t(length, n_buckets, rows){'' if rows else ' WHERE false'};"]
    has_graph = (version.stage_path("graph") / "edges.parquet").is_file()
    for f in sorted(sql_dir("macros").glob("*.sql")):
        if f.stem.endswith("route_nodes") and not has_graph:
            continue
        stmts.extend(s.query.strip() for s in duckdb.extract_statements(f.read_text()))
    return stmts


def resolve_version(version: Version | str | Path | None = None, *, warehouse: str | Path | None = None,
                    city: str | None = None, name: str | None = None) -> Version:
    """A Version object from a Version, a version folder, or (warehouse, city[, vNNNN])."""
    if isinstance(version, Version):
        return version
    if version is not None:
        v = Version(Path(version))
        v.manifest()
        return v
    if city is None:
        raise InputError("no warehouse version given: pass `city` NAME (and `warehouse` DIR).")
    c = Warehouse(warehouse).city(city)
    if name is None:
        return c.current()
    for v in c.versions():
        if v.name == name:
            v.manifest()
            return v
    have = [v.name for v in c.versions()]
    raise WarehouseError(f"city {city!r} has no version {name!r} under {c.root} "
                         f"(published: {', '.join(have) or 'none'}).")


def connect(version: Version, extra_estimates: Mapping[str, str | Path] | None = None,
            threads: int | None = None, check: set[str] | None = None
            ) -> duckdb.DuckDBPyConnection:
    """An in-memory DuckDB connection with the version's views defined; the files of the
    stages in ``check`` (default all: see :func:`view_statements`) are checked first."""
    from bsdpipe.store import integrity

    con = duckdb.connect(":memory:")
    if threads:
        con.execute(f"SET threads = {int(threads)}")
    for s in view_statements(version, extra_estimates, check):
        try:
            con.execute(s)
        except duckdb.Error as e:
            con.close()
            # a view reads its files' footers: an unchecked damaged file is reported as such
            integrity.check_read(*(version.stage_path(st) for st in STAGE_VIEWS))
            raise SchemaError(f"{version.path}: cannot define a view ({e}); the stage's Parquet "
                              "does not have the columns of docs/CONTRACTS.md. Rebuild the stage "
                              "or fix the estimates table (node_id, bsd).") from None
    return con


def estimates_names(con: duckdb.DuckDBPyConnection) -> list[str]:
    return [r[0] for r in con.execute("select distinct name from estimates order by 1").fetchall()]


def _check_estimates(q: Query, shown: dict[str, Any], con: duckdb.DuckDBPyConnection,
                     v: Version) -> None:
    """A varchar parameter named ``estimates`` must name an estimates table of the version."""
    for p in q.params:
        if p.name == "estimates" and p.type == "varchar" and shown[p.name] is not None:
            have = estimates_names(con)
            if shown[p.name] not in have:
                raise InputError(
                    f"analytics query {q.name}: estimates table {shown[p.name]!r} not found in "
                    f"{v.path}/estimates (available: {', '.join(have) or 'none'}); pass one of "
                    "them, or add a file with `estimates` NAME=FILE.parquet.")


def _execute(q: Query, con: duckdb.DuckDBPyConnection, bound: dict[str, Any], v: Version) -> pa.Table:
    body = "\n".join(ln for ln in q.sql.splitlines() if not ln.lstrip().startswith("--"))
    used = set(_USE.findall(body))
    args = {k: val for k, val in bound.items() if k in used}
    try:
        return con.sql(q.sql, params=args or None).to_arrow_table()
    except duckdb.CatalogException as e:
        m = re.search(r"Table with name (\w+) does not exist", str(e))
        if m and m.group(1).split("_")[0] not in _VIEW_OF_STAGE:
            raise InputError(
                f"analytics query {q.name} ({q.path}): no table or view {m.group(1)!r}; the "
                f"views are {', '.join(_VIEW_OF_STAGE)} (`bsdpipe shell --city ... "
                "--print-init` shows them).") from None
        if m:
            view = m.group(1)
            stage = _VIEW_OF_STAGE.get(view.split("_")[0], view)
            raise WarehouseError(
                f"analytics query {q.name}: needs the {view!r} view, but {v.path} has no "
                f"{stage} stage; build it first (`bsdpipe build --city ...`).") from None
        raise InputError(f"analytics query {q.name} ({q.path}): {' '.join(str(e).split())}") from None
    except duckdb.Error as e:
        msg = " ".join(str(e).split())  # DuckDB's message spans lines: keep the error one line
        raise InputError(f"analytics query {q.name} ({q.path}) failed: {msg}") from None


def run_sql(name_or_file: str | Path, version: Version | str | Path,
            params: Mapping[str, Any] | None = None, *,
            con: duckdb.DuckDBPyConnection | None = None,
            extra_estimates: Mapping[str, str | Path] | None = None) -> QueryResult:
    """Run one analytics query against ``version`` with checked, bound parameters."""
    q = load_query(name_or_file)
    v = resolve_version(version)
    shown, bound = bind_params(q, params)
    own = con is None
    con = connect(v, extra_estimates, check=stages_named(q.sql)) if own else con
    try:
        _check_estimates(q, shown, con, v)
        table = _execute(q, con, bound, v)
    finally:
        if own:
            con.close()
    log.debug("query %s on %s: %d rows", q.name, v.path, table.num_rows)
    return QueryResult(q, v, shown, table, bound)


# -- figures ---------------------------------------------------------------------------------
PLOTS = ("bsd_histogram", "hamming_histogram")
from bsdpipe.core.credit import OSM_CREDIT as CREDIT  # noqa: E402


def plot_result(res: QueryResult, path: str | Path) -> Path:
    """A PNG of a bsd_histogram (the paper's Figure 4) or hamming_histogram (Figure 8) result."""
    import os

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if res.query.name not in PLOTS:
        raise InputError(f"no figure for analytics query {res.query.name}; figures exist for "
                         f"{', '.join(PLOTS)}.")
    rows = res.rows()
    fig, ax = plt.subplots(figsize=(8, 4.2), dpi=120)
    city = res.version.manifest().get("city", "?")
    if res.query.name == "bsd_histogram":
        import numpy as np

        x = np.arange(len(rows))
        est = res.params.get("estimates")
        w = 0.4 if est else 0.8
        ax.bar(x - (w / 2 if est else 0), [r["truth_share"] or 0 for r in rows], w,
               color="tab:blue", label="ground truth (OSM)")
        if est:
            ax.bar(x + w / 2, [r["estimated_share"] or 0 for r in rows], w, color="tab:red",
                   label=f"estimated ({est})")
        ax.set_xticks(x, [r["pattern"] for r in rows], rotation=60, fontsize=8)
        ax.set_xlabel("BSD pattern (F B L R)")
        ax.set_ylabel("share of nodes")
        ax.set_title(f"{city} {res.version.name}: BSD pattern histogram "
                     f"({sum(r['truth'] for r in rows):,} nodes)")
        ax.legend()
    else:
        ax.bar([r["hamming"] for r in rows], [r["routes"] for r in rows], 0.9, color="tab:blue",
               label="routes")
        hit = [r for r in rows if r["true_route"]]
        if hit:
            h = hit[0]["hamming"]
            closer = sum(r["routes"] for r in rows if r["hamming"] < h)
            ax.bar([h], [hit[0]["routes"]], 0.9, color="tab:red")
            ax.axvline(h, color="tab:red", ls="--", lw=1,
                       label=f"true route: H = {h} ({closer} routes closer, "
                             f"{hit[0]['routes'] - 1} tied)")
        n = res.bound.get("query_len")
        turns = "with its turn pattern" if res.bound.get("turns_tp") is not None else "no turn filter"
        ax.set_xlabel("Hamming distance to the query")
        ax.set_ylabel("routes")
        ax.set_title(f"{city} {res.version.name}: routes of length {n}, {turns}")
        ax.legend()
    fig.text(0.99, 0.01, CREDIT, ha="right", va="bottom", fontsize=7, color="0.4")
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.stem}.tmp-{os.getpid()}{out.suffix or '.png'}")
    try:
        fig.savefig(tmp)
        os.replace(tmp, out)
    finally:  # a failed save (unknown format, a folder in the way) leaves no scratch file
        plt.close(fig)
        tmp.unlink(missing_ok=True)
    return out
