"""The pretrained backbone and the multi-task heads: the wheel's weights, calibration
arithmetic on cases whose answer is known, and a short train -> classify -> locate run on
small clips of real London."""

from __future__ import annotations

import json

import numpy as np
import polars as pl
import pytest

from bsdpipe.core.errors import ConfigError, InputError
from bsdpipe.core.vision_config import CropConfig, TrainConfig, render_preset
from bsdpipe.store.artifacts import Artifacts
from bsdpipe.vision import backbone as bb
from bsdpipe.vision import multitask as mt

# one worker compiles the render kernels (conftest: groups under xdist)
pytestmark = pytest.mark.xdist_group("kernels-vision")

torch = pytest.importorskip("torch")


def test_backbone_weights_come_from_the_wheel_and_split_anywhere():
    prov = bb.provenance()
    assert prov["package"] == bb.WHEEL and prov["sha256"] == bb.WEIGHTS_SHA256
    assert prov["licence"] == "Apache-2.0" and prov["bytes"] > 10_000_000
    net = bb.load_backbone()
    torch.manual_seed(0)
    x = torch.randn(2, 3, 64, 64)
    with torch.inference_mode():
        full = net.features(x)
        for k in (0, 5, 11, 16):
            h = net.trunk(x, k)
            assert h.shape[1] == bb.block_channels(k)
            assert h.shape[-1] == 64 // bb.block_stride(k)
            assert torch.allclose(net.tail(h, k), full, atol=1e-5)
    assert full.shape == (2, bb.FEATURES, 2, 2)
    # ImageNet weights, not a fresh init: the stem's batch-norm statistics are the trained ones
    assert not torch.allclose(net._bn0.running_var, torch.ones(32))


def test_a_backbone_file_with_another_hash_is_refused(monkeypatch):
    monkeypatch.setattr(bb, "WEIGHTS_SHA256", "0" * 64)
    with pytest.raises(InputError, match="SHA-256"):
        bb.load_backbone()


def test_fit_temperature_recovers_the_temperature_that_made_the_labels():
    rng = np.random.default_rng(3)
    z = rng.normal(0, 4, 40_000)
    for t0 in (0.5, 2.0, 6.0):
        y = rng.random(z.size) < 1 / (1 + np.exp(-z / t0))
        t = mt.fit_temperature(z, y, multi=False)
        assert abs(t / t0 - 1) < 0.06, (t, t0)
    # multi-class: softmax(z / T0) labels
    zm = rng.normal(0, 3, (30_000, 4))
    p = mt.softmax(zm / 1.5)
    ym = (p.cumsum(1) < rng.random((len(p), 1))).sum(1)
    assert abs(mt.fit_temperature(zm, ym, multi=True) / 1.5 - 1) < 0.06


def test_ece_and_balanced_accuracy_on_hand_made_cases():
    # confident and always right: ECE 0; p = 0.8 and right 80 % of the time: ECE 0
    assert mt.expected_calibration_error(np.array([1.0, 0.0, 1.0]), np.array([1, 0, 1])) == 0
    y = np.array([1] * 8 + [0] * 2)
    assert mt.expected_calibration_error(np.full(10, 0.8), y) == pytest.approx(0.0, abs=1e-12)
    # p = 0.9 and right half of the time: ECE 0.4
    assert mt.expected_calibration_error(np.full(4, 0.9), np.array([1, 0, 1, 0])) == \
        pytest.approx(0.4)
    # always "0" on 9 negatives and 1 positive: accuracy 0.9, balanced 0.5
    assert mt.balanced_accuracy(np.r_[np.zeros(9), 1], np.zeros(10)) == 0.5


def test_class_balanced_weights_give_each_class_half():
    y = np.array([[1, 0], [0, 0], [0, 0], [0, 1]])
    w = mt.binary_weights(y)
    for c in range(2):
        assert w[y[:, c] == 1, c].sum() == pytest.approx(w[y[:, c] == 0, c].sum())


# ---------------------------------------------------------------------------------------
# train -> classify -> locate on three small clips of real London
# ---------------------------------------------------------------------------------------

def _clip_city(root, name, bbox):
    from test_vision import _real_city

    return _real_city(root, name, bbox)


