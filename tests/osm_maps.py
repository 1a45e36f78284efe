"""Hand-made maps and graphs shared by several test modules."""

from __future__ import annotations

from pathlib import Path

from bsdpipe.core.geo import LocalProjection

# All hand-made maps are drawn in metres on the UTM grid of zone 30 around a point in London.
CRS = "EPSG:32630"


PROJ = LocalProjection(CRS)


def lonlat(x: float, y: float) -> tuple[float, float]:
    lon, lat = PROJ.to_lonlat([X0 + x], [Y0 + y])
    return float(lon[0]), float(lat[0])


def write_osm(path: Path, nodes: dict[int, tuple[float, float]], ways=(), relations=(),
              bounds: tuple[float, float, float, float] | None = (-500, -500, 500, 500),
              node_tags: dict[int, dict[str, str]] | None = None) -> Path:
    """Write an .osm XML file. nodes: id -> (x, y) metres; ways: (id, [refs], {tags});
    relations: (id, [(type, ref, role)], {tags}); bounds (x0, y0, x1, y1) metres or None;
    node_tags: id -> {tags} of tagged nodes."""
    out = ["<?xml version='1.0' encoding='UTF-8'?>", '<osm version="0.6" generator="test">']
    if bounds is not None:
        w, s = lonlat(bounds[0], bounds[1])
        e, n = lonlat(bounds[2], bounds[3])
        out.append(f'<bounds minlat="{s:.9f}" minlon="{w:.9f}" maxlat="{n:.9f}" maxlon="{e:.9f}"/>')
    def tags(t):
        return "".join(f'<tag k="{k}" v="{v}"/>' for k, v in t.items())

    for nid, (x, y) in nodes.items():
        lon, lat = lonlat(x, y)
        t = (node_tags or {}).get(nid)
        body = f'>{tags(t)}</node>' if t else "/>"
        out.append(f'<node id="{nid}" version="1" lat="{lat:.9f}" lon="{lon:.9f}"{body}')

    for wid, refs, t in ways:
        nds = "".join(f'<nd ref="{r}"/>' for r in refs)
        out.append(f'<way id="{wid}" version="1">{nds}{tags(t)}</way>')
    for rid, members, t in relations:
        ms = "".join(f'<member type="{ty}" ref="{r}" role="{role}"/>' for ty, r, role in members)
        out.append(f'<relation id="{rid}" version="1">{ms}{tags(t)}</relation>')
    out.append("</osm>")
    path.write_text("\n".join(out))
    return path


def box_building(nid0: int, wid: int, x0, y0, x1, y1, tags=None):
    """Nodes + way of a rectangular building."""
    nodes = {nid0: (x0, y0), nid0 + 1: (x1, y0), nid0 + 2: (x1, y1), nid0 + 3: (x0, y1)}
    way = (wid, [nid0, nid0 + 1, nid0 + 2, nid0 + 3, nid0], {"building": "yes"} if tags is None else tags)
    return nodes, way


def t_junction_map(tmp_path: Path, extra_b_tags=None, name="t.osm") -> Path:
    """Road A west->east 200 m through J (node 2, inside A); road B from J 100 m north."""
    nodes = {1: (-100, 0), 2: (0, 0), 3: (100, 0), 4: (0, 100)}
    bn, bw = box_building(100, 900, 20, 20, 60, 60)
    ways = [(10, [1, 2, 3], {"highway": "residential"}),
            (11, [2, 4], {"highway": "residential", **(extra_b_tags or {})}), bw]
    return write_osm(tmp_path / name, {**nodes, **bn}, ways)


SMALL = {  # about 500 m x 450 m inside each extract's header bbox
    "london": (-0.1040, 51.5140, -0.0970, 51.5180),
    "munich": (11.5700, 48.1350, 11.5770, 48.1390),
    "monaco": (7.4180, 43.7300, 7.4250, 43.7340),
    "nyc": (-74.0080, 40.7340, -74.0030, 40.7380),
}


X0, Y0 = (float(v[0]) for v in PROJ.to_metric([-0.1], [51.5]))


def osm_way(path: Path, way_id: int) -> tuple[int, dict[str, str], list[int]]:
    """(version, tags, node refs) of one way of an extract."""
    import osmium

    for w in osmium.FileProcessor(str(path), osmium.osm.WAY):
        if w.id == way_id:
            return w.version, dict(w.tags), [n.ref for n in w.nodes]
    raise KeyError(way_id)


def write_osc(path: Path, modify_ways=(), create_nodes=None, create_ways=()) -> Path:
    """Write an osmChange file. modify_ways / create_ways: (id, version, [refs], {tags});
    create_nodes: id -> (lon, lat)."""
    from xml.sax.saxutils import quoteattr

    def meta(i, v):
        return (f'id="{i}" version="{v}" timestamp="2026-12-15T00:00:00Z" uid="1" user="test" '
                'changeset="1"')

    def way(i, v, refs, tags):
        nds = "".join(f'<nd ref="{r}"/>' for r in refs)
        tg = "".join(f"<tag k={quoteattr(k)} v={quoteattr(x)}/>" for k, x in tags.items())
        return f"<way {meta(i, v)}>{nds}{tg}</way>"

    out = ['<?xml version="1.0" encoding="UTF-8"?>', '<osmChange version="0.6" generator="test">']
    if modify_ways:
        out += ["<modify>", *(way(*w) for w in modify_ways), "</modify>"]
    if create_nodes or create_ways:
        out.append("<create>")
        out += [f'<node {meta(i, 1)} lat="{lat:.7f}" lon="{lon:.7f}"/>'
                for i, (lon, lat) in (create_nodes or {}).items()]
        out += [way(*w) for w in create_ways]
        out.append("</create>")
    out.append("</osmChange>")
    path.write_text("\n".join(out))
    return path
