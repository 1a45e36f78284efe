"""Vision: crop geometry, snapping, ingest rejects, renderer, classifiers.

Synthetic cases with known answers (a hand-made cross junction in UTM 30N) plus one small
real-map render (London, clipped)."""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import polars as pl
import pyproj
import pytest
import shapely

from bsdpipe.core.errors import ConfigError, InputError, SchemaError
from bsdpipe.core.vision_config import (
    CropConfig,
    RenderConfig,
    SnapConfig,
    TrainConfig,
    render_preset,
)
from bsdpipe.store.artifacts import Artifacts
from bsdpipe.store.warehouse import Warehouse
from bsdpipe.vision import panorama as P
from bsdpipe.vision import render as R

# one worker compiles the render kernels (conftest: groups under xdist)
pytestmark = pytest.mark.xdist_group("kernels-vision")

CRS = "EPSG:32630"
E0, N0 = 699000.0, 5710000.0


def synth_city(spacing: float = 10.0):
    """A + junction at (E0, N0): four residential arms of 150 m, eight blocks set back 8 m.

    Locations every ``spacing`` m on both roads (both directions = two nodes each)."""
    to_ll = pyproj.Transformer.from_crs(CRS, "EPSG:4326", always_xy=True)
    arms = [((-150, 0), (0, 0)), ((0, 0), (150, 0)), ((0, 0), (0, 150)), ((0, -150), (0, 0))]
    roads = pl.DataFrame({
        "segment_id": list(range(4)), "highway": ["residential"] * 4,
        "geometry": [shapely.to_wkb(shapely.LineString([(E0 + a[0], N0 + a[1]),
                                                         (E0 + b[0], N0 + b[1])]))
                     for a, b in arms],
    })
    boxes = []
    for sx in (1, -1):
        for sy in (1, -1):
            ys = sorted([sy * 8, sy * 30])
            for x0, x1 in ((8, 40), (50, 140)):
                xs = sorted([sx * x0, sx * x1])
                boxes.append(shapely.box(E0 + xs[0], N0 + ys[0], E0 + xs[1], N0 + ys[1]))
    blds = pl.DataFrame({
        "building_id": list(range(len(boxes))), "height_m": [12.0] * len(boxes),
        "levels": [None] * len(boxes), "geometry": [shapely.to_wkb(g) for g in boxes],
    })
    xs = np.arange(-145, 150, spacing)
    xs = xs[np.abs(xs) > 3]
    lx = np.r_[E0 + xs, np.full(len(xs), E0)]
    ly = np.r_[np.full(len(xs), N0), N0 + xs]
    lon, lat = to_ll.transform(lx, ly)
    n_loc = len(lx)
    locs = pl.DataFrame({"location_id": np.arange(n_loc, dtype=np.int32), "lon": lon, "lat": lat,
                         "x_m": lx, "y_m": ly})
    grid = np.r_[np.full(len(xs), 90.0), np.zeros(len(xs))]
    conv = np.asarray(pyproj.Proj(CRS).get_factors(lon, lat).meridian_convergence)
    true = np.mod(grid + conv, 360.0)
    nodes = pl.DataFrame({
        "node_id": np.arange(2 * n_loc, dtype=np.int32),
        "location_id": np.r_[np.arange(n_loc), np.arange(n_loc)].astype(np.int32),
        "heading_deg": np.r_[true, np.mod(true + 180, 360)],
        "grid_heading_deg": np.r_[grid, np.mod(grid + 180, 360)],
        "bsd": np.zeros(2 * n_loc, np.uint8),
    })
    return (SimpleNamespace(roads=roads, buildings=blds, crs=CRS),
            SimpleNamespace(locations=locs, nodes=nodes))


# ---------------------------------------------------------------------------------------
# crop geometry
# ---------------------------------------------------------------------------------------

