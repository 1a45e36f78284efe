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
            "views_seen", "heading_change_deg", "heading_deg", "radius_m", "state",
            "candidate_locations")
STATES = {"searching", "localised", "re-localising", "not in this map"}


def _cli(capsys, *argv: str) -> tuple[int, str, str]:
    rc = main(list(argv))
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def _json(capsys, *argv: str) -> dict:
    rc, out, err = _cli(capsys, *argv, "--json")
    assert rc == 0, err
    return json.loads(out)


@pytest.fixture(scope="module")
def case(tmp_path_factory, copy_london_small):
    """(warehouse root, folder of the rendered route)."""
    pytest.importorskip("torch")
    from bsdpipe.build import build_city
    from bsdpipe.core.config import preset

    root = copy_london_small(tmp_path_factory.mktemp("locate-wh"))  # the paper preset
    build_city(root, "lon-train", extract("london"), preset("paper"), TRAIN_BBOX)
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
                 "--routes", "3", "--length", str(STEPS), "--size", "256", "--front-hfov", "90",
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
        assert s["state"] in STATES and (s["state"] == "localised") == s["localised"]
        assert 0.0 <= s["heading_deg"] < 360.0
        assert s["radius_m"] >= 5.0 and s["radius_m"] >= s["mass_radius_m"]
        assert s["candidates"] >= len(s["candidate_locations"]) >= 1
    assert r["final"] == {k: steps[-1].get(k) for k in r["final"]}
    first = next((s["step"] for s in steps if s["localised"]), None)
    assert r["first_localised"] == first
    if steps[-1]["localised"]:  # the current run of localised steps
        since = max(s["step"] for s in steps if not s["localised"]) + 1 \
            if not all(s["localised"] for s in steps) else 1
        assert r["localised_at"] == since
    else:
        assert r["localised_at"] is None
    assert "OpenStreetMap" in r["credit"]

    # --out: locate.json holds the same steps; points and lines in separate layers / files
    assert sorted(p.name for p in out.iterdir()) == [
        "locate.gpkg", "locate.json", "map.png", "steps.geojson", "track.geojson"]
    assert not list(tmp_path.glob(".tmp-*"))
    saved = json.loads((out / "locate.json").read_text())
    assert saved["steps"] == steps and saved["final"] == r["final"]
    from shapely.geometry import shape

    pts = json.loads((out / "steps.geojson").read_text())
    assert pts["type"] == "FeatureCollection" and "OpenStreetMap" in pts["properties"]["credit"]
    assert len(pts["features"]) == STEPS
    for f, s in zip(pts["features"], steps):
        assert shape(f["geometry"]).geom_type == "Point"
        assert f["geometry"]["coordinates"] == [s["lon"], s["lat"]]
        assert f["properties"]["confidence"] == s["confidence"]
        assert f["properties"]["localised"] == s["localised"]
        assert f["properties"]["radius_m"] == s["radius_m"]
    lines = json.loads((out / "track.geojson").read_text())["features"]
    assert {shape(f["geometry"]).geom_type for f in lines} <= {"LineString"}
    est = [f for f in lines if f["properties"]["kind"] == "estimated track"]
    if r["first_localised"] is not None and r["first_localised"] < STEPS:
        (line,) = est  # the track from the first fix on, never the search before it
        assert line["properties"]["from_step"] == r["first_localised"]
        assert np.allclose(shape(line["geometry"]).coords,
                           [[s["lon"], s["lat"]] for s in steps[r["first_localised"] - 1:]])
    else:
        assert est == []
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


# ---------------------------------------------------------------------------------------
# sequences without headings, bad images, bad options
# ---------------------------------------------------------------------------------------

def _copy_route(route: Path, d: Path, rows: list[dict] | None = None) -> Path:
    d.mkdir()
    for f in route.glob("c*.jpg"):
        shutil.copy(f, d / f.name)
    if rows is not None:
        _write(d / "manifest.csv", rows, list(rows[0]))
    return d


def test_sequences_without_headings_are_located(case, capsys, tmp_path):
    """An empty yaw column, the gsv convention forced on a bsdpipe manifest, and a folder
    of JPEGs without EXIF direction: the same images without headings, the same answer."""
    root, route = case
    man = _rows(route / "manifest.csv")
    empty = _locate(capsys, root, _copy_route(route, tmp_path / "empty",
                                               [{**r, "yaw_deg": ""} for r in man]))
    gsv = _locate(capsys, root, route / "manifest.csv", "--convention", "gsv")
    exif = _locate(capsys, root, _copy_route(route, tmp_path / "exif"))
    for r in (empty, gsv, exif):
        assert r["captures"] == STEPS and r["rejected"] == 0 and not r["headings"]
        assert all(s["heading_change_deg"] is None for s in r["steps"])
        assert any("no capture has a heading" in n for n in r["notes"])
    assert _estimates(empty) == _estimates(gsv) == _estimates(exif)
    with_h = _locate(capsys, root, route)
    assert _estimates(with_h) != _estimates(empty)  # the headings do reach the filter


