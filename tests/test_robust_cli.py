"""bsdpipe robust on a small clip of real London (simulated estimates) and on the real
Wall Street capture graph with a real CNN's estimates (slow)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from bsdpipe.cli import main

WS = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "streetlearn" / "wallstreet5k"


def _run(capsys, *argv):
    rc = main(list(argv))
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def test_robust_cli_simulated_small_london(london_small, capsys):
    root = str(london_small.path.parent.parent)
    rc, out, err = _run(capsys, "robust", "--city", "london-small", "--warehouse", root,
                        "--routes", "12", "--tune-routes", "12", "--captures", "20",
                        "--methods", "hmm+heading", "--models", "assumed,markov",
                        "--temperatures", "1", "--n-temp", "6", "--json")
    assert rc == 0, err
    r = json.loads(out)
    labels = [x["label"] for x in r["results"]]
    assert labels == ["bsd+turns (paper)", "hmm+heading/assumed", "hmm+heading/markov"]
    for x in r["results"]:
        for c in (x["within"]["20"], x["false"], x["never"]):
            assert c["n"] == 12 and c["lo"] <= c["pct"] <= c["hi"]
        # within 40 counts every correct localisation; false + never + correct = 100 %
        assert x["within"]["40"]["k"] + x["false"]["k"] + x["never"]["k"] == 12
    assert 0 <= r["results"][1]["ece"] <= 1
    assert r["motion"]["simulator"]["advance"] != r["motion"]["filter"]["advance"]
    folder = Path(r["path"])
    for f in ("summary.json", "report.md", "reliability.png", "per_route.parquet"):
        assert (folder / f).is_file(), f
    pr = pl.read_parquet(folder / "per_route.parquet")
    assert pr.height == 3 * 12 and set(pr["method"]) == set(labels)
    assert "95 % Wilson" in (folder / "report.md").read_text()


def test_robust_cli_errors(london_small, capsys):
    root = str(london_small.path.parent.parent)
    rc, _, err = _run(capsys, "robust", "--city", "london-small", "--warehouse", root,
                      "--test-routes", "x.parquet")
    assert rc == 2 and "--test-routes needs --estimates" in err and err.count("\n") == 1
    assert "simulated at --q." in err  # the library names keys; the CLI the flags typed
    from bsdpipe.core.errors import InputError
    from bsdpipe.evaluate.robust import evaluate_area

    with pytest.raises(InputError, match="experiment.routes.published needs "
                                         "experiment.world.estimates"):
        evaluate_area(london_small, test_routes="x.parquet", show_progress=False)
    rc, _, err = _run(capsys, "robust", "--city", "london-small", "--warehouse", root,
                      "--methods", "hmm+nope")
    assert rc == 2 and "unknown filter method" in err


@pytest.mark.slow
def test_robust_wallstreet_real_cnn(tmp_path, capsys):
    """Real capture graph, real resnet18 estimates, 60 of the published routes: the errors
    are correlated along routes (the fitted chain's gap persistence is large) and every
    reported number carries its interval."""
    if not (WS / "nodes.parquet").is_file():
        pytest.fail(f"{WS} missing: the slow tests need ../shared/data/streetlearn")
    wh = str(tmp_path / "wh")
    assert main(["graph", "--city", "ws", "--nodes", str(WS / "nodes.parquet"), "--edges",
                 str(WS / "edges.parquet"), "--turn-threshold", "30", "--turn-rule", "gt",
                 "--warehouse", wh]) == 0
    assert main(["routes", "build", "--city", "ws", "--warehouse", wh]) == 0
    assert main(["estimates", "import", "--city", "ws", str(WS / "estimates" / "resnet18.parquet"),
                 "--name", "resnet18", "--warehouse", wh]) == 0
    routes = pl.read_parquet(WS / "test_routes.parquet").filter(pl.col("route_id") < 60)
    routes.write_parquet(tmp_path / "r60.parquet")
    capsys.readouterr()
    rc, out, err = _run(capsys, "robust", "--city", "ws", "--warehouse", wh, "--estimates",
                        "resnet18", "--test-routes", str(tmp_path / "r60.parquet"),
                        "--tune-routes", "80", "--methods", "hmm+heading", "--models",
                        "assumed,markov", "--temperatures", "1,2", "--n-temp", "40", "--json")
    assert rc == 0, err
    r = json.loads(out)
    assert r["routes"] == 60 and r["graph"]["turn_rule"] == ">"
    mk = r["models"]["drawn"]["hmm+heading/markov"]["markov"]
    assert mk["persistence"]["gap"] > 0.1  # correlated errors, measured on the real CNN
    assert r["motion"]["filter"]["advance"] == [0.0, 1.0, 0.0]  # captures are the nodes
    paper, assumed, markov = r["results"]
    assert paper["label"] == "bsd+turns (paper)"
    assert markov["within"]["40"]["pct"] >= paper["within"]["40"]["pct"]
    assert np.isfinite(markov["ece"])


def test_input_keys_become_the_flags_typed():
    from bsdpipe.cli import build_parser, input_flags

    argv = ["locate", "--city", "x", "--images", "d"]
    msg = "`truth` t.csv: file not found; `images` d; `nope` stays; `bsdpipe locate --out` too"
    assert input_flags(msg, build_parser(argv), argv) == (
        "--truth t.csv: file not found; --images d; `nope` stays; `bsdpipe locate --out` too")