def _line_pano(w: int, yaw: float, az_lines: list[float], el_lines: list[float]) -> np.ndarray:
    """Equirectangular image: thin bright lines at given true azimuths and elevations."""
    h = w // 2
    az = yaw + (np.arange(w) + 0.5) / w * 360.0 - 180.0
    el = 90.0 - (np.arange(h) + 0.5) / h * 180.0
    sig = 0.6
    img = np.zeros((h, w), np.float64)
    for a in az_lines:
        d = np.abs((az - a + 180.0) % 360.0 - 180.0)
        img = np.maximum(img, np.exp(-(d / sig) ** 2)[None, :])
    for e in el_lines:
        img = np.maximum(img, np.exp(-((el - e) / sig) ** 2)[:, None])
    return np.repeat((img * 255).round().astype(np.uint8)[..., None], 3, axis=2)


def _peaks(profile: np.ndarray, thr: float = 60.0) -> list[float]:
    """Sub-pixel centroids of runs above thr (pixel-centre coordinates)."""
    above = profile > thr
    out = []
    i = 0
    while i < len(profile):
        if above[i]:
            j = i
            while j < len(profile) and above[j]:
                j += 1
            idx = np.arange(i, j)
            wts = profile[i:j].astype(np.float64)
            out.append(float((idx * wts).sum() / wts.sum()))
            i = j
        else:
            i += 1
    return out


def test_crop_geometry_matches_pinhole_model():
    yaw, heading = 37.3, 101.7  # image centre and travel heading differ
    crop = CropConfig(size=227, hfov_deg=90.0)
    f = crop.focal_px
    # distinct line offsets per view, so a swapped or mirrored view cannot pass
    view_lines = {0: [-30.0, 5.0], 1: [-10.0, 20.0], 2: [15.0], 3: [-40.0, -5.0, 35.0]}
    view_off = {0: 0.0, 1: 180.0, 2: -90.0, 3: 90.0}
    az_lines = [heading + view_off[v] + o for v, offs in view_lines.items() for o in offs]
    el_lines = [12.0, -20.0]
    pano = _line_pano(4096, yaw, az_lines, el_lines)
    crops = P.extract_crops(pano, yaw, heading, crop)
    assert crops.shape == (4, 227, 227, 3) and crops.dtype == np.uint8
    S = crop.size
    for v in range(4):
        c = crops[v, :, :, 0].astype(np.float64)
        # vertical lines: a level pinhole sees a constant-azimuth plane as a vertical line at
        # x = f tan(a - view centre); measure on a row band away from the elevation lines
        prof = c[int(S / 2 - 25):int(S / 2 - 15)].mean(axis=0)
        got = _peaks(prof)
        want = [S / 2 + f * math.tan(math.radians(o)) - 0.5 for o in view_lines[v]]
        assert len(got) == len(want), (v, got, want)
        assert np.allclose(sorted(got), sorted(want), atol=0.6), (v, got, want)
        # elevation lines on the centre column: y = -f tan(e)
        col = c[:, int(S / 2) - 1:int(S / 2) + 1].mean(axis=1)
        got_r = _peaks(col)
        want_r = [S / 2 - f * math.tan(math.radians(e)) - 0.5 for e in el_lines]
        assert np.allclose(sorted(got_r), sorted(want_r), atol=0.6), (v, got_r, want_r)


def test_crop_maps_cached_and_reduced_decode_same_geometry():
    m1 = P.crop_maps(1024, 512, 64, 90.0, 12.0)
    m2 = P.crop_maps(1024, 512, 64, 90.0, 12.0 + 360.0)
    assert m1[0] is m2[0]  # same cache entry
    # a 2048-wide JPEG is decoded at 1/2 scale; crops agree with full-scale crops
    pano = _line_pano(2048, 0.0, [10.0, 50.0, 200.0], [5.0])
    pano = cv2.GaussianBlur(pano, (0, 0), 2.0)
    _ok, buf = cv2.imencode(".jpg", pano, [cv2.IMWRITE_JPEG_QUALITY, 98])
    crop = CropConfig(size=227)  # needs 908 px per 360 deg: 2048 decodes at 1/2
    img, w, h = P.decode_panorama(buf.tobytes(), crop, SnapConfig())
    assert (w, h) == (2048, 1024) and img.shape[1] == 1024
    full = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    a = P.extract_crops(img, 0.0, 10.0, crop).astype(float)
    b = P.extract_crops(full, 0.0, 10.0, crop).astype(float)
    assert np.abs(a - b).mean() < 3.0


