"""Hand-made warehouse versions shared by several test modules."""

from __future__ import annotations

import pyarrow as pa
import pyarrow.parquet as pq

from bsdpipe.store.warehouse import Warehouse

# truth: n0 0000, n1 0000, n2 1000, n3 0100, n4 0011, n5 1111
TRUTH = [0b0000, 0b0000, 0b1000, 0b0100, 0b0011, 0b1111]


# "sim": n0 0000, n1 0001, n2 1000, n3 1000, n4 0011, n5 0111, + node 99 (not in the graph) 0000
SIM = {0: 0b0000, 1: 0b0001, 2: 0b1000, 3: 0b1000, 4: 0b0011, 5: 0b0111, 99: 0b0000}


# "partial": only n0 and n2
PARTIAL = {0: 0b1111, 2: 0b1000}


# routes: (length, bucket, start, path, tp, d0, d1, d2)
ROUTES = (
    # length 1: one route per node, descriptor = the node's bsd
    [(1, 0, i, 0, 0, b, 0, 0) for i, b in enumerate(TRUTH)]
    + [
        # length 2
        (2, 0, 0, 0, 0, 0x00, 0, 0),  # r1 nodes 0,1   0000 0000
        (2, 0, 1, 0, 0, 0x00, 0, 0),  # r2 nodes 1,0
        (2, 1, 2, 0, 1, 0x48, 0, 0),  # r3 nodes 2,3   step0 1000, step1 0100, turn
        (2, 1, 3, 0, 1, 0x84, 0, 0),  # r4 nodes 3,2
        (2, 0, 4, 1, 0, 0xF3, 0, 0),  # r5 nodes 4,5
        (2, 1, 5, 0, 1, 0x00, 0, 0),  # r6 same descriptor as r1, other turn pattern
        # length 33: step 16 -> d1 bits 0-3, step 32 -> d2 bits 0-3
        (33, 2, 0, 7, 0, 0, 0x1, 0xF),  # A: equals the query below -> hamming 0
        (33, 2, 1, 8, 0, 0, 0x0, 0x0),  # B: misses 1 bit of d1 and 4 of d2 -> 5
        (33, 2, 2, 9, 0, (1 << 64) - 1, 0x1, 0xF),  # C: d0 all ones -> 64
    ]
)


def make_version(wh: Warehouse, city: str = "tiny", routes=ROUTES, digest: str = "d1"):
    c = wh.city(city)
    v = c.build_dir(digest)
    with v.write_stage("graph") as g:
        write_table(g / "nodes.parquet",
               {"node_id": list(range(6)), "location_id": [0, 0, 1, 1, 2, 2],
                "heading_deg": [0.0, 180.0, 90.0, 270.0, 10.0, 190.0],
                "grid_heading_deg": [0.0, 180.0, 90.0, 270.0, 10.0, 190.0], "bsd": TRUTH},
               {"node_id": pa.int32(), "location_id": pa.int32(), "heading_deg": pa.float64(),
                "grid_heading_deg": pa.float64(), "bsd": pa.uint8()})
        write_table(g / "locations.parquet",
               {"location_id": [0, 1, 2], "lon": [0.0, 0.0001, 0.0002], "lat": [51.5] * 3},
               {"location_id": pa.int32(), "lon": pa.float64(), "lat": pa.float64()})
        write_table(g / "edges.parquet", {"src": [0, 2], "dst": [2, 4], "turn": [False, True]},
               {"src": pa.int32(), "dst": pa.int32(), "turn": pa.bool_()})
    if routes:
        with v.write_stage("routes") as r:
            groups: dict = {}
            for row in routes:
                groups.setdefault((row[0], row[1]), []).append(row[2:])
            for (n, b), rows in groups.items():
                d = r / f"length={n:02d}" / f"bucket={b:02d}"
                d.mkdir(parents=True)
                cols = list(zip(*rows))
                write_table(d / "part-0000.parquet",
                       dict(zip(("start", "path", "tp", "d0", "d1", "d2"), cols)),
                       {"start": pa.uint32(), "path": U64, "tp": U64, "d0": U64, "d1": U64,
                        "d2": U64})
    with v.write_stage("estimates") as e:
        for name, est in (("sim", SIM), ("partial", PARTIAL)):
            write_table(e / f"{name}.parquet", {"node_id": list(est), "bsd": list(est.values())},
                   {"node_id": pa.int32(), "bsd": pa.uint8()})
    return c.publish(v)


U64 = pa.uint64()


def write_table(path, cols: dict, schema: dict) -> None:
    pq.write_table(pa.table({k: pa.array(v, schema[k]) for k, v in cols.items()}), path)