def _png_header(w: int, h: int) -> bytes:
    import struct
    import zlib

    def chunk(t: bytes, d: bytes) -> bytes:
        return struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d))

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(b"\x00" * 64)) + chunk(b"IEND", b""))


def test_images_over_the_pixel_limit_are_rejected_from_the_header(case, capsys, tmp_path):
    root, route = case
    man = _rows(route / "manifest.csv")
    d = _copy_route(route, tmp_path / "big")
    (d / "huge.png").write_bytes(_png_header(20000, 10000))  # 2:1, 200 Mpx claimed, 100 bytes
    (d / "liar.png").write_bytes(_png_header(100000, 100000))
    rows = [{**r, "seq": 10 * int(r["seq"])} for r in man]
    extra = [{"seq": 15, "pano_id": "huge", "file": "huge.png", "yaw_deg": "10",
              "distance_m": "5"},
             {"seq": 35, "pano_id": "liar", "file": "liar.png", "yaw_deg": "10",
              "distance_m": "5"}]
    r = _locate(capsys, root, _write(d / "manifest.csv", rows + extra, list(man[0])))
    reasons = {j["capture_id"]: j["reason"] for j in r["rejects"]}
    assert set(reasons) == {"huge", "liar"}
    assert "20000 x 10000 pixels is over the limit" in reasons["huge"]
    assert "100000x100000" in reasons["liar"]  # not 2:1: rejected before any decoding
    assert r["captures"] == STEPS
    assert _estimates(r) == _estimates(_locate(capsys, root, route))


@pytest.mark.parametrize("args, expect", [
    (["--threads", "0"], "--threads 0: give at least 1"),
    (["--threads", "-1"], "--threads -1: give at least 1"),
    (["--workers", "0"], "--workers 0: give at least 1"),
    (["--idle-timeout", "0", "--follow"], "--idle-timeout 0"),
])
def test_bad_numbers_are_one_clear_error(case, capsys, args, expect):
    root, route = case
    rc, out, err = _cli(capsys, "locate", "--warehouse", str(root), "--city", "london-small",
                        "--images", str(route), "--model", "tiny", *args)
    assert rc == 2 and out == "" and expect in err and len(err.strip().splitlines()) == 1


def test_truth_that_is_not_a_csv_is_one_clear_error(case, capsys, tmp_path):
    root, route = case
    png = tmp_path / "truth.png"
    shutil.copy(route / "c000.jpg", png)
    for bad, expect in ((png, "not a CSV table"), (route / "manifest.csv", "need columns"),
                        (tmp_path / "nope.csv", "file not found")):
        rc, out, err = _cli(capsys, "locate", "--warehouse", str(root), "--city",
                            "london-small", "--images", str(route), "--model", "tiny",
                            "--truth", str(bad))
        assert rc == 2 and expect in err and "Traceback" not in err
        assert len(err.strip().splitlines()) == 1


def test_manifest_paths_stay_inside_the_images_folder(case, capsys, tmp_path):
    root, route = case
    man = _rows(route / "manifest.csv")
    d = _copy_route(route, tmp_path / "imgs")
    shutil.copy(route / "c000.jpg", tmp_path / "outside.jpg")
    (tmp_path / "a-folder").mkdir()
    rows = [{**r, "seq": 10 * int(r["seq"])} for r in man]
    extra = [{"seq": 15, "pano_id": "up", "file": "../outside.jpg", "yaw_deg": "10",
              "distance_m": "5"},
             # a folder outside: had it been opened, the reason would be "file is a folder"
             {"seq": 25, "pano_id": "abs", "file": str(tmp_path / "a-folder"), "yaw_deg": "10",
              "distance_m": "5"},
             {"seq": 35, "pano_id": "../outside", "file": "", "yaw_deg": "10",
              "distance_m": "5"}]
    m = _write(d / "manifest.csv", rows + extra, list(man[0]))
    r = _locate(capsys, root, m)
    reasons = {j["capture_id"]: j["reason"] for j in r["rejects"]}
    assert set(reasons) == {"up", "abs", "../outside"}
    assert all("leads outside the images folder" in v and "not opened" in v
               for v in reasons.values())
    assert r["captures"] == STEPS
    allowed = _locate(capsys, root, m, "--allow-outside-paths")
    reasons = {j["capture_id"]: j["reason"] for j in allowed["rejects"]}
    assert set(reasons) == {"abs"} and reasons["abs"] == "file is a folder"
    assert allowed["captures"] == STEPS + 2


