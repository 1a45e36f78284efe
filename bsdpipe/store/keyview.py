"""What decoding a few route keys needs of a version's graph stage, read from the columns that
hold it: the CSR (``indptr``, ``dst``), each node's location and the locations' lon / lat.

A process that answers one query (``bsdpipe search``) decodes k route keys and reports where
each ends. :func:`graph_io.load_graph_arrays` reads every column of the three graph files and
validates the whole graph (BSDs, headings, turn flags, metric positions, edge rules) for the
stages that walk it; at city scale that is most of a one-shot search's time (Vancouver: ~0.2 s
against ~0.03 s for these columns). :func:`load_key_view` reads ``nodes.node_id`` /
``location_id``, ``edges.src`` / ``dst`` and ``locations.location_id`` / ``lon`` / ``lat`` only,
after the same integrity check of the stage's files against the manifest
(``integrity.check_read``: sizes and checksums of every file of ``graph/``) and with page CRCs
as every checked read. It checks what the decode relies on (node and location ids 0..N-1 /
0..L-1 in row order, edges strictly ascending by (src, dst), ids in range); a graph written
otherwise (any order the full loader accepts) is loaded by ``load_graph_arrays`` instead, so
the answer never depends on which of the two ran.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from bsdpipe.core.arrowcols import column_numpy
from bsdpipe.core.errors import WarehouseError
from bsdpipe.store import layout


@dataclass(frozen=True, eq=False)
class KeyView:
    """The arrays a route key's decode and its end location need (see the module docstring):
    ``indptr`` int64[N+1], ``dst`` int32[E] (out-edges of each node by dst ascending),
    ``node_location`` int32[N], ``loc_lon`` / ``loc_lat`` float64[L] (None without
    ``locations.parquet``)."""

    indptr: np.ndarray
    dst: np.ndarray
    node_location: np.ndarray
    loc_lon: np.ndarray | None
    loc_lat: np.ndarray | None

    @property
    def n_nodes(self) -> int:
        return int(self.node_location.shape[0])

    @property
    def csr(self) -> tuple[np.ndarray, np.ndarray]:
        return self.indptr, self.dst


def _columns(path: Any, cols: tuple[str, ...], version_path: Any) -> dict[str, np.ndarray] | None:
    """The columns of one graph file as numpy arrays; None when one is missing or holds nulls
    (left to the full loader, which names the problem)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from bsdpipe.store import integrity

    try:
        f = pq.ParquetFile(path, page_checksum_verification=integrity.read_checks())
        if any(c not in f.schema_arrow.names for c in cols):
            return None
        t = f.read(columns=list(cols), use_threads=False)
    except (OSError, pa.ArrowException) as e:
        raise integrity.damaged(path, f"cannot read it: {e}", version_path) from None
    out = {}
    for c in cols:
        a = t.column(c)
        if a.null_count or not (pa.types.is_integer(a.type) or pa.types.is_floating(a.type)):
            return None
        out[c] = column_numpy(a)
    return out


def _is_range(a: np.ndarray) -> bool:
    """Whether ``a`` is exactly 0, 1, ..., len(a) - 1."""
    n = a.shape[0]
    return bool(n == 0 or (a[0] == 0 and a[-1] == n - 1 and (np.diff(a) == 1).all()))


def read_key_view(version: Any) -> KeyView | None:
    """The :class:`KeyView` of a version's graph stage, or None when its files are not in the
    row order it reads positionally (the caller then loads the full graph)."""
    from bsdpipe.store import integrity

    folder = version.stage_path("graph")
    integrity.check_read(folder)  # every file of the published stage, against its record
    files = {k: layout.graph_file(folder, k) for k in ("nodes", "edges", "locations")}
    missing = [str(p) for k, p in files.items() if k != "locations" and not p.is_file()]
    if missing:
        raise WarehouseError(f"{version.path}: graph stage incomplete, missing {missing}; run "
                             "`bsdpipe build` (or `bsdpipe graph`) for this city first.")
    nd = _columns(files["nodes"], ("node_id", "location_id"), version.path)
    ed = _columns(files["edges"], ("src", "dst"), version.path)
    if nd is None or ed is None or not _is_range(nd["node_id"]):
        return None
    n = nd["node_id"].shape[0]
    src, dst = ed["src"], ed["dst"]
    if src.size and (min(src.min(), dst.min()) < 0 or max(src.max(), dst.max()) >= n):
        return None
    key = src.astype(np.int64) * np.int64(n) + dst
    if key.size > 1 and not (key[1:] > key[:-1]).all():  # CSR order, no duplicate
        return None
    loc = nd["location_id"]
    if loc.size and loc.min() < 0:
        return None
    indptr = np.zeros(n + 1, np.int64)
    np.cumsum(np.bincount(src, minlength=n), out=indptr[1:])
    lon = lat = None
    if files["locations"].is_file():
        lt = _columns(files["locations"], ("location_id", "lon", "lat"), version.path)
        if lt is None or not _is_range(lt["location_id"]) \
                or (loc.size and loc.max() >= lt["location_id"].shape[0]):
            return None
        lon, lat = (np.asarray(lt[c], np.float64) for c in ("lon", "lat"))
    return KeyView(indptr, dst.astype(np.int32, copy=False), loc.astype(np.int32, copy=False),
                   lon, lat)
