"""The extended methods (issue 8) inside the paper's evaluation and the localiser, on a small
clip of real London: the same test routes and estimates for every method, rows for every
method in the outputs, with q = 1 every unique route localised correctly, clear errors."""

from __future__ import annotations

import json

import numpy as np
import polars as pl
import pytest
from extended_helpers import unique_on_routes

from bsdpipe.core.config import LocaliseConfig
from bsdpipe.core.errors import ConfigError, InputError
from bsdpipe.store.artifacts import Artifacts
from bsdpipe.store.graph_io import load_graph_arrays

LEN = 20
METHODS = ("bsd+turns", "ll+signed", "hmm+heading")


@pytest.fixture(scope="module")
def q1_run(london_small):
    from bsdpipe.evaluate.run import evaluate_city

    cfg = LocaliseConfig(q=1.0, n_routes=16, route_len=LEN, seed=4, methods=METHODS)
    summary = evaluate_city(london_small, cfg, run="ext-q1", figures=False,
                            show_progress=False)
    return cfg, summary


def test_paper_and_extended_methods_side_by_side(london_small, q1_run):
    from bsdpipe.evaluate.inputs import draw_test_routes
    from bsdpipe.evaluate.run import evaluate_city
    from bsdpipe.localise.beyond.observation import ObservationModel
    from bsdpipe.localise.beyond.runner import ExtendedContext

    _, summary = q1_run
    d = Artifacts.of(london_small).path("eval", "ext-q1")
    res = pl.read_parquet(d / "results.parquet")
    assert res.height == len(METHODS) * 16 * LEN
    assert res.group_by("method").len().sort("method")["len"].to_list() == [16 * LEN] * 3
    # one set of routes and estimates for every method
    est = res.pivot(on="method", index=["route_id", "step"], values="est_bsd")
    assert (est["bsd+turns"] == est["ll+signed"]).all() and (est["ll+signed"] ==
                                                              est["hmm+heading"]).all()
    items = {m["method"]: m for m in summary["results"]}
    assert set(items) == set(METHODS)
    assert items["bsd+turns"]["kind"] == "paper" and items["hmm+heading"]["kind"] == "extended"
    assert "posterior" in items["hmm+heading"]["rule"]
    report = (d / "report.md").read_text()
    assert "| hmm+heading | own rule |" in report and "## Extended methods" in report
    assert json.loads((d / "summary.json").read_text())["extended"]["config"]["hmm_threshold"]

    # q = 1, on-location: every route unique in the warehouse (BSDs + signed turns over its
    # LEN nodes, counted over all routes of that length) is localised, and correctly
    routes = draw_test_routes(load_graph_arrays(london_small), 16, LEN, seed=4)
    tr = pl.read_parquet(d / "test_routes.parquet").sort("route_id", "step")
    assert np.array_equal(tr["node_id"].to_numpy().reshape(16, LEN), routes.nodes)
    ctx = ExtendedContext.from_version(london_small, ObservationModel.symmetric(1.0))
    uniq = unique_on_routes(ctx, routes)
    assert uniq.sum() >= 8, "the check has teeth"
    loc = pl.read_parquet(d / "localisation.parquet").filter(pl.col("criterion") == "paper")
    for m in ("ll+signed", "hmm+heading"):
        f = loc.filter(pl.col("method") == m).sort("route_id")
        at = f["localised_at"].to_numpy()[uniq]
        ok = f["correct"].to_numpy()[uniq]
        assert not np.isnan(at.astype(float)).any(), f"{m}: a unique route never localised"
        assert ok.all(), f"{m}: wrong at first localisation: {np.flatnonzero(~ok)}"
        # exact BSDs and turns: no method localises anywhere wrong
        assert not f["false"].any(), m
        assert items[m]["criteria"]["paper"]["false"] == 0.0

    # the paper's method gives the same numbers with or without the extended ones
    alone = evaluate_city(london_small, LocaliseConfig(q=1.0, n_routes=16, route_len=LEN,
                                                       seed=4, methods=("bsd+turns",)),
                          run="ext-q1-paper", figures=False, show_progress=False)
    a = pl.read_parquet(Artifacts.of(london_small).path("eval", "ext-q1-paper") / "localisation.parquet")
    b = pl.read_parquet(d / "localisation.parquet").filter(pl.col("method") == "bsd+turns")
    assert a.equals(b)
    assert alone["results"][0]["criteria"] == items["bsd+turns"]["criteria"]


