"""Node locations for the OSM reader without an index of every node in memory.

pyosmium's ``FileProcessor.with_locations()`` keeps the location of every node of the file
in an index (16 bytes a node, in a sparse array that doubles as it grows) and looks them up
in way order, at random: that index was what still grew with the extract's area in the map
stage. Here the same ways reach the same handlers (``NodeLocationsForWays``, the area
assembler, the filters) with the same locations, but the index in memory holds only the
nodes of one block of ways at a time:

1. the relations (the area assembler's first pass, as ``FileProcessor`` makes it);
2. the nodes written to a file by pyosmium's ``sparse_file_array`` index (its (id, x, y)
   records, :data:`DUMP`, in file order; written through a mapping that grows by a fixed
   step, so the process keeps only the last step resident);
3. the ways written as OPL text by pyosmium (no metadata, no locations) and their node ids
   parsed by polars :data:`TEXT_CHUNK` bytes at a time, in blocks of consecutive ways of
   about :data:`LOCATION_BLOCK` way nodes, each block's unique ids to a scratch file;
4. the join: the nodes and the blocks' ids split by node id modulo ``ceil(nodes /
   NODE_PART)`` parts, each part's ids looked up in its nodes (sorted), the located ids
   written back to their block's file;
5. the file read again, ways and relations only: before the first way of each block
   (:class:`_Prefetch`, a handler ahead of ``NodeLocationsForWays``) the small index is
   emptied and filled with that block's located nodes; a node missing from the file is
   missing from the index as before (the way's location is invalid).

An area's member ways are copied by the assembler with their locations when they pass, so
emptying the index between blocks loses nothing. Locations are pyosmium's fixed-point
coordinates (1e-7 degree) carried as integers and set as ``x / 1e7`` degrees, which the
index rounds back to the same integers. Node ids must be positive (pyosmium's location
tables take only those)."""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import osmium

log = logging.getLogger(__name__)

#: way nodes per block of ways (whose nodes the index in memory holds at once)
LOCATION_BLOCK = 1 << 18
#: nodes per part of the join (the parts are split by node id)
NODE_PART = 1 << 21
#: one node of pyosmium's ``sparse_file_array`` index file
DUMP = np.dtype([("id", "<u8"), ("x", "<i4"), ("y", "<i4")])
_REF = np.dtype([("id", "<u8"), ("block", "<i4")])
#: located nodes handed to the index per Python loop
SET_SLICE = 8192
#: bytes of the ways' OPL text parsed at a time (numpy, about 40 bytes of arrays a byte)
TEXT_CHUNK = 1 << 20


def _opl_chunks(path: Path) -> Iterator[bytes]:
    """Whole lines of the text file ``path``, about :data:`TEXT_CHUNK` bytes at a time."""
    rest = b""
    with open(path, "rb") as f:
        while True:
            data = f.read(TEXT_CHUNK)
            buf = rest + data
            cut = buf.rfind(b"\n") + 1 if data else len(buf)
            if cut:
                yield buf[:cut]
            rest = buf[cut:]
            if not data:
                return


def opl_way_nodes(chunk: bytes) -> tuple[np.ndarray, np.ndarray]:
    """(node count of each way, node ids in way order) of whole OPL way lines without
    metadata (``w<id> T<tags> N<refs>\\n``, ``<refs>`` like ``n12,n-3,n45``; OPL escapes
    spaces in tags, so a line's node list follows its last space)."""
    a = np.frombuffer(chunk, np.uint8)
    ends = np.flatnonzero(a == 10)
    spaces = np.flatnonzero(a == 32)
    starts = spaces[np.searchsorted(spaces, ends) - 1] + 2  # after " N"
    n_pos = np.flatnonzero(a == ord("n"))
    line = np.searchsorted(ends, n_pos)
    inside = n_pos >= starts[np.minimum(line, ends.size - 1)]
    n_pos, line = n_pos[inside], line[inside]
    counts = np.bincount(line, minlength=ends.size).astype(np.int64)
    if not n_pos.size:
        return counts, np.zeros(0, np.int64)
    neg = a[n_pos + 1] == ord("-")
    first = n_pos + 1 + neg  # first digit of each id
    d_pos = np.flatnonzero((a >= 48) & (a <= 57))
    run_end = d_pos[np.r_[d_pos[1:] != d_pos[:-1] + 1, True]]  # last digit of each run
    length = run_end[np.searchsorted(run_end, first)] - first + 1
    off = np.cumsum(length) - length
    pos = np.repeat(first - off, length) + np.arange(int(length.sum()))
    exp = np.repeat(first + length - 1, length) - pos
    ids = np.add.reduceat((a[pos].astype(np.int64) - 48) * 10 ** exp, off)
    ids[neg] = -ids[neg]
    return counts, ids