@pytest.fixture(scope="module")
def clips(tmp_path_factory):
    from bsdpipe.vision import panorama as P
    from bsdpipe.vision.render import render_stage

    root = tmp_path_factory.mktemp("eyes") / "wh"
    boxes = {"lon-a": (-0.1040, 51.5170, -0.1000, 51.5195),
             "lon-b": (-0.1000, 51.5170, -0.0960, 51.5195),
             "lon-c": (-0.0960, 51.5170, -0.0920, 51.5195)}
    cfg = render_preset("default", width=256, height=128)
    versions = {}
    for name, bbox in boxes.items():
        v = _clip_city(root, name, bbox)
        info = render_stage(v, cfg, name="t", n=24)
        P.ingest_panoramas(v, info["folder"], crop=CropConfig(size=64), set_name="t")
        versions[name] = v
    return root, versions


@pytest.fixture(scope="module")
def trained(clips):
    from bsdpipe.vision.eyes import train_eyes

    root, versions = clips
    cfg = TrainConfig(arch="effnet-lite0", input_size=64, epochs=2, batch_size=8, threads=1,
                      finetune_blocks=1, hidden=32, layers=("tree", "open"),
                      junction_bands=(20.0, 30.0, 45.0), flip_train=True, flip_test=False,
                      gap_rays=True, pool_grid=(2, 1))
    out = train_eyes(root, ["lon-a"], "lon-b", "lon-c", set_name="t", cfg=cfg, name="eyes")
    return out, cfg


