"""Batch evaluation: test routes, simulated estimates, metrics, the online/batch agreement,
bad inputs; and on a small real warehouse (London clip) q = 1 localises unique routes."""

from __future__ import annotations

import numpy as np
import polars as pl
import pytest
from graphs import brute_search, grid_graph

from bsdpipe.core.config import LocaliseConfig
from bsdpipe.core.errors import ConfigError, InputError
from bsdpipe.evaluate.inputs import (
    draw_test_routes,
    estimates_for_routes,
    estimates_from_frame,
    flip_uniforms,
    route_turns,
    simulate_estimates,
    simulated_settings,
    validate_test_routes,
)
from bsdpipe.evaluate.metrics import summarise_result
from bsdpipe.evaluate.run import evaluate_routes
from bsdpipe.localise import Criterion, Localiser
from bsdpipe.store.artifacts import Artifacts


def test_drawn_routes_are_simple_paths_and_seeded():
    idx = grid_graph(5)
    a = draw_test_routes(idx, 30, 10, seed=7)
    b = draw_test_routes(idx, 30, 10, seed=7)
    c = draw_test_routes(idx, 30, 10, seed=8)
    assert np.array_equal(a.nodes, b.nodes) and not np.array_equal(a.nodes, c.nodes)
    assert a.nodes.shape == (30, 10) and (a.nodes >= 0).all()
    route_turns(idx, a)  # raises if a step is not an edge
    for r in a.nodes:
        assert len(set(idx.node_location[r].tolist())) == 10
    # validating the drawn table gives the same routes back
    v = validate_test_routes(a.table(), idx, max_len=10)
    assert np.array_equal(v.nodes, a.nodes)


def test_no_long_route_is_a_clear_error():
    idx = grid_graph(2)  # 4 locations: no route of 6
    with pytest.raises(InputError, match="dead-ended"):
        draw_test_routes(idx, 3, 6, seed=0, max_rounds=5)


def test_simulated_flips_hit_rate_one_minus_q():
    rng = np.random.default_rng(0)
    true = rng.integers(0, 16, (400, 40)).astype(np.uint8)
    u = flip_uniforms(true.shape, seed=3)
    n_bits = true.size * 2  # per bit type
    for qj, qg in ((0.75, 0.75), (0.9, 0.6), (1.0, 0.5)):
        est = simulate_estimates(true, qj, qg, u)
        x = est ^ true
        rate_j = np.bitwise_count(x & 0b1100).sum() / n_bits
        rate_g = np.bitwise_count(x & 0b0011).sum() / n_bits
        for rate, q in ((rate_j, qj), (rate_g, qg)):
            sd = np.sqrt(q * (1 - q) / n_bits)
            assert abs(rate - (1 - q)) <= 4 * sd + 1e-12, (rate, q)
    # common random numbers: a higher q flips a subset of the bits a lower q flips
    lo = simulate_estimates(true, 0.6, 0.6, u) ^ true
    hi = simulate_estimates(true, 0.8, 0.8, u) ^ true
    assert ((hi & ~lo) == 0).all()


def test_q_outside_the_accuracy_range_is_an_error():
    """One range for every per-bit accuracy (bsdpipe.core.defaults.Q_RANGE): [0.5, 1]."""
    true = np.zeros((2, 3), np.uint8)
    u = flip_uniforms(true.shape, 0)
    with pytest.raises(ConfigError, match=r"accuracy is in \[0.5, 1\]"):
        simulate_estimates(true, 1.2, 0.5, u)
    with pytest.raises(ConfigError, match=r"q_gap"):
        simulate_estimates(true, 0.7, -0.1, u)
    with pytest.raises(ConfigError, match=r"localise.q = 1.5: a per-bit"):
        LocaliseConfig(q=1.5)
    with pytest.raises(ConfigError, match=r"localise.q = 0.3"):
        LocaliseConfig(q=0.3)
    with pytest.raises(ConfigError, match=r"q_sweep"):
        LocaliseConfig(q_sweep=(0.5, 1.1))