# ---------------------------------------------------------------------------------------
# snapping
# ---------------------------------------------------------------------------------------

def test_snap_nearest_node_with_heading():
    _, g = synth_city()
    locs, nodes = g.locations, g.nodes
    to_ll = pyproj.Transformer.from_crs(CRS, "EPSG:4326", always_xy=True)
    # location on the E-W road at x = -45 (index of xs == -45)
    loc_row = locs.filter((pl.col("x_m") - (E0 - 45)).abs() < 1e-6, (pl.col("y_m") - N0).abs() < 1e-6)
    lid = int(loc_row["location_id"][0])
    east = nodes.filter(pl.col("location_id") == lid).sort("heading_deg")
    h_east, h_west = east["heading_deg"].to_list()  # ~92, ~272 (true)
    id_east, id_west = east["node_id"].to_list()
    pts = [(E0 - 43.0, N0 + 1.0, h_east + 10),  # 2.2 m off, heading east -> east node
           (E0 - 47.0, N0 - 1.0, h_west - 20),  # heading west -> west node
           (E0 - 45.0, N0 + 30.0, h_east),  # 30 m off the road: nothing within 8 m
           (E0 - 45.0, N0 + 0.5, h_east + 90)]  # heading north on an E-W road: rejected
    lon, lat = to_ll.transform([p[0] for p in pts], [p[1] for p in pts])
    sr = P.snap_to_nodes(np.asarray(lon), np.asarray(lat), np.asarray([p[2] for p in pts]),
                         locs, nodes, SnapConfig(max_distance_m=8.0, max_heading_diff_deg=45.0))
    assert sr.node_id[0] == id_east and sr.node_id[1] == id_west
    assert abs(sr.distance_m[0] - math.hypot(2, 1)) < 0.05
    assert abs(sr.distance_m[1] - math.hypot(2, 1)) < 0.05
    assert sr.node_id[2] == -1 and "within 8 m" in sr.reason[2]
    assert sr.node_id[3] == -1 and "heading" in sr.reason[3]
    assert sr.reason[0] is None and sr.reason[1] is None


def test_snap_prefers_nearer_location():
    _, g = synth_city()
    to_ll = pyproj.Transformer.from_crs(CRS, "EPSG:4326", always_xy=True)
    lon, lat = to_ll.transform([E0 - 51.0], [N0])  # between x=-55 and x=-45, nearer -55? no: -51
    sr = P.snap_to_nodes(np.asarray(lon), np.asarray(lat), np.asarray([92.0]), g.locations,
                         g.nodes, SnapConfig())
    loc = g.locations.filter(pl.col("location_id") == int(sr.location_id[0]))
    assert abs(float(loc["x_m"][0]) - (E0 - 55.0)) < 1e-6
    assert abs(sr.distance_m[0] - 4.0) < 0.05


# ---------------------------------------------------------------------------------------
# ingest: good and bad items
# ---------------------------------------------------------------------------------------

def _version(tmp_path):
    wh = Warehouse(tmp_path / "wh")
    city = wh.city("synth")
    v = city.build_dir("test")
    return v