# ---------------------------------------------------------------------------------------
# models and image sets by one name
# ---------------------------------------------------------------------------------------

def test_a_model_is_found_anywhere_in_the_warehouse(case, capsys):
    root, route = case
    # the model lives under its test city (london-small); locating in lon-train finds it
    r = _json(capsys, "locate", "--warehouse", str(root), "--city", "lon-train", "--images",
              str(route), "--model", "tiny")
    assert r["model"] == "tiny" and r["city"] == "lon-train"
    ml = _json(capsys, "models", "list", "--warehouse", str(root))
    assert [(m["city"], m["name"]) for m in ml["models"]] == [("london-small", "tiny")]
    assert ml["best"] == "tiny" and ml["best_city"] == "london-small"
    rc, _, err = _cli(capsys, "locate", "--warehouse", str(root), "--city", "lon-train",
                      "--images", str(route), "--model", "nope")
    assert rc == 2 and "no model 'nope' in the warehouse" in err and "london-small/tiny" in err
    rc, _, err = _cli(capsys, "locate", "--warehouse", str(root), "--city", "lon-train",
                      "--images", str(route), "--model", "tiny", "--model-city", "lon-train")
    assert rc == 2 and "no model 'tiny' in city 'lon-train'" in err


def test_one_set_name_from_render_to_train_and_checks_before_training(case, capsys):
    root, _ = case
    wh = ["--warehouse", str(root)]
    r = _json(capsys, "render", *wh, "--city", "lon-train", "--n", "4", "--size", "128",
              "--workers", "1")
    assert r["set"] == "render-default"
    assert r["next"] == "bsdpipe ingest-panoramas --city lon-train --rendered render-default"
    i = _json(capsys, "ingest-panoramas", *wh, "--city", "lon-train", "--rendered",
              "render-default", "--crop-size", "48", "--workers", "1")
    assert i["stage"].endswith("render-default")
    rc, _, err = _cli(capsys, "render", *wh, "--city", "lon-train", "--set", "default")
    assert rc == 2 and "'default' is the name of the unnamed panorama set" in err
    # london-small has no render-default set: refused before any training
    rc, _, err = _cli(capsys, "train", *wh, "--train-cities", "lon-train", "--test-city",
                      "london-small", "--set", "render-default", "--name", "never",
                      "--epochs", "1", "--input-size", "32")
    assert rc == 2 and "london-small" in err and "render-default" in err
    assert "train junc" not in err
    from bsdpipe.store.warehouse import Warehouse
    from bsdpipe.vision.models import list_models

    assert [m["name"] for m in list_models(Warehouse(root).current("london-small"))] == ["tiny"]


# ---------------------------------------------------------------------------------------
# datasets, streams, quiet output, GIS outputs, the viewer
# ---------------------------------------------------------------------------------------

def _same_steps(a: dict, b: dict) -> None:
    assert _estimates(a) == _estimates(b)
    assert [s["capture_id"] for s in a["steps"]] == [s["capture_id"] for s in b["steps"]]
    assert a["final"] == b["final"] and a["localised_at"] == b["localised_at"]