def test_test_routes_that_are_not_paths_are_rejected():
    idx = grid_graph(4)
    good = draw_test_routes(idx, 3, 6, seed=1).table()
    # node 0 -> node 5 is a diagonal: not an edge of the grid
    bad = pl.DataFrame({"route_id": [0, 0, 0], "step": [0, 1, 2], "node_id": [0, 5, 6]})
    with pytest.raises(InputError, match="not paths in the graph"):
        validate_test_routes(bad, idx, max_len=10)
    loop = pl.DataFrame({"route_id": [0] * 3, "step": [0, 1, 2], "node_id": [0, 1, 0]})
    with pytest.raises(InputError, match="visit a location twice"):
        validate_test_routes(loop, idx, max_len=10)
    unknown = good.with_columns(pl.when(pl.col("step") == 2).then(999).otherwise(pl.col("node_id"))
                                .alias("node_id"))
    with pytest.raises(InputError, match="not in the graph"):
        validate_test_routes(unknown, idx, max_len=10)
    gap = good.filter(pl.col("step") != 3)
    with pytest.raises(InputError, match="steps are not 0, 1, 2"):
        validate_test_routes(gap, idx, max_len=10)
    with pytest.raises(InputError, match="longer than"):
        validate_test_routes(good, idx, max_len=4)
    with pytest.raises(Exception, match="missing column"):
        validate_test_routes(good.drop("step"), idx, max_len=10)


def test_estimates_for_unknown_nodes_are_rejected():
    idx = grid_graph(4)
    ok = pl.DataFrame({"node_id": np.arange(16), "bsd": np.zeros(16, np.uint8)})
    est = estimates_from_frame(ok, idx)
    assert (est == 0).all()
    bad = pl.DataFrame({"node_id": [0, 1, 77], "bsd": [0, 1, 2]})
    with pytest.raises(InputError, match="not in the graph"):
        estimates_from_frame(bad, idx)
    with pytest.raises(InputError, match="outside 0..15"):
        estimates_from_frame(pl.DataFrame({"node_id": [0], "bsd": [16]}), idx)
    partial = estimates_from_frame(pl.DataFrame({"node_id": [0, 1], "bsd": [3, 4]}), idx)
    routes = draw_test_routes(idx, 2, 5, seed=0)
    with pytest.raises(InputError, match="no estimate"):
        estimates_for_routes(partial, routes)


def _setting(idx, routes, q, seed=0):
    true = np.where(routes.nodes >= 0, idx.bsd[np.clip(routes.nodes, 0, None)], 0)
    cfg = LocaliseConfig(q=q)
    return simulated_settings(true.astype(np.uint8), cfg, False,
                              flip_uniforms(routes.nodes.shape, seed))[0]


@pytest.mark.parametrize("criterion", ["paper", "confident:2"])
def test_batch_evaluation_equals_the_online_localiser(criterion):
    idx = grid_graph(5, seed=2)
    fn = brute_search(idx, 10)
    routes = draw_test_routes(idx, 12, 10, seed=5)
    turns = route_turns(idx, routes)
    setting = _setting(idx, routes, 0.8, seed=1)
    crits = [Criterion.parse(criterion), Criterion.parse("untied")]
    n_localised = 0
    for method in ("turns", "bsd", "bsd+turns"):
        res = evaluate_routes(idx, fn, routes, [setting], [method], crits, k=5,
                              show_progress=False)
        run = res.runs[0]
        for i in range(routes.n):
            loc = Localiser(fn, idx, method=method, max_len=10,
                            config=LocaliseConfig(q=0.8, k=5, criterion=criterion))
            steps = loc.run(setting.est[i].tolist(), turns[i].tolist())
            f = run.first[criterion][i]
            n_localised += f > 0
            assert (steps[-1].localised_at or 0) == f
            for s in steps:
                j = s.step - 1
                if s.phase == "bootstrap":
                    assert s.hamming == run.steps["h1"][i, j]
                    assert s.node_id == run.steps["end_node"][i, j]
                else:
                    assert s.node_id == run.track_node[i, j]
    assert n_localised >= 5


