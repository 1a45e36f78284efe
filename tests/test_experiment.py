"""Experiments as configuration (bsdpipe.evaluate.experiment): presets resolve, every key is
checked in one place, each driver through the one entry gives the numbers of its library call
with the same settings (real London clip), and evaluating every method leaves the published
version as it was (``verify --deep``)."""

from __future__ import annotations

import json
from pathlib import Path

import polars as pl
import pytest

from bsdpipe.cli import main
from bsdpipe.core.config import LocaliseConfig
from bsdpipe.core.errors import ConfigError
from bsdpipe.evaluate import experiment as ex


def untimed(x):
    """A result without its timings (seconds, per-step costs): what must be equal."""
    if isinstance(x, dict):
        return {k: untimed(v) for k, v in x.items()
                if not any(t in k for t in ("second", "wall", "cost", "ms_per", "_s"))}
    if isinstance(x, list):
        return [untimed(v) for v in x]
    return x


def same(a, b) -> bool:
    return json.dumps(untimed(a), sort_keys=True) == json.dumps(untimed(b), sort_keys=True)


def test_presets_resolve_and_roundtrip_through_toml(tmp_path):
    assert set(ex.presets()) >= {"paper", "extended", "robust", "cityscale", "loao"}
    for name in ex.presets():
        e = ex.resolve(name)
        assert e.driver == {"loao": "robust"}.get(name, name)
        f = tmp_path / f"{name}.toml"
        f.write_text(ex.to_toml(e))
        assert ex.resolve(None, f) == e  # the written experiment.toml reproduces the run
    c = ex.resolve("cityscale")
    # the published city-scale protocol is the preset's default, not something to retype
    assert (c.routes.seed, c.routes.tuning_count, c.threshold.hold, c.threshold.max_false_pct,
            c.assumptions.prune_mass, c.assumptions.localise_radius_m) == (3, 600, 2, 0.33,
                                                                           1e-7, 0.0)
    assert ex.cityscale_args(c)["rule"] == "hold2"


def test_overrides_are_typed_and_checked_in_one_place():
    e = ex.resolve("robust", overrides=dict([ex.parse_override("routes.count=12"),
                                             ex.parse_override("world.motion=exact"),
                                             ex.parse_override("assumptions.temperatures=[1, 2]")]))
    assert (e.routes.count, e.world.motion, e.assumptions.temperatures) == (12, "exact", (1.0, 2.0))
    assert ex.robust_config(e).temperatures == (1.0, 2.0)
    for over, msg in ((("routes.count", 0), "routes.count must be an integer >= 1"),
                      (("world.q", 0.3), r"world.q = 0.3: a per-bit classifier accuracy is in"),
                      (("world.nope", 1), "unknown key"),
                      (("threshold.bound", "sometimes"), "threshold.bound 'sometimes' unknown"),
                      (("world.observations", "estimated"), "needs estimates"),
                      (("criterion", "untied"), "have no effect with driver 'robust'")):
        with pytest.raises(ConfigError, match=msg):
            ex.resolve("robust", overrides=dict([over]))
    with pytest.raises(ConfigError, match="preset 'nope' unknown"):
        ex.resolve("nope")


def test_paper_driver_equals_the_library_call(london_small):
    from bsdpipe.evaluate.run import evaluate_city

    e = ex.resolve("paper", overrides={"routes.count": 8, "routes.length": 15, "routes.seed": 5,
                                       "run": "exp-paper"})
    a = ex.run(london_small, e, show_progress=False, figures=False)
    b = evaluate_city(london_small, LocaliseConfig(n_routes=8, route_len=15, seed=5),
                      run="lib-paper", figures=False, show_progress=False)
    fa = pl.read_parquet(Path(a["path"]) / "localisation.parquet")
    fb = pl.read_parquet(Path(b["path"]) / "localisation.parquet")
    assert fa.height > 0 and fa.equals(fb)
    assert ex.resolve(None, Path(a["path"]) / "experiment.toml") == e


