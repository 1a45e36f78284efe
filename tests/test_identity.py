"""One build identity per city: a registry city builds its registry bbox / config / extract
whether built by the CLI or by the flow (deployment parameters); a city outside the registry
rebuilds what its first build recorded; a differing option is one clear error unless asked
for with --new-identity."""

from __future__ import annotations

import json
import sys

import pytest
from conftest import LONDON_SMALL_BBOX, REPO, extract

from bsdpipe.build import build_city, plan_build, resolve_identity
from bsdpipe.cli import main
from bsdpipe.core.config import preset
from bsdpipe.ingest.identity import IdentityError
from bsdpipe.ingest.registry import load_registry
from bsdpipe.store.identity import identity_path
from bsdpipe.store.warehouse import Warehouse

BBOX = ",".join(str(x) for x in LONDON_SMALL_BBOX)
OTHER = (-0.1010, 51.5125, -0.0950, 51.5150)  # inside the small box: fewer routes
OTHER_ARG = ",".join(str(x) for x in OTHER)


def build(capsys, *args):
    rc = main(["build", *args, "--json"])
    cap = capsys.readouterr()
    return rc, (json.loads(cap.out) if rc == 0 else None), cap.err.strip()


def listing(city_path):
    return sorted(p.name for p in city_path.iterdir())


@pytest.fixture()
def registry(tmp_path, monkeypatch):
    """A registry with one city on the small London clip (the shared file, an absolute path),
    with a config override so that the registry's config is not the CLI's default."""
    f = tmp_path / "cities.toml"
    f.write_text(f"""
[cities.ldn-reg]
title = "small London clip"
bbox = [{", ".join(str(x) for x in LONDON_SMALL_BBOX)}]
preset = "paper"
config.routes = {{ max_len = 30 }}
source = {{ file = "{extract("london")}" }}
""")
    monkeypatch.setenv("BSDPIPE_CITIES", str(f))
    return load_registry(f)


# -- registry city: the CLI and the flow (deployment parameters) build one digest -----------------
def test_registry_city_cli_and_flow_resolve_to_one_digest(registry, tmp_path, capsys):
    sys.path.insert(0, str(REPO / "flows"))
    import deployments
    from build_city import identity as flow_identity

    wh = tmp_path / "wh"
    rc, r, err = build(capsys, "--city", "ldn-reg", "--warehouse", str(wh))
    assert rc == 0, err
    v = Warehouse(wh).current("ldn-reg")
    m = v.manifest()
    # the registry's bbox and config, not the extract's header box and the paper defaults
    assert m["bbox_arg"] == list(LONDON_SMALL_BBOX) and m["config"]["routes"]["max_len"] == 30
    assert max(int(k) for k in r["routes_per_length"]) == 30
    (spec,) = deployments.deployment_specs(registry, ["ldn-reg"], warehouse=wh)
    params = spec["parameters"]
    ident = flow_identity(params["warehouse"], params["city"], params.get("osm_path"),
                          params.get("config"), params.get("preset_name"), params.get("bbox"),
                          False)
    ident = ident.located(resolve_identity(wh, "ldn-reg").osm_path)
    plan = plan_build(params["warehouse"], "ldn-reg", ident.osm_path, ident.cfg, ident.bbox)
    assert plan.digest == m["build_digest"] and plan.skip  # the deployment would skip it
    # the flow given no parameters but the city resolves the same as well
    bare = flow_identity(str(wh), "ldn-reg", None, None, None, None, False)
    assert bare.bbox == ident.bbox and bare.cfg == ident.cfg and bare.origin == "registry"
    rec = json.loads(identity_path(v.path.parent).read_text())
    assert rec["origin"] == "registry" and rec["build_digest"] == m["build_digest"]
    assert rec["overrides"] == {"routes": {"max_len": 30}}
    # rerunning the CLI is skipped (the same identity, the same digest)
    rc, r2, _ = build(capsys, "--city", "ldn-reg", "--warehouse", str(wh))
    assert rc == 0 and r2["skipped"] and r2["version"] == "v0001"


def test_registry_city_refuses_other_options(registry, tmp_path, capsys):
    wh = tmp_path / "wh"
    for args, names in (
            ([f"--bbox={OTHER_ARG}"], ["--bbox " + ",".join(f"{x:g}" for x in OTHER),
                                       "registry " + ",".join(f"{x:g}" for x in LONDON_SMALL_BBOX)]),
            (["--max-len", "40"], ["routes.max_len 40 (registry 30)"]),
            (["--preset", "paper-service"], ["--preset paper-service (registry paper)"]),
            (["--osm", str(extract("nyc"))], [f"--osm {extract('nyc')}",
                                              f"registry {extract('london')}"]),
            ([f"--bbox={OTHER_ARG}", "--new-identity"], ["does not apply to a registry city"])):
        rc, _, err = build(capsys, "--city", "ldn-reg", "--warehouse", str(wh), *args)
        assert rc == 2 and len(err.splitlines()) == 1, (args, err)
        assert "[cities.ldn-reg] of" in err and "edit [cities.ldn-reg]" in err
        for n in names:
            assert n in err, (n, err)
    assert not wh.exists() or not (wh / "ldn-reg").exists()  # nothing written
    # the registry's own file given as --osm is the same identity
    ident = resolve_identity(wh, "ldn-reg", osm=extract("london"), bbox=LONDON_SMALL_BBOX)
    assert ident.origin == "registry" and ident.cfg.routes.max_len == 30


