"""Write the small OSM change used to measure incremental rebuilds (README, "Incremental
rebuilds"): one street's ``highway`` set to ``footway`` (it leaves the car network) and one
6 m x 6 m building 15 m to the left of the node nearest the map's centre that has no gap on
its left and open ground there.

    python bench/incremental_change.py --warehouse W --city london --way 3996551 --out london.osc
    python bench/incremental_change.py --warehouse W --city vancouver --way 22977251 --out van.osc

The city must be built (the building's place is chosen on its current version); the way is
read from the extract that version was built from. Then
``bsdpipe build --city C --warehouse W --osc OUT --verify-full``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from osm_maps import osm_way, write_osc  # noqa: E402
from test_incremental import beside_a_node  # noqa: E402

from bsdpipe.store.warehouse import Warehouse  # noqa: E402
from bsdpipe.update import base_extract  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--warehouse", required=True)
    ap.add_argument("--city", required=True)
    ap.add_argument("--way", type=int, required=True, help="OSM id of the street to reclass")
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args()
    v = Warehouse(a.warehouse).current(a.city)
    ver, tags, refs = osm_way(base_extract(v), a.way)
    lon, lat = beside_a_node(v)
    d_lat, d_lon = 3 / 111_320, 3 / (111_320 * np.cos(np.radians(lat)))
    pts = [(lon - d_lon, lat - d_lat), (lon + d_lon, lat - d_lat), (lon + d_lon, lat + d_lat),
           (lon - d_lon, lat + d_lat)]
    nodes = {99_000_000_001 + i: p for i, p in enumerate(pts)}
    write_osc(a.out, modify_ways=[(a.way, ver + 1, refs, {**tags, "highway": "footway"})],
              create_nodes=nodes,
              create_ways=[(99_000_000_001, 1, [*nodes, 99_000_000_001], {"building": "yes"})])
    print(f"{a.out}: way {a.way} ({tags.get('name')}, {tags.get('highway')} -> footway), "
          f"building at {lon:.6f},{lat:.6f}")


if __name__ == "__main__":
    main()