def _row_keys(bsd: np.ndarray, turns: np.ndarray) -> np.ndarray:
    """One opaque, sortable key per row of (descriptors, turns)."""
    k = np.ascontiguousarray(np.concatenate([bsd.astype(np.int64), turns.astype(np.int64)], 1))
    return k.view(np.dtype((np.void, k.shape[1] * 8))).ravel()


def unique_flags(idx, fn, routes, turns) -> np.ndarray:
    """(N, W) whether no other route of that length has the prefix's descriptor and turn
    pattern, by brute force over all routes (every prefix is itself one of them)."""
    out = np.zeros(routes.nodes.shape, bool)
    for n in range(1, routes.width + 1):
        t = fn.by_len[n]
        have, count = np.unique(_row_keys(t["bsd"], t["turns"]), return_counts=True)
        q = _row_keys(idx.bsd[routes.nodes[:, :n]], turns[:, :n - 1])
        pos = np.searchsorted(have, q)
        assert (pos < len(have)).all() and (have[pos] == q).all()
        out[:, n - 1] = count[pos] == 1
    return out


def stable_from(unique: np.ndarray) -> np.ndarray:
    """First length from which a route stays unique up to the end (0 if not unique at W)."""
    w = unique.shape[1]
    out = np.zeros(unique.shape[0], int)
    for i, row in enumerate(unique):
        if row[-1]:
            j = w - 1
            while j > 0 and row[j - 1]:
                j -= 1
            out[i] = j + 1
    return out


def test_exact_bsds_localise_every_unique_route_on_the_grid():
    idx = grid_graph(5, seed=6)
    m = 12
    fn = brute_search(idx, m)
    routes = draw_test_routes(idx, 60, m, seed=9)
    turns = route_turns(idx, routes)
    setting = _setting(idx, routes, 1.0)
    assert np.array_equal(setting.est, idx.bsd[routes.nodes])
    crits = [Criterion.parse("untied"), Criterion.parse("paper")]
    res = evaluate_routes(idx, fn, routes, [setting], ["bsd+turns"], crits, k=5,
                          show_progress=False)
    run = res.runs[0]
    uniq = unique_flags(idx, fn, routes, turns)
    assert (run.steps["h1"] == 0).all()
    # unique at length n: the best route of length n is the true one
    assert run.steps["top1_end"][uniq].all() and run.steps["top1_last5"][uniq].all()
    n0 = stable_from(uniq)
    stable = (n0 > 0) & (n0 <= m - 5)
    assert stable.sum() >= 10
    # untied: every route unique from n0 <= m-5 on is localised correctly by n0+5, and
    # with exact BSDs no localisation is ever wrong
    f, ok = run.first["untied"], run.correct["untied"]
    assert ok[stable].all()
    assert (f[stable] <= n0[stable] + 5).all()
    assert not ((f > 0) & ~ok).any()
    summ = summarise_result(res, idx)["results"][0]["criteria"]
    assert summ["untied"]["false"] == 0.0
    # the paper's rule accepts every step untied accepts, so it never fires later
    fp = run.first["paper"]
    assert ((fp > 0) & (fp <= f))[f > 0].all()


