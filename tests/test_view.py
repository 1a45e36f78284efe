"""The localisation viewer: its data against the evaluation run, and the page in a real browser.

The browser test opens the page in Debian's Chromium (Playwright, headless), checks that it
loads nothing from the network, that the drawn elements match the data at the first step, after
moving the slider to the last step and while playing, and saves a screenshot into docs/.
It is skipped when Chromium or Playwright is missing, unless BSDPIPE_REQUIRE_BROWSER=1 (CI).
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from bsdpipe.cli import main
from bsdpipe.core.errors import InputError
from bsdpipe.view import view_data, write_view
from bsdpipe.view.browser import chromium_path

REPO = Path(__file__).resolve().parents[1]
RUN = "view-test"


def run_dir(v):
    from bsdpipe.store import artifacts

    return artifacts.resolve(v, "eval", RUN)[0]


@pytest.fixture(scope="module")
def evaluated(london_small):
    root = london_small.path.parent.parent
    assert main(["evaluate", "--warehouse", str(root), "--city", "london-small", "--routes", "10",
                 "--route-len", "20", "--seed", "2", "--run", RUN, "--no-figures"]) == 0
    return london_small


def test_view_data_follows_the_run(evaluated):
    v = evaluated
    d = view_data(v, RUN, route=None)
    res = pl.read_parquet(run_dir(v) / "results.parquet").filter(
        (pl.col("route_id") == d["route"]) & (pl.col("method") == "bsd+turns")).sort("step")
    assert d["method"] == "bsd+turns" and len(d["steps"]) == res.height == 20
    tests = pl.read_parquet(run_dir(v) / "test_routes.parquet")
    loc = pl.read_parquet(v.stage_path("graph/nodes.parquet")).sort("node_id")["location_id"]
    nodes = tests.filter(pl.col("route_id") == d["route"]).sort("step")["node_id"].to_numpy()
    assert d["true_route"] == loc.to_numpy()[nodes].tolist()
    for s, row in zip(d["steps"], res.iter_rows(named=True)):
        assert s["est_bsd"] == format(row["est_bsd"], "04b")
        if s["best"] is not None:
            # the best route of length n ends at the run's best location
            assert len(s["best"]) == s["step"] and s["best"][-1] == row["best_location"]
        # the candidate search reproduces the run's best Hamming distance and tie count
        if row["found"]:
            assert s["candidate_best"] == row["hamming"]
            best_locs = [c for c in s["candidates"] if c[1] == 0]
            assert s["best_routes"] >= sum(c[2] for c in best_locs)
            assert min(s["best_routes"], 10) == row["n_best"]  # the run counts ties in its top 10
            if s["best_routes"] <= 2000:
                assert sum(c[2] for c in best_locs) == s["best_routes"]
            assert row["best_location"] in [c[0] for c in best_locs]
    # default route: the first one localised correctly under the run's criterion
    lt = pl.read_parquet(run_dir(v) / "localisation.parquet").filter(
        (pl.col("method") == "bsd+turns") & (pl.col("criterion") == d["criterion"]) &
        pl.col("correct"))
    assert d["route"] == lt["route_id"].min() and d["correct"] is True
    assert d["localised_at"] == lt.filter(pl.col("route_id") == d["route"])["localised_at"][0]
    assert "OpenStreetMap" in d["attribution"]
    with pytest.raises(InputError, match="no evaluation run"):
        view_data(v, "nope")
    with pytest.raises(InputError, match="`method` 'xyz'"):
        view_data(v, RUN, method="xyz")


def test_page_is_self_contained(evaluated, tmp_path):
    r = write_view(evaluated, RUN, tmp_path / "p.html", route=0, method="bsd")
    text = Path(r["out"]).read_text()
    assert r["method"] == "bsd" and r["steps"] == 20
    # no external scripts, styles, images or fonts; Leaflet inlined with its licence
    assert not re.search(r"""<(script|link|img)[^>]+(src|href)=""", text)
    assert "url(images/" not in text and "sourceMappingURL" not in text
    assert 'version="1.9.4"' in text or "1.9.4" in text
    assert "BSD 2-Clause License" in text and "OpenStreetMap contributors" in text
    data = json.loads(re.search(r'<script type="application/json" id="bsd-data">(.*?)</script>',
                                text, re.S).group(1))
    assert data["route"] == 0 and data["query"] == "bsd"


def _browser_or_skip():
    need = os.environ.get("BSDPIPE_REQUIRE_BROWSER") == "1"
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        if need:
            raise
        pytest.skip("playwright not installed")
    if chromium_path() is None:
        if need:
            pytest.fail("BSDPIPE_REQUIRE_BROWSER=1 but no /usr/bin/chromium")
        pytest.skip("no Chromium (apt-get install chromium)")


def test_viewer_in_headless_chromium(evaluated, tmp_path):
    _browser_or_skip()
    from bsdpipe.view.browser import open_page

    r = write_view(evaluated, RUN, tmp_path / "view.html")
    data = view_data(evaluated, RUN, r["route"])
    W = len(data["steps"])
    with open_page(r["out"]) as (page, requests):
        count = lambda sel: page.locator(sel).count()  # noqa: E731
        # map layers are drawn from the warehouse: one SVG path per layer
        assert count("path.bsd-road") == 1 and count("path.bsd-building") == 1
        assert count("path.bsd-true") == 1 and count("path.bsd-here") == 1
        st = page.evaluate("window.bsdView.state()")
        assert st["step"] == 1 and st["steps"] == W
        assert count("path.bsd-cand") == st["candidates"] == len(data["steps"][0]["candidates"])
        assert count("path.bsd-cand-d0") == sum(1 for c in data["steps"][0]["candidates"]
                                                if c[1] == 0)
        assert page.locator("#bsd-label").inner_text() == f"step 1 / {W}"
        # the road outline really is on screen: a road path with a long "d" attribute
        assert len(page.locator("path.bsd-road").get_attribute("d")) > 1000
        # move the slider with the keyboard, as a user would: End -> the last step
        page.locator("#bsd-step").focus()
        page.keyboard.press("End")
        st = page.evaluate("window.bsdView.state()")
        last = data["steps"][-1]
        assert st["step"] == W and page.locator("#bsd-step").input_value() == str(W)
        assert count("path.bsd-cand") == len(last["candidates"])
        assert st["best_points"] == (len(last["best"]) if last["best"] else 0)
        assert st["locked"] == (data["localised_at"] is not None)
        assert "localised at step" in page.locator("#bsd-status").inner_text()
        # candidates shrink from the first step to the last (more observations)
        assert len(last["candidates"]) < len(data["steps"][0]["candidates"])
        # one step back with the arrow key, then the localisation step by the slider
        page.keyboard.press("ArrowLeft")
        assert page.evaluate("window.bsdView.state()")["step"] == W - 1
        at = data["localised_at"]
        page.locator("#bsd-step").fill(str(at))
        st = page.evaluate("window.bsdView.state()")
        assert st["step"] == at and st["locked"]
        assert "(correct)" in page.locator("#bsd-status").inner_text()
        page.evaluate("window.bsdView.show(1)")
        assert not page.evaluate("window.bsdView.state()")["locked"]
        # play: the step advances by itself, pause stops it
        page.locator("#bsd-play").click()
        page.wait_for_function("window.bsdView.state().step >= 3", timeout=10_000)
        page.locator("#bsd-play").click()
        st = page.evaluate("window.bsdView.state()")
        assert not st["playing"] and st["step"] >= 3
        assert "OpenStreetMap" in page.locator(".leaflet-control-attribution").inner_text()
        page.evaluate(f"window.bsdView.show({max(1, at - 2)})")
        page.wait_for_timeout(200)
        png = tmp_path / "viewer_test.png"
        page.screenshot(path=str(png))
        assert not requests, f"the page requested {requests}"
    head = png.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n"
    w, h = int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
    assert (w, h) == (1280, 860)
    assert np.frombuffer(png.read_bytes(), np.uint8).size > 20_000


def test_view_cli(evaluated, tmp_path, capsys):
    root = str(evaluated.path.parent.parent)
    out = tmp_path / "v.html"
    assert main(["view", "--warehouse", root, "--city", "london-small", "--run", RUN,
                 "--route", "1", "--out", str(out), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["route"] == 1 and r["out"] == str(out) and out.is_file()
    assert len(r["candidates_per_step"]) == 20
    assert main(["view", "--warehouse", root, "--city", "london-small", "--run", RUN,
                 "--route", "99", "--out", str(tmp_path / "w.html")]) == 2
    assert "--route 99" in capsys.readouterr().err and not (tmp_path / "w.html").exists()


def test_view_every_method_of_a_run(evaluated, tmp_path):
    """The forward filters keep no route key (best_start -1): the page shows their best
    location per step, with no route line."""
    root = evaluated.path.parent.parent
    assert main(["evaluate", "--warehouse", str(root), "--city", "london-small", "--routes", "3",
                 "--route-len", "10", "--seed", "4", "--run", "ext", "--no-figures",
                 "--methods", "bsd+turns,hmm,hmm+heading,hmm+odometry,hmm+viterbi,hmm+edge",
                 "-q"]) == 0
    from bsdpipe.store import artifacts

    res = pl.read_parquet(artifacts.resolve(evaluated, "eval", "ext")[0] / "results.parquet")
    for m in sorted(res["method"].unique().to_list()):
        d = view_data(evaluated, "ext", route=0, method=m)
        rows = res.filter((pl.col("route_id") == 0) & (pl.col("method") == m)).sort("step")
        assert [s["best_location"] for s in d["steps"]] == rows["best_location"].to_list()
        if m != "bsd+turns":
            assert all(s["best"] is None for s in d["steps"])
        r = write_view(evaluated, "ext", tmp_path / f"{m}.html", route=0, method=m)
        assert r["method"] == m and r["steps"] == 10