def test_unknown_method_is_a_clear_error(london_small, capsys):
    from bsdpipe.cli import main
    from bsdpipe.evaluate.run import evaluate_routes, prepare

    with pytest.raises(ConfigError, match=r"unknown method\(s\) \['hmm\+magic'\].*ll\+signed"):
        LocaliseConfig(methods=("bsd+turns", "hmm+magic"))
    with pytest.raises(ConfigError, match="more than once"):
        LocaliseConfig(methods=("hmm", "hmm"))
    inputs = prepare(london_small, LocaliseConfig(n_routes=2, route_len=6, seed=1,
                                                  methods=("hmm",)), criteria=("paper",))
    with pytest.raises(ConfigError, match="need the warehouse version"):
        evaluate_routes(inputs.index, lambda *a: None, inputs.routes, inputs.settings,
                        ["hmm"], inputs.criteria)
    with pytest.raises(ConfigError, match=r"unknown method\(s\) \['nope'\]"):
        evaluate_routes(inputs.index, lambda *a: None, inputs.routes, inputs.settings,
                        ["nope"], inputs.criteria)
    root = str(london_small.path.parent.parent)
    rc = main(["evaluate", "--warehouse", root, "--city", "london-small", "--routes", "2",
               "--methods", "bsd+turns,hmm+magic", "--run", "bad-method"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "hmm+magic" in err and "hmm+heading" in err and "bsd+turns" in err
    assert not Artifacts.of(london_small).exists("eval", "bad-method")


def test_q_sweep_covers_the_extended_methods(london_small):
    """--q-sweep: every q (0.5 included) for the extended methods too, with common random
    numbers (the same uniforms, so q = 1 is the true BSDs)."""
    from bsdpipe.evaluate.metrics import results_frame, summarise_result
    from bsdpipe.evaluate.run import prepare, run_inputs

    cfg = LocaliseConfig(n_routes=3, route_len=10, seed=2, methods=("bsd", "hmm"),
                         q_sweep=(0.5, 1.0))
    inputs = prepare(london_small, cfg, sweep=True, criteria=("paper",))
    res = run_inputs(inputs, show_progress=False)
    frame = results_frame(res, inputs.index)
    got = frame.group_by("method", "setting").len().sort("method", "setting")
    assert got["setting"].to_list() == ["q=0.50", "q=1.00"] * 2
    q1 = frame.filter((pl.col("setting") == "q=1.00") & (pl.col("method") == "hmm"))
    assert (q1["est_bsd"] == q1["true_bsd"]).all()
    summ = summarise_result(res, inputs.index)
    assert {(m["method"], m["q"]) for m in summ["results"]} == {
        ("bsd", 0.5), ("bsd", 1.0), ("hmm", 0.5), ("hmm", 1.0)}


def test_localise_cli_runs_an_extended_method(london_small, capsys):
    from bsdpipe.cli import main
    from bsdpipe.evaluate.inputs import draw_test_routes
    from bsdpipe.localise import localise_extended
    from bsdpipe.localise.beyond.observation import ObservationModel, route_heading_changes
    from bsdpipe.localise.beyond.runner import ExtendedContext

    ctx = ExtendedContext.from_version(london_small, ObservationModel.symmetric(1.0))
    routes = draw_test_routes(load_graph_arrays(london_small), 16, LEN, seed=4)
    r = int(np.flatnonzero(unique_on_routes(ctx, routes))[0])
    v = routes.nodes[r]
    bsd = ",".join(format(int(b), "04b") for b in ctx.ga.bsd[v])
    heads = ",".join(f"{h:.2f}" for h in route_heading_changes(ctx.ga, v))
    root = str(london_small.path.parent.parent)
    for method in ("hmm+heading", "ll+signed"):
        rc = main(["localise", "--warehouse", root, "--city", "london-small", "--bsd", bsd,
                   "--headings", heads, "--method", method, "--q", "1", "--json"])
        assert rc == 0
        out = json.loads(capsys.readouterr().out)
        assert [s["step"] for s in out["steps"]] == list(range(1, LEN + 1))
        assert out["localised_at"] is not None, method
        last = out["steps"][-1]
        assert last["localised"] and last["location_id"] == int(ctx.ga.node_location[v[-1]])
        at = out["steps"][out["localised_at"] - 1]
        assert at["location_id"] == int(ctx.ga.node_location[v[out["localised_at"] - 1]])
    # the human table prints too
    assert main(["localise", "--warehouse", root, "--city", "london-small", "--bsd", bsd,
                 "--headings", heads, "--method", "hmm", "--q", "1"]) == 0
    assert "LOCALISED" in capsys.readouterr().out
    # inputs a method needs but the command lacks: one clear error
    turns = "0" * (LEN - 1)
    with pytest.raises(InputError, match="needs signed turns.*`headings`.*left or right"):
        localise_extended(london_small, "ll+signed", bsd, turns=turns)
    with pytest.raises(InputError, match="needs the travelled distances"):
        localise_extended(london_small, "hmm+odometry", bsd, headings=heads)
    with pytest.raises(InputError, match="need 19 values"):
        localise_extended(london_small, "hmm+heading", bsd, headings="0,90")
    from bsdpipe.localise import Localiser

    with pytest.raises(ConfigError, match="extended method: use bsdpipe.localise.localise_ext"):
        Localiser(london_small, method="hmm")
    rc = main(["localise", "--warehouse", root, "--city", "london-small", "--bsd", bsd,
               "--method", "hmm+heading"])
    assert rc == 2 and "--headings" in capsys.readouterr().err


def test_estimates_table_probabilities_feed_the_extended_methods(london_small):
    """An estimates table with per-bit probabilities (the vision stage's p_front ...): bits
    the classifier cannot call (p = 0.5, hard decision 1) cost the soft extended methods
    nothing, while under q = 1 a hard wrong bit rules the true route out."""
    from bsdpipe.evaluate.metrics import summarise_result
    from bsdpipe.evaluate.run import prepare, run_inputs
    from bsdpipe.localise.beyond.observation import ObservationModel
    from bsdpipe.localise.beyond.runner import ExtendedContext

    ctx = ExtendedContext.from_version(london_small, ObservationModel.symmetric(1.0))
    n = ctx.ga.n_nodes
    bits = (ctx.ga.bsd[:, None] >> np.array([3, 2, 1, 0])) & 1  # FBLR
    rng = np.random.default_rng(5)
    p = np.where(bits == 1, 0.95, 0.05)
    p[rng.random(p.shape) < 0.08] = 0.5
    hard = ((p >= 0.5).astype(np.uint8) << np.array([3, 2, 1, 0], np.uint8)).sum(1)
    path = london_small.path / "estimates" / "soft-test.parquet"  # where older builds kept it
    path.parent.mkdir(parents=True, exist_ok=True)
    pl.DataFrame({"node_id": np.arange(n, dtype=np.int32), "bsd": hard.astype(np.uint8),
                  "p_front": p[:, 0], "p_back": p[:, 1], "p_left": p[:, 2],
                  "p_right": p[:, 3]}).write_parquet(path)
    # explicit per-type accuracies: assumed (q = 1), not calibrated from the table
    cfg = LocaliseConfig(q=1.0, q_junction=1.0, q_gap=1.0, n_routes=16, route_len=LEN, seed=4,
                         methods=("bsd+turns", "ll+signed", "hmm"))
    inputs = prepare(london_small, cfg, estimates="soft-test", criteria=("paper",))
    s = inputs.settings[0]
    assert s.probs is not None and s.probs.shape == (16, LEN, 4)
    wrong = (s.est != ctx.ga.bsd[inputs.routes.nodes]).any(1)
    assert wrong.sum() >= 8, "most routes carry a hard-wrong bit"
    res = run_inputs(inputs, show_progress=False)
    uniq = unique_on_routes(ctx, inputs.routes)
    runs = {r.method: r for r in res.runs}
    for m in ("ll+signed", "hmm"):
        r = runs[m]
        assert (r.first["paper"][uniq] > 0).all() and r.correct["paper"][uniq].all(), m
        # and at the last step the best location is the true one for every unique route
        last = r.steps["end_loc"][uniq, -1]
        assert (last == ctx.ga.node_location[inputs.routes.nodes[uniq, -1]]).all(), m
    summ = summarise_result(res, inputs.index)
    assert summ["extended"]["soft_probabilities"] is True
    # without the probabilities (same hard bsd), q = 1 cannot explain the wrong bits
    pl.DataFrame({"node_id": np.arange(n, dtype=np.int32),
                  "bsd": hard.astype(np.uint8)}).write_parquet(path)
    hard_in = prepare(london_small, cfg, estimates="soft-test", criteria=("paper",))
    assert hard_in.settings[0].probs is None
    hr = {r.method: r for r in run_inputs(hard_in, show_progress=False).runs}["hmm"]
    assert hr.correct["paper"][uniq & wrong].mean() < runs["hmm"].correct["paper"][
        uniq & wrong].mean()
    path.unlink()