# --------------------------------------------------------------------------------------------
# on a small real warehouse (London clip, car roads, M = 40)
# --------------------------------------------------------------------------------------------
def _unique_on_warehouse(version, index, routes, turns) -> np.ndarray:
    """(N, W): no other route of length n in the warehouse has the prefix's descriptor and
    turn pattern (counted over the route arrays, independent of the localiser)."""
    from bsdpipe.search import load_length, pack_descriptors, pack_turns, routes_stage

    stage = routes_stage(version)
    true = index.bsd[routes.nodes]
    out = np.zeros(routes.nodes.shape, bool)
    for n in range(1, routes.width + 1):
        arr = load_length(stage, n)
        qw = pack_descriptors(true[:, :n])
        tps = pack_turns(turns[:, :n - 1])
        for i in range(routes.n):
            lo = np.searchsorted(arr.tp_sorted, tps[i], "left")
            hi = np.searchsorted(arr.tp_sorted, tps[i], "right")
            rows = arr.tp_perm[lo:hi]
            same = np.ones(rows.size, bool)
            for j, w in enumerate(arr.words):
                same &= w[rows] == qw[i, j]
            out[i, n - 1] = same.sum() == 1
    return out


def test_q1_localises_unique_routes_on_real_london(london_small):
    from bsdpipe.evaluate.run import prepare, run_inputs

    cfg = LocaliseConfig(q=1.0, n_routes=40, seed=11, methods=("bsd+turns",), criterion="untied")
    inputs = prepare(london_small, cfg, criteria=("untied", "paper"))
    res = run_inputs(inputs, show_progress=False)
    run = res.runs[0]
    routes, idx = inputs.routes, inputs.index
    turns = route_turns(idx, routes)
    uniq = _unique_on_warehouse(london_small, idx, routes, turns)
    assert (run.steps["h1"] == 0).all()
    # unique at n: the best route of length n is the true route (the true last 5 nodes)
    assert run.steps["top1_last5"][uniq].all()
    n0 = stable_from(uniq)
    stable = (n0 > 0) & (n0 <= 35)
    assert stable.sum() >= 10, "most routes of 40 nodes are unique in a real city"
    assert uniq[:, -1].sum() >= stable.sum()
    f, ok = run.first["untied"], run.correct["untied"]
    # every route unique from n0 <= 35 on is correctly localised by n0 + 5; none is wrong
    assert ok[stable].all() and (f[stable] <= n0[stable] + 5).all()
    assert not ((f > 0) & ~ok).any()


def test_online_localiser_equals_batch_on_real_london(london_small):
    from bsdpipe.evaluate.run import prepare, run_inputs

    cfg = LocaliseConfig(n_routes=6, seed=2, methods=("bsd+turns", "turns"))
    inputs = prepare(london_small, cfg, criteria=("paper",))
    res = run_inputs(inputs, show_progress=False)
    turns = route_turns(inputs.index, inputs.routes)
    for run in res.runs:
        for i in range(inputs.routes.n):
            loc = Localiser(london_small, index=inputs.index, method=run.method, config=cfg)
            steps = loc.run(inputs.main_setting.est[i].tolist(), turns[i].tolist())
            assert (steps[-1].localised_at or 0) == run.first["paper"][i]
            for s in steps:
                node = (run.steps["end_node"] if s.phase == "bootstrap" else run.track_node)
                assert s.node_id == node[i, s.step - 1]


def test_engines_give_identical_evaluations(london_small):
    from bsdpipe.evaluate.metrics import results_frame
    from bsdpipe.evaluate.run import prepare, run_inputs

    out = []
    for engine in ("numpy", "duckdb"):
        cfg = LocaliseConfig(n_routes=8, seed=4, methods=("bsd", "bsd+turns"), engine=engine,
                             route_len=25)
        inputs = prepare(london_small, cfg, criteria=("paper", "untied"))
        out.append(results_frame(run_inputs(inputs, show_progress=False), inputs.index))
    assert out[0].height == 2 * 8 * 25
    assert out[0].equals(out[1])


