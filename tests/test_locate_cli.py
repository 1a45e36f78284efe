"""``bsdpipe locate`` end to end on a small clip of real London, through the CLI.

One warehouse with two cities cut from the same real extract: ``lon-train`` (Smithfield)
trains a tiny model with ``bsdpipe train`` on its rendered panoramas and the held-out
``london-small`` (St Paul's / Cheapside) tests it; ``bsdpipe render-routes`` renders one
route of ``london-small`` and ``bsdpipe locate`` localises it. The model is tiny and trained
for one epoch, so nothing here asserts that the estimate is right: the tests check the
command's contract (per-step fields, outputs, rejects, positions that never reach the
localiser, the model's recorded versions).
"""

from __future__ import annotations

import csv
import json
import math
import re
import shutil
from importlib.metadata import version as dist_version
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import LONDON_SMALL_BBOX, extract

from bsdpipe.cli import main

TRAIN_BBOX = (-0.1040, 51.5170, -0.1000, 51.5195)
STEPS = 12
EST_KEYS = ("lon", "lat", "confidence", "localised", "candidates", "node_id", "p", "bsd",
            "views_seen", "heading_change_deg")


def _cli(capsys, *argv: str) -> tuple[int, str, str]:
    rc = main(list(argv))
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def _json(capsys, *argv: str) -> dict:
    rc, out, err = _cli(capsys, *argv, "--json")
    assert rc == 0, err
    return json.loads(out)


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    """(warehouse root, folder of the rendered route)."""
    pytest.importorskip("torch")
    from bsdpipe.build import build_city
    from bsdpipe.core.config import preset

    root = tmp_path_factory.mktemp("locate-wh")
    for city, bbox in (("lon-train", TRAIN_BBOX), ("london-small", LONDON_SMALL_BBOX)):
        build_city(root, city, extract("london"), preset("paper"), bbox)
    wh = ["--warehouse", str(root)]  # (capsys is function-scoped: main is called directly)
    for city in ("lon-train", "london-small"):
        assert main(["render", *wh, "--city", city, "--n", "40", "--size", "256", "--set", "t",
                     "--workers", "1"]) == 0
        assert main(["ingest-panoramas", *wh, "--city", city, "--rendered", "t", "--set", "t",
                     "--crop-size", "48", "--workers", "1"]) == 0
    assert main(["train", *wh, "--train-cities", "lon-train", "--test-city", "london-small",
                 "--set", "t", "--name", "tiny", "--arch", "small", "--epochs", "1",
                 "--input-size", "32", "--width", "0.5", "--threads", "1"]) == 0
    seq = root / "seq"
    assert main(["render-routes", *wh, "--city", "london-small", "--out", str(seq),
                 "--routes", "1", "--length", str(STEPS), "--size", "256", "--front-hfov", "90",
                 "--seed", "3", "--workers", "1"]) == 0
    return root, seq / "route-000"


def _locate(capsys, root: Path, images: Path, *extra: str) -> dict:
    return _json(capsys, "locate", "--warehouse", str(root), "--city", "london-small",
                 "--images", str(images), "--model", "tiny", *extra)


def _rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _write(path: Path, rows: list[dict], header: list[str]) -> Path:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=header)
        w.writeheader()
        w.writerows(rows)
    return path


def _estimates(r: dict) -> list[tuple]:
    return [tuple(json.dumps(s[k]) for k in EST_KEYS) for s in r["steps"]]


def _haversine(lon1, lat1, lon2, lat2) -> float:
    p1, p2 = math.radians(lat1), math.radians(lat2)
    a = (math.sin((p2 - p1) / 2) ** 2
         + math.cos(p1) * math.cos(p2) * math.sin(math.radians(lon2 - lon1) / 2) ** 2)
    return 2 * 6371008.8 * math.asin(math.sqrt(a))


def test_render_routes_writes_an_ordered_sequence_without_positions(case):
    _, route = case
    man = _rows(route / "manifest.csv")
    assert [int(r["seq"]) for r in man] == list(range(STEPS))
    assert not {"lat", "lon", "lng", "x_m", "y_m"} & set(man[0])  # no position for the localiser
    assert all((route / r["file"]).is_file() for r in man)
    img = cv2.imread(str(route / man[0]["file"]))
    assert img.shape[:2] == (128, 256)
    truth = _rows(route / "truth.csv")
    assert [t["capture_id"] for t in truth] == [r["pano_id"] for r in man]
    lo0, la0, lo1, la1 = LONDON_SMALL_BBOX
    assert all(lo0 - 1e-3 <= float(t["lon"]) <= lo1 + 1e-3 and la0 - 1e-3 <= float(t["lat"])
               <= la1 + 1e-3 for t in truth)


