"""bsdpipe robust with a per-node estimates table on a map's graph (a classifier's estimates
of every node): routes are drawn and captured as for simulated estimates, each capture gets
the table's estimate of its node, and the observation model is calibrated on the nodes no
reported route passes (small clip of real London)."""

from __future__ import annotations

import json

import numpy as np
import polars as pl
import pytest

from bsdpipe.cli import main
from bsdpipe.core.errors import InputError
from bsdpipe.localise.beyond.observation import BitConfusion, ObservationModel
from bsdpipe.store.graph_io import load_graph_arrays


def _table(version, tmp_path, name, drop=()):
    from bsdpipe.evaluate.estimates_import import import_estimates

    ga = load_graph_arrays(version)
    truth = ObservationModel(BitConfusion(0.30, 0.10), BitConfusion(0.05, 0.20))
    est = truth.sample(ga.bsd, np.random.default_rng(3)).astype(np.uint8)
    keep = np.setdiff1d(np.arange(ga.n_nodes), np.asarray(drop, dtype=np.int64))
    path = tmp_path / f"{name}.parquet"
    pl.DataFrame({"node_id": keep.astype(np.int32), "bsd": est[keep]}).write_parquet(path)
    import_estimates(version, path, name)
    return ga, est


def test_table_estimates_on_drawn_routes(london_small, tmp_path):
    from bsdpipe.evaluate.robust import RobustConfig, fit_models, simulated_splits

    ga, est = _table(london_small, tmp_path, "asym-robust")
    cfg = RobustConfig(n_routes=10, n_tune=10, width=20, seed=2, calibration="off-routes",
                       models=("confusion",), methods=("hmm+heading",))
    sp = simulated_splits(london_small, ga, cfg, est.astype(np.int64), "asym-robust")[0]
    for caps, e in ((sp.test, sp.test_est), (sp.tune, sp.tune_est)):
        valid = caps.nodes >= 0
        assert valid.sum() > 0
        # every capture carries the table's estimate of its node, not a fresh flip
        assert np.array_equal(e[valid], est[caps.nodes[valid]])
    # the calibration nodes are estimated nodes no reported route passes
    on_test = np.unique(sp.test.nodes[sp.test.nodes >= 0])
    assert 0 < sp.off_true.size <= ga.n_nodes - on_test.size
    assert "table 'asym-robust'" in sp.info["estimates"]
    m = fit_models(sp, cfg, cfg.q)["confusion"].confusion
    assert m.junction.p_fp == pytest.approx(0.30, abs=0.05)
    assert m.junction.p_fn == pytest.approx(0.10, abs=0.05)
    assert m.gap.p_fp == pytest.approx(0.05, abs=0.03)
    assert m.gap.p_fn == pytest.approx(0.20, abs=0.05)


def test_table_missing_a_route_node_is_a_clear_error(london_small, tmp_path):
    from bsdpipe.evaluate.robust import RobustConfig, simulated_splits

    ga = load_graph_arrays(london_small)
    ga, est = _table(london_small, tmp_path, "holey", drop=np.arange(0, ga.n_nodes, 2))
    cfg = RobustConfig(n_routes=5, n_tune=5, width=20, seed=0)
    est_by_node = np.full(ga.n_nodes, -1, np.int64)
    odd = np.arange(1, ga.n_nodes, 2)
    est_by_node[odd] = est[odd]
    with pytest.raises(InputError, match="no estimate for .* node"):
        simulated_splits(london_small, ga, cfg, est_by_node, "holey")


