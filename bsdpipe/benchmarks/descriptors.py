"""Descriptor benchmark input: a synthetic grid city, and the median time of ``compute_bsd``
on it (``bsdpipe.stages.descriptors``)."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import shapely

from bsdpipe.core.config import DescriptorConfig
from bsdpipe.stages.descriptors import bsd_str, compute_bsd


def synthetic_city(blocks: int = 15, block_m: float = 100.0, spacing_m: float = 10.0,
                   seed: int = 0) -> dict[str, Any]:
    """A grid city for benchmarks: roads on the lines ``x, y = k * block_m``, junctions at
    their crossings, buildings (random widths, 12-18 m deep, random gaps) along every block's
    frontage, locations every ``spacing_m`` along each road with both travel directions."""
    rng = np.random.default_rng(seed)
    setback = 6.0
    k = np.arange(blocks + 1) * block_m
    jx, jy = np.meshgrid(k, k)
    junctions = np.column_stack([jx.ravel(), jy.ravel()])
    # Locations: half a spacing from each end of every road segment between junctions.
    nloc = max(1, round(block_m / spacing_m))
    t = (np.arange(nloc) + 0.5) * block_m / nloc
    seg0 = np.arange(blocks) * block_m
    along = (seg0[:, None] + t[None, :]).ravel()
    lines = np.repeat(k, len(along))
    al = np.tile(along, len(k))
    lx = np.concatenate([al, lines])  # horizontal roads (y = line), then vertical (x = line)
    ly = np.concatenate([lines, al])
    lh = np.concatenate([np.full(len(al), 90.0), np.zeros(len(al))])
    x = np.concatenate([lx, lx])
    y = np.concatenate([ly, ly])
    h = np.concatenate([lh, lh + 180.0])
    # Buildings: for every block side, pieces of random width with occasional gaps.
    polys = []
    inner = block_m - 2 * setback
    for bx in range(blocks):
        for by in range(blocks):
            x0, y0 = bx * block_m + setback, by * block_m + setback
            for side in range(4):
                pos = 0.0
                while pos < inner - 4:
                    w = min(rng.uniform(8, 30), inner - pos)
                    d = rng.uniform(12, 18)
                    if side == 0:  # south frontage
                        polys.append(shapely.box(x0 + pos, y0, x0 + pos + w, y0 + d))
                    elif side == 1:  # north
                        polys.append(shapely.box(x0 + pos, y0 + inner - d,
                                                 x0 + pos + w, y0 + inner))
                    elif side == 2:  # west
                        polys.append(shapely.box(x0, y0 + pos, x0 + d, y0 + pos + w))
                    else:  # east
                        polys.append(shapely.box(x0 + inner - d, y0 + pos,
                                                 x0 + inner, y0 + pos + w))
                    pos += w + (rng.uniform(3, 20) if rng.random() < 0.3 else 0.0)
    return {"x": x, "y": y, "heading": h, "junctions": junctions,
            "buildings": np.array(polys, dtype=object)}


def benchmark(repeats: int = 5, **city: Any) -> dict[str, Any]:
    """Median wall time of ``compute_bsd`` on ``synthetic_city(**city)`` (a JSON-able dict)."""
    c = synthetic_city(**city)
    cfg = DescriptorConfig()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        b = compute_bsd(c["x"], c["y"], c["heading"], c["junctions"], c["buildings"], cfg)
        times.append(time.perf_counter() - t0)
    hist = np.bincount(b, minlength=16)
    return {"nodes": len(c["x"]), "locations": len(c["x"]) // 2,
            "buildings": len(c["buildings"]), "junctions": len(c["junctions"]),
            "median_s": float(np.median(times)), "times_s": [round(t, 3) for t in times],
            "bsd_histogram": {bsd_str(i): int(hist[i]) for i in range(16)}}
