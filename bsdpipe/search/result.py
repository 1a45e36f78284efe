"""The result of one search: the top-k routes as arrays, their paths and polars frame on demand.

A :class:`SearchResult` holds the columns of the result contract as numpy arrays: ``start``
uint32, ``path`` uint64, ``hamming`` int32, ``node_ids`` (k, n) int32, ``end_node`` int32,
``lon``/``lat`` float64 (the end location), plus ``length`` n; ``rank`` is 1..k. The node
sequences are decoded from the route keys by one compiled call (:func:`decode_ends`) the first
time one of the last four is read: a decode walks each route's n steps through the graph, a
chain of dependent loads that costs about as much as the turn-filtered query itself when the
graph is not in cache, and a caller that needs only the keys and distances (a localiser's
consistency test, a count) never pays it. A key that does not decode raises SchemaError there.

The polars frame (columns rank, start, path, length, hamming, node_ids (list[int32]),
end_node, lon, lat) is built the first time it is asked for (``.frame``, ``res["col"]``, or
any DataFrame method, which the result passes on to its frame): building it costs ~0.1 ms,
15-30x the turn-filtered query itself at n = 40, so a caller that reads the arrays or the rows
(``iter_rows``, ``rows``, ``to_dicts``, which are answered from the arrays with the same Python
values polars gives) never pays for it, and a process that never builds a frame never imports
polars.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from bsdpipe.core.errors import SchemaError

#: the result contract's columns, in order
COLUMNS = ("rank", "start", "path", "length", "hamming", "node_ids", "end_node", "lon", "lat")

_BAD_KEYS = ("route key(s) do not decode to routes of this graph (the routes and graph stages "
             "do not belong together); rebuild the city.")


def decode_ends(ga: Any, start: np.ndarray, path: np.ndarray, n: int
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(node_ids (B, n) int32, end_node int32, lon, lat) of route keys of n nodes of the graph
    ``ga`` (a ``GraphArrays`` with locations); SchemaError when a key does not decode."""
    b = int(start.shape[0])
    node_ids = np.empty((b, n), np.int32)
    end = np.empty(b, np.int32)
    lon = np.empty(b, np.float64)
    lat = np.empty(b, np.float64)
    if b:
        from bsdpipe.search.decodekernel import decode_ends_kernel  # numba, on first use

        bad = decode_ends_kernel(ga.indptr, ga.dst, ga.node_location, ga.loc_lon, ga.loc_lat,
                           start, path, n, node_ids, end, lon, lat, np.empty(b, np.uint64))
        if bad >= 0:
            raise SchemaError(_BAD_KEYS)
    return node_ids, end, lon, lat