# -- a city outside the registry: its first build's options are its identity -------------------
def test_recorded_bbox_is_rebuilt_and_a_new_one_needs_the_flag(tmp_path, capsys):
    wh = tmp_path / "wh"
    city = Warehouse(wh).city("ldn")
    rc, r1, err = build(capsys, "--city", "ldn", "--osm", str(extract("london")),
                        f"--bbox={BBOX}", "--warehouse", str(wh))
    assert rc == 0 and r1["version"] == "v0001", err
    rec = json.loads(identity_path(city.path).read_text())
    assert rec["bbox"] == list(LONDON_SMALL_BBOX) and rec["origin"] == "options"
    assert rec["osm"] == str(extract("london").resolve()) and rec["preset"] == "paper"
    assert not [p for p in city.path.iterdir() if ".tmp-" in p.name]
    # rerun without --osm and --bbox: the recorded ones (skipped: same digest)
    rc, r2, err = build(capsys, "--city", "ldn", "--warehouse", str(wh))
    assert rc == 0 and r2["skipped"] and r2["version"] == "v0001", err
    # forced: rebuilt with the recorded bbox, not the whole file
    rc, r3, err = build(capsys, "--city", "ldn", "--warehouse", str(wh), "--force")
    assert rc == 0 and r3["version"] == "v0002" and r3["routes_total"] == r1["routes_total"]
    assert city.current().manifest()["bbox_arg"] == list(LONDON_SMALL_BBOX)
    assert city.current().manifest()["build_digest"] == \
        city.versions()[0].manifest()["build_digest"]
    before = listing(city.path)
    # a different bbox: refused, naming both values and the flag; nothing written
    rc, _, err = build(capsys, "--city", "ldn", "--warehouse", str(wh), f"--bbox={OTHER_ARG}")
    assert rc == 2 and len(err.splitlines()) == 1
    assert "--bbox " + ",".join(f"{x:g}" for x in OTHER) in err
    assert "recorded " + ",".join(f"{x:g}" for x in LONDON_SMALL_BBOX) in err
    assert "--new-identity" in err and str(identity_path(city.path)) in err
    # a different preset / config / extract likewise
    for args, text in ((["--preset", "paper-service"], "--preset paper-service (recorded paper)"),
                       (["--spacing", "5"], "graph.spacing_m 5.0 (recorded 10.0)"),
                       (["--osm", str(extract("nyc"))], f"--osm {extract('nyc')}")):
        rc, _, err = build(capsys, "--city", "ldn", "--warehouse", str(wh), *args)
        assert rc == 2 and text in err and len(err.splitlines()) == 1, (args, err)
    assert listing(city.path) == before
    # with the flag: built and recorded; a rerun without options keeps the new bbox
    rc, r4, err = build(capsys, "--city", "ldn", "--warehouse", str(wh), f"--bbox={OTHER_ARG}",
                        "--new-identity")
    assert rc == 0 and r4["version"] == "v0003" and r4["routes_total"] < r1["routes_total"], err
    assert json.loads(identity_path(city.path).read_text())["bbox"] == list(OTHER)
    rc, r5, _ = build(capsys, "--city", "ldn", "--warehouse", str(wh))
    assert rc == 0 and r5["skipped"] and r5["version"] == "v0003"
    # the old bbox is now the one that needs the flag
    rc, _, err = build(capsys, "--city", "ldn", "--warehouse", str(wh), f"--bbox={BBOX}")
    assert rc == 2 and "--new-identity" in err


def test_identity_read_back_from_an_older_manifest(tmp_path, capsys):
    """A city published before identity.json existed: its current manifest is the identity."""
    wh = tmp_path / "wh"
    build_city(wh, "old", extract("london"), preset("paper").replace(graph={"spacing_m": 12.0}),
               LONDON_SMALL_BBOX)
    city = Warehouse(wh).city("old")
    identity_path(city.path).unlink()
    ident = resolve_identity(wh, "old", locate=False)
    assert ident.origin == "recorded" and ident.bbox == LONDON_SMALL_BBOX
    assert ident.cfg.graph.spacing_m == 12.0 and ident.overrides == {"graph": {"spacing_m": 12.0}}
    assert "manifest.json" in ident.where
    rc, r, err = build(capsys, "--city", "old", "--warehouse", str(wh))
    assert rc == 0 and r["skipped"] and r["version"] == "v0001", err
    assert identity_path(city.path).is_file()  # recorded now
    with pytest.raises(IdentityError, match=r"graph.spacing_m 10.0 \(recorded 12.0\)"):
        resolve_identity(wh, "old", preset="paper", locate=False)


def test_first_build_without_osm_is_the_registry_error(tmp_path, capsys):
    rc, _, err = build(capsys, "--city", "nowhere", "--warehouse", str(tmp_path / "wh"))
    assert rc == 2 and "not in the registry" in err and "--osm FILE" in err
    assert not (tmp_path / "wh").exists()