def test_train_calibrate_classify_and_locate(clips, trained, capsys):
    from bsdpipe.cli import main
    from bsdpipe.vision.eyes import MODEL_FILE, EyesClassifier, train_eyes
    from bsdpipe.vision.locate import ViewClassifier

    root, versions = clips
    out, cfg = trained
    folder = Artifacts.of(versions["lon-c"]).path("models", "eyes")
    assert (folder / MODEL_FILE).is_file() and out["model_bytes"] > 0
    assert (folder / "reliability.png").stat().st_size > 10_000
    assert out["train_captures"] == 24 and len(out["loss_history"]) == 2
    assert set(out["test"]) >= {"F", "B", "L", "R", "junc", "gap", "tree", "open"}
    assert out["test"]["junc"]["n"] == 48 and out["test"]["gap"]["n"] == 48
    assert all(t > 0 for t in out["temperatures"].values())
    assert out["backbone"]["sha256"] == bb.WEIGHTS_SHA256
    with pytest.raises(InputError, match="must all differ"):
        train_eyes(root, ["lon-a"], "lon-a", "lon-c", set_name="t", cfg=cfg)
    # the frozen trunk's activations are kept per set, and a retraining reads them back
    from bsdpipe.vision.eyes import cached_activations

    names = [n for n in Artifacts.of(versions["lon-a"]).names("derived")
             if n.startswith("trunk-") and "-flip-" not in n]
    assert len(names) == 1
    acts, nodes, _ = cached_activations(versions["lon-a"], "t", 64, 15, bb.load_backbone())
    assert acts.shape[0] == 4 * len(nodes) == 96 and acts.dtype == np.float16
    # the saved model reproduces the training run's test logits
    eyes = EyesClassifier(folder)
    assert eyes.spec.layers == ("tree", "open")
    # the junction-distance head is trained and saved, and not part of what is classified
    assert eyes.spec.junction_bands == (20.0, 30.0, 45.0)
    assert tuple(eyes.heads.jband.weight.shape) == (3, 32)
    # so is the gap-ray head: 19 rays and 18 neighbouring pairs per side crop
    assert eyes.spec.gap_rays == 19 and tuple(eyes.heads.gray.weight.shape) == (37, 32)
    # the crop features pooled to their mean and a 2-row x 1-column grid
    assert eyes.spec.pool_grid == (2, 1) and eyes.heads.embed[0].in_features == 1280 * 3
    z = eyes.logits(np.zeros((1, 4, 64, 64, 3), np.uint8))
    assert "jband" not in z and "gray" not in z and z["bsd"].shape == (1, 4)
    # the fused inference path decides as the training code's path, on the real crops
    from bsdpipe.vision.eyes import capture_crops

    x, _, _ = capture_crops(versions["lon-c"], "t", 64)
    ref, got = (eyes.calibrated(z) for z in (eyes.logits_reference(x), eyes.logits(x)))
    for k in ("bsd", "open"):
        assert np.abs(ref[k] - got[k]).max() < 1e-3
        assert np.array_equal(ref[k] >= 0.5, got[k] >= 0.5)
    assert np.array_equal(ref["tree"].argmax(1), got["tree"].argmax(1))
    # bfloat16 autocast: float32 logits near the float32 pass's; an unknown precision is
    # refused before any work
    zr = eyes.logits(x)
    eyes.precision = "bf16"
    zb = eyes.logits(x)
    eyes.precision = "fp32"
    for k in zr:
        assert zb[k].dtype == np.float32 and zb[k].shape == zr[k].shape
        assert np.abs(zb[k] - zr[k]).mean() < 0.1 * (np.abs(zr[k]).mean() + 0.1)
        assert np.corrcoef(zb[k].ravel(), zr[k].ravel())[0, 1] > 0.98
    from bsdpipe.core.errors import ConfigError

    with pytest.raises(ConfigError, match="precision 'int8'"):
        EyesClassifier(folder, precision="int8")
    # the precision bench: its fp32 accuracy is the training run's own test accuracy
    prec = _bench("eyes_precision").one_model(str(folder), str(root), "lon-c:t", 1)
    assert prec["decisions"] == 4 * 24 and 0 <= prec["decisions_differing"] <= 96
    for t in ("junc", "gap"):
        assert prec["fp32"][t] == pytest.approx(out["test"][t]["balanced_accuracy"], abs=1e-3)
    # flip test-time averaging: the mean of the crops' and their mirror images' logits
    from bsdpipe.vision.eyes import mirrored

    assert eyes.flip_test is False  # from the model's meta
    plain, flip = eyes.logits(x[:3]), eyes.logits(mirrored(x[:3]))
    eyes.flip_test = True
    avg = eyes.logits(x[:3])
    eyes.flip_test = False
    for k in plain:
        assert np.allclose(avg[k], 0.5 * (plain[k] + flip[k]), atol=1e-6)
    assert out["epoch_kept"] == 2 and len(out["val_score_history"]) == 2
    # classify through the CLI: the estimates carry the layer heads' columns
    rc = main(["classify", "--warehouse", str(root), "--city", "lon-c", "--model", "eyes",
               "--set", "t", "--json"])
    assert rc == 0
    est = json.loads(capsys.readouterr().out)
    rc = main(["classify", "--warehouse", str(root), "--city", "lon-c", "--model", "eyes",
               "--set", "t", "--precision", "bf16", "--name", "eyes-bf16", "--json"])
    assert rc == 0
    est16 = json.loads(capsys.readouterr().out)
    b16 = pl.read_parquet(est16["path"]).sort("node_id")
    b32 = pl.read_parquet(est["path"]).sort("node_id")
    assert b16["node_id"].to_list() == b32["node_id"].to_list()
    assert (b16["p_front"] - b32["p_front"]).abs().max() < 0.1
    df = pl.read_parquet(est["path"])
    assert {"tree", "tree_p", "open", "open_p_left", "open_p_right"} <= set(df.columns)
    d = df.filter(pl.col("source") == "direct")
    bits = ((d["p_front"] >= 0.5).cast(pl.UInt8) * 8 + (d["p_back"] >= 0.5).cast(pl.UInt8) * 4
            + (d["p_left"] >= 0.5).cast(pl.UInt8) * 2 + (d["p_right"] >= 0.5).cast(pl.UInt8))
    assert (bits == d["bsd"]).all()
    r = df.filter(pl.col("source") == "reversed")
    assert r.height > 0 and r["open"].max() <= 3
    # locate's classifier takes the same model folder
    vc = ViewClassifier(folder)
    crops = np.random.default_rng(0).integers(0, 255, (2, 4, 80, 80, 3), dtype=np.uint8)
    p = vc.probs_batch(crops, np.array([[True] * 4, [True, False, True, False]]))
    assert p.shape == (2, 4) and np.all((p > 0) & (p < 1))
    assert p[1, 1] == 0.5 and p[1, 3] == 0.5
    # one capture's numbers do not depend on the batch it came in
    assert np.array_equal(vc.probs_batch(crops[:1], np.ones((1, 4), bool)), p[:1])


def test_cli_train_effnet_needs_a_validation_city(clips, capsys):
    from bsdpipe.cli import main

    root, _ = clips
    rc = main(["train", "--warehouse", str(root), "--train-cities", "lon-a", "--test-city",
               "lon-c", "--set", "t", "--arch", "effnet-lite0"])
    assert rc != 0
    assert "--val-city" in capsys.readouterr().err