def test_robust_cli_table_without_test_routes(london_small, tmp_path, capsys):
    _table(london_small, tmp_path, "asym-cli")
    root = str(london_small.path.parent.parent)
    capsys.readouterr()
    rc = main(["robust", "--city", "london-small", "--warehouse", root, "--estimates",
               "asym-cli", "--routes", "10", "--tune-routes", "10", "--captures", "20",
               "--methods", "hmm+heading", "--models", "confusion", "--temperatures", "1",
               "--n-temp", "5", "--calibration", "off-routes", "--json"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    r = json.loads(cap.out)
    assert r["estimates"] == "asym-cli" and r["routes"] == 10
    assert "table 'asym-cli'" in r["splits"][0]["estimates"]
    # drawn routes keep the simulator's motion apart from the filter's
    assert r["motion"]["simulator"]["advance"] != r["motion"]["filter"]["advance"]
    assert [x["label"] for x in r["results"]] == ["bsd+turns (paper)", "hmm+heading/confusion"]


def test_odometry_sigma_chosen_on_tuning_routes(london_small, capsys):
    root = str(london_small.path.parent.parent)
    capsys.readouterr()
    rc = main(["robust", "--city", "london-small", "--warehouse", root, "--routes", "10",
               "--tune-routes", "12", "--captures", "20", "--methods",
               "hmm+heading,hmm+odometry", "--models", "assumed", "--odometry-sigmas", "1,3",
               "--n-temp", "12", "--json"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    r = json.loads(cap.out)
    assert "odometry sigma" in r["odometry_sigma_rule"]
    runs = {x["label"]: x for x in r["results"]}
    head = runs["hmm+heading/assumed"]["folds"][0]
    assert head["odometry_sigma_m"] is None and head["odometry_sigma_fit"] == []
    odo = runs["hmm+odometry/assumed"]["folds"][0]
    fit = odo["odometry_sigma_fit"]
    assert [f["odometry_sigma_m"] for f in fit] == [3.0, 1.0]
    # the chosen sigma ranks best (rule met, then within, then log loss; ties: the larger)
    best = max(fit, key=lambda f: (f["met"], f["within"], -f["log_loss"], f["odometry_sigma_m"]))
    assert odo["odometry_sigma_m"] == best["odometry_sigma_m"]
    assert "--odometry-sigmas" not in cap.err


def test_bad_odometry_sigmas_are_a_clear_error(london_small, capsys):
    root = str(london_small.path.parent.parent)
    rc = main(["robust", "--city", "london-small", "--warehouse", root, "--odometry-sigmas",
               "1,x"])
    cap = capsys.readouterr()
    assert rc == 2 and "--odometry-sigmas" in cap.err and cap.err.count("\n") == 1
    rc = main(["robust", "--city", "london-small", "--warehouse", root, "--odometry-sigmas",
               "0,1"])
    cap = capsys.readouterr()
    assert rc == 2 and "odometry sigmas must be > 0" in cap.err


def test_heading_sigma_and_advance_chosen_on_tuning_routes(london_small, capsys):
    root = str(london_small.path.parent.parent)
    capsys.readouterr()
    rc = main(["robust", "--city", "london-small", "--warehouse", root, "--routes", "10",
               "--tune-routes", "12", "--captures", "20", "--methods", "hmm+odometry",
               "--models", "assumed", "--heading-sigmas", "6,14", "--advances",
               "0.05/0.90/0.05,0.05/0.85/0.10", "--odometry-floors", "0,0.1", "--n-temp",
               "12", "--json"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    r = json.loads(cap.out)
    assert "heading sigma" in r["motion_rule"] and "advance" in r["motion_rule"]
    odo = next(x for x in r["results"] if x["label"] == "hmm+odometry/assumed")["folds"][0]
    assert odo["odometry_sigma_m"] is None  # no odometry grid: the preset's
    hfit, afit = odo["heading_sigma_fit"], odo["advance_fit"]
    assert [f["heading_sigma_deg"] for f in hfit] == [14.0, 6.0]
    best_h = max(hfit, key=lambda f: (f["met"], f["within"], -f["log_loss"],
                                      f["heading_sigma_deg"]))
    assert odo["heading_sigma_deg"] == best_h["heading_sigma_deg"]
    assert [f["advance"] for f in afit] == [[0.05, 0.9, 0.05], [0.05, 0.85, 0.1]]
    ranks = [(f["met"], f["within"], -f["log_loss"]) for f in afit]
    assert odo["advance"] == afit[ranks.index(max(ranks))]["advance"]
    # a different advance assumption changes what the filter computes
    assert afit[0]["log_loss"] != afit[1]["log_loss"]
    ffit = odo["odometry_floor_fit"]
    assert [f["odometry_floor"] for f in ffit] == [0.0, 0.1]
    assert ffit[0]["log_loss"] != ffit[1]["log_loss"]  # the wider tail changes the filter
    franks = [(f["met"], f["within"], -f["log_loss"]) for f in ffit]
    assert odo["odometry_floor"] == ffit[franks.index(max(franks))]["odometry_floor"]
    from bsdpipe.evaluate.robust_report import render_text

    assert f"hmm+odometry/assumed {odo['heading_sigma_deg']:g} / (" in render_text(r)


def test_bad_advances_are_a_clear_error(london_small, capsys):
    root = str(london_small.path.parent.parent)
    for bad, msg in (("0.1/0.9", "--advances"), ("0.5/0.6/0.1", "summing to 1"),
                     ("a/b/c", "--advances")):
        rc = main(["robust", "--city", "london-small", "--warehouse", root, "--advances", bad])
        cap = capsys.readouterr()
        assert rc == 2 and msg in cap.err and cap.err.count("\n") == 1, (bad, cap.err)
    rc = main(["robust", "--city", "london-small", "--warehouse", root, "--heading-sigmas",
               "0,5"])
    cap = capsys.readouterr()
    assert rc == 2 and "heading sigmas must be > 0" in cap.err
    rc = main(["robust", "--city", "london-small", "--warehouse", root, "--odometry-floors",
               "0,1.5"])
    cap = capsys.readouterr()
    assert rc == 2 and "odometry floors must be in [0, 1)" in cap.err