def test_locate_json_steps_and_out_files(case, capsys, tmp_path):
    root, route = case
    out = tmp_path / "out"
    r = _locate(capsys, root, route, "--out", str(out))
    assert r["city"] == "london-small" and r["model"] == "tiny" and r["method"] == "hmm+heading"
    assert r["captures"] == r["rows"] == STEPS and r["rejected"] == 0 and r["headings"]
    steps = r["steps"]
    assert [s["step"] for s in steps] == list(range(1, STEPS + 1))
    lo0, la0, lo1, la1 = LONDON_SMALL_BBOX
    for i, s in enumerate(steps):
        assert lo0 - 1e-3 <= s["lon"] <= lo1 + 1e-3 and la0 - 1e-3 <= s["lat"] <= la1 + 1e-3
        assert 0.0 <= s["confidence"] <= 1.0
        assert s["localised"] == (s["confidence"] >= 0.95)
        assert isinstance(s["candidates"], int) and s["candidates"] >= 1
        assert s["views_seen"] == "FBLR" and len(s["p"]) == 4
        assert all(0.0 <= p <= 1.0 for p in s["p"])
        assert s["bsd"] == "".join("1" if p >= 0.5 else "0" for p in s["p"])
        assert (s["heading_change_deg"] is None) == (i == 0)
        assert "error_m" not in s  # no position anywhere: nothing to report
    assert r["final"] == {k: steps[-1].get(k) for k in r["final"]}
    first = next((s["step"] for s in steps if s["localised"]), None)
    assert r["localised_at"] == first
    assert "OpenStreetMap" in r["credit"]

    # --out: locate.json holds the same steps, a valid GeoJSON track, a readable PNG
    assert sorted(p.name for p in out.iterdir()) == ["locate.json", "map.png", "track.geojson"]
    assert not list(tmp_path.glob(".tmp-*"))
    saved = json.loads((out / "locate.json").read_text())
    assert saved["steps"] == steps and saved["final"] == r["final"]
    gj = json.loads((out / "track.geojson").read_text())
    from shapely.geometry import shape

    assert gj["type"] == "FeatureCollection" and "OpenStreetMap" in gj["properties"]["credit"]
    line, *points = gj["features"]
    track = shape(line["geometry"])
    assert track.geom_type == "LineString" and track.is_valid
    assert np.allclose(np.asarray(track.coords), [[s["lon"], s["lat"]] for s in steps])
    assert "OpenStreetMap" in line["properties"]["credit"]
    assert len(points) == STEPS
    for f, s in zip(points, steps):
        assert shape(f["geometry"]).geom_type == "Point"
        assert f["geometry"]["coordinates"] == [s["lon"], s["lat"]]
        assert f["properties"]["confidence"] == s["confidence"]
        assert f["properties"]["localised"] == s["localised"]
    png = cv2.imread(str(out / "map.png"))
    assert png is not None and png.shape[0] > 400 and png.shape[1] > 400
    assert png.std() > 10  # drawn, not blank

    # the text form names every step and the credit
    rc, text, _ = _cli(capsys, "locate", "--warehouse", str(root), "--city", "london-small",
                       "--images", str(route), "--model", "tiny")
    assert rc == 0
    assert len(re.findall(r"^ +\d+  c\d{3} ", text, re.M)) == STEPS
    assert "OpenStreetMap" in text and "final:" in text


def test_truth_only_reports_the_error(case, capsys):
    root, route = case
    plain = _locate(capsys, root, route)
    r = _locate(capsys, root, route, "--truth", str(route / "truth.csv"))
    assert _estimates(r) == _estimates(plain)
    truth = {t["capture_id"]: t for t in _rows(route / "truth.csv")}
    for s in r["steps"]:
        t = truth[s["capture_id"]]
        assert s["error_m"] == pytest.approx(
            _haversine(s["lon"], s["lat"], float(t["lon"]), float(t["lat"])), abs=0.06)
    assert r["final"]["error_m"] == r["steps"][-1]["error_m"]