def test_estimated_routes_feed_the_city_scale_driver(clips, trained, capsys):
    from bsdpipe.cli import main
    from bsdpipe.evaluate import experiment as X

    root, versions = clips
    rc = main(["estimate-routes", "--warehouse", str(root), "--city", "lon-c", "--model",
               "eyes", "--routes", "3", "--tuning-routes", "4", "--length", "12", "--seed", "5",
               "--size", "256", "--name", "re", "--json"])
    assert rc == 0
    info = json.loads(capsys.readouterr().out)
    assert info["captures"] == (3 + 4) * 12 and set(info["bit_accuracy"]) == set("FBLR")
    df = pl.read_parquet(info["path"])
    assert df.height == 84 and {"tree", "open", "p_front"} <= set(df.columns)
    over = {"world.observations": "estimated", "world.estimates": "re", "routes.count": 3,
            "routes.length": 12, "routes.seed": 5, "routes.tuning_count": 4,
            "routes.tuning_seed": 1005, "methods": "bsd+tree+open+heading",
            "information": False, "paper_baseline": False, "run": "est"}
    exp = X.resolve("cityscale", None, over)
    res = X.run(versions["lon-c"], exp, show_progress=False, figures=False)
    assert res["observations"].startswith("estimated")
    m = res["measured_accuracy"]
    assert 0 <= m["q_junction"] <= 1 and set(m["q_layers"]) == {"tree", "open"}
    assert "bsd+tree+open+heading" in res["configs"]
    # the emission temperature is chosen on the tuning routes by the stated rank
    fit = res["configs"]["bsd+tree+open+heading"]["temperature"]
    tried = {r["temperature"]: r for r in fit["tries"]}
    assert {1.0, 1.4, 2.0, 2.8, 4.0} <= set(tried) and fit["temperature"] in tried
    rank = {t: (r["qualified"], r["correct_area"]) for t, r in tried.items()}
    assert rank[fit["temperature"]] == max(rank.values())
    assert res["configs"]["bsd+tree+open+heading"]["emission_temperature"] == fit["temperature"]
    # errors as chains along the route: BSD and every layer, counted on the tuning routes'
    # consecutive captures alone (4 routes x 11 pairs; the test routes would give 3 x 11)
    ch = X.run(versions["lon-c"], X.resolve("cityscale", None, {
        **over, "assumptions.error_model": "chain", "assumptions.temperatures": [1.0],
        "run": "est-chain"}), show_progress=False, figures=False)
    chains = ch["error_model"]["chains"]
    assert ch["error_model"]["kind"] == "chain" and set(chains) == {"bsd", "tree", "open"}
    assert {c["counts"]["pairs"] for c in chains.values()} == {4 * 11}
    assert "bsd+tree+open+heading" in ch["configs"]
    # the BSD from its probabilities (recalibrated on the tuning routes), the layers chained,
    # as one of two candidate error models: each method's chosen on the tuning routes
    sc = X.run(versions["lon-c"], X.resolve("cityscale", None, {
        **over, "assumptions.error_models": ["soft-chain", "confusion"],
        "assumptions.temperatures": [2.0], "run": "est-soft"}), show_progress=False,
        figures=False)
    # one temperature given: the filters run at it, no search
    cfg = sc["configs"]["bsd+tree+open+heading"]
    assert cfg["emission_temperature"] == 2.0 and "temperature" not in cfg
    pick = cfg["error_model"]
    assert set(pick["tried"]) == {"soft-chain", "confusion"}
    rank = {k: (r["qualified"], r["correct_area"]) for k, r in pick["tried"].items()}
    assert rank[pick["chosen"]] == max(rank.values())
    assert pick["chosen"] == "soft-chain" or rank["confusion"] > rank["soft-chain"]
    assert [c["kind"] for c in sc["error_model"]["candidates"]] == ["soft-chain", "confusion"]
    em = sc["error_model"]["candidates"][0]
    assert em["kind"] == "soft-chain" and set(em["chains"]) == {"tree", "open"}
    assert em["platt"]["fitted_on"] == "48 tuning-route captures"
    assert all(0 < b < 1 for b in em["platt"]["base_rate"])
    # the same probabilities against the map's graded BSDs, fitted on the tuning captures;
    # the layers with a confidence column scored per confidence bin (2 of equal count)
    gr = X.run(versions["lon-c"], X.resolve("cityscale", None, {
        **over, "assumptions.error_model": "graded-chain", "assumptions.temperatures": [2.0],
        "assumptions.confidence_bins": 2, "run": "est-graded"}), show_progress=False,
        figures=False)
    em = gr["error_model"]
    assert em["kind"] == "graded-chain" and set(em["chains"]) == {"tree", "open"}
    assert list(gr["confidence_bins"]["edges"]) == ["tree"]  # open has no confidence column
    assert em["chains"]["tree"]["bins"] == 2 and "bins" not in em["chains"]["open"]
    assert em["graded"]["source"] == "48 tuning-route captures"
    assert sum(em["graded"]["counts"]["junction"]["per_grade"]) == 2 * 48
    assert "bsd+tree+open+heading" in gr["configs"]
    with pytest.raises(ConfigError, match="needs world.observations"):
        X.run(versions["lon-c"], X.resolve("cityscale", None, {
            "methods": "bsd+heading", "routes.count": 3, "routes.length": 12,
            "routes.tuning_count": 4, "assumptions.error_model": "graded",
            "paper_baseline": False, "run": "sim-graded"}), show_progress=False,
            figures=False)
    with pytest.raises(ConfigError, match="error_model"):
        X.resolve("cityscale", None, {**over, "assumptions.error_model": "markov"})
    with pytest.raises(ConfigError, match="error_models"):
        X.resolve("cityscale", None, {**over, "assumptions.error_models": ["chain", "markov"]})
    with pytest.raises(ConfigError, match="confidence_bins"):
        X.resolve("cityscale", None, {**over, "world.observations": "simulated",
                                      "world.estimates": [], "assumptions.confidence_bins": 4})
    # estimates made for other routes are refused, naming the artifact
    bad = X.resolve("cityscale", None, {**over, "routes.seed": 6, "run": "est2"})
    with pytest.raises(InputError, match="route estimates 're'"):
        X.run(versions["lon-c"], bad, show_progress=False, figures=False)
    # a layer the model did not learn
    bad = X.resolve("cityscale", None, {**over, "methods": "bsd+shop+heading", "run": "est3"})
    with pytest.raises(InputError, match="shop"):
        X.run(versions["lon-c"], bad, show_progress=False, figures=False)