def test_ingest_rejects_bad_items_and_keeps_the_rest(tmp_path):
    m, g = synth_city()
    folder = tmp_path / "panos"
    cfg = RenderConfig(width=512, height=256, cars_per_100m=0, trees_per_100m=0)
    nid = g.nodes["node_id"].to_numpy()[:3]
    info = R.render_city(m, g, folder, cfg, node_ids=nid)
    assert info["panoramas"] == 3
    man = pl.read_csv(folder / "manifest.csv")
    good = cv2.imread(str(folder / man["file"][0]))
    # bad items
    raw = (folder / man["file"][1]).read_bytes()
    (folder / "trunc.jpg").write_bytes(raw[: len(raw) // 2])
    (folder / "junk.jpg").write_bytes(b"this is not an image at all" * 10)
    cv2.imwrite(str(folder / "square.png"), good[:, :256])
    cv2.imwrite(str(folder / "good.png"), good)
    (folder / "empty.jpg").write_bytes(b"")
    row = man.row(0, named=True)
    extra = []
    for pid, fname in (("trunc", "trunc.jpg"), ("junk", "junk.jpg"), ("square", "square.png"),
                       ("png", "good.png"), ("missing", "nope.jpg"), ("empty", "empty.jpg")):
        extra.append({**row, "pano_id": pid, "file": fname})
    extra.append({**row, "pano_id": "far", "lat": row["lat"] + 0.01})
    extra.append({**row, "pano_id": man["pano_id"][0]})  # duplicate id
    full = pl.concat([man, pl.DataFrame(extra, schema=man.schema)])
    full.write_csv(folder / "manifest.csv")

    v = _version(tmp_path)
    res = P.ingest_panoramas(v, folder, crop=CropConfig(size=64), graph=g)
    assert res["manifest_rows"] == 11
    assert res["ingested"] == 4  # 3 rendered + the PNG copy
    assert res["rejected"] == 7
    assert res["crops"] == 16
    rej = {r["pano_id"]: r["reason"] for r in P.read_rejects(v).iter_rows(named=True)}
    assert "truncated JPEG" in rej["trunc"]
    assert "not a JPEG or PNG" in rej["junk"]
    assert "aspect ratio" in rej["square"]
    assert rej["missing"] == "file not found"
    assert rej["empty"] == "empty file"
    assert "no graph node within" in rej["far"]
    assert "duplicate" in rej[man["pano_id"][0]]
    idx = P.read_index(v)
    assert idx.height == 4 and idx["snap_m"].max() < 1e-3
    # rendered panoramas snap back to the node they were rendered at
    want = dict(zip(man["pano_id"].to_list(), man["node_id"].to_list()))
    for pid, node in zip(idx["pano_id"].to_list(), idx["node_id"].to_list()):
        if pid in want:
            assert node == want[pid]
    crops = P.read_crops(v, views=[0])
    assert crops.num_rows == 4
    arr = P.decode_crops(crops.column("image").to_pylist())
    assert arr.shape == (4, 64, 64, 3) and arr.dtype == np.uint8


def test_ingest_bad_manifest_is_one_error_and_writes_nothing(tmp_path):
    _, g = synth_city()
    folder = tmp_path / "p"
    folder.mkdir()
    pl.DataFrame({"pano_id": ["a"], "file": ["a.jpg"], "lat": [51.5]}).write_csv(folder / "manifest.csv")
    v = _version(tmp_path)
    with pytest.raises(SchemaError, match=r"missing column\(s\) \['lon', 'yaw_deg'\]"):
        P.ingest_panoramas(v, folder, graph=g)
    assert not v.has_stage("panoramas")
    with pytest.raises(InputError, match="manifest .* not found"):
        P.ingest_panoramas(v, folder, manifest=folder / "nope.csv", graph=g)


# ---------------------------------------------------------------------------------------
# renderer
# ---------------------------------------------------------------------------------------

def _flat_cfg(**kw) -> RenderConfig:
    base = {"width": 720, "height": 360, "cars_per_100m": 0, "trees_per_100m": 0, "position_noise_m": 0,
                "heading_noise_deg": 0, "missing_building_share": 0, "extra_building_share": 0,
                "image_noise": 0, "lighting_variation": 0, "texture": 0}
    base.update(kw)
    return RenderConfig(**base)


def test_render_geometry_walls_sky_and_side_road():
    m, _ = synth_city()
    cfg = _flat_cfg()
    scene = R.prepare_scene(m, cfg)
    # camera 25 m west of the junction, looking east (grid 90)
    img = R.render_panorama(scene, E0 - 25.0, N0, 90.0, cfg, seed=1).astype(float)
    W, H = cfg.width, cfg.height

    def px(rel_az, el):
        u = int((rel_az + 180.0) / 360.0 * W)
        v = int((90.0 - el) / 180.0 * H)
        return img[v, u]

    def is_sky(p):
        return p[2] > p[0] + 15  # blue-ish
    # north (left): building 8 m away, 12 m tall -> wall up to atan(9.5 / 8) = 49.9 deg
    assert not is_sky(px(-90, 40)) and is_sky(px(-90, 58))
    # looking at the side road opening ahead-left: at rel az -17 deg the ray passes x in
    # (-8, 8) between the blocks, so low elevations see the far block (x<-8 side) ...
    # straight ahead along the road: no wall within 90 m at the horizon+5 deg -> sky
    assert is_sky(px(0, 5))
    # ground ahead is road surface (dark grey), ground to the side near the kerb is pavement
    road = px(0, -20)
    pave = px(-90, -30)  # 2.5 / tan(30) = 4.3 m north: pavement (road half-width 4)
    assert road.mean() < pave.mean() - 20
    # the side road: looking north-east from 25 m west, the ray at rel az -45 deg crosses the
    # opening of the north arm (x in [-8, 8]) without hitting a wall: road surface visible
    # at a ground distance of ~ 25 m * sqrt(2)
    el = -math.degrees(math.atan(2.5 / 30.0))
    opening = px(-45, el)
    assert opening.mean() < pave.mean() - 20


def test_render_config_checks():
    with pytest.raises(ConfigError, match="exactly 2 x height"):
        RenderConfig(width=1000, height=400)
    with pytest.raises(ConfigError, match="unknown render preset"):
        render_preset("impossible")
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['colour'\]"):
        render_preset("default", colour=1)
    h = render_preset("hard")
    d = render_preset("default")
    assert h.heading_noise_deg > d.heading_noise_deg and h.cars_per_100m > d.cars_per_100m


def test_render_is_seeded_and_map_errors_change_the_world():
    m, _g = synth_city()
    cfg = _flat_cfg(width=256, height=128, seed=3, cars_per_100m=5)
    s1, s2 = R.prepare_scene(m, cfg), R.prepare_scene(m, cfg)
    a = R.render_panorama(s1, E0 - 25, N0, 90.0, cfg, seed=5)
    b = R.render_panorama(s2, E0 - 25, N0, 90.0, cfg, seed=5)
    assert np.array_equal(a, b)
    err = R.prepare_scene(m, _flat_cfg(missing_building_share=0.5, extra_building_share=0.5, seed=3))
    assert err.counts["buildings_left_out"] > 0 and err.counts["extra_buildings"] > 0


# ---------------------------------------------------------------------------------------
# classifiers
# ---------------------------------------------------------------------------------------

def _stripe_set(n: int, size: int, seed: int):
    """Positives: a bright vertical bar somewhere in the middle third; negatives: none."""
    rng = np.random.default_rng(seed)
    x = (rng.random((n, size, size, 3)) * 80 + 60).astype(np.uint8)
    y = np.arange(n) % 2
    for i in np.flatnonzero(y == 1):
        c = rng.integers(size // 3, 2 * size // 3)
        x[i, :, c - 2:c + 2] = 240
    return x, y


@pytest.mark.parametrize("arch", ["small", "alexnet"])
def test_short_training_lowers_loss_and_inference_shape(arch, tmp_path):
    torch = pytest.importorskip("torch")
    torch.set_num_threads(1)
    from bsdpipe.vision import classify as C

    size = 32 if arch == "small" else 64
    x, y = _stripe_set(96, size, 0)
    cfg = TrainConfig(arch=arch, input_size=size, epochs=4, batch_size=16, lr=3e-3,
                      threads=1, augment=False, width=0.5)
    model, hist = C.train_binary(x, y, cfg, x[:32], y[:32])
    assert len(hist) == 4
    assert hist[-1]["train_loss"] < hist[0]["train_loss"]
    p = C.predict_proba(model, x[:10])
    assert p.shape == (10,) and p.dtype == np.float32 and ((p >= 0) & (p <= 1)).all()
    C._save_model(model, tmp_path / "junc.pt", {"arch": arch, "width": 0.5, "input_size": size,
                                                "mean": C.MEAN, "std": C.STD})
    m2, _meta = C.load_model(tmp_path, "junc")
    assert np.allclose(C.predict_proba(m2, x[:10]), p, atol=1e-6)
    if arch == "small":
        xt, yt = _stripe_set(64, size, 1)
        assert C.binary_metrics(yt, C.predict_proba(model, xt))["accuracy"] >= 0.8


def test_binary_metrics_per_class():
    from bsdpipe.vision.classify import binary_metrics

    y = np.array([1, 1, 1, 0, 0, 0, 0, 0])
    p = np.array([0.9, 0.8, 0.1, 0.7, 0.2, 0.1, 0.3, 0.4])
    m = binary_metrics(y, p)
    assert (m["tp"], m["fn"], m["fp"], m["tn"]) == (2, 1, 1, 4)
    assert m["precision_1"] == pytest.approx(2 / 3) and m["recall_1"] == pytest.approx(2 / 3)
    assert m["precision_0"] == pytest.approx(4 / 5) and m["recall_0"] == pytest.approx(4 / 5)
    assert m["accuracy"] == pytest.approx(6 / 8)


def test_reverse_bits_swaps_front_back_and_left_right():
    from bsdpipe.vision.classify import _reverse_bits

    assert _reverse_bits(np.array([0b1000, 0b0100, 0b0010, 0b0001, 0b1010, 0b1111])).tolist() == \
        [0b0100, 0b1000, 0b0001, 0b0010, 0b0101, 0b1111]


# ---------------------------------------------------------------------------------------
# end to end on a small clip of real London: render -> ingest -> train -> classify
# ---------------------------------------------------------------------------------------

_REAL_CITIES: dict[tuple[str, tuple[float, ...]], Path] = {}  # built once per process


def _real_city(wh_root, name, bbox):
    """A published city ``name`` (map and graph of the London clip ``bbox``) in the warehouse
    at ``wh_root``: a copy of the city folder built once per process for each (name, bbox)
    (a city's files name each other by relative paths only)."""
    import shutil

    from conftest import extract, scratch_dir

    from bsdpipe.core.config import preset
    from bsdpipe.ingest.mapstream import ingest_stage
    from bsdpipe.stages.graph import graph_stage

    key = (name, tuple(bbox))
    if key not in _REAL_CITIES:
        first = scratch_dir("bsdpipe-clip-") / "wh"
        cfg = preset("paper")
        city = Warehouse(first).city(name)
        v = city.build_dir(name)
        ingest_stage(v, extract("london"), cfg, bbox)
        graph_stage(v, cfg)
        city.publish(v)
        _REAL_CITIES[key] = first / name
    shutil.copytree(_REAL_CITIES[key], Path(wh_root) / name, symlinks=True)
    return Warehouse(wh_root).current(name)


def test_end_to_end_on_real_london_clip(tmp_path, capsys):
    torch = pytest.importorskip("torch")
    torch.set_num_threads(1)
    from bsdpipe.vision import classify as C
    from bsdpipe.vision.render import render_stage

    root = tmp_path / "wh"
    # two small neighbouring clips (Smithfield / Farringdon): one trains, one tests
    va = _real_city(root, "lon-a", (-0.1040, 51.5170, -0.1000, 51.5195))
    vb = _real_city(root, "lon-b", (-0.1000, 51.5170, -0.0960, 51.5195))
    cfg = render_preset("default", width=256, height=128)
    for v in (va, vb):
        info = render_stage(v, cfg, name="t", n=60)
        assert info["panoramas"] == 60
        assert not (v.path / "renders").exists()  # never inside the published version
        res = P.ingest_panoramas(v, info["folder"], crop=CropConfig(size=48), set_name="t")
        assert res["ingested"] == 60 and res["rejected"] == 0
    tcfg = TrainConfig(arch="small", input_size=32, epochs=1, batch_size=16, threads=1, width=0.5)
    out = C.train_classifiers(root, ["lon-a"], "lon-b", set_name="t", cfg=tcfg, name="m")
    for task in ("junc", "bgap"):
        m = out["metrics"][task]
        assert m["test_all"]["n"] == 120  # 60 panoramas x 2 views
        assert 0.0 <= m["test_all"]["accuracy"] <= 1.0
    assert (Artifacts.of(vb).path("models", "m") / "junc.pt").is_file()
    with pytest.raises(InputError, match="also a training city"):
        C.train_classifiers(root, ["lon-a", "lon-b"], "lon-b", set_name="t", cfg=tcfg)
    # classify through the CLI (--json prints the same result the library returns)
    import json

    from bsdpipe.cli import main

    rc = main(["classify", "--warehouse", str(root), "--city", "lon-b", "--model", "m",
               "--set", "t", "--json"])
    assert rc == 0
    est = json.loads(capsys.readouterr().out)
    assert set(est["crop_metrics"]) == {"junc", "bgap"}
    df = pl.read_parquet(est["path"])
    assert df["node_id"].n_unique() == df.height
    assert df["bsd"].dtype == pl.UInt8 and df["p_front"].dtype == pl.Float32
    # every location with a panorama gives both of its nodes an estimate
    assert est["reversed"] > 0 and df.height == est["panoramas"] + est["reversed"]
    d = df.filter(pl.col("source") == "direct")
    recomputed = ((d["p_front"] >= 0.5).cast(pl.UInt8) * 8 + (d["p_back"] >= 0.5).cast(pl.UInt8) * 4
                  + (d["p_left"] >= 0.5).cast(pl.UInt8) * 2 + (d["p_right"] >= 0.5).cast(pl.UInt8))
    assert (recomputed == d["bsd"]).all()
    # bfloat16 is for multi-task models: one clear error for this one, nothing written
    rc = main(["classify", "--warehouse", str(root), "--city", "lon-b", "--model", "m",
               "--set", "t", "--precision", "bf16", "--name", "m-bf16"])
    assert rc == 2 and "needs a multi-task model" in capsys.readouterr().err
    assert not Artifacts.of(vb).path("estimates", "m-bf16").exists()


def test_ingest_without_travel_heading_uses_yaw_and_crops_relative_to_node(tmp_path):
    m, g = synth_city()
    folder = tmp_path / "panos"
    cfg = RenderConfig(width=512, height=256, cars_per_100m=0, trees_per_100m=0)
    node = 5
    R.render_city(m, g, folder, cfg, node_ids=[node])
    man = pl.read_csv(folder / "manifest.csv")
    node_heading = float(man["heading_deg"][0])
    # a capture whose image centre is 30 deg off its travel direction, with no heading column:
    # the image is the same pixels, re-labelled with yaw = heading + 30 and rolled to match
    img = cv2.imread(str(folder / man["file"][0]))
    shift = round(30 / 360 * img.shape[1])
    cv2.imwrite(str(folder / "rolled.png"), np.roll(img, -shift, axis=1))
    pl.DataFrame({"pano_id": ["r"], "file": ["rolled.png"], "lat": man["lat"], "lon": man["lon"],
                  "yaw": [node_heading + 30.0]}).write_csv(folder / "m2.csv")
    v = _version(tmp_path)
    res = P.ingest_panoramas(v, folder, manifest=folder / "m2.csv", crop=CropConfig(size=64,
                             encoding="png"), graph=g)
    assert res["ingested"] == 1
    idx = P.read_index(v)
    assert int(idx["node_id"][0]) == node
    assert idx["heading_deg"][0] == pytest.approx(node_heading)
    got = P.decode_crops(P.read_crops(v).column("image").to_pylist())
    want = P.extract_crops(img, node_heading, node_heading, CropConfig(size=64))[..., ::-1]
    assert np.abs(got.astype(float) - want.astype(float)).mean() < 4.0


def test_cli_ingest_needs_exactly_one_source(tmp_path, capsys):
    from bsdpipe.cli import main

    rc = main(["ingest-panoramas", "--warehouse", str(tmp_path), "--city", "nowhere",
               "--folder", str(tmp_path)])
    assert rc == 2
    assert "no warehouse" in capsys.readouterr().err
