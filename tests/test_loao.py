"""Leave one area out (the ``loao`` preset of the one evaluation driver): everything fitted
on routes drawn on another area's capture graph, reported on this area's published routes;
on the two real StreetLearn areas, cut to a few routes."""

from __future__ import annotations

import json
from pathlib import Path

import polars as pl
import pytest

from bsdpipe.cli import main
from bsdpipe.core.errors import ConfigError
from bsdpipe.evaluate import experiment as ex

SL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "streetlearn"
AREAS = ("wallstreet", "unionsquare")


@pytest.fixture(scope="module")
def two_areas(tmp_path_factory):
    if not all((SL / f"{a}5k" / "nodes.parquet").is_file() for a in AREAS):
        pytest.fail(f"{SL} missing: the StreetLearn areas are needed (../shared/data)")
    root = tmp_path_factory.mktemp("loao")
    wh = str(root / "wh")
    for a in AREAS:
        d = SL / f"{a}5k"
        assert main(["-q", "graph", "--city", a, "--nodes", str(d / "nodes.parquet"), "--edges",
                     str(d / "edges.parquet"), "--turn-threshold", "30", "--turn-rule", "gt",
                     "--warehouse", wh]) == 0
        assert main(["-q", "routes", "build", "--city", a, "--warehouse", wh]) == 0
        assert main(["-q", "estimates", "import", "--city", a,
                     str(d / "estimates" / "resnet18.parquet"), "--name", "resnet18",
                     "--warehouse", wh]) == 0
        routes = pl.read_parquet(d / "test_routes.parquet").filter(pl.col("route_id") < 24)
        routes.write_parquet(root / f"{a}-r24.parquet")
    return root, wh


def test_loao_preset_fits_on_the_other_area(two_areas, capsys):
    root, wh = two_areas
    for test, tune in (AREAS, AREAS[::-1]):
        capsys.readouterr()
        rc = main(["evaluate", "--preset", "loao", "--city", test, "--warehouse", wh,
                   "--estimates", "resnet18", "--test-routes", str(root / f"{test}-r24.parquet"),
                   "--set", f"routes.tune_city={tune}", "--set", "routes.tuning_count=40",
                   "--set", "assumptions.n_temp=20", "--set", "assumptions.models=markov",
                   "--json"])
        out, err = capsys.readouterr()
        assert rc == 0, err
        r = json.loads(out)
        assert r["routes"] == 24 and r["config"]["tune"] == "area"
        assert r["config"]["tune_city"] == tune and r["config"]["widen_temperatures"]
        (split,) = r["splits"]
        assert split["tune_area"] == tune and tune in split["tune_routes"]
        # the error model's calibration data: the other area's tuning captures
        assert "40 tuning captures" not in r["models"]["area"]["hmm+heading/markov"]["source"]
        assert r["models"]["area"]["hmm+heading/markov"]["source"].startswith("1600 tuning")
        markov = r["results"][1]
        assert markov["label"] == "hmm+heading/markov"
        assert markov["within"]["40"]["n"] == 24
        temps = [t["temperature"] for t in markov["folds"][0]["temperature_fit"]]
        assert temps[:6] == [0.7, 1.0, 1.4, 2.0, 2.8, 4.0]
        best = markov["folds"][0]["temperature"]
        # the chosen temperature is inside the tried range unless widening ran out
        assert best in temps and (min(temps) < best < max(temps) or len(temps) == 6 + 8 or
                                  any(t.get("edge") for t in
                                      markov["folds"][0]["temperature_fit"]))


def test_loao_runs_the_error_chains(two_areas, capsys):
    """The per-bit error chain and the mixture of chains, fitted on the other area's tuning
    routes, reported beside each other on this area's published routes."""
    root, wh = two_areas
    rc = main(["evaluate", "--preset", "loao", "--city", "unionsquare", "--warehouse", wh,
               "--estimates", "resnet18", "--test-routes", str(root / "unionsquare-r24.parquet"),
               "--set", "routes.tune_city=wallstreet", "--set", "routes.tuning_count=40",
               "--set", "assumptions.n_temp=20", "--set", 'assumptions.models=["chain", "mixture"]',
               "--set", "assumptions.mixture_classes=2", "--set",
               "assumptions.temperatures=[1.0, 2.0]", "--json"])
    out, err = capsys.readouterr()
    assert rc == 0, err
    r = json.loads(out)
    models = r["models"]["area"]
    chain = models["hmm+heading/chain"]
    assert chain["markov"]["index"].startswith("[bit name]") and set(chain["markov"]["bits"]) \
        == {"F", "B", "L", "R"}
    mix = models["hmm+heading/mixture"]
    assert len(mix["classes"]) == 2 and sum(mix["weights"]) == pytest.approx(1, abs=1e-3)
    assert mix["source"].startswith("tuning routes: 40 routes")
    assert [x["label"] for x in r["results"][1:]] == ["hmm+heading/chain", "hmm+heading/mixture"]
    assert all(x["within"]["40"]["n"] == 24 for x in r["results"])