def test_positions_in_the_manifest_never_reach_the_localiser(case, capsys, tmp_path):
    root, route = case
    man = _rows(route / "manifest.csv")
    truth = {t["capture_id"]: t for t in _rows(route / "truth.csv")}
    plain = _locate(capsys, root, route / "manifest.csv")
    hdr = list(man[0])

    def variant(name: str, rows: list[dict], header: list[str]) -> dict:
        d = tmp_path / name
        d.mkdir()
        for r in man:
            (d / r["file"]).symlink_to(route / r["file"])
        return _locate(capsys, root, _write(d / "manifest.csv", rows, header))

    with_pos = variant("true", [{**r, "lat": truth[r["pano_id"]]["lat"],
                                 "lon": truth[r["pano_id"]]["lon"]} for r in man],
                       hdr + ["lat", "lon"])
    rng = np.random.default_rng(0)
    perm = rng.permutation(len(man))
    shuffled = variant("shuffled", [{**r, "lat": float(truth[man[j]["pano_id"]]["lat"]) + 0.002,
                                     "lon": truth[man[j]["pano_id"]]["lon"]}
                                    for r, j in zip(man, perm)], ["lon", "lat"] + hdr)
    # Google Street View columns: heading = image yaw, lng; positions far off the map
    gsv = variant("gsv", [{"panoid": r["pano_id"], "file": r["file"], "seq": r["seq"],
                           "heading": r["yaw_deg"], "distance_m": r["distance_m"],
                           "lat": 40.0, "lng": -74.0} for r in man],
                  ["panoid", "lat", "lng", "heading", "file", "seq", "distance_m"])
    assert gsv["convention"] == "gsv" and with_pos["convention"] == "bsdpipe"
    for r in (with_pos, shuffled, gsv):
        assert r["captures"] == STEPS and r["rejected"] == 0
        assert _estimates(r) == _estimates(plain)
    # the positions given were used to report errors, and only that
    assert "error_m" not in plain["steps"][0]
    e_true = [s["error_m"] for s in with_pos["steps"]]
    e_shuf = [s["error_m"] for s in shuffled["steps"]]
    assert e_true != e_shuf and min(s["error_m"] for s in gsv["steps"]) > 1e6
    t0 = truth[with_pos["steps"][0]["capture_id"]]
    s0 = with_pos["steps"][0]
    assert e_true[0] == pytest.approx(
        _haversine(s0["lon"], s0["lat"], float(t0["lon"]), float(t0["lat"])), abs=0.06)


def test_bad_rows_become_rejects_and_the_rest_is_localised(case, capsys, tmp_path):
    root, route = case
    man = _rows(route / "manifest.csv")
    plain = _locate(capsys, root, route / "manifest.csv")
    d = tmp_path / "bad"
    d.mkdir()
    for r in man:
        shutil.copy(route / r["file"], d / r["file"])
    (d / "broken.jpg").write_bytes(b"\xff\xd8\xff\xe0 this is not a JPEG")
    shutil.copy(route / man[0]["file"], d / "nohead.jpg")
    shutil.copy(route / man[0]["file"], d / "badnum.jpg")
    rows = [{**r, "seq": 10 * int(r["seq"])} for r in man]
    bad = [{"seq": 25, "pano_id": "gone", "file": "missing.jpg", "yaw_deg": "10",
            "distance_m": "5"},
           {"seq": 45, "pano_id": "broken", "file": "broken.jpg", "yaw_deg": "10",
            "distance_m": "5"},
           {"seq": 65, "pano_id": "nohead", "file": "nohead.jpg", "yaw_deg": "",
            "distance_m": "5"},
           {"seq": 85, "pano_id": "badnum", "file": "badnum.jpg", "yaw_deg": "north",
            "distance_m": "5"}]
    r = _locate(capsys, root, _write(d / "manifest.csv", rows + bad, list(man[0])))
    reasons = {j["capture_id"]: j["reason"] for j in r["rejects"]}
    assert set(reasons) == {"gone", "broken", "nohead", "badnum"}, reasons
    assert "not found" in reasons["gone"] or "missing" in reasons["gone"]
    assert "heading" in reasons["nohead"]
    assert "north" in reasons["badnum"] or "bad value" in reasons["badnum"]
    assert r["rows"] == STEPS + 4 and r["captures"] == STEPS and r["rejected"] == 4
    assert [s["capture_id"] for s in r["steps"]] == [m["pano_id"] for m in man]
    assert _estimates(r) == _estimates(plain)

    # a sequence with nothing usable: one error line, exit 2, no output folder
    d2 = tmp_path / "none"
    d2.mkdir()
    _write(d2 / "manifest.csv", bad[:1], list(man[0]))
    rc, out, err = _cli(capsys, "locate", "--warehouse", str(root), "--city", "london-small",
                        "--images", str(d2), "--model", "tiny", "--out", str(tmp_path / "o2"))
    assert rc == 2 and not (tmp_path / "o2").exists()
    assert "no usable capture" in err and len(err.strip().splitlines()) == 1


