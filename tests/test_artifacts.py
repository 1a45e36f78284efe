"""Artifacts outside versions: an evaluation run, a model and an estimates table survive forced
rebuilds with keep = 2 and are read with a warning that they were made on an older version;
``estimates import`` maps input ids; ``models list`` and ``--model best``."""

from __future__ import annotations

import json

import polars as pl
import pytest
from conftest import LONDON_SMALL_BBOX, extract
from graphs import capture_tables

from bsdpipe.cli import main
from bsdpipe.store import integrity
from bsdpipe.store.artifacts import Artifacts
from bsdpipe.store.warehouse import Warehouse

CITY = "london-small"  # the name of the session build (conftest.london_small)


def _cli(capsys, *argv) -> tuple[int, str, str]:
    rc = main(list(argv))
    out = capsys.readouterr()
    return rc, out.out, out.err


def _fake_trained_model(v, name: str, acc_junc: float, acc_bgap: float) -> None:
    """A model artifact with real (untrained) weights saved the way ``train`` saves them and
    hand-set held-out accuracies (the ``best`` rule is then known)."""
    from bsdpipe.vision import classify as C
    from bsdpipe.vision.models import held_out_accuracy, software_versions

    metrics = {"junc": {"test_balanced": {"accuracy": acc_junc}},
               "bgap": {"test_balanced": {"accuracy": acc_bgap}}}
    meta = {"arch": "small", "width": 0.5, "input_size": 32, "mean": C.MEAN, "std": C.STD,
            "train_cities": ["elsewhere"], "test_city": CITY, "set": "panoramas",
            "software": software_versions()}
    info = {"arch": "small", "input_size": 32, "width": 0.5, "train_cities": ["elsewhere"],
            "test_city": CITY, "held_out_balanced_accuracy": held_out_accuracy(metrics),
            "software": software_versions()}
    with Artifacts.of(v).write("models", name, v, {"train_cities": {}}, info) as tmp:
        for task in C.TASKS:
            C._save_model(C.build_net("small", 0.5), tmp / f"{task}.pt",
                          {**meta, "task": task, "views": C.TASKS[task]})
        (tmp / "metrics.json").write_text(json.dumps({"metrics": metrics}))


def test_eval_model_estimates_survive_forced_rebuilds_keep_2(tmp_path, capsys, caplog,
                                                            copy_london_small):
    pytest.importorskip("torch")
    from bsdpipe.build import build_city
    from bsdpipe.core.config import LocaliseConfig, preset
    from bsdpipe.evaluate.run import evaluate_city
    from bsdpipe.stages.graph import load_graph
    from bsdpipe.vision.classify import load_model
    from bsdpipe.vision.models import find_model

    root = copy_london_small(tmp_path / "wh")  # v0001: the paper preset on the small clip
    cfg = preset("paper")
    v1 = Warehouse(root).current(CITY)
    assert v1.name == "v0001"
    # 1. an evaluation run
    s = evaluate_city(v1, LocaliseConfig(n_routes=6, route_len=10, seed=3), run="r1",
                      figures=False, show_progress=False)
    assert s["artifact_warnings"] == []
    # 2. an estimates table imported from a file (truth, ids = the graph's input ids)
    nodes = load_graph(v1.stage_path("graph")).nodes
    f = tmp_path / "truth.csv"
    nodes.select("node_id", pl.col("bsd").cast(pl.Int64)).write_csv(f)
    rc, out, err = _cli(capsys, "estimates", "import", "--city", CITY, str(f), "--name", "truth",
                        "--warehouse", str(root), "--json")
    assert rc == 0, err
    assert json.loads(out)["rows"] == nodes.height
    # 3. two models with known held-out accuracies
    _fake_trained_model(v1, "m-low", 0.60, 0.62)
    _fake_trained_model(v1, "m-high", 0.71, 0.69)

    for _ in range(2):
        build_city(root, CITY, extract("london"), cfg, LONDON_SMALL_BBOX, keep=2, force=True)
    city = Warehouse(root).city(CITY)
    cur = city.current()
    assert cur.name == "v0003"
    assert [v.name for v in city.versions()] == ["v0002", "v0003"]  # v0001 was pruned
    assert not v1.path.exists()

    area = Artifacts.of(cur)
    assert area.names("eval") == ["r1"] and area.names("estimates") == ["truth"]
    assert area.names("models") == ["m-high", "m-low"]
    assert json.loads((area.path("eval", "r1") / "summary.json").read_text())["version"] == "v0001"
    assert area.meta("eval", "r1")["origin"]["version"] == "v0001"

    # evaluate with the old estimates: works, says so (warning line + JSON field)
    rc, out, err = _cli(capsys, "evaluate", "--warehouse", str(root), "--city", CITY,
                        "--routes", "6", "--route-len", "10", "--seed", "3",
                        "--estimates", "truth", "--run", "r2", "--no-figures", "--json")
    assert rc == 0, err
    r = json.loads(out)
    (w,) = r["artifact_warnings"]
    assert (w["made_on"], w["current"], w["same_graph"]) == ("v0001", "v0003", True)
    assert "made on v0001" in w["warning"]
    assert any("made on v0001" in rec.getMessage() and rec.levelname == "WARNING"
               for rec in caplog.records)  # logged (stderr under the CLI) as well
    best = next(x for x in r["results"] if x["method"] == "bsd+turns")
    assert best["localised_within"]["10"] > 0  # true BSDs localise some of the routes
    rc, out, _ = _cli(capsys, "evaluate", "--warehouse", str(root), "--city", CITY,
                      "--routes", "6", "--route-len", "10", "--seed", "3",
                      "--estimates", "truth", "--run", "r2", "--no-figures")
    assert rc == 0 and "  warning: estimates table 'truth' was made on v0001" in out

    # models: listed with their origin, `best` by the stated rule, loaded weights-only
    rc, out, err = _cli(capsys, "models", "list", "--city", CITY, "--warehouse", str(root),
                        "--json")
    assert rc == 0, err
    ml = json.loads(out)
    assert ml["best"] == "m-high"
    row = next(m for m in ml["models"] if m["name"] == "m-high")
    assert row["held_out_balanced_accuracy"] == pytest.approx(0.70)
    assert row["made_on"] == "v0001" and row["stale"]["current"] == "v0003"
    assert set(row["software"]) == {"torch", "bsdpipe"}
    folder, entry = find_model(cur, "best")
    assert folder.name == "m-high" and entry["stale"] is not None
    net, meta = load_model(folder, "junc")
    assert meta["input_size"] == 32
    rc, _, err = _cli(capsys, "models", "list", "--city", "nope", "--warehouse", str(root))
    assert rc == 2