def test_a_dataset_in_one_command_equals_one_sequence_at_a_time(case, capsys, tmp_path):
    root, route = case
    data = route.parent
    out = tmp_path / "out"
    r = _json(capsys, "locate", "--warehouse", str(root), "--city", "london-small", "--images",
              str(data), "--model", "tiny", "--workers", "2", "--truth", "truth.csv",
              "--out", str(out), "--keep-steps")
    names = ["route-000", "route-001", "route-002"]
    assert r["sequences"] == 3 and r["located"] == 3 and r["failed"] == 0
    assert [x["sequence"] for x in r["rows"]] == names and r["captures"] == 3 * STEPS
    assert sorted(p.name for p in out.iterdir()) == names + ["summary.csv", "summary.json"]
    assert not list(tmp_path.glob(".tmp-*"))
    for name, res in zip(names, r["results"]):
        alone = _locate(capsys, root, data / name, "--truth", str(data / name / "truth.csv"))
        _same_steps(res, alone)
        assert json.loads((out / name / "locate.json").read_text())["steps"] == res["steps"]
    summ = _rows(out / "summary.csv")
    assert [x["sequence"] for x in summ] == names
    assert [float(x["error_m"]) for x in summ] == [x["error_m"] for x in r["rows"]]
    assert r["radius_coverage"]["steps"] == 3 * STEPS

    # one worker gives the same; a manifest with a sequence column is the same dataset
    one = _json(capsys, "locate", "--warehouse", str(root), "--city", "london-small",
                "--images", str(data), "--model", "tiny", "--workers", "1", "--keep-steps")
    rows = []
    for name in names:
        for m in _rows(data / name / "manifest.csv"):
            rows.append({"sequence": name, **m, "file": f"{name}/{m['file']}"})
    big = _write(data / "all.csv", rows, list(rows[0]))
    try:
        by_col = _json(capsys, "locate", "--warehouse", str(root), "--city", "london-small",
                       "--images", str(big), "--model", "tiny", "--keep-steps")
    finally:
        big.unlink()
    assert [x["sequence"] for x in by_col["rows"]] == names
    for a, b, c in zip(r["results"], one["results"], by_col["results"]):
        assert _estimates(a) == _estimates(b) == _estimates(c)

    # a sequence that cannot be located is a row with its reason; the others are located
    bad = tmp_path / "mixed"
    bad.mkdir()
    (bad / "a").symlink_to(data / "route-000")
    (bad / "b").mkdir()
    _write(bad / "b" / "manifest.csv", [{"pano_id": "x", "file": "x.jpg", "yaw_deg": "1"}],
           ["pano_id", "file", "yaw_deg"])
    rc, text, err = _cli(capsys, "locate", "--warehouse", str(root), "--city", "london-small",
                         "--images", str(bad), "--model", "tiny")
    assert rc == 1 and "no usable capture" in text and re.search(r"^  a +12 ", text, re.M)


def test_a_stream_equals_the_sequence(case, capsys, tmp_path, monkeypatch):
    import io

    root, route = case
    batch = _locate(capsys, root, route)
    lines = []
    for m in _rows(route / "manifest.csv"):
        lines.append(json.dumps({**m, "file": str(Path(route.name) / m["file"])}))
    lines.insert(3, "this is not json")
    monkeypatch.chdir(route.parent)
    monkeypatch.setattr("sys.stdin", io.StringIO("\n".join(lines) + "\n"))
    rc, out, err = _cli(capsys, "locate", "--warehouse", str(root), "--city", "london-small",
                        "--images", "-", "--model", "tiny", "-q")
    assert rc == 0, err
    recs = [json.loads(x) for x in out.strip().splitlines()[:-1]]
    assert out.strip().splitlines()[-1].startswith("final:")
    assert recs[3] == {"capture_id": "line 4", "rejected": recs[3]["rejected"]}
    steps = [x for x in recs if "step" in x]
    assert [tuple(json.dumps(s[k]) for k in EST_KEYS) for s in steps] == _estimates(batch)

    # a folder followed until it is idle: the same steps
    monkeypatch.chdir(tmp_path)
    rc, out, err = _cli(capsys, "locate", "--warehouse", str(root), "--city", "london-small",
                        "--images", str(route), "--model", "tiny", "--follow",
                        "--idle-timeout", "0.3", "-q")
    assert rc == 0, err
    steps = [json.loads(x) for x in out.strip().splitlines()[:-1]]
    assert [tuple(json.dumps(s[k]) for k in EST_KEYS) for s in steps] == _estimates(batch)


def test_quiet_before_or_after_the_command(case, capsys):
    root, route = case
    args = ["locate", "--warehouse", str(root), "--city", "london-small", "--images",
            str(route), "--model", "tiny"]
    rc, loud, _ = _cli(capsys, *args)
    assert rc == 0 and len(loud.strip().splitlines()) > STEPS
    for argv in (["-q", *args], [*args, "-q"], ["--quiet", *args]):
        rc, out, err = _cli(capsys, *argv)
        assert rc == 0 and len(out.strip().splitlines()) == 1 and out.startswith("final:")
        assert out.strip() in loud


