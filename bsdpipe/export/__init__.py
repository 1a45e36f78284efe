"""Export a warehouse version's layers to GIS formats (``bsdpipe export``).

``export_layer(version, layer, fmt, out=None, **opts)`` writes one layer (see
``bsdpipe.export.layers``: locations, nodes, edges, roads, buildings, routes-sample) as
GeoParquet 1.1, GeoJSON or GeoPackage in WGS84, or the directed node graph as GraphML
(``--layer nodes`` or ``edges`` with ``--format graphml``). The file is written to a temporary
name and renamed into place; the default output is ``<version>/export/<layer>.<suffix>``.
Every file carries the data's attribution (OpenStreetMap's ODbL credit, or the capture source).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from bsdpipe.core.errors import InputError
from bsdpipe.export.formats import (
    FORMATS,
    SUFFIX,
    write_geojson,
    write_geoparquet,
    write_gpkg,
    write_graphml,
)
from bsdpipe.export.layers import LAYERS, layer_table
from bsdpipe.store import parquet_meta
from bsdpipe.store.warehouse import Version

__all__ = ["FORMATS", "LAYERS", "default_out", "export_layer", "layer_table"]


def default_out(version: Version, layer: str, fmt: str) -> Path:
    """``<city>/exports/<version>/<layer><suffix>``: beside the city's versions, never inside
    a published one (only a build writes into a version)."""
    name = "graph" if fmt == "graphml" else layer
    return Path(version.path).parent / "exports" / version.name / f"{name}{SUFFIX[fmt]}"


def export_layer(version: Version, layer: str, fmt: str, out: str | Path | None = None,
                 **opts: Any) -> dict[str, Any]:
    """Write one layer; returns {layer, format, out, rows (or nodes/edges), bytes, attribution}."""
    problems = []
    if layer not in LAYERS:
        problems.append(f"`layer` {layer!r}: unknown; use one of {', '.join(LAYERS)}")
    if fmt not in FORMATS:
        problems.append(f"`format` {fmt!r}: unknown; use one of {', '.join(FORMATS)}")
    if fmt == "graphml" and layer not in ("nodes", "edges"):
        problems.append(f"`format` graphml writes the directed node graph: use `layer` nodes "
                        f"(or edges), not {layer!r}")
    if problems:
        raise InputError("; ".join(problems) + ".")
    manifest = version.manifest()
    credit, lic = parquet_meta.attribution_of(manifest)
    out = Path(out) if out is not None else default_out(version, layer, fmt)
    if out.is_dir():
        raise InputError(f"`out` {out}: is a folder; give a file name "
                         f"(e.g. {out / (layer + SUFFIX[fmt])}).")
    out.parent.mkdir(parents=True, exist_ok=True)
    result: dict[str, Any] = {"layer": layer, "format": fmt, "out": str(out),
                              "city": manifest.get("city"), "version": version.name,
                              "attribution": credit}
    if fmt == "graphml":
        result.update(write_graphml(version, out, credit))
    else:
        table = layer_table(version, layer, **opts)
        kind = f"export/{layer}"
        if fmt == "geoparquet":
            write_geoparquet(table, out, kind, manifest)
        elif fmt == "geojson":
            write_geojson(table, out, layer, credit)
        else:
            meta = parquet_meta.file_metadata(out, kind, manifest=manifest)
            write_gpkg(table, out, layer, meta)
        result["rows"] = table.num_rows
    if lic:
        result["license"] = lic
    result["bytes"] = out.stat().st_size
    return result