def decode_ends_numpy(ga: Any, start: np.ndarray, path: np.ndarray, n: int
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`decode_ends` without compiled code (``graph_io.decode_batch``: Python ints for a
    few keys), for a process that decodes one result."""
    from bsdpipe.core.errors import InputError
    from bsdpipe.store.graph_io import decode_batch

    if start.shape[0] == 0:
        return (np.empty((0, n), np.int32), np.empty(0, np.int32), np.empty(0), np.empty(0))
    try:
        node_ids = decode_batch(start, path, n, ga).astype(np.int32)
    except InputError:
        raise SchemaError(_BAD_KEYS) from None
    end = node_ids[:, -1]
    loc = ga.node_location[end]
    return node_ids, end.copy(), ga.loc_lon[loc], ga.loc_lat[loc]


class SearchResult:
    """Top-k routes of one query (see the module docstring): numpy columns, the node
    sequences decoded and the polars frame built on first use; DataFrame attributes and
    methods not defined here are answered by the frame."""

    __slots__ = ("length", "start", "path", "hamming", "_graph", "_compiled", "_decoded",
                 "_frame")

    def __init__(self, length: int, start: np.ndarray, path: np.ndarray, hamming: np.ndarray,
                 graph: Any, compiled: bool = True):
        self.length = int(length)
        self.start = start
        self.path = path
        self.hamming = hamming
        self._graph = graph  # the GraphArrays the keys are decoded with
        self._compiled = compiled  # decode with the compiled kernel (else numpy / Python)
        self._decoded = None
        self._frame = None

    def _decode(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        if self._decoded is None:
            f = decode_ends if self._compiled else decode_ends_numpy
            self._decoded = f(self._graph, self.start, self.path, self.length)
            self._graph = None
        return self._decoded

    @property
    def node_ids(self) -> np.ndarray:
        """(k, n) int32 node ids of each route (SchemaError if a key does not decode)."""
        return self._decode()[0]

    @property
    def end_node(self) -> np.ndarray:
        return self._decode()[1]

    @property
    def lon(self) -> np.ndarray:
        """Longitude of each route's end location (where the camera is now)."""
        return self._decode()[2]

    @property
    def lat(self) -> np.ndarray:
        return self._decode()[3]

    # -- cheap answers from the arrays --------------------------------------------------------
    @property
    def rank(self) -> np.ndarray:
        return np.arange(1, self.height + 1, dtype=np.int32)

    @property
    def height(self) -> int:
        return int(self.start.shape[0])

    def __len__(self) -> int:
        return self.height

    @property
    def width(self) -> int:
        return len(COLUMNS)

    @property
    def shape(self) -> tuple[int, int]:
        return self.height, len(COLUMNS)

    @property
    def columns(self) -> list[str]:
        return list(COLUMNS)

    def is_empty(self) -> bool:
        return self.height == 0

    def __contains__(self, name: object) -> bool:
        return name in COLUMNS

    def _columns_py(self) -> list[list[Any]]:
        h = self.height
        return [list(range(1, h + 1)), self.start.tolist(), self.path.tolist(),
                [self.length] * h, self.hamming.tolist(), self.node_ids.tolist(),
                self.end_node.tolist(), self.lon.tolist(), self.lat.tolist()]

    def iter_rows(self, *, named: bool = False, buffer_size: int = 512) -> Any:
        """Rows as tuples (or dicts with ``named``) of Python values, as polars gives them."""
        rows = zip(*self._columns_py())
        if named:
            return (dict(zip(COLUMNS, r)) for r in rows)
        return iter(rows)

    def rows(self, *, named: bool = False) -> list[Any]:
        return list(self.iter_rows(named=named))

    def to_dicts(self) -> list[dict[str, Any]]:
        return self.rows(named=True)

    def to_dict(self, *, as_series: bool = True) -> dict[str, Any]:
        if as_series:
            return self.frame.to_dict(as_series=True)
        return dict(zip(COLUMNS, self._columns_py()))

    # -- the polars frame ---------------------------------------------------------------------
    @property
    def frame(self) -> Any:
        """The result as a polars DataFrame (built once)."""
        if self._frame is None:
            import polars as pl

            h = self.height
            self._frame = pl.DataFrame({
                "rank": pl.Series(self.rank),
                "start": pl.Series(np.asarray(self.start, dtype=np.uint32)),
                "path": pl.Series(np.asarray(self.path, dtype=np.uint64)),
                "length": pl.Series(np.full(h, self.length, dtype=np.int32)),
                "hamming": pl.Series(np.asarray(self.hamming, dtype=np.int32)),
                "node_ids": (pl.Series(self.node_ids).cast(pl.List(pl.Int32)) if h
                             else pl.Series([], dtype=pl.List(pl.Int32))),
                "end_node": pl.Series(self.end_node),
                "lon": pl.Series(self.lon),
                "lat": pl.Series(self.lat),
            })
        return self._frame

    def to_polars(self) -> Any:
        return self.frame

    def __getitem__(self, item: Any) -> Any:
        return self.frame[item]

    def __iter__(self) -> Any:
        return iter(self.frame)

    def equals(self, other: Any, *args: Any, **kwargs: Any) -> bool:
        if isinstance(other, SearchResult):
            other = other.frame
        return self.frame.equals(other, *args, **kwargs)

    def __getattr__(self, name: str) -> Any:
        if name.startswith("_"):
            raise AttributeError(name)
        return getattr(self.frame, name)

    def __repr__(self) -> str:
        return repr(self.frame)

    def _repr_html_(self) -> str:
        return self.frame._repr_html_()

    def __getstate__(self) -> tuple[Any, ...]:
        return self.length, self.start, self.path, self.hamming, self._decode()

    def __setstate__(self, state: tuple[Any, ...]) -> None:
        self.length, self.start, self.path, self.hamming, self._decoded = state
        self._graph = None
        self._compiled = True
        self._frame = None