class _Blocks:
    """The node ids of the ways in blocks of consecutive ways holding about
    ``LOCATION_BLOCK`` way nodes each, each block's unique ids to ``ids-K.npy``;
    ``starts[K]`` is the position (among all ways of the file) of block K's first way."""

    def __init__(self, folder: Path):
        self.dir = folder
        self.starts: list[int] = []
        self.ways = 0  # ways seen
        self.refs = 0  # way nodes seen
        self.open: list[np.ndarray] = []  # ids of the block not yet written
        self.current = -1  # that block's number

    def add(self, n: np.ndarray, ids: np.ndarray) -> None:
        """The next ways: ``n`` node ids each, ``ids`` in way order. A way's block is the
        number of way nodes before it (in the file) // ``LOCATION_BLOCK``."""
        if not n.size:
            return
        blk = (self.refs + np.cumsum(n) - n) // LOCATION_BLOCK
        new = np.flatnonzero(np.r_[blk[0] != self.current, blk[1:] != blk[:-1]])
        off = np.r_[0, np.cumsum(n)]
        cuts = np.unique(np.r_[0, new, n.size])
        for a, b in zip(cuts[:-1], cuts[1:]):
            if blk[a] != self.current:
                self.flush()
                self.starts.append(self.ways + int(a))
                self.current = int(blk[a])
            self.open.append(ids[off[a]:off[b]])
        self.ways += n.size
        self.refs += int(off[-1])

    def flush(self) -> None:
        if self.starts and self.open:
            ids = np.unique(np.concatenate(self.open))
            np.save(self.dir / f"ids-{len(self.starts) - 1}.npy", ids[ids > 0].astype(np.uint64))
        self.open = []


def way_blocks(p: Path, folder: Path) -> list[int]:
    """Step 3: every way of ``p`` (written as OPL by pyosmium, without metadata), its node
    ids in blocks (:class:`_Blocks`); returns the blocks' first way positions."""
    text = folder / "ways.opl"
    with osmium.io.Reader(str(p), osmium.osm.WAY) as rd, \
            osmium.SimpleWriter(osmium.io.File(str(text), "opl,add_metadata=false")) as w:
        osmium.apply(rd, w)
    blocks = _Blocks(folder)
    for chunk in _opl_chunks(text):
        blocks.add(*opl_way_nodes(chunk))
    blocks.flush()
    text.unlink()
    return blocks.starts


class _Prefetch:
    """Way handler ahead of ``NodeLocationsForWays``: at the first way of each block, the
    index emptied and given the block's located nodes (in id order, as the sparse array's
    lookup needs)."""

    def __init__(self, index, folder: Path, starts: list[int]):
        self.index, self.dir, self.starts = index, folder, starts
        self.i = -1
        self.k = 0

    def way(self, w) -> None:
        self.i += 1
        if self.k < len(self.starts) and self.i == self.starts[self.k]:
            self.index.clear()
            q = self.dir / f"loc-{self.k}.bin"
            loc = np.fromfile(q, DUMP)
            q.unlink()
            loc = loc[np.argsort(loc["id"], kind="stable")]
            location, put = osmium.osm.Location, self.index.set
            for a in range(0, loc.size, SET_SLICE):  # short Python lists at a time
                part = loc[a:a + SET_SLICE]
                for i, x, y in zip(part["id"].tolist(), (part["x"] / 1e7).tolist(),
                                   (part["y"] / 1e7).tolist()):
                    put(i, location(x, y))
            self.k += 1


def dump_nodes(p: Path, path: Path) -> int:
    """Every node of ``p`` to ``path`` as :data:`DUMP` records (pyosmium's
    ``sparse_file_array``); returns their number."""
    index = osmium.index.create_map(f"sparse_file_array,{path}")
    with osmium.io.Reader(str(p), osmium.osm.NODE) as rd:
        osmium.apply(rd, osmium.NodeLocationsForWays(index))
    n = index.used_memory() // DUMP.itemsize
    del index
    return n


