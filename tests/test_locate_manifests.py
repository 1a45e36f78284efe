"""Capture manifest conventions on small real-format samples (CSV tables, JPEGs with EXIF
written by piexif and GPano XMP packets), bad rows included, and the view geometry."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import piexif
import pytest

from bsdpipe.core.errors import InputError
from bsdpipe.vision.locate import (
    LocateConfig,
    capture_views,
    panorama_view_maps,
    perspective_view_maps,
)
from bsdpipe.vision.manifests import Capture, read_exif_folder, read_sequence, read_xmp_gpano
from bsdpipe.vision.panorama import crop_maps


def _jpeg(path, w=128, h=64, seed=0):
    img = np.random.default_rng(seed).integers(0, 255, (h, w, 3), dtype=np.uint8)
    cv2.imwrite(str(path), img)
    return path


def _rat(x, den=100):
    return (int(round(x * den)), den)


def _dms(v):
    v = abs(v)
    d = int(v)
    m = int((v - d) * 60)
    s = (v - d - m / 60) * 3600
    return ((d, 1), (m, 1), _rat(s, 10000))


def _exif_bytes(heading=None, lat=None, lon=None, time=None, f35=None):
    gps, exif = {}, {}
    if heading is not None:
        gps[piexif.GPSIFD.GPSImgDirection] = _rat(heading)
        gps[piexif.GPSIFD.GPSImgDirectionRef] = b"T"
    if lat is not None:
        gps[piexif.GPSIFD.GPSLatitudeRef] = b"N" if lat >= 0 else b"S"
        gps[piexif.GPSIFD.GPSLatitude] = _dms(lat)
        gps[piexif.GPSIFD.GPSLongitudeRef] = b"E" if lon >= 0 else b"W"
        gps[piexif.GPSIFD.GPSLongitude] = _dms(lon)
    if time:
        exif[piexif.ExifIFD.DateTimeOriginal] = time.encode()
    if f35:
        exif[piexif.ExifIFD.FocalLengthIn35mmFilm] = int(f35)
    return piexif.dump({"0th": {}, "Exif": exif, "GPS": gps, "1st": {}})


def _add_xmp(path, props: dict[str, str]):
    """Insert a GPano XMP packet as an APP1 segment after SOI (Adobe XMP spec, part 3)."""
    attrs = " ".join(f'GPano:{k}="{v}"' for k, v in props.items())
    pkt = ('<?xpacket begin="" id="W5M0MpCehiHzreSzNTczkc9d"?><x:xmpmeta xmlns:x="adobe:ns:meta/">'
           '<rdf:RDF xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#"><rdf:Description '
           f'rdf:about="" xmlns:GPano="http://ns.google.com/photos/1.0/panorama/" {attrs}/>'
           '</rdf:RDF></x:xmpmeta><?xpacket end="w"?>').encode()
    payload = b"http://ns.adobe.com/xap/1.0/\x00" + pkt
    buf = path.read_bytes()
    seg = b"\xff\xe1" + (len(payload) + 2).to_bytes(2, "big") + payload
    path.write_bytes(buf[:2] + seg + buf[2:])


def _csv(path, header, rows):
    path.write_text("\n".join([",".join(header)] + [",".join(map(str, r)) for r in rows]) + "\n")
    return path


def _reasons(seq):
    return {r["capture_id"]: r["reason"] for r in seq.rejects}


def test_streetlearn_manifest(tmp_path):
    for i in (0, 1, 2, 5):
        _jpeg(tmp_path / f"p{i}.jpg", seed=i)
    (tmp_path / "p3.jpg").write_bytes(b"this is not an image")
    _csv(tmp_path / "meta.csv", ["pano_id", "lat", "lng", "yaw", "pitch", "roll", "camera_height"],
         [["p2", 40.7, -74.0, 10, 1.5, -0.5, 2.5], ["p0", 40.7, -74.0, 350, 0, 0, 2.5],
          ["p1", 40.7, -74.0, 20, 0, 0, 2.5], ["p3", 40.7, -74.0, 0, 0, 0, 2.5],
          ["p4", 40.7, -74.0, 0, 0, 0, 2.5], ["p5", 40.7, -74.0, "", 0, 0, 2.5]])
    seq = read_sequence(tmp_path / "meta.csv")
    assert seq.convention == "streetlearn"
    assert [c.capture_id for c in seq.captures] == ["p0", "p1", "p2"]  # file-name order
    c2 = seq.captures[2]
    assert (c2.yaw_deg, c2.pitch_deg, c2.roll_deg, c2.lon) == (10.0, 1.5, -0.5, -74.0)
    why = _reasons(seq)
    assert why["p3"].startswith("not a JPEG or PNG")
    assert why["p4"] == "file not found"
    assert why["p5"].startswith("no heading")
    assert any("camera_height" in n for n in seq.notes)


def test_gsv_heading_is_image_yaw(tmp_path):
    _jpeg(tmp_path / "a.jpg")
    _jpeg(tmp_path / "b.jpg")
    _csv(tmp_path / "gsv.csv", ["panoid", "lat", "lng", "heading", "date", "file"],
         [["a", 51.5, -0.1, 91.5, "2019-06", "a.jpg"], ["b", 51.5, -0.1, "north", "2019-06",
                                                          "b.jpg"]])
    seq = read_sequence(tmp_path / "gsv.csv")
    assert seq.convention == "gsv"
    a = seq.captures[0]
    assert a.yaw_deg == 91.5 and a.travel_deg is None and a.heading_deg == 91.5
    assert _reasons(seq)["b"].startswith("bad value")
    assert len(seq.captures) == 1


def test_mapillary_geometry_camera_type_and_order(tmp_path):
    for n in ("m1", "m2", "m3", "m4"):
        _jpeg(tmp_path / f"{n}.jpg", 128 if n != "m3" else 96, 64 if n != "m3" else 72)
    geom = json.dumps({"type": "Point", "coordinates": [11.57, 48.14]}).replace('"', '""')
    rows = [["m2", 30, f'"{geom}"', "spherical", "1600000002000", ""],
            ["m1", 20, f'"{geom}"', "spherical", "1600000001000", ""],
            ["m3", 40, f'"{geom}"', "perspective", "1600000003000", 60],
            ["m4", "", f'"{geom}"', "spherical", "1600000004000", ""]]
    _csv(tmp_path / "mly.csv", ["id", "compass_angle", "computed_geometry", "camera_type",
                                "captured_at", "hfov_deg"], rows)
    seq = read_sequence(tmp_path / "mly.csv")
    assert seq.convention == "mapillary"
    assert [c.capture_id for c in seq.captures] == ["m1", "m2", "m3"]  # by captured_at
    assert seq.captures[0].lon == 11.57 and seq.captures[0].lat == 48.14
    assert seq.captures[2].projection == "perspective" and seq.captures[2].hfov_deg == 60
    assert seq.captures[0].projection == "panorama"
    assert _reasons(seq)["m4"].startswith("no heading")


def test_mapillary_perspective_without_fov_is_rejected(tmp_path):
    _jpeg(tmp_path / "x.jpg", 96, 72)
    _csv(tmp_path / "m.csv", ["id", "compass_angle", "lat", "lon", "camera_type"],
         [["x", 10, 48.1, 11.5, "perspective"]])
    seq = read_sequence(tmp_path / "m.csv")
    assert not seq.captures and "field of view" in seq.rejects[0]["reason"]
    seq = read_sequence(tmp_path / "m.csv", default_hfov_deg=70.0)
    assert seq.captures[0].hfov_deg == 70.0


def test_exif_and_gpano_folder(tmp_path):
    d = tmp_path / "imgs"
    d.mkdir()
    # b: GPano equirectangular with pose; a: plain EXIF heading; c: perspective with 35 mm focal
    for name, kw in (("b", {"time": "2024:05:01 10:00:02"}),
                     ("a", {"heading": 123.4, "lat": 51.5, "lon": -0.1,
                            "time": "2024:05:01 10:00:01"}),
                     ("c", {"heading": 200.0, "time": "2024:05:01 10:00:03", "f35": 26})):
        p = _jpeg(d / f"{name}.jpg", 128 if name != "c" else 96, 64 if name != "c" else 72)
        piexif.insert(_exif_bytes(**kw), str(p))
    _add_xmp(d / "b.jpg", {"ProjectionType": "equirectangular", "PoseHeadingDegrees": "271.5",
                           "PosePitchDegrees": "2.0", "PoseRollDegrees": "-1.0"})
    p = _jpeg(d / "d.jpg")  # no heading at all
    piexif.insert(_exif_bytes(time="2024:05:01 10:00:04"), str(p))
    (d / "e.jpg").write_bytes((d / "a.jpg").read_bytes()[:40])  # truncated: unreadable
    seq = read_exif_folder(d)
    assert seq.convention == "exif"
    assert [c.capture_id for c in seq.captures] == ["a", "b", "c"]  # DateTimeOriginal order
    a, b, c = seq.captures
    assert a.yaw_deg == pytest.approx(123.4) and a.lat == pytest.approx(51.5, abs=1e-4)
    assert a.lon == pytest.approx(-0.1, abs=1e-4)
    assert (b.yaw_deg, b.pitch_deg, b.roll_deg, b.projection) == (271.5, 2.0, -1.0, "panorama")
    assert c.projection == "perspective"
    assert c.hfov_deg == pytest.approx(math.degrees(2 * math.atan(36 / 52)))
    why = _reasons(seq)
    assert why["d"].startswith("no heading")
    assert why["e"].startswith("unreadable image")
    assert read_xmp_gpano((d / "b.jpg").read_bytes())["PoseHeadingDegrees"] == "271.5"
    # the folder form goes through read_sequence too (no manifest inside)
    assert [c.capture_id for c in read_sequence(d).captures] == ["a", "b", "c"]


def test_bsdpipe_render_manifest_with_seq_and_odometry(tmp_path):
    for i in range(3):
        _jpeg(tmp_path / f"c{i}.jpg")
    _csv(tmp_path / "manifest.csv", ["seq", "pano_id", "file", "yaw_deg", "distance_m"],
         [[2, "c2", "c2.jpg", 90, 10], [0, "c0", "c0.jpg", 0, ""], [1, "c1", "c1.jpg", 45, 5]])
    seq = read_sequence(tmp_path)
    assert seq.convention == "bsdpipe"
    assert [c.capture_id for c in seq.captures] == ["c0", "c1", "c2"]
    assert [c.distance_m for c in seq.captures] == [None, 5.0, 10.0]
    assert seq.has_headings and not seq.rejects


def test_unknown_convention_is_one_clear_error(tmp_path):
    _csv(tmp_path / "x.csv", ["foo", "bar"], [[1, 2]])
    with pytest.raises(InputError, match="match no known convention"):
        read_sequence(tmp_path / "x.csv")
    with pytest.raises(InputError, match="no such folder"):
        read_sequence(tmp_path / "missing")


def test_level_panorama_views_match_ingest_crops():
    mx, my = panorama_view_maps(512, 256, 64, 90.0, 37.0)
    ex, ey = crop_maps(512, 256, 64, 90.0, 37.0)
    assert np.array_equal(mx, ex) and np.array_equal(my, ey)
    # a pitched camera: the level view's horizon row moves by the pitch (rows per degree)
    _, py = panorama_view_maps(512, 256, 64, 90.0, 0.0, pitch_deg=10.0)
    centre = float(py[32, 32] - ey[32, 32])
    assert centre == pytest.approx(10.0 * 256 / 180.0, abs=0.3)


def test_perspective_coverage_forward_image_sees_only_front():
    img = np.random.default_rng(0).integers(0, 255, (90, 90, 3), dtype=np.uint8)
    cap = Capture("x", None, "perspective", yaw_deg=10.0, hfov_deg=90.0)
    crops, seen = capture_views(img, cap, LocateConfig(crop_size=90))
    assert seen.tolist() == [True, False, False, False]
    # a 90 deg view of a 90 deg image of the same size is the image itself
    assert np.abs(crops[0].astype(int) - img.astype(int)).mean() < 1.0
    # a 170 deg image reaches 85 deg: under half of a side view (45..135 deg) is covered
    _, _, cover = perspective_view_maps(400, 300, 170.0, 64, 90.0, 90.0)
    assert 0.35 < cover < 0.55


def test_radius_calibration_hand_made():
    """Scales from a known set of errors: 100 localised steps with error i m (i = 0..99) and
    mass radius 10 m need scale >= 9.5 to hold 95 % of them (conformal rank 96 of 100)."""
    from bsdpipe.vision.locate import RadiusCalibration, fit_radius, radius_coverage

    steps = [{"state": "localised", "error_m": float(i), "mass_radius_m": 10.0,
              "log_evidence": -1.0} for i in range(100)]
    steps += [{"state": "searching", "error_m": 50.0, "mass_radius_m": 100.0,
               "log_evidence": -2.0} for _ in range(10)]  # too few: the pooled scale
    cal = fit_radius([{"steps": steps}], min_samples=30)
    assert cal.scale["localised"] == pytest.approx(9.5)
    assert "searching" not in cal.scale and cal.samples == {"localised": 100, "searching": 10}
    assert cal.radius("localised", 10.0) == pytest.approx(95.0)
    assert cal.radius("localised", 0.0) == pytest.approx(47.5)  # floor 5 m x 9.5
    assert cal.radius("searching", 100.0) == pytest.approx(cal.pooled * 100.0)
    assert RadiusCalibration(scale={"localised": 1e-6}).radius("localised", 0.0) == 5.0
    for s in steps:
        s["radius_m"] = cal.radius(s["state"], s["mass_radius_m"])
    cov = radius_coverage([{"steps": steps}])
    assert cov["per_state"]["localised"] == {"steps": 100, "coverage": 0.96}
    # evidence: 110 steps -> 101 windows of 10; the 1 % quantile of their means
    assert cal.evidence_threshold is not None and -2.0 <= cal.evidence_threshold <= -1.0


def test_challenge_threshold_is_the_quantile_of_right_windows():
    """The challenger threshold: the 1 % quantile of the in-map evidence summed over every 5
    consecutive steps whose estimate is right and P(in map) >= 0.5; windows with a wrong
    step, or P below 0.5, are left out; never above 0."""
    from bsdpipe.vision.locate_radius import challenge_sums, challenge_threshold

    def step(e, err=0.0, p=0.99):
        return {"state": "localised", "error_m": err, "mass_radius_m": 5.0,
                "in_map_evidence": e, "p_in_map": p, "log_evidence": -1.0}

    # 0 .. 104 nats a step: window sums 10, 15, ...; one wrong step (20 m > 5 m) and one at
    # P = 0.3 each remove the five windows they are in
    steps = [step(float(i)) for i in range(105)]
    steps[50] = step(50.0, err=20.0)
    steps[80] = step(80.0, p=0.3)
    sums = challenge_sums(steps)
    assert len(sums) == 101 - 10 and sums[0] == 10.0
    assert 5 * 46 + 10 not in sums and 5 * 45 + 10 in sums and 5 * 51 + 10 in sums
    assert challenge_threshold([{"steps": steps}]) == 0.0  # all positive: at most 0
    neg = [step(-float(i) / 5.0) for i in range(105)]  # sums -(i + 2) for window i
    thr = challenge_threshold([{"steps": neg}])
    assert thr == pytest.approx(float(np.quantile([-(i + 2.0) for i in range(101)], 0.01)))
    assert challenge_threshold([{"steps": neg[:20]}]) is None  # 16 windows: too few
    assert challenge_threshold([{"steps": [dict(s, in_map_evidence=None) for s in neg]}]) \
        is None  # no in-map model


def test_tracker_rule_counts_and_choice():
    """The tracker fit's counts on hand-made replays (mass, P(in map), misfit, error) and its
    choice: the most right at the end among the qualifying rows, ties to the cautious."""
    from bsdpipe.vision.locate_rule import choose, score

    right = [(0.2, 0.1, False, 0.0), (0.999, 0.96, False, 0.0)]
    late = [(0.999, 0.85, False, 0.0), (0.999, 0.85, False, 0.0)]
    once_wrong = [(0.995, 0.92, False, 80.0), (0.999, 0.99, False, 0.0)]
    misfit = [(0.999, 0.99, True, 0.0)]
    foreign = [[(0.999, 0.6, False, None)]]
    s = score([right, late, misfit], foreign, None, None, 0.95)  # the product rule
    assert s == {"right_at_end": 1, "wrong_ever": 0, "foreign_ever": 0, "qualified": True}
    s = score([right, late], foreign, 0.99, 0.8, 0.95)
    assert s["right_at_end"] == 2 and s["qualified"]
    assert score([right, late], foreign, 0.99, 0.5, 0.95)["foreign_ever"] == 1
    assert score([once_wrong], [], 0.99, 0.9, 0.95)["wrong_ever"] == 1
    assert score([once_wrong], [], 0.999, 0.95, 0.95)["qualified"]
    base = {"prior_nats": 12.0, "challenge_below": None, "challenger_min": 20,
            "mass_min": None, "p_in_min": None, "wrong_ever": 0, "foreign_ever": 0}
    rows = [dict(base, right_at_end=40, qualified=True),
            dict(base, prior_nats=6.0, right_at_end=45, qualified=True, mass_min=0.99,
                 p_in_min=0.8),
            dict(base, prior_nats=9.0, right_at_end=45, qualified=True, mass_min=0.99,
                 p_in_min=0.8, challenge_below=-6.0),
            dict(base, prior_nats=9.0, right_at_end=45, qualified=True, mass_min=0.99,
                 p_in_min=0.8),
            dict(base, prior_nats=3.0, right_at_end=48, qualified=False)]
    # 45 right: the larger prior (9), then the higher challenger threshold (the fitted -2.5)
    assert choose(rows, -2.5) == {"prior_nats": 9.0, "challenger_min": 20, "mass_min": 0.99,
                                  "p_in_min": 0.8}
    assert choose(rows, -7.0)["challenge_below"] == -6.0
    assert choose([dict(r, qualified=False) for r in rows], -2.5) is None


def test_tracker_rule_jumps_are_spliced_tuning_sequences():
    """A jump: sequence i's first captures, then sequence i+1's from the jump on, with the
    truth of each capture; a fix held wrongly after the jump is counted."""
    from types import SimpleNamespace

    from bsdpipe.vision.locate_rule import jump_wrong, splice

    def seq(tag):
        caps = [SimpleNamespace(capture_id=f"c{i}") for i in range(4)]
        return caps, [f"{tag}p{i}" for i in range(4)], [f"{tag}s{i}" for i in range(4)]

    home = {"a": seq("a"), "b": seq("b"), "short": ([], [], [])}
    truths = {n: [{"capture_id": f"c{i}", "lon": i, "tag": n} for i in range(4)]
              for n in ("a", "b")}
    jumps, jt = splice(home, truths, at=2)
    assert sorted(jumps) == ["a+b", "b+a"]
    caps, probs, seen = jumps["a+b"]
    assert probs == ["ap0", "ap1", "bp2", "bp3"] and seen[2] == "bs2"
    assert [t["tag"] for t in jt["a+b"]] == ["a", "a", "b", "b"]
    held = [(0.999, 0.99, False, 0.0)] * 2 + [(0.999, 0.99, False, 300.0)] * 2
    doubt = [(0.999, 0.99, False, 0.0)] * 2 + [(0.0, 0.99, False, 300.0)] * 2
    assert jump_wrong([held, doubt], None, None, 0.95, at=2) == 1
    assert jump_wrong([held], 0.999, 0.995, 0.95, at=2) == 0


def test_radius_calibration_file_is_checked(tmp_path):
    from bsdpipe.core.errors import InputError
    from bsdpipe.vision.locate import RadiusCalibration

    p = tmp_path / "cal.json"
    p.write_text(json.dumps(RadiusCalibration(scale={"localised": 2.0}, pooled=1.5,
                                              challenge_below=-2.5).to_dict()))
    assert RadiusCalibration.load(p).radius("searching", 10.0) == 15.0
    assert RadiusCalibration.load(p).challenge_below == -2.5
    assert RadiusCalibration.load(p).tracker is None  # files without one: unchanged
    t = {"prior_nats": 6.0, "challenger_min": 10, "mass_min": 0.99, "p_in_min": 0.9}
    p.write_text(json.dumps(RadiusCalibration(tracker=t).to_dict()))
    assert RadiusCalibration.load(p).tracker == t
    for bad in ({"prior": 6.0}, {"mass_min": 0.99}, {"mass_min": 2.0, "p_in_min": 0.9}):
        p.write_text(json.dumps({**RadiusCalibration().to_dict(), "tracker": bad}))
        with pytest.raises(InputError, match="not a radius calibration"):
            RadiusCalibration.load(p)
    p.write_text("[1, 2]")
    with pytest.raises(InputError, match="not a radius calibration"):
        RadiusCalibration.load(p)
    with pytest.raises(InputError, match="file not found"):
        RadiusCalibration.load(tmp_path / "none.json")


def test_manifest_paths_outside_the_folder_are_decided_from_the_text():
    from bsdpipe.vision.manifests import outside_folder

    inside = ["a.jpg", "sub/a.jpg", "sub/../a.jpg", "./a.jpg"]
    outside = ["../a.jpg", "sub/../../a.jpg", "/etc/shadow", "..", "C:/x.jpg"]
    assert not any(outside_folder(Path("imgs"), f) for f in inside)
    assert all(outside_folder(Path("imgs"), f) for f in outside)