def test_geopackage_layers_keep_their_types(case, capsys, tmp_path):
    import pyogrio

    root, route = case
    out = tmp_path / "o"
    r = _locate(capsys, root, route, "--truth", str(route / "truth.csv"), "--out", str(out))
    g = out / "locate.gpkg"
    layers = {name: kind for name, kind in pyogrio.list_layers(g)}
    assert layers == {"steps": "Point", "track": "LineString", "true_track": "LineString"}
    pts = pyogrio.read_dataframe(g, layer="steps")
    for c in ("step", "node_id", "location_id", "candidates"):
        assert str(pts[c].dtype) == "int64", c
    assert str(pts["localised"].dtype) == "bool" and str(pts["radius_m"].dtype) == "float64"
    assert pts["step"].tolist() == list(range(1, STEPS + 1))
    assert pts["capture_id"].tolist() == [s["capture_id"] for s in r["steps"]]
    assert pts.crs.to_epsg() == 4326
    track = pyogrio.read_dataframe(g, layer="track")
    if r["first_localised"] is not None and r["first_localised"] < STEPS:
        assert track["from_step"].tolist() == [r["first_localised"]]
        assert str(track["from_step"].dtype) == "int64"
        assert len(track.geometry[0].coords) == STEPS - r["first_localised"] + 1
    else:
        assert len(track) == 0
    true = pyogrio.read_dataframe(g, layer="true_track")
    truth = _rows(route / "truth.csv")
    assert np.allclose(true.geometry[0].coords, [[float(t["lon"]), float(t["lat"])]
                                                 for t in truth])


def test_view_a_locate_run(case, capsys, tmp_path):
    root, route = case
    out = tmp_path / "o"
    _locate(capsys, root, route, "--truth", str(route / "truth.csv"), "--out", str(out))
    v = _json(capsys, "view", "--warehouse", str(root), "--locate", str(out))
    page = Path(v["out"])
    assert page == out / "view.html" and v["steps"] == STEPS and v["method"] == "hmm+heading"
    html = page.read_text()
    assert "OpenStreetMap" in html and '"run":"locate"' in html
    rc, _, err = _cli(capsys, "view", "--warehouse", str(root), "--locate", str(tmp_path))
    assert rc == 2 and "no locate.json" in err


def test_radius_calibrated_on_tuning_sequences(case, capsys, tmp_path):
    root, route = case
    data = route.parent
    cal = tmp_path / "radius.json"
    r = _json(capsys, "locate", "--warehouse", str(root), "--city", "london-small", "--images",
              str(data), "--model", "tiny", "--truth", "truth.csv", "--calibrate-radius",
              str(cal), "--keep-steps")
    saved = json.loads(cal.read_text())
    assert r["calibration"]["path"] == str(cal) and saved["level"] == 0.95
    assert sum(saved["samples"].values()) == 3 * STEPS
    from bsdpipe.vision.locate_radius import challenge_threshold

    # the in-map challenger's threshold, from the same tuning steps (each with its evidence)
    assert all(s["in_map_evidence"] is not None for res in r["results"] for s in res["steps"][1:])
    assert saved["challenge_below"] == challenge_threshold(r["results"])
    c = _json(capsys, "locate", "--warehouse", str(root), "--city", "london-small", "--images",
              str(data), "--model", "tiny", "--truth", "truth.csv", "--radius-calibration",
              str(cal), "--keep-steps")
    assert c["radius"]["calibrated"] and c["radius"]["scale"] == saved["scale"]
    from bsdpipe.vision.locate import RadiusCalibration

    k = RadiusCalibration.load(cal)
    for res in c["results"]:
        for s in res["steps"]:
            # both numbers are printed to 0.1 m: the radius's own rounding plus its scale
            # times the mass radius's
            scale = (k.scale or {}).get(s["state"], k.pooled)
            assert s["radius_m"] == pytest.approx(k.radius(s["state"], s["mass_radius_m"]),
                                                  abs=0.05 * (1 + scale) + 1e-9)
    # on its own tuning steps the conformal radius holds the truth >= 95 % of the time
    # (per state with its own scale; "not in this map" steps use the pooled one)
    cov = c["radius_coverage"]
    assert cov["steps"] == 3 * STEPS
    for st, v in cov["per_state"].items():
        if st in saved["scale"] and st != "not in this map":
            assert v["coverage"] >= 0.95, (st, v)
    rc, _, err = _cli(capsys, "locate", "--warehouse", str(root), "--city", "london-small",
                      "--images", str(data), "--model", "tiny", "--calibrate-radius",
                      str(tmp_path / "x.json"))
    assert rc == 2 and "--calibrate-radius needs --truth" in err
    # the tracker fitted beside it, the tuning sequences themselves given as "foreign": a
    # rule qualifies only if it never declares them, so none is declared at the end
    f = _json(capsys, "locate", "--warehouse", str(root), "--city", "london-small", "--images",
              str(data), "--model", "tiny", "--truth", "truth.csv", "--calibrate-radius",
              str(tmp_path / "t.json"), "--calibrate-foreign", str(data))["calibration"]
    from bsdpipe.vision import locate_rule

    fit = f["tracker_fit"]
    assert fit["tried"] == 32 * len(locate_rule.DECLARE) and fit["rule"] == locate_rule.RULE
    if f["tracker"] is not None:
        assert fit["chosen"]["foreign_ever"] == 0 and fit["chosen"]["right_at_end"] == 0
    rc, _, err = _cli(capsys, "locate", "--warehouse", str(root), "--city", "london-small",
                      "--images", str(data), "--model", "tiny", "--calibrate-foreign",
                      str(data))
    assert rc == 2 and "--calibrate-foreign fits the tracker beside the radius" in err
    # the graded observation model: the classifier's logit per grade, fitted on the tuning
    # sequences' true nodes, kept in the calibration and used by a run with it
    gfile = tmp_path / "g.json"
    _json(capsys, "locate", "--warehouse", str(root), "--city", "london-small", "--images",
          str(data), "--model", "tiny", "--truth", "truth.csv", "--calibrate-radius",
          str(gfile), "--observation-model", "graded")
    graded = json.loads(gfile.read_text())["graded"]
    assert graded["source"].startswith(f"{3 * STEPS} tuning captures")
    assert sum(graded["counts"]["junction"]["per_grade"]) == 2 * 3 * STEPS
    g = _json(capsys, "locate", "--warehouse", str(root), "--city", "london-small", "--images",
              str(data), "--model", "tiny", "--truth", "truth.csv", "--radius-calibration",
              str(gfile), "--keep-steps")
    assert [len(x["steps"]) for x in g["results"]] == [STEPS] * 3
    rc, _, err = _cli(capsys, "locate", "--warehouse", str(root), "--city", "london-small",
                      "--images", str(data), "--model", "tiny", "--observation-model", "graded")
    assert rc == 2 and "--observation-model is fitted with --calibrate-radius" in err


