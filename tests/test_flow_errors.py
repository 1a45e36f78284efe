"""Flow scripts given bad input end in one clear line and exit 2, before any flow run (so no
Prefect server, no traceback, no build folder). One subprocess per script (each ~5 s: the
Prefect import); the other cases call the scripts' ``main`` in-process."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
from conftest import REPO, extract

PY = sys.executable


def _env(tmp_path):
    return {**os.environ, "PREFECT_HOME": str(tmp_path / "prefect"),
            "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
            "PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS": "90"}


def _wh_of(version):
    return str(version.path.parent.parent)


# whole script processes (exit status, one line on stderr, no traceback) for two flows; the
# other flows' checks run in process below, through the same main()
@pytest.mark.parametrize("script,args,expect", [
    ("build_city.py", ["--city", "../x"], "not a plain slug"),
    ("evaluate.py", ["--city", "london-small", "--test-routes", "/nonexistent/r.parquet"],
     "--test-routes /nonexistent/r.parquet: no such file"),
])
def test_flow_script_bad_input_one_line(london_small, tmp_path, script, args, expect):
    wh = _wh_of(london_small)
    before = sorted(os.listdir(wh))
    cp = subprocess.run([PY, str(REPO / "flows" / script), *args, "--warehouse", wh],
                        cwd=tmp_path, env=_env(tmp_path), capture_output=True, text=True,
                        timeout=120)
    out = (cp.stdout + cp.stderr).strip()
    assert cp.returncode == 2, out
    assert len(out.splitlines()) == 1 and "Traceback" not in out, out
    assert out.startswith(script.removesuffix(".py") + ": error: ") and expect in out, out
    assert sorted(os.listdir(wh)) == before
    assert not [p for p in (london_small.path.parent).iterdir() if p.name.startswith(".build-")]


def _main(module, argv, capsys):
    sys.path.insert(0, str(REPO / "flows"))
    mod = __import__(module)
    rc = mod.main(argv)
    return rc, capsys.readouterr().err.strip()


def test_build_city_checks_before_the_flow(tmp_path, capsys):
    wh = tmp_path / "wh"
    nyc = str(extract("nyc"))
    for argv, text in (
            (["--city", "c", "--osm", nyc, "--bbox", "10,10,10.1,10.1"],
             "lies outside the header box"),
            (["--city", "c", "--osm", nyc, "--bbox", "1,2,3"], "expected four numbers"),
            (["--city", "c", "--osm", str(tmp_path / "none.pbf")], "no such file"),
            (["--city", "c", "--osm", nyc, "--keep", "0"], "--keep 0"),
            (["--city", "c", "--osm", nyc, "--preset", "nope"], "unknown config preset"),
            (["--city", "c"], "not in the registry"),
            (["--city", "london", "--bbox=-0.11,51.51,-0.10,51.52"],
             "does not apply to a registry city")):
        rc, err = _main("build_city", [*argv, "--warehouse", str(wh)], capsys)
        assert rc == 2 and text in err and len(err.splitlines()) == 1, (argv, err)
    assert not wh.exists()


def test_other_flows_check_before_the_flow(london_small, tmp_path, capsys):
    wh = _wh_of(london_small)
    cases = [
        ("evaluate", ["--city", "london-small", "--q", "1.5"], "localise.q"),
        ("evaluate", ["--city", "london-small", "--estimates", "nope"], "estimates 'nope'"),
        ("evaluate", ["--city", "paris"], "city 'paris' has no warehouse"),
        ("ingest_panoramas", ["--city", "london-small"], "exactly one of --folder"),
        ("ingest_panoramas", ["--city", "london-small", "--folder", "/nonexistent/panos"],
         "--folder /nonexistent/panos: no such folder"),
        ("ingest_panoramas", ["--city", "london-small", "--render", "nope"],
         "unknown render preset 'nope'"),
        ("ingest_panoramas", ["--city", "london-small", "--render", "default", "--n", "0"],
         "--n 0"),
        ("train_classifiers", ["--train", "london-small", "--test", "london-small",
                               "--epochs", "0"], "epochs must be >= 1"),
        ("train_classifiers", ["--train", ",", "--test", "london-small"], "--train"),
        ("train_classifiers", ["--train", "london-small", "--test", "nowhere"],
         "city 'nowhere' has no warehouse"),
    ]
    for module, argv, text in cases:
        rc, err = _main(module, [*argv, "--warehouse", wh], capsys)
        assert rc == 2 and text in err and len(err.splitlines()) == 1, (module, argv, err)