def test_evaluate_cli_writes_the_run(london_small, tmp_path):

    from bsdpipe.cli import main

    root = london_small.path.parent.parent
    rc = main(["evaluate", "--warehouse", str(root), "--city", "london-small", "--routes", "12",
               "--route-len", "20", "--seed", "5", "--run", "cli-test", "--json"])
    assert rc == 0
    d = Artifacts.of(london_small).path("eval", "cli-test")
    for f in ("results.parquet", "localisation.parquet", "test_routes.parquet", "report.md",
              "localisation_vs_length.png", "hamming_histograms.png", "map_steps.png"):
        assert (d / f).is_file(), f
    res = pl.read_parquet(d / "results.parquet")
    assert res.height == 3 * 12 * 20
    assert set(res["method"].unique()) == {"turns", "bsd", "bsd+turns"}
    assert "OpenStreetMap" in (d / "report.md").read_text()
    # the user can feed the drawn routes back in, and gets the same localisation
    rc = main(["evaluate", "--warehouse", str(root), "--city", "london-small", "--test-routes",
               str(d / "test_routes.parquet"), "--seed", "5", "--run", "cli-test-2",
               "--no-figures"])
    assert rc == 0
    a = pl.read_parquet(d / "localisation.parquet")
    b = pl.read_parquet(Artifacts.of(london_small).path("eval", "cli-test-2") / "localisation.parquet")
    assert a.equals(b)
    # bad inputs: one clear error, exit 2, nothing written
    assert main(["evaluate", "--warehouse", str(root), "--city", "london-small", "--q", "1.5",
                 "--run", "bad"]) == 2
    assert main(["evaluate", "--warehouse", str(root), "--city", "london-small",
                 "--estimates", "nope", "--run", "bad"]) == 2
    bad = tmp_path / "bad.csv"
    bad.write_text("route_id,step,node_id\n0,0,0\n0,1,0\n")
    assert main(["evaluate", "--warehouse", str(root), "--city", "london-small",
                 "--test-routes", str(bad), "--run", "bad"]) == 2
    assert not Artifacts.of(london_small).exists("eval", "bad")


def test_localise_cli_prints_steps(london_small, capsys):
    import json

    from bsdpipe.cli import main

    root = london_small.path.parent.parent
    rc = main(["localise", "--warehouse", str(root), "--city", "london-small",
               "--bsd", "0000,0101,0000,1000", "--turns", "010", "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert [s["step"] for s in out["steps"]] == [1, 2, 3, 4]
    assert all(s["query_len"] == s["step"] for s in out["steps"])
    rc = main(["localise", "--warehouse", str(root), "--city", "london-small",
               "--bsd", "0000,0101", "--turns", "01"])
    assert rc == 2
    capsys.readouterr()
    # bsd+turns without --turns is an error (it used to assume "no turns" silently)
    rc = main(["localise", "--warehouse", str(root), "--city", "london-small",
               "--bsd", "0000,0101,0000"])
    assert rc == 2 and "needs the turn pattern (--turns" in capsys.readouterr().err
    assert main(["localise", "--warehouse", str(root), "--city", "london-small",
                 "--bsd", "0000,0101,0000", "--method", "bsd"]) == 0


def test_evaluate_flow_matches_the_library(london_small, prefect_api):
    """The Prefect flow (thin: tasks call bsdpipe.evaluate) writes the same localisation
    table as the library call with the same settings."""
    import os
    import sys

    from conftest import REPO

    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    sys.path.insert(0, str(REPO))
    from bsdpipe.evaluate.run import evaluate_city
    from flows.evaluate import evaluate_flow

    cfg = {"n_routes": 6, "route_len": 15, "seed": 8}
    root = str(london_small.path.parent.parent)
    out = evaluate_flow("london-small", root, cfg, run_name="flow-test", figures=False)
    lib = evaluate_city(london_small, LocaliseConfig(**cfg), run="lib-test", figures=False,
                        show_progress=False)
    a = pl.read_parquet(f"{out['path']}/localisation.parquet")
    b = pl.read_parquet(f"{lib['path']}/localisation.parquet")
    assert a.height == 3 * 6 * len(lib["criteria"]) and a.equals(b)
