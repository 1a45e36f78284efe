"""A synthetic OSM extract several times the area of a real one: copies of the real extract
laid side by side in a grid (each copy shifted by its header bbox's width / height, so copies
do not overlap), every node, way and relation given a fresh id (copy k adds k * (max id + 1)
per object type, references shifted to match), and a header bbox that covers the grid.

The copies share no node, so no road joins across a seam; the data in each copy is the real
extract's. For measuring the map and graph stages at areas no real extract here has
(``bench/stage_memory.py``). Map data (c) OpenStreetMap contributors, ODbL 1.0: the output is
a database derived from OSM data and carries the same licence.

    python bench/osm_tiles.py --osm ../shared/data/osm/vancouver-2015.osm.pbf \\
        --cols 2 --rows 2 --out /tmp/vancouver-2x2.osm.pbf
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import osmium


class _MaxIds(osmium.SimpleHandler):
    def __init__(self) -> None:
        super().__init__()
        self.max = {"n": 0, "w": 0, "r": 0}

    def node(self, n) -> None:
        self.max["n"] = max(self.max["n"], n.id)

    def way(self, w) -> None:
        self.max["w"] = max(self.max["w"], w.id)

    def relation(self, r) -> None:
        self.max["r"] = max(self.max["r"], r.id)


class _Copy(osmium.SimpleHandler):
    """Write one kind of object of one copy: ids offset, nodes shifted by (dlon, dlat)."""

    def __init__(self, writer, kind: str, offsets: dict[str, int], dlon: float, dlat: float):
        super().__init__()
        self.w, self.kind, self.off, self.dlon, self.dlat = writer, kind, offsets, dlon, dlat
        self.count = 0

    def node(self, n) -> None:
        if self.kind != "n":
            return
        loc = osmium.osm.Location(n.location.lon + self.dlon, n.location.lat + self.dlat)
        self.w.add_node(n.replace(id=n.id + self.off["n"], location=loc, tags=dict(n.tags)))
        self.count += 1

    def way(self, w) -> None:
        if self.kind != "w":
            return
        refs = [nd.ref + self.off["n"] for nd in w.nodes]
        self.w.add_way(w.replace(id=w.id + self.off["w"], nodes=refs, tags=dict(w.tags)))
        self.count += 1

    def relation(self, r) -> None:
        if self.kind != "r":
            return
        members = [(m.type, m.ref + self.off[m.type], m.role) for m in r.members]
        self.w.add_relation(r.replace(id=r.id + self.off["r"], members=members,
                                      tags=dict(r.tags)))
        self.count += 1


def tile_extract(src: Path, out: Path, cols: int, rows: int) -> dict:
    """Write ``cols`` x ``rows`` shifted copies of ``src`` with fresh ids to ``out``."""
    r = osmium.io.Reader(str(src), osmium.osm.NOTHING)
    box = r.header().box()
    r.close()
    if not box.valid():
        raise SystemExit(f"{src}: no bbox in the header; the tiler shifts copies by it")
    w0, s0 = box.bottom_left.lon, box.bottom_left.lat
    e0, n0 = box.top_right.lon, box.top_right.lat
    ids = _MaxIds()
    ids.apply_file(str(src))
    stride = {k: v + 1 for k, v in ids.max.items()}
    header = osmium.io.Header()
    header.add_box(osmium.osm.Box(w0, s0, w0 + cols * (e0 - w0), s0 + rows * (n0 - s0)))
    header.set("generator", "bsdpipe bench/osm_tiles.py")
    out.parent.mkdir(parents=True, exist_ok=True)
    counts = {"n": 0, "w": 0, "r": 0}
    writer = osmium.SimpleWriter(str(out), header=header, overwrite=True)
    try:
        for kind in ("n", "w", "r"):  # all nodes first, then ways, then relations (id order)
            for k in range(cols * rows):
                i, j = k % cols, k // cols
                offs = {t: k * stride[t] for t in stride}
                h = _Copy(writer, kind, offs, i * (e0 - w0), j * (n0 - s0))
                h.apply_file(str(src))
                counts[kind] += h.count
    finally:
        writer.close()
    return {"copies": cols * rows, "bbox": [w0, s0, w0 + cols * (e0 - w0),
                                            s0 + rows * (n0 - s0)],
            "nodes": counts["n"], "ways": counts["w"], "relations": counts["r"],
            "bytes": out.stat().st_size}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--osm", required=True, type=Path, help="the real extract (with a header bbox)")
    ap.add_argument("--cols", type=int, default=2)
    ap.add_argument("--rows", type=int, default=2)
    ap.add_argument("--out", required=True, type=Path, help="the .osm.pbf to write")
    a = ap.parse_args(argv)
    t = time.perf_counter()
    info = tile_extract(a.osm, a.out, a.cols, a.rows)
    print(f"{a.out}: {info['copies']} copies of {a.osm.name}, bbox {info['bbox']}, "
          f"{info['nodes']} nodes, {info['ways']} ways, {info['relations']} relations, "
          f"{info['bytes']:,} bytes, {time.perf_counter() - t:.1f} s")
    print("map data (c) OpenStreetMap contributors, ODbL 1.0")
    return 0


if __name__ == "__main__":
    sys.exit(main())
