"""The one numpy view of a warehouse version's directed-node graph, its loader and cache, the
route-key decoder and the edge lookup.

Every stage after the graph (routes, search, localisation, the filters beyond the paper, the
evaluation) reads the graph through :func:`load_graph_arrays`, which returns one validated,
cached :class:`GraphArrays`. ``indptr``/``dst``/``turn`` are the CSR of out-edges sorted by dst
ascending: the order a route key's choice index refers to (docs/CONTRACTS.md).
"""

from __future__ import annotations

import hashlib
import json
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from bsdpipe.core.arrowcols import column_numpy
from bsdpipe.core.errors import InputError, SchemaError, WarehouseError, raise_all
from bsdpipe.core.geo import wrap_signed_deg
from bsdpipe.store import layout

#: a route key of at most this many nodes (tp is one uint64: 64 edges)
MAX_ROUTE_NODES = 65
#: a decode of at most this many (route, step) cells uses Python ints: for the k <= ~50 rows
#: of one search this is ~3.5x faster than numpy calls on tiny arrays (measured 0.19 vs
#: 0.69 ms for 10 routes of 40 nodes)
DECODE_PY_MAX = 2048


@dataclass(frozen=True, eq=False)
class GraphArrays:
    """The directed node graph as flat numpy arrays.

    Always present: ``node_location`` int32[N], ``bsd`` uint8[N] (ground truth, FBLR),
    ``indptr`` int64[N+1], ``dst`` int32[E], ``turn`` bool[E]. Present when the graph has them
    (a warehouse version's graph always does): ``heading`` float64[N] (true bearing of travel),
    ``loc_lon``/``loc_lat`` float64[L], ``loc_xy`` float64[L, 2] metric positions (NaN where
    unknown, e.g. capture graphs without positions); ``turn_threshold_deg`` of the graph.
    """

    node_location: np.ndarray
    bsd: np.ndarray
    indptr: np.ndarray
    dst: np.ndarray
    turn: np.ndarray
    heading: np.ndarray | None = None
    loc_lon: np.ndarray | None = None
    loc_lat: np.ndarray | None = None
    loc_xy: np.ndarray | None = None
    turn_threshold_deg: float = 60.0
    turn_strict: bool = False  # the graph's turn rule: change > tau (True) or >= tau

    def __post_init__(self) -> None:
        # lazily computed lookups (src, edge keys, Python lists): an attribute, not a field,
        # so that tools walking a dataclass's fields (Prefect's input collection, asdict)
        # never iterate a dict another thread is filling
        object.__setattr__(self, "_cache", {})
        n = self.node_location.shape[0]
        problems = []
        if self.indptr.shape != (n + 1,) or self.indptr[0] != 0 or self.indptr[-1] != self.dst.size:
            problems.append("indptr must have N+1 entries from 0 to E")
        if self.turn.shape != self.dst.shape:
            problems.append("turn must have one entry per edge")
        if self.bsd.shape != (n,) or (self.heading is not None and self.heading.shape != (n,)):
            problems.append("heading and bsd must have one entry per node")
        if self.dst.size and (self.dst.min() < 0 or self.dst.max() >= n):
            problems.append("dst holds node ids outside 0..N-1")
        for name in ("loc_lon", "loc_lat", "loc_xy"):
            a = getattr(self, name)
            if a is not None and n and self.node_location.max() >= a.shape[0]:
                problems.append(f"node_location holds location ids outside {name}'s 0..L-1")
        if problems:
            raise SchemaError("graph arrays: " + "; ".join(problems) + ".")

    # -- sizes -------------------------------------------------------------------------------
    @property
    def n_nodes(self) -> int:
        return int(self.node_location.shape[0])

    @property
    def n_locations(self) -> int:
        return int(self.node_location.max()) + 1 if self.n_nodes else 0

    @property
    def n_edges(self) -> int:
        return int(self.dst.shape[0])

    @property
    def outdeg(self) -> np.ndarray:
        return np.diff(self.indptr)

    @property
    def src(self) -> np.ndarray:
        """int32[E]: the source node of each edge (CSR order)."""
        if "src" not in self._cache:
            self._cache["src"] = np.repeat(np.arange(self.n_nodes, dtype=np.int32),
                                           np.diff(self.indptr))
        return self._cache["src"]

    @property
    def csr(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.indptr, self.dst, self.turn

    def csr_lists(self) -> tuple[list[int], list[int]]:
        """indptr and dst as Python lists (for decoding a few keys with Python ints)."""
        if "lists" not in self._cache:
            self._cache["lists"] = (self.indptr.tolist(), self.dst.tolist())
        return self._cache["lists"]

    def digest(self) -> str:
        """sha256 of the route-relevant arrays (the graph's identity for route builds)."""
        h = hashlib.sha256()
        for a in (self.node_location.astype("<i4"), self.bsd.astype("u1"),
                  self.indptr.astype("<i8"), self.dst.astype("<i4"), self.turn.astype("u1")):
            h.update(np.ascontiguousarray(a).tobytes())
            h.update(b"|")
        return h.hexdigest()[:16]

    # -- lookups -----------------------------------------------------------------------------
    def require(self, *names: str, what: str = "this method") -> None:
        """InputError unless the optional arrays ``names`` are present (e.g. ``loc_xy``)."""
        missing = [n for n in names if getattr(self, n) is None
                   or (n == "loc_xy" and not np.isfinite(self.loc_xy).any())]
        if missing:
            raise InputError(f"{what} needs the graph's {missing} (positions of locations or "
                             "headings of nodes), which this graph does not have; import the "
                             "capture graph with x_m/y_m (or lon/lat) and heading columns.")

    def edge_ids(self, a: Any, b: Any) -> np.ndarray:
        """Edge index (CSR order) of each a -> b, -1 where it is not an edge (vectorised)."""
        a = np.asarray(a, np.int64)
        b = np.asarray(b, np.int64)
        n = np.int64(self.n_nodes)
        if "edge_keys" not in self._cache:  # sorted: CSR is by src, then dst
            self._cache["edge_keys"] = self.src.astype(np.int64) * n + self.dst.astype(np.int64)
        keys = self._cache["edge_keys"]
        if keys.size == 0:
            return np.full(a.shape, -1, np.int64)
        want = a * n + b
        pos = np.minimum(np.searchsorted(keys, want), keys.size - 1)
        return np.where(keys[pos] == want, pos, -1)

    def edge_index(self, a: Any, b: Any) -> np.ndarray:
        """:meth:`edge_ids`, but an InputError if some pair is not an edge."""
        e = self.edge_ids(a, b)
        if e.size and (e < 0).any():
            k = int(np.flatnonzero(np.ravel(e) < 0)[0])
            u, v = np.ravel(np.asarray(a))[k], np.ravel(np.asarray(b))[k]
            raise InputError(f"route: nodes {int(u)} -> {int(v)} are not joined by an edge "
                             "of the graph; a route must be a path in the graph.")
        return e

    def edge_change(self) -> np.ndarray:
        """Signed heading change per edge, degrees in (-180, 180], positive = clockwise."""
        self.require("heading", what="heading changes")
        return wrap_signed_deg(self.heading[self.dst] - self.heading[self.src])

    def edge_sign(self) -> np.ndarray:
        """Signed turn per edge: -1 left, 0 straight (no turn), +1 right (int8)."""
        ch = self.edge_change()
        return np.where(self.turn, np.where(ch > 0, 1, -1), 0).astype(np.int8)

    def with_bsd(self, bsd: np.ndarray) -> GraphArrays:
        """The same graph with other per-node BSDs."""
        return GraphArrays(self.node_location, np.asarray(bsd, np.uint8), self.indptr, self.dst,
                           self.turn, self.heading, self.loc_lon, self.loc_lat, self.loc_xy,
                           self.turn_threshold_deg, self.turn_strict)


# -- construction --------------------------------------------------------------------------
def graph_arrays(node_id: Any, location_id: Any, bsd: Any, src: Any, dst: Any, turn: Any,
                 name: str = "graph") -> GraphArrays:
    """Validate node and edge columns and build the CSR. Every problem is reported at once.

    Node ids must be exactly 0..N-1 (any order), unique; BSDs integers in 0..15; edges must
    refer to existing nodes, join nodes at different locations, and be unique.
    """
    problems: list[str] = []

    def arr(x: Any, what: str) -> np.ndarray:
        a = x.to_numpy() if hasattr(x, "to_numpy") else np.asarray(x)
        if a.dtype == object and any(v is None for v in a):
            problems.append(f"{what} has null values")
            a = np.array([(-1 if v is None else v) for v in a])
        return a

    node_id = arr(node_id, "nodes.node_id")
    location_id = arr(location_id, "nodes.location_id")
    bsd = arr(bsd, "nodes.bsd")
    src = arr(src, "edges.src")
    dst = arr(dst, "edges.dst")
    turn = arr(turn, "edges.turn")
    if problems:
        raise_all(problems, SchemaError, name)
    n = node_id.shape[0]
    if not (location_id.shape[0] == bsd.shape[0] == n):
        raise SchemaError(f"{name}: node columns have different lengths "
                          f"({n}, {location_id.shape[0]}, {bsd.shape[0]}).")
    if not (src.shape[0] == dst.shape[0] == turn.shape[0]):
        raise SchemaError(f"{name}: edge columns have different lengths.")
    for a, what in ((node_id, "nodes.node_id"), (location_id, "nodes.location_id"),
                    (bsd, "nodes.bsd"), (src, "edges.src"), (dst, "edges.dst")):
        if a.size and not np.issubdtype(a.dtype, np.integer):
            if np.issubdtype(a.dtype, np.floating) and np.all(np.isfinite(a)) \
                    and np.all(a == np.round(a)):
                continue
            problems.append(f"{what} must be integers, got dtype {a.dtype}")
    if problems:
        raise_all(problems, SchemaError, name)
    node_id = node_id.astype(np.int64)
    location_id = location_id.astype(np.int64)
    bsd_i = bsd.astype(np.int64)
    src = src.astype(np.int64)
    dst = dst.astype(np.int64)
    turn = turn.astype(bool)

    if n == 0:
        raise InputError(f"{name}: the graph has no nodes; there are no routes to enumerate "
                         "(check the bbox and road classes of the build).")
    # ids exactly 0..N-1 (the normal case) by one count, no sort; else the full checks
    dense = bool(node_id.min() >= 0 and node_id.max() < n
                 and (np.bincount(node_id, minlength=n) == 1).all())
    if not dense:
        uniq, counts = np.unique(node_id, return_counts=True)
        dup = uniq[counts > 1]
        if dup.size:
            problems.append(f"duplicate node ids ({dup.size}, e.g. {dup[:5].tolist()}): "
                            "node_id must be unique")
        if uniq.size and (uniq[0] != 0 or uniq[-1] != uniq.size - 1) and not dup.size:
            problems.append(f"node ids must be dense 0..N-1 (N={n}); got range "
                            f"{int(uniq[0])}..{int(uniq[-1])}")
    bad_bsd = (bsd_i < 0) | (bsd_i > 15)
    if bad_bsd.any():
        problems.append(f"{int(bad_bsd.sum())} BSD value(s) outside 0..15 (e.g. "
                        f"{np.unique(bsd_i[bad_bsd])[:5].tolist()}): a BSD has 4 bits")
    if (location_id < 0).any():
        problems.append("negative location ids")
    elif location_id.size and location_id.max() > np.iinfo(np.int32).max:
        problems.append("location ids exceed int32")
    if dense:  # a node id is an id of the graph iff it is in 0..N-1
        dangling = (src < 0) | (src >= n) | (dst < 0) | (dst >= n)
    else:
        dangling = ~np.isin(src, node_id) | ~np.isin(dst, node_id)
    if dangling.any():
        k = np.flatnonzero(dangling)[:5]
        problems.append(f"{int(dangling.sum())} dangling edge(s) referring to missing nodes "
                        f"(e.g. {[(int(src[i]), int(dst[i])) for i in k]})")
    if problems:
        raise_all(problems, SchemaError, name)

    order = (np.arange(n) if (node_id[1:] > node_id[:-1]).all()  # ids 0..N-1, in order
             else np.argsort(node_id, kind="stable"))
    loc = location_id[order].astype(np.int32)
    bsd_u8 = bsd_i[order].astype(np.uint8)
    same = loc[src] == loc[dst]
    if same.any():
        k = np.flatnonzero(same)[:5]
        problems.append(f"{int(same.sum())} edge(s) join two nodes of the same location "
                        f"(e.g. {[(int(src[i]), int(dst[i])) for i in k]}); edges must move "
                        "to another location")
    ekey = src * np.int64(n) + dst  # (src, dst) order; ids are 0..N-1 here
    eorder = (np.arange(ekey.size) if (ekey[1:] >= ekey[:-1]).all()  # written in CSR order
              else np.argsort(ekey, kind="stable"))
    s_sorted, d_sorted = src[eorder], dst[eorder]
    dupe = (s_sorted[1:] == s_sorted[:-1]) & (d_sorted[1:] == d_sorted[:-1])
    if dupe.any():
        k = np.flatnonzero(dupe)[:5]
        problems.append(f"{int(dupe.sum())} duplicate edge(s) (e.g. "
                        f"{[(int(s_sorted[i]), int(d_sorted[i])) for i in k]})")
    if problems:
        raise_all(problems, SchemaError, name)
    indptr = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(np.bincount(s_sorted, minlength=n), out=indptr[1:])
    return GraphArrays(loc, bsd_u8, indptr, d_sorted.astype(np.int32), turn[eorder])


def require_columns(frame: Any, cols: Sequence[str], what: str) -> None:
    """SchemaError naming the contract columns missing from a frame or Parquet schema."""
    have = set(frame.names if isinstance(frame, pa.Schema) else frame.columns)
    missing = [c for c in cols if c not in have]
    if missing:
        raise SchemaError(f"{what}: missing column(s) {missing}; the graph contract "
                          "(docs/CONTRACTS.md) needs them. Rebuild the graph stage.")


def with_positions(ga: GraphArrays, heading: Any = None, loc_lon: Any = None,
                   loc_lat: Any = None, loc_xy: Any = None,
                   turn_threshold_deg: float | None = None,
                   turn_strict: bool | None = None) -> GraphArrays:
    """``ga`` with the optional per-node / per-location arrays set."""
    def f64(x: Any) -> np.ndarray | None:
        return None if x is None else np.asarray(x, np.float64)

    return GraphArrays(ga.node_location, ga.bsd, ga.indptr, ga.dst, ga.turn, f64(heading),
                       f64(loc_lon), f64(loc_lat), f64(loc_xy),
                       float(ga.turn_threshold_deg if turn_threshold_deg is None
                             else turn_threshold_deg),
                       bool(ga.turn_strict if turn_strict is None else turn_strict))


def from_tables(node_id: Any, location_id: Any, bsd: Any, src: Any, dst: Any, turn: Any,
                loc_lon: Any = None, loc_lat: Any = None, heading: Any = None,
                loc_xy: Any = None, turn_threshold_deg: float = 60.0,
                name: str = "graph") -> GraphArrays:
    """From node and edge columns (validated by :func:`graph_arrays`); lon/lat default to 0."""
    ga = graph_arrays(node_id, location_id, bsd, src, dst, turn, name=name)
    n_loc = ga.n_locations
    lon = np.zeros(n_loc) if loc_lon is None else np.asarray(loc_lon, np.float64)
    lat = np.zeros(n_loc) if loc_lat is None else np.asarray(loc_lat, np.float64)
    if lon.shape[0] < n_loc or lat.shape[0] < n_loc:
        raise InputError(f"{name}: lon/lat given for {lon.shape[0]} locations but nodes "
                         f"refer to {n_loc}.")
    if heading is not None:
        order = np.argsort(np.asarray(node_id), kind="stable")
        heading = np.asarray(heading, np.float64)[order]
    return with_positions(ga, heading, lon, lat, loc_xy, turn_threshold_deg)


def from_graph(graph: Any, name: str = "graph") -> GraphArrays:
    """From a ``bsdpipe.stages.graph.Graph`` (polars nodes, edges, locations)."""
    nodes, edges = graph.nodes, graph.edges
    require_columns(nodes, ("node_id", "location_id", "bsd"), f"{name}.nodes")
    require_columns(edges, ("src", "dst", "turn"), f"{name}.edges")
    ga = graph_arrays(nodes["node_id"], nodes["location_id"], nodes["bsd"],
                      edges["src"], edges["dst"], edges["turn"], name=name)
    locs = getattr(graph, "locations", None)
    meta = getattr(graph, "meta", None) or {}
    tau = float(meta.get("turn_threshold_deg") or 60.0)
    strict = meta.get("turn_rule") == ">"
    heading = (nodes.sort("node_id")["heading_deg"].to_numpy()
               if "heading_deg" in nodes.columns else None)
    if locs is None:
        return with_positions(ga, heading, turn_threshold_deg=tau, turn_strict=strict)
    locs = locs.sort("location_id")
    return with_positions(ga, heading, *_location_arrays(
        locs["location_id"].to_numpy(), {c: locs[c].to_numpy() for c in ("lon", "lat", "x_m", "y_m")
                                         if c in locs.columns}, ga.n_locations), tau, strict)


def _location_arrays(lid: np.ndarray, cols: dict[str, np.ndarray], n_loc: int
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(lon, lat, xy) indexed by location id; NaN where a location or a column is missing."""
    n = max(n_loc, int(lid.max()) + 1 if lid.size else 0)
    out = {}
    for c in ("lon", "lat", "x_m", "y_m"):
        a = np.full(n, np.nan)
        if c in cols:
            v = cols[c]
            a[lid] = np.where(np.equal(v, None), np.nan, v).astype(np.float64) \
                if v.dtype == object else v
        out[c] = a
    return out["lon"], out["lat"], np.column_stack([out["x_m"], out["y_m"]])


# -- the loader and its cache ------------------------------------------------------------
_cache: dict[tuple[str, int], GraphArrays] = {}
_lock = threading.RLock()


def load_graph_arrays(version: Any) -> GraphArrays:
    """The graph stage of a warehouse version (nodes, edges, locations), validated, cached per
    process while ``nodes.parquet`` is unchanged."""
    folder = version.stage_path("graph")
    files = {k: layout.graph_file(folder, k) for k in ("nodes", "edges", "locations")}
    try:
        key = (str(version.path), files["nodes"].stat().st_mtime_ns)
    except OSError:
        key = None
    with _lock:
        if key is not None and key in _cache:
            return _cache[key]
    from bsdpipe.store import integrity

    integrity.check_read(folder)  # every file of a published graph stage, against its record
    missing = [str(p) for k, p in files.items() if k != "locations" and not p.is_file()]
    if missing:
        raise WarehouseError(f"{version.path}: graph stage incomplete, missing {missing}; run "
                             "`bsdpipe build` (or `bsdpipe graph`) for this city first.")
    wanted = {"nodes": (("node_id", "location_id", "bsd"), ("heading_deg",)),
              "edges": (("src", "dst", "turn"), ()),
              "locations": (("location_id", "lon", "lat"), ("x_m", "y_m"))}
    tabs = {}
    for k, (cols, optional) in wanted.items():
        if not files[k].is_file():  # locations: optional for route enumeration
            continue
        try:
            schema = pq.read_schema(files[k])
            require_columns(schema, cols, str(files[k]))
            have = [c for c in (*cols, *optional) if c in schema.names]
            tabs[k] = pq.ParquetFile(  # no pyarrow.dataset import
                files[k], page_checksum_verification=integrity.read_checks()).read(columns=have)
        except (OSError, pa.ArrowException) as e:
            raise integrity.damaged(files[k], f"cannot read it: {e}", version.path) from None
    nd, ed = tabs["nodes"], tabs["edges"]
    nd_np = {c: column_numpy(nd.column(c)) for c in nd.column_names}
    ed_np = {c: column_numpy(ed.column(c)) for c in ("src", "dst", "turn")}
    ga = graph_arrays(nd_np["node_id"], nd_np["location_id"], nd_np["bsd"], ed_np["src"],
                      ed_np["dst"], ed_np["turn"], name=str(folder))
    heading = None
    if "heading_deg" in nd.column_names:
        order = np.argsort(nd_np["node_id"], kind="stable")
        heading = nd_np["heading_deg"][order]
    meta = _graph_meta(folder)
    tau = meta.get("turn_threshold_deg")
    tau = float(tau) if tau is not None else 60.0
    strict = meta.get("turn_rule") == ">"
    if "locations" not in tabs:
        out = with_positions(ga, heading, turn_threshold_deg=tau, turn_strict=strict)
        with _lock:
            if key is not None:
                _cache[key] = out
        return out
    lt = tabs["locations"]
    lid = column_numpy(lt.column("location_id"))
    lid_ok = not lid.size or (lid.min() >= 0 and (np.bincount(lid) <= 1).all()
                              if lid.max() < 4 * lid.size + 1024 else
                              np.unique(lid).size == lid.size and lid.min() >= 0)
    if not lid_ok or \
            (ga.n_nodes and ga.node_location.max() >= (lid.max() + 1 if lid.size else 0)):
        raise SchemaError(f"{files['locations']}: location_id must be unique, >= 0 and cover "
                          "every node's location; rebuild the graph stage.")
    cols = {c: column_numpy(lt.column(c)) for c in ("lon", "lat", "x_m", "y_m")
            if c in lt.column_names}
    out = with_positions(ga, heading, *_location_arrays(lid, cols, ga.n_locations), tau, strict)
    with _lock:
        if key is not None:
            _cache[key] = out
    return out


def _graph_meta(folder: Any) -> dict[str, Any]:
    """The graph's ``meta`` from ``graph/graph.json`` (empty when absent or unreadable)."""
    try:
        doc = json.loads(layout.graph_file(folder, layout.GRAPH_META).read_text())
    except (OSError, ValueError):
        return {}
    return doc.get("meta") or {} if isinstance(doc, dict) else {}


def clear_cache() -> None:
    with _lock:
        _cache.clear()


# -- route keys ----------------------------------------------------------------------------
def decode(start: int, path: int, n: int, csr: Any) -> np.ndarray:
    """Node ids (int32[n]) of the route (start, path) of n nodes. ``csr`` = (indptr, dst, turn)
    or a GraphArrays. Raises InputError if the key does not describe a route of this graph."""
    return decode_batch(np.array([start]), np.array([path], dtype=np.uint64), n, csr)[0]


def decode_batch(start: Any, path: Any, n: Any, csr: Any, check: bool = True) -> np.ndarray:
    """Vectorised :func:`decode`: (B, max n) int32 node ids, padded with -1 after each route's
    length. ``n`` is one length or one per route. ``csr`` = (indptr, dst, ...) or an object
    with ``indptr`` and ``dst`` (a GraphArrays, a ``keyview.KeyView``). With ``check``, a key
    whose path code is not used up exactly (or whose start is not a node) raises InputError."""
    indptr, dst = (csr.indptr, csr.dst) if hasattr(csr, "indptr") else (csr[0], csr[1])
    if isinstance(csr, GraphArrays) and np.ndim(n) == 0 and np.size(start) * int(n) <= DECODE_PY_MAX:
        return _decode_small(csr, start, path, int(n), check)
    start = np.atleast_1d(np.asarray(start)).astype(np.int64)
    p = np.atleast_1d(np.asarray(path, dtype=np.uint64)).copy()
    lens = np.broadcast_to(np.atleast_1d(np.asarray(n, dtype=np.int64)), start.shape)
    n_nodes = indptr.shape[0] - 1
    if start.size and (start.min() < 0 or start.max() >= n_nodes):
        raise InputError(f"decode: start node(s) outside 0..{n_nodes - 1}.")
    if lens.size and (lens.min() < 1 or lens.max() > MAX_ROUTE_NODES):
        raise InputError(f"decode: route length must be in 1..{MAX_ROUTE_NODES}.")
    width = int(lens.max()) if lens.size else 0
    out = np.full((start.size, width), -1, dtype=np.int32)
    if width == 0:
        return out
    cur = start.copy()
    out[:, 0] = cur
    bad = np.zeros(start.size, dtype=bool)
    for i in range(1, width):
        act = lens > i
        deg = (indptr[cur + 1] - indptr[cur]).astype(np.uint64)
        dead = act & (deg == 0)
        bad |= dead
        act &= ~dead
        safe = np.where(deg == 0, np.uint64(1), deg)
        c = p % safe
        p = np.where(act, p // safe, p)
        if dst.size:
            nxt = dst[np.minimum(indptr[cur] + c.astype(np.int64), dst.shape[0] - 1)]
        else:
            nxt = cur
        cur = np.where(act, nxt, cur)
        out[:, i] = np.where(act, cur, -1)
    bad |= p != 0
    if check and bad.any():
        k = int(np.flatnonzero(bad)[0])
        pk = int(np.atleast_1d(np.asarray(path, dtype=np.uint64))[k])
        raise InputError(f"decode: route key (start={int(start[k])}, path={pk}, "
                         f"n={int(lens[k])}) does not describe a route of this graph "
                         "(path code not used up, or a dead end before n nodes).")
    return out


def _decode_small(ga: GraphArrays, start: Any, path: Any, n: int, check: bool) -> np.ndarray:
    """:func:`decode_batch` for a few keys of one length, with Python ints."""
    starts = np.atleast_1d(np.asarray(start)).astype(np.int64)
    paths = np.atleast_1d(np.asarray(path, dtype=np.uint64))
    out = np.full((starts.size, n), -1, dtype=np.int32)
    if n < 1 or n > MAX_ROUTE_NODES:
        raise InputError(f"decode: route length must be in 1..{MAX_ROUTE_NODES}.")
    if starts.size and (starts.min() < 0 or starts.max() >= ga.n_nodes):
        raise InputError(f"decode: start node(s) outside 0..{ga.n_nodes - 1}.")
    ip, ds = ga.csr_lists()
    for r, (node, code) in enumerate(zip(starts.tolist(), paths.tolist())):
        row = out[r]
        row[0] = node
        s0, p0 = node, code
        for i in range(1, n):
            lo = ip[node]
            deg = ip[node + 1] - lo
            if deg == 0:
                code = -1
                break
            code, c = divmod(code, deg)
            node = ds[lo + c]
            row[i] = node
        if check and code != 0:
            raise InputError(f"decode: route key (start={s0}, path={p0}, n={n}) does not "
                             "describe a route of this graph (path code not used up, or a dead "
                             "end before n nodes).")
    return out
