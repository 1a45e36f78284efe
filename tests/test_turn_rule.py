"""The turn rule: heading change >= tau (default) or strictly > tau, recorded in the graph."""

from __future__ import annotations

import json

import numpy as np
import pytest
from graphs import capture_tables

from bsdpipe.cli import main
from bsdpipe.core.config import GraphConfig
from bsdpipe.core.errors import ConfigError
from bsdpipe.localise.beyond.observation import turn_class
from bsdpipe.stages.graph import import_capture_graph, load_graph
from bsdpipe.store.graph_io import from_graph
from bsdpipe.store.warehouse import Warehouse


def test_rule_at_exactly_the_threshold():
    nodes, edges = capture_tables()  # two edges turn by exactly 90 deg
    ge = import_capture_graph(nodes, edges, GraphConfig(turn_threshold_deg=90))
    gt = import_capture_graph(nodes, edges, GraphConfig(turn_threshold_deg=90, turn_rule=">"))
    assert ge.counts()["turn_edges"] == 2 and gt.counts()["turn_edges"] == 0
    assert ge.meta["turn_rule"] == ">=" and gt.meta["turn_rule"] == ">"
    assert not from_graph(ge).turn_strict and from_graph(gt).turn_strict
    ch = np.array([-90.0, 90.0, 89.0, 91.0])
    assert turn_class(ch, 90).tolist() == [-1, 1, 0, 1]
    assert turn_class(ch, 90, strict=True).tolist() == [0, 0, 0, 1]
    with pytest.raises(ConfigError, match="turn_rule"):
        GraphConfig(turn_rule="=>")


def test_cli_records_the_rule_in_the_manifest(tmp_path, capsys):
    nodes, edges = capture_tables()
    nodes.write_parquet(tmp_path / "n.parquet")
    edges.write_parquet(tmp_path / "e.parquet")
    wh = tmp_path / "wh"
    rc = main(["graph", "--nodes", str(tmp_path / "n.parquet"), "--edges",
               str(tmp_path / "e.parquet"), "--city", "cap", "--warehouse", str(wh),
               "--turn-threshold", "90", "--turn-rule", "gt", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and out["turn_edges"] == 0
    v = Warehouse(wh).current("cap")
    info = v.manifest()["stages"]["graph"]
    assert info["turn_rule"] == ">" and info["turn_threshold_deg"] == 90
    assert v.manifest()["config"]["graph"]["turn_rule"] == ">"
    assert load_graph(v.stage_path("graph")).meta["turn_rule"] == ">"