def test_forward_perspective_images_see_only_the_front(case, capsys):
    root, route = case
    r = _locate(capsys, root, route / "manifest-front.csv")
    assert r["captures"] == STEPS and r["rejected"] == 0
    for s in r["steps"]:
        assert s["views_seen"] == "F"
        assert s["p"][1:] == [0.5, 0.5, 0.5]  # unseen views are unknown


def test_models_list_records_software_and_data_versions(case, capsys):
    import torch

    from bsdpipe.store.warehouse import Warehouse
    from bsdpipe.vision.classify import load_model

    root, _ = case
    wh = Warehouse(root)
    train_v, test_v = wh.current("lon-train"), wh.current("london-small")
    ml = _json(capsys, "models", "list", "--warehouse", str(root), "--city", "london-small")
    (row,) = ml["models"]
    assert row["name"] == "tiny" and ml["best"] == "tiny" and not row["legacy"]
    assert row["software"] == {"torch": str(torch.__version__),
                               "bsdpipe": dist_version("bsdpipe")}
    tm = train_v.manifest()
    assert row["train_versions"] == {"lon-train": {
        "version": train_v.name, "build_digest": tm["build_digest"],
        "graph_digest": tm["stages"]["routes"]["graph_digest"]}}
    assert isinstance(tm["build_digest"], str) and len(tm["build_digest"]) >= 8
    assert row["made_on"] == test_v.name and row["stale"] is None
    assert row["arch"] == "small" and row["input_size"] == 32
    assert row["train_cities"] == ["lon-train"] and row["test_city"] == "london-small"
    assert 0.0 <= row["held_out_balanced_accuracy"] <= 1.0
    # the weights file carries the same record (what `locate` / `classify` load)
    _, meta = load_model(row["path"], "junc")
    assert meta["software"] == row["software"]
    assert meta["train_versions"] == row["train_versions"]
    assert meta["test_version"]["london-small"]["build_digest"] == \
        test_v.manifest()["build_digest"]
    rc, text, _ = _cli(capsys, "models", "list", "--warehouse", str(root), "--city",
                       "london-small")
    assert rc == 0 and "tiny" in text and f"torch {torch.__version__}" in text


@pytest.mark.parametrize("damage", ["flip", "truncate", "delete", "manifest"])
def test_damaged_published_file_is_one_clear_error(case, capsys, damage):
    """A flipped byte, a truncated or deleted graph file, or a damaged manifest of the city
    searched: one line naming the file and `bsdpipe verify`, exit 2, never an answer."""
    import os

    from bsdpipe.search import clear_cache
    from bsdpipe.store import integrity
    from bsdpipe.store.warehouse import Warehouse

    root, images = case
    vp = Warehouse(root).current("london-small").path
    f = vp / ("manifest.json" if damage == "manifest" else "graph/edges.parquet")
    data, st = f.read_bytes(), f.stat()
    try:
        if damage == "delete":
            f.unlink()
        elif damage == "truncate":
            f.write_bytes(data[: len(data) // 2])
        else:
            i = len(data) // 3
            f.write_bytes(data[:i] + bytes([data[i] ^ 0x5A]) + data[i + 1:])
        clear_cache()
        integrity.clear_cache()
        rc, out, err = _cli(capsys, "locate", "--warehouse", str(root), "--city",
                            "london-small", "--images", str(images), "--model", "tiny", "-q")
        lines = err.strip().splitlines()
        assert rc == 2 and len(lines) == 1 and "Traceback" not in err, err
        assert f.name in lines[0] and "bsdpipe verify" in lines[0], err
    finally:
        f.write_bytes(data)
        os.utime(f, ns=(st.st_atime_ns, st.st_mtime_ns))
        clear_cache()
        integrity.clear_cache()