def _lookup(nodes: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """The records of ``nodes`` (sorted by id) whose ids are in ``ids``."""
    if not nodes.size or not ids.size:
        return nodes[:0]
    pos = np.minimum(np.searchsorted(nodes["id"], ids), nodes.size - 1)
    return nodes[pos[nodes["id"][pos] == ids]]


def _sorted(nodes: np.ndarray) -> np.ndarray:
    ids = nodes["id"]
    if ids.size > 1 and not bool(np.all(ids[1:] >= ids[:-1])):
        nodes = nodes[np.argsort(ids, kind="stable")]
    return nodes


def _append(path: Path, a: np.ndarray) -> None:
    with open(path, "ab") as f:
        f.write(a.tobytes())


def locate(folder: Path, dump: Path, n_nodes: int, n_blocks: int) -> None:
    """Step 4: ``loc-K.bin`` (:data:`DUMP` records) for every block K from its ``ids-K.npy``
    and the node file ``dump``."""
    n_part = max(1, -(-n_nodes // NODE_PART))
    if n_part == 1:
        nodes = _sorted(np.fromfile(dump, DUMP, count=n_nodes))
        for k in range(n_blocks):
            q = folder / f"ids-{k}.npy"
            _lookup(nodes, np.load(q)).tofile(folder / f"loc-{k}.bin")
            q.unlink()
        return
    for start in range(0, n_nodes, NODE_PART):
        chunk = np.fromfile(dump, DUMP, count=min(NODE_PART, n_nodes - start),
                            offset=start * DUMP.itemsize)
        part = chunk["id"] % np.uint64(n_part)
        for b in range(n_part):
            _append(folder / f"part-nodes-{b}.bin", chunk[part == b])
        del chunk, part
    for k in range(n_blocks):
        q = folder / f"ids-{k}.npy"
        ids = np.load(q)
        q.unlink()
        refs = np.empty(ids.size, _REF)
        refs["id"], refs["block"] = ids, k
        part = ids % np.uint64(n_part)
        for b in range(n_part):
            _append(folder / f"part-ids-{b}.bin", refs[part == b])
        (folder / f"loc-{k}.bin").touch()
    for b in range(n_part):
        nodes = _sorted(np.fromfile(folder / f"part-nodes-{b}.bin", DUMP))
        refs = np.fromfile(folder / f"part-ids-{b}.bin", _REF)
        (folder / f"part-nodes-{b}.bin").unlink()
        (folder / f"part-ids-{b}.bin").unlink()
        refs = refs[np.argsort(refs["block"], kind="stable")]
        cuts = np.searchsorted(refs["block"], np.arange(n_blocks + 1))
        for k in np.flatnonzero(np.diff(cuts)):
            _append(folder / f"loc-{k}.bin", _lookup(nodes, refs["id"][cuts[k]:cuts[k + 1]]))
        del nodes, refs


def iterate(p: Path, folder: Path, area_filters: list, filters: list) -> Iterator:
    """The objects ``osmium.FileProcessor(p).with_locations().with_areas(*area_filters)``
    with ``filters`` yields, in the same order and with the same way locations, from the
    steps above (scratch files in ``folder``, removed as they are used)."""
    folder.mkdir(parents=True, exist_ok=True)
    areas = osmium.area.AreaManager()
    with osmium.io.Reader(str(p), osmium.osm.RELATION) as rd:
        osmium.apply(rd, *area_filters, areas.first_pass_handler())
    dump = folder / "nodes.idx"
    n_nodes = dump_nodes(p, dump)
    starts = way_blocks(p, folder)
    locate(folder, dump, n_nodes, len(starts))
    dump.unlink()
    log.info("%s: %d nodes, %d blocks of way nodes located out of core", p.name, n_nodes,
             len(starts))
    index = osmium.index.create_map("sparse_mem_array")
    lh = osmium.NodeLocationsForWays(index)
    lh.ignore_errors()
    buffered = osmium.BufferIterator(*filters)
    handlers = [_Prefetch(index, folder, starts), lh,
                areas.second_pass_to_buffer(buffered)]
    with osmium.io.Reader(str(p), osmium.osm.WAY | osmium.osm.RELATION) as rd:
        for obj in osmium.OsmFileIterator(rd, *handlers, *filters):
            yield obj
            if buffered:
                yield from buffered
    if buffered:
        yield from buffered
