"""Stitched synthetic city: tiles of a real London clip under the square symmetries, joined
at their borders by the clip's cut road ends."""

from __future__ import annotations

import numpy as np
import pytest

from bsdpipe.stages import passes, stitch
from bsdpipe.stages import routes as R


@pytest.fixture(scope="module")
def tile(london_small):
    return stitch.load_tile(london_small, "london-small")


def test_tile_has_clip_ends_on_every_side(tile):
    sides = stitch._sides(tile.x[tile.ends["loc"]], tile.y[tile.ends["loc"]], *tile.half)
    assert set(sides.tolist()) == {0, 1, 2, 3}
    # an arriving node at a clip end has no way on (the road was cut there)
    out = np.bincount(tile.src, minlength=tile.node_loc.size)
    assert (out[tile.ends["arrive"]] == 0).all()


def test_symmetries_keep_turns_and_swap_left_right(tile):
    x0, y0, h0, b0 = stitch._transform(tile, 0, False)
    for rot in range(4):
        for mirror in (False, True):
            x, y, h, b = stitch._transform(tile, rot, mirror)
            # distances between locations are kept
            i, j = 3, len(x) - 5
            assert np.isclose(np.hypot(x[i] - x[j], y[i] - y[j]),
                              np.hypot(x0[i] - x0[j], y0[i] - y0[j]))
            # |heading change| along every edge is kept, so turn flags are
            d = np.abs((h[tile.dst] - h[tile.src] + 180) % 360 - 180)
            d0 = np.abs((h0[tile.dst] - h0[tile.src] + 180) % 360 - 180)
            assert np.allclose(d, d0)
            if mirror:
                assert np.array_equal(b & 0b1100, b0 & 0b1100)
                assert np.array_equal((b >> 1) & 1, b0 & 1)
                assert np.array_equal(b & 1, (b0 >> 1) & 1)
            else:
                assert np.array_equal(b, b0)


def test_stitched_graph_counts_and_routes(tile, tmp_path):
    g, meta = stitch.stitch([tile], 4, cols=2)
    n_loc, n_node, n_edge = len(tile.x), len(tile.node_loc), len(tile.src)
    assert g.locations.height == 4 * n_loc and g.nodes.height == 4 * n_node
    links = meta["border_links"]
    assert links > 0 and g.edges.height == 4 * n_edge + 2 * links  # two edges per link
    assert [t["mirror"] for t in meta["tile_list"]] == [False, False, False, False]
    assert [t["rot"] for t in meta["tile_list"]] == [0, 90, 180, 270]
    # routes on the stitched graph: more than 4 tiles' worth (some cross the borders)
    from bsdpipe.core.config import Config
    from bsdpipe.store.warehouse import Warehouse

    v = Warehouse(tmp_path).city("st").build_dir("x")
    from bsdpipe.stages.graph import write_graph

    with v.write_stage("graph", {}) as t:
        write_graph(g, t)
    cfg = Config().replace(routes={"max_len": 12})
    passes.build_routes(v, cfg)
    one = Warehouse(tmp_path).city("one").build_dir("y")
    g1, _ = stitch.stitch([tile], 1)
    with one.write_stage("graph", {}) as t:
        write_graph(g1, t)
    passes.build_routes(one, cfg)
    assert R.routes_info(v)["total"] > 4 * R.routes_info(one)["total"]
    # every stored route decodes to adjacent, simple node sequences of the stitched graph
    ga = R.load_graph_arrays(v)
    t = R.routes_table(v, 12)
    nodes = R.decode_batch(t.column("start").to_numpy()[:500], t.column("path").to_numpy()[:500],
                           12, ga)
    d = R.describe_routes(ga, nodes, 12)
    assert d["adjacent"].all() and d["simple"].all()
    assert np.array_equal(d["tp"], t.column("tp").to_numpy()[:500])


def test_stitch_cli_builds_once_and_refuses_bad_input(london_small, tmp_path, capsys):
    import json
    import shutil

    from bsdpipe.cli import main

    wh = tmp_path / "wh"
    shutil.copytree(london_small.path.parent, wh / "london-small", symlinks=True)
    cmd = ["stitch", "--warehouse", str(wh), "--city", "st", "--sources", "london-small",
           "--tiles", "2", "--json"]
    capsys.readouterr()
    assert main([*cmd, "--partition-hash"]) == 0
    first = json.loads(capsys.readouterr().out)
    assert first["skipped"] is False and first["version"] == "v0001"
    assert first["routes"] > 2 * R.routes_info(london_small)["total"]
    assert len(first["partition_hash"]) == 64
    assert main(cmd) == 0
    again = json.loads(capsys.readouterr().out)
    assert again["skipped"] is True and again["version"] == "v0001"  # same inputs: nothing new
    for bad, msg in ((["--tiles", "0"], "--tiles must be an integer >= 1"),
                     (["--sources", "nowhere"], "city 'nowhere' has no warehouse")):
        assert main([*cmd[:-1], *bad]) == 2
        err = capsys.readouterr().err
        assert msg in err and err.count("error:") == 1, err