def test_a_frozen_backbone_trains_the_heads_only(clips):
    from bsdpipe.vision.eyes import cached_activations, spec_of
    from bsdpipe.vision.multitask import Targets, train_heads

    root, versions = clips
    cfg = TrainConfig(arch="effnet-lite0", input_size=64, epochs=1, batch_size=8,
                      finetune_blocks=0, hidden=16, junction_bands=(), gap_rays=False)
    spec = spec_of(cfg)
    assert spec.start == 14 and spec.n_trainable == 0  # shares the two-block cache
    net = bb.load_backbone()
    acts, nodes, _ = cached_activations(versions["lon-a"], "t", 64, spec.start, net)
    y = Targets(np.random.default_rng(0).integers(0, 2, (len(nodes), 4)))
    with pytest.raises(ValueError, match="gap-ray head"):
        train_heads(acts, y, spec_of(TrainConfig(arch="effnet-lite0", finetune_blocks=0,
                                                 junction_bands=())), net,
                    epochs=1, batch_captures=8, lr=1e-2, weight_decay=0.0, seed=0)
    model, hist, _ = train_heads(acts, y, spec, net, epochs=1, batch_captures=8, lr=1e-2,
                                 weight_decay=0.0, seed=0)
    assert np.isfinite(hist).all()
    sd, ref = model.state_dict(), net.state_dict()
    for k in ("_conv_head.weight", "_bn1.running_mean", "_blocks.0._project_conv.weight"):
        rk = k if not k.startswith("_blocks.0") else "_blocks.14._project_conv.weight"
        assert torch.equal(sd[f"tail.{k}"], ref[rk]), k
    assert not torch.equal(sd["junc.weight"], torch.zeros_like(sd["junc.weight"]))
    # the mirrored crops' activations: computed (not mirrored activations), same captures in
    # the same order, cached apart from the unmirrored ones
    from bsdpipe.vision.eyes import capture_crops, mirrored

    flip, nodes_f, _ = cached_activations(versions["lon-a"], "t", 64, spec.start, net, flip=True)
    assert np.array_equal(nodes_f, nodes) and flip.shape == acts.shape
    x, _, _ = capture_crops(versions["lon-a"], "t", 64)
    want = mt.trunk_activations(net, mirrored(x).reshape(-1, 64, 64, 3), spec.start)
    assert np.array_equal(flip, want) and not np.array_equal(flip, acts)
    names = Artifacts.of(versions["lon-a"]).names("derived")
    assert sum(n.startswith("trunk-t-flip-") for n in names) == 1
    assert np.array_equal(cached_activations(versions["lon-a"], "t", 64, spec.start, net)[0],
                          acts)  # the unmirrored cache is untouched
    # a step's mirror draws touch neither the labels nor the batches: mirrored activations
    # equal to the crops' own train the very same weights
    same, _, _ = train_heads(acts, y, spec, net, epochs=1, batch_captures=8, lr=1e-2,
                             weight_decay=0.0, seed=0, acts_flip=acts)
    assert all(torch.equal(v, same.state_dict()[k]) for k, v in sd.items())
    z = mt.predict_logits(model, acts)
    assert all(np.array_equal(v, mt.predict_logits(model, acts, acts_flip=acts)[k])
               for k, v in z.items())
    # epoch scores are recorded; keep_best returns the best epoch's weights
    import copy

    seen: list = []

    def score(m) -> float:
        seen.append(copy.deepcopy(m.state_dict()))
        return -float(len(seen))  # the first epoch scores best

    best, _, sc = train_heads(acts, y, spec, net, epochs=2, batch_captures=8, lr=1e-2,
                              weight_decay=0.0, seed=0, acts_flip=flip, score=score,
                              keep_best=True)
    assert sc == [-1.0, -2.0]
    assert all(torch.equal(v, seen[0][k]) for k, v in best.state_dict().items())
    assert not all(torch.equal(v, seen[1][k]) for k, v in best.state_dict().items())