def test_phone_images_narrower_than_a_view_give_the_front_bit(case, capsys, tmp_path):
    """60 deg images cut from the centre of the 90 deg forward images: with the default
    (zoom) the front view comes from the sector they show; off: no view at all."""
    root, route = case
    d = tmp_path / "phone"
    (d / "front").mkdir(parents=True)
    man = _rows(route / "manifest-front.csv")
    for m in man:
        im = cv2.imread(str(route / m["file"]))
        w = im.shape[1]
        k = int(round(w * math.tan(math.radians(30)) / math.tan(math.radians(45))))
        a = (w - k) // 2
        cv2.imwrite(str(d / m["file"]), im[a:a + k, a:a + k], [cv2.IMWRITE_JPEG_QUALITY, 95])
    rows = [{**m, "hfov_deg": "60"} for m in man]
    mf = _write(d / "manifest.csv", rows, list(man[0]))
    zoom = _locate(capsys, root, mf)
    off = _locate(capsys, root, mf, "--narrow-views", "off")
    assert zoom["captures"] == off["captures"] == STEPS
    assert all(s["views_seen"] == "F" and s["p"][1:] == [0.5, 0.5, 0.5] for s in zoom["steps"])
    assert all(s["views_seen"] == "" and s["p"] == [0.5] * 4 for s in off["steps"])
    assert any(s["p"][0] != 0.5 for s in zoom["steps"])


def test_captures_that_do_not_fit_the_map_are_not_in_this_map(case, capsys, tmp_path):
    """With an evidence threshold above any log evidence, every step once the 10-step window
    is full is "not in this map" (never localised); below any, none is."""
    from bsdpipe.vision.locate import EVIDENCE_WINDOW, RadiusCalibration

    root, route = case
    for thr, expect in ((1e9, True), (-1e9, False)):
        cal = tmp_path / f"cal{thr:g}.json"
        cal.write_text(json.dumps(RadiusCalibration(evidence_threshold=thr).to_dict()))
        r = _locate(capsys, root, route, "--radius-calibration", str(cal))
        for s in r["steps"]:
            full = s["step"] > EVIDENCE_WINDOW  # step 1 has no evidence (the first capture)
            assert (s["state"] == "not in this map") == (expect and full), s["step"]
            if expect and full:
                assert not s["localised"]
