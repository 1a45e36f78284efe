"""bsdpipe evaluate with an estimates table calibrates the extended methods' observation
model from the nodes off the test routes; a method whose inputs are missing is an error."""

from __future__ import annotations

import numpy as np
import polars as pl
import pytest
from extended_helpers import street_grid

from bsdpipe.core.config import LocaliseConfig
from bsdpipe.core.errors import InputError
from bsdpipe.localise.beyond.observation import BitConfusion, ObservationModel
from bsdpipe.store.graph_io import GraphArrays


def test_estimates_table_calibrates_instead_of_assuming_q(london_small, tmp_path):
    from bsdpipe.evaluate import prepare
    from bsdpipe.evaluate.estimates_import import import_estimates
    from bsdpipe.stages.graph import load_graph

    g = load_graph(london_small.stage_path("graph"))
    true = g.nodes.sort("node_id")["bsd"].to_numpy()
    truth = ObservationModel(BitConfusion(0.30, 0.10), BitConfusion(0.05, 0.20))
    est = truth.sample(true, np.random.default_rng(0))
    path = tmp_path / "asym-test.parquet"
    pl.DataFrame({"node_id": np.arange(true.size, dtype=np.int32),
                  "bsd": est.astype(np.uint8)}).write_parquet(path)
    import_estimates(london_small, path, "asym-test")
    try:
        cfg = LocaliseConfig(q=0.75, n_routes=8, route_len=20, seed=1,
                             methods=("bsd+turns", "hmm+heading"))
        s = prepare(london_small, cfg, estimates="asym-test", criteria=("paper",)).settings[0]
        m = s.model
        assert m is not None and "off the test routes" in m.source
        assert m.junction.p_fp == pytest.approx(0.30, abs=0.05)
        assert m.junction.p_fn == pytest.approx(0.10, abs=0.05)
        assert m.gap.p_fp == pytest.approx(0.05, abs=0.03)
        assert s.q_junction == pytest.approx(m.accuracy("junction"))
        assert s.q_junction != 0.75
        # explicit accuracies are assumed, not calibrated
        cfg2 = LocaliseConfig(q=0.75, q_junction=0.8, q_gap=0.9, n_routes=8, route_len=20,
                              seed=1, methods=("bsd+turns", "hmm+heading"))
        s2 = prepare(london_small, cfg2, estimates="asym-test", criteria=("paper",)).settings[0]
        assert s2.model is None and (s2.q_junction, s2.q_gap) == (0.8, 0.9)
    finally:
        path.unlink()


def test_odometry_method_on_a_graph_without_positions_is_an_error():
    from bsdpipe.localise.beyond.runner import ExtendedContext, run_routes

    ga = street_grid(2, 2)
    no_xy = GraphArrays(node_location=ga.node_location, bsd=ga.bsd, indptr=ga.indptr,
                        dst=ga.dst, turn=ga.turn, heading=ga.heading,
                        loc_xy=np.full(ga.loc_xy.shape, np.nan))
    ctx = ExtendedContext(no_xy, ObservationModel.symmetric(0.75))
    nodes = np.zeros((1, 3), np.int32)
    with pytest.raises(InputError, match="no position"):
        run_routes("hmm+odometry", ctx, nodes, np.array([3]), nodes.astype(np.uint8),
                   np.zeros((1, 2), np.int8), np.zeros((1, 2)), show_progress=False)