def test_loao_needs_the_other_area():
    with pytest.raises(ConfigError, match="tune_city"):
        ex.robust_config(ex.resolve("loao", overrides={
            "world.estimates": ["resnet18"]}))
    e = ex.resolve("robust", overrides={"routes.tune_city": "x"})
    with pytest.raises(ConfigError, match="tune = 'area'"):
        ex.robust_config(e)


def test_temperature_grid_is_widened_until_its_best_is_inside():
    from bsdpipe.evaluate.robust_tuning import choose_temperature

    def peak(at):
        return lambda t: ((-abs(t - at),), {"score": -abs(t - at)})

    best, tries = choose_temperature(peak(6.0), (1.0, 2.0, 4.0), widen=True)
    assert best == 5.6569 and [r["temperature"] for r in tries] == [1.0, 2.0, 4.0, 5.6569, 8.0]
    assert not any(r.get("edge") for r in tries)
    best, tries = choose_temperature(peak(0.3), (1.0, 2.0), widen=True)
    assert best == 0.25 and [r["temperature"] for r in tries][-1] == 0.1768
    # without widening the grid's edge is the answer, as before
    assert choose_temperature(peak(6.0), (1.0, 2.0, 4.0))[0] == 4.0
    # widening that runs out marks the edge it stopped at
    best, tries = choose_temperature(peak(1e6), (1.0, 2.0), widen=True, max_widen=2)
    assert best == 4.0 and tries[-1]["edge"]
    # a rank that must meet a need (a qualifying threshold) first: while no try meets it the
    # grid widens upward, even with the best inside it; met from 5.6569 on, whose best is then
    # inside the grid (8.0 tried too)
    def met_above(t):
        return (t > 5.0, -abs(t - 2.0)), {}

    best, tries = choose_temperature(met_above, (1.0, 2.0, 4.0), widen=True,
                                     needs=lambda rank: rank[0])
    assert [r["temperature"] for r in tries] == [1.0, 2.0, 4.0, 5.6569, 8.0]
    assert best == 5.6569
    assert choose_temperature(met_above, (1.0, 2.0, 4.0), widen=True)[0] == 2.0


def test_fast_engine_equals_dense_reference_on_real_cnn_estimates(two_areas):
    """Real capture graph (Wall Street), real resnet18 estimates on its published routes, the
    Markov error model fitted on Union Square's: the fast engine and the dense reference
    (quantised heading table) pick the same location at >= 99 % of the steps."""
    from dataclasses import replace

    import numpy as np

    from bsdpipe.evaluate.inputs import load_estimates, read_test_routes
    from bsdpipe.localise.beyond import calibrated as ref
    from bsdpipe.localise.beyond import calibration as cal
    from bsdpipe.localise.beyond import fastcalibrated as fc
    from bsdpipe.localise.beyond import motion as mot
    from bsdpipe.store.graph_io import load_graph_arrays
    from bsdpipe.store.warehouse import Warehouse

    root, wh = two_areas
    ws, us = (Warehouse(wh).current(a) for a in AREAS)
    ga, gu = load_graph_arrays(ws), load_graph_arrays(us)
    eu = load_estimates(us, "resnet18", gu)
    em = cal.ErrorModel(cal.fit_confusion(gu.bsd, eu.astype(np.uint8)),
                        cal.fit_markov(cal.pairs_from_edges(gu.src, gu.dst, gu.bsd, eu)), 2.0)
    routes = read_test_routes(str(root / "wallstreet-r24.parquet"), ga, 40)
    sim, fm = mot.preset_pair("standard")
    sim = replace(sim, advance=(0.0, 1.0, 0.0))
    caps = mot.simulate(ga, routes.nodes, routes.length, sim, routes.width, 0, follow_routes=True)
    e = load_estimates(ws, "resnet18", ga)
    est = np.where(caps.nodes >= 0, e[np.clip(caps.nodes, 0, None)], 0).astype(np.uint8)
    fcfg = replace(fm, advance=(0.0, 1.0, 0.0)).filter_config()
    dense = ref.run_filter(ref.LikelihoodFilter(ga, fcfg), em, caps, est, False)
    fast = fc.run_filter(fc.likelihood_filter(ga, em, fcfg), caps, est, False)
    valid = caps.nodes >= 0
    assert (fast.location[valid] == dense.location[valid]).mean() >= 0.99
    assert np.abs(fast.conf[valid] - dense.conf[valid]).max() < 0.05