def test_bits_at_chance_on_the_tuning_routes_carry_almost_no_evidence():
    from bsdpipe.evaluate.estimated_routes import calibrate_capped

    rng = np.random.default_rng(0)
    t = rng.integers(0, 16, 4000)
    e = t.copy()
    e ^= 0b1100  # junction bits always wrong, gap bits always right
    m = calibrate_capped(t, e, "test")
    assert m.junction.p_fp + m.junction.p_fn == pytest.approx(0.999)
    assert m.counts["junction"]["at_chance"] and not m.counts["gap"]["at_chance"]
    assert m.gap.p_fp < 0.01 and m.gap.p_fn < 0.01


def test_gap_ray_targets_reproduce_the_gap_bits_and_mirror(clips):
    from bsdpipe.store.graph_io import load_graph_arrays
    from bsdpipe.vision.eyes import capture_gap_rays
    from bsdpipe.vision.multitask import mirror_rays

    _, versions = clips
    v = versions["lon-a"]
    bsd = load_graph_arrays(v).bsd.astype(np.int64)
    nodes = np.arange(0, len(bsd), 3)
    lr = np.stack([(bsd[nodes] >> 1) & 1, bsd[nodes] & 1], 1).astype(bool)
    g = capture_gap_rays(v, nodes, 19, lr)  # checked against the graph's L / R bits inside
    assert g.shape == (len(nodes), 2, 37) and set(np.unique(g).tolist()) <= {0, 1}
    near, split = g[..., :19].astype(bool), g[..., 19:].astype(bool)
    # the label's rule on the targets: a wall within 30 m, and 3 open rays or a split
    run3 = np.lib.stride_tricks.sliding_window_view(~near, 3, axis=2).all(3).any(2)
    assert np.array_equal(near.any(2) & (run3 | split.any(2)), lr)
    assert lr.any() and (~lr).any() and near.any() and (~near).any()
    # a split needs walls on both rays
    assert not (split & ~(near[..., :-1] & near[..., 1:])).any()
    with pytest.raises(InputError, match="disagree with the graph's L / R bits"):
        capture_gap_rays(v, nodes, 19, ~lr)
    with pytest.raises(InputError, match="19 rays a side"):
        capture_gap_rays(v, nodes, 13)
    m = mirror_rays(np.arange(5)[None], 3)
    assert m.tolist() == [[2, 1, 0, 4, 3]]