def test_robust_and_cityscale_drivers_equal_their_library_calls(london_small):
    from bsdpipe.evaluate.cityscale import evaluate_city as city_eval
    from bsdpipe.evaluate.robust import RobustConfig, evaluate_area
    from bsdpipe.evaluate.robust_report import public_summary

    e = ex.resolve("robust", overrides={"routes.count": 6, "routes.tuning_count": 8,
                                        "assumptions.n_temp": 8, "methods": ["hmm+heading"],
                                        "assumptions.models": ["assumed"], "run": "exp-rob"})
    a = ex.run(london_small, e, show_progress=False)
    b = public_summary(evaluate_area(london_small, RobustConfig(
        n_routes=6, n_tune=8, n_temp=8, methods=("hmm+heading",), models=("assumed",)),
        show_progress=False))
    assert same(a["results"], b["results"])
    d = Path(a["path"])
    for f in ("experiment.toml", "summary.json", "results.parquet", "report.md",
              "reliability.png", "per_route.parquet"):
        assert (d / f).is_file(), f
    rows = pl.read_parquet(d / "results.parquet")
    assert rows.height > 0 and rows["n"].max() == 6
    assert "observations: simulated" in (d / "report.md").read_text()

    c = ex.resolve("cityscale", overrides={"routes.count": 5, "routes.length": 30,
                                           "routes.tuning_count": 5, "methods": ["bsd+heading"],
                                           "information": False, "run": "exp-city"})
    ca = ex.run(london_small, c, show_progress=False)
    kw = ex.cityscale_args(c)
    cb = city_eval(london_small, show_progress=False, **kw)
    assert same(ca["configs"], cb["configs"]) and same(ca["paper"], cb["paper"])


def test_aliases_are_the_presets_and_errors_name_the_flags(london_small, capsys):
    root = str(london_small.path.parent.parent)
    args = ["--city", "london-small", "--warehouse", root, "--routes", "5", "--tune-routes", "6",
            "--n-temp", "6", "--methods", "hmm+heading", "--models", "assumed", "--json"]
    assert main(["robust", *args, "--run", "alias-a"]) == 0
    a = json.loads(capsys.readouterr().out)
    assert main(["evaluate", "--preset", "robust", "--city", "london-small", "--warehouse", root,
                 "--routes", "5", "--set", "routes.tuning_count=6", "--set",
                 "assumptions.n_temp=6", "--methods", "hmm+heading", "--set",
                 "assumptions.models=assumed", "--run", "alias-b", "--json"]) == 0
    b = json.loads(capsys.readouterr().out)
    assert b["driver"] == "robust"
    assert same(a["results"], b["results"])
    rc = main(["robust", "--city", "london-small", "--warehouse", root, "--tune-routes", "0"])
    err = capsys.readouterr().err
    assert rc == 2 and "--tune-routes must be an integer >= 1" in err and err.count("\n") == 1
    rc = main(["evaluate", "--city", "london-small", "--warehouse", root, "--set", "x"])
    err = capsys.readouterr().err
    assert rc == 2 and "use KEY=VALUE" in err


def test_every_method_leaves_the_published_version_intact(london_small, capsys):
    """Evaluating every method (hmm+field computes the BSD field) writes only artifacts."""
    from bsdpipe.core.methods import known_methods

    root = str(london_small.path.parent.parent)
    before = json.loads(london_small.manifest_path.read_text())
    assert main(["evaluate", "--city", "london-small", "--warehouse", root, "--routes", "4",
                 "--route-len", "12", "--methods", ",".join(known_methods()), "--no-figures",
                 "--run", "every-method", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert {m["method"] for m in out["results"]} == set(known_methods())
    assert json.loads(london_small.manifest_path.read_text()) == before
    assert main(["verify", "--city", "london-small", "--warehouse", root, "--deep",
                 "--json"]) == 0, capsys.readouterr().err


def test_inmap_driver_runs_through_the_one_entry(london_small, capsys):
    root = str(london_small.path.parent.parent)
    assert main(["evaluate", "--preset", "", "--city", "london-small", "--warehouse", root,
                 "--set", "driver=inmap", "--set", "methods=bsd+heading+odometry",
                 "--routes", "6", "--set", "routes.length=60", "--set",
                 "routes.tuning_count=6", "--set", "world.jump_at=30", "--set",
                 "assumptions.evidence_nats=8", "--run", "inmap-t", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["driver"] == "inmap" and r["jump"]["at"] == 30
    assert r["in_map"]["with_model"]["within"]["40"]["n"] == 6
    d = Path(r["path"])
    assert "Knowing when it knows" in (d / "report.md").read_text()
    assert ex.resolve(None, d / "experiment.toml").world.jump_at == 30
    with pytest.raises(ConfigError, match="one filter"):
        ex.run(london_small, ex.resolve(None, overrides={
            "driver": "inmap", "methods": ["bsd+heading", "hmm+odometry"]}))