def test_estimates_import_maps_capture_ids_and_names_unknown_ids(tmp_path, capsys):
    nodes, edges = capture_tables()
    nodes.write_csv(tmp_path / "nodes.csv")
    edges.write_csv(tmp_path / "edges.csv")
    wh = tmp_path / "wh"
    assert main(["graph", "--nodes", str(tmp_path / "nodes.csv"), "--edges",
                 str(tmp_path / "edges.csv"), "--city", "cap", "--warehouse", str(wh)]) == 0
    capsys.readouterr()
    v = Warehouse(wh).current("cap")
    g = pl.read_parquet(v.stage_path("graph") / "nodes.parquet")
    src = g["source_node_id"].to_list()
    assert src != g["node_id"].to_list()  # the capture ids are not the dense ids
    # FBLR strings keyed by the capture's own ids, in reverse order
    est = pl.DataFrame({"node_id": src[::-1], "bsd": ["1010"] * len(src),
                        "p_front": [0.9] * len(src), "p_back": [0.1] * len(src),
                        "p_left": [0.8] * len(src), "p_right": [0.2] * len(src)})
    est.write_parquet(tmp_path / "est.parquet")
    rc, out, err = _cli(capsys, "estimates", "import", "--city", "cap",
                        str(tmp_path / "est.parquet"), "--warehouse", str(wh), "--json")
    assert rc == 0, err
    r = json.loads(out)
    assert r["name"] == "est" and r["id_column"] == "source_node_id"
    t = pl.read_parquet(r["path"])
    assert t["node_id"].to_list() == g["node_id"].to_list()
    assert (t["bsd"] == 0b1010).all() and t["p_front"].dtype == pl.Float32
    # an id the graph does not have: one line naming the file and the ids; nothing written
    bad = est.with_columns(pl.Series("node_id", [*src[:-1], 987654]))
    bad.write_parquet(tmp_path / "bad.parquet")
    rc, out, err = _cli(capsys, "estimates", "import", "--city", "cap",
                        str(tmp_path / "bad.parquet"), "--warehouse", str(wh))
    assert rc == 2
    assert "bad.parquet: 1 node id(s) not in the graph" in err and "987654" in err
    assert len(err.strip().splitlines()) == 1
    assert not Artifacts.of(v).exists("estimates", "bad")
    rc, _, err = _cli(capsys, "estimates", "import", "--city", "cap",
                      str(tmp_path / "missing.csv"), "--warehouse", str(wh))
    assert rc == 2 and "no such file" in err


def test_artifact_write_is_atomic_and_names_are_checked(tmp_path):
    from bsdpipe.core.errors import InputError

    city = Warehouse(tmp_path).city("c")
    area = Artifacts(city)
    with pytest.raises(InputError):
        area.path("eval", "../x")
    with pytest.raises(InputError):
        area.path("nonsense", "x")
    with area.write("eval", "a", None) as tmp:
        (tmp / "f.txt").write_text("one")
    with pytest.raises(RuntimeError), area.write("eval", "a", None) as tmp:
        (tmp / "f.txt").write_text("two")
        raise RuntimeError("killed half-way")
    assert (area.path("eval", "a") / "f.txt").read_text() == "one"
    assert [p.name for p in area.path("eval", "a").parent.iterdir()] == ["a"]


def test_cities_list_reports_an_unknown_schema_per_city(tmp_path, capsys):
    from bsdpipe.store.warehouse import Warehouse as W

    wh = W(tmp_path / "wh")
    v = wh.city("london").build_dir("x")
    wh.city("london").publish(v)
    m = json.loads(v.path.parent.joinpath("current", "manifest.json").read_text())
    m["schema_version"] = 99
    (v.path.parent / "current" / "manifest.json").write_text(json.dumps(integrity.seal(m)))
    rc, out, err = _cli(capsys, "cities", "list", "--warehouse", str(tmp_path / "wh"), "--json")
    assert rc == 0, err
    rows = {c["name"]: c for c in json.loads(out)["cities"]}
    assert rows["london"]["current"] is None and "schema_version 99" in rows["london"]["problem"]
    assert all(c["problem"] is None for n, c in rows.items() if n != "london")