def test_junction_bands_grade_the_labels_and_are_checked():
    from bsdpipe.core.errors import ConfigError
    from bsdpipe.vision.multitask import HeadSpec, Targets

    y = Targets(np.array([[1, 0, 0, 0], [0, 0, 1, 1]]),
                junction_m=np.array([[25.0, np.inf], [35.0, 50.0]]))
    b = y.bands((20.0, 30.0, 45.0))
    assert b.shape == (2, 2, 3)
    assert b[0, 0].tolist() == [0, 1, 1] and b[0, 1].tolist() == [0, 0, 0]
    assert b[1, 0].tolist() == [0, 0, 1] and b[1, 1].tolist() == [0, 0, 0]
    assert y.take(np.array([1])).junction_m.tolist() == [[35.0, 50.0]]
    with pytest.raises(ConfigError, match="junction_bands"):
        HeadSpec(junction_bands=(30.0, 20.0)).check()
    with pytest.raises(ConfigError, match="pool_grid"):
        HeadSpec(pool_grid=(0, 2)).check()


def test_context_heads_read_every_crop_and_keep_the_symmetries():
    """With ``context`` a crop's junction / gap logit reads the capture's other crops; the
    same function serves both crops of a pair, so a capture seen the other way round
    (F <-> B, L <-> R) swaps the logits of each pair, and a mirrored one (L <-> R) swaps
    the gap logits and keeps the junction logits."""
    spec = mt.HeadSpec(hidden=8, context=True)
    heads = mt.build_heads(spec).eval()
    d = heads.embed[0].in_features
    g = torch.Generator().manual_seed(0)
    pooled = torch.randn(3 * 4, d, generator=g)  # 3 captures, FBLR crops

    def bsd(p):
        with torch.no_grad():
            return heads.from_pooled(p)["bsd"]

    base = bsd(pooled).reshape(3, 4)
    crops = pooled.reshape(3, 4, d)
    reverse = bsd(crops[:, [1, 0, 3, 2]].reshape(-1, d))
    mirror = bsd(crops[:, [0, 1, 3, 2]].reshape(-1, d))
    assert torch.allclose(reverse, base[:, [1, 0, 3, 2]], atol=1e-6)
    assert torch.allclose(mirror, base[:, [0, 1, 3, 2]], atol=1e-6)
    # the front logit moves with the side crops: context is read
    side = crops.clone()
    side[:, 2:] += 1.0
    assert not torch.allclose(bsd(side.reshape(-1, d))[:, 0], base[:, 0])
    # without context a crop's logit depends on its own crop only
    own = mt.build_heads(mt.HeadSpec(hidden=8)).eval()
    with torch.no_grad():
        a = own.from_pooled(pooled)["bsd"]
        b = own.from_pooled(side.reshape(-1, d))["bsd"]
    assert torch.allclose(a[:, :2], b[:, :2]) and not torch.allclose(a[:, 2:], b[:, 2:])
    assert spec.to_meta()["context"] is True


def _bench(name):
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "bench" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(f"bench_{name}", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_calibration_bench_recovers_a_known_scaling_and_a_known_base_rate():
    """Platt scaling finds the (a, b) that made the labels; EM finds a held-out city's base
    rate from probabilities calibrated under another one (classes N(+-1, 1) on the logit)."""
    cal = _bench("eyes_calibration")
    rng = np.random.default_rng(5)
    z = rng.normal(0, 2, 40_000)
    y = (rng.random(z.size) < mt.sigmoid(2.0 * z - 1.0)).astype(np.float64)
    a, b = cal.platt(z, y)
    assert abs(a - 2.0) < 0.08 and abs(b + 1.0) < 0.06, (a, b)
    source, target = 0.3, 0.6
    yt = rng.random(40_000) < target
    zt = np.where(yt, 1.0, -1.0) + rng.normal(0, 1, yt.size)
    p = mt.sigmoid(2.0 * zt + np.log(source / (1 - source)))  # exact posterior at rate 0.3
    moved, rate = cal.em_prior(p, source)
    assert abs(rate - target) < 0.015, rate
    assert abs(moved.mean() - rate) < 1e-6  # the fixed point
    assert mt.expected_calibration_error(moved, yt) < mt.expected_calibration_error(p, yt)
