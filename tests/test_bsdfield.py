"""The map's BSD field along the edges (real London clip): layout, known values at the
nodes, and hmm+field uses it."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bsdpipe.core.config import ExtendedConfig
from bsdpipe.core.errors import WarehouseError
from bsdpipe.localise.beyond.observation import ObservationModel
from bsdpipe.localise.beyond.runner import ExtendedContext
from bsdpipe.stages import bsdfield
from bsdpipe.store.graph_io import GraphArrays, load_graph_arrays


def test_field_layout_and_values_at_the_nodes(london_small):
    ga = load_graph_arrays(london_small)
    f = bsdfield.load_field(london_small, ga, 2.5)
    # the field scores the edge filter's sub-positions (the fast engine's states)
    ctx = ExtendedContext(ga, ObservationModel.symmetric(0.8), ExtendedConfig(),
                          version=london_small)
    plain = ctx.edge_filter()
    ef = ctx.edge_filter(field=True)
    assert ef is not plain and f.shape == (plain.S,)
    assert np.array_equal(ef.code_of_state, f)
    assert np.array_equal(plain.code_of_state, ga.bsd[plain.node_of_state])
    p = bsdfield.positions(ga, 2.5)
    # at k = 0 the position is the source node's location, looking along its road: the
    # field there is the node's own ground-truth BSD (the graph stage's computation)
    at_node = p["k"] == 0
    assert np.array_equal(f[at_node], ga.bsd[p["src"][at_node]])
    # between nodes the field differs from the nearest node's BSD somewhere (it is what the
    # positions really see), but mostly agrees
    same = np.mean(f[~at_node] == ga.bsd[p["node"][~at_node]])
    assert 0.5 < same < 1.0
    # the field is a derived artifact of the city, never a stage of the published version
    assert "bsdfield/bin-2.5" not in london_small.manifest()["stages"]
    assert not (london_small.path / "bsdfield").exists()
    folder = bsdfield.field_stage(london_small, 2.5)
    info = json.loads((folder / "field.json").read_text())
    assert info["positions"] == f.size
    assert folder.parent.name == "derived" and folder.parent.parent.name == "artifacts"


def test_field_leaves_the_published_version_verifiable(london_small):
    from bsdpipe.store.integrity import verify

    bsdfield.field_stage(london_small, 2.5)
    rep = verify(london_small.path, london_small.manifest(), deep=True)
    assert rep["ok"], rep["problems"]


def test_field_layout_mismatch_is_an_error(london_small):
    ga = load_graph_arrays(london_small)
    bsdfield.field_stage(london_small, 2.5)
    with pytest.raises(WarehouseError, match="does not match"):
        # the same stored field read for another resolution's layout
        ga2 = GraphArrays(node_location=ga.node_location, bsd=ga.bsd, indptr=ga.indptr,
                          dst=ga.dst, turn=ga.turn, heading=ga.heading, loc_xy=ga.loc_xy * 1.5)
        bsdfield.load_field(london_small, ga2, 2.5)
