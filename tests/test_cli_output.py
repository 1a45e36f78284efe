"""CLI output for people and programs: --version, --quiet, --log-format json, progress on a
terminal (rich) and off one (plain log lines), help texts that show the bbox form."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import pytest
from conftest import LONDON_SMALL_BBOX, extract

from bsdpipe.cli import build_parser, main
from bsdpipe.store.parquet_meta import package_version

BSDPIPE = [sys.executable, "-m", "bsdpipe"]
BBOX = "--bbox=" + ",".join(str(x) for x in LONDON_SMALL_BBOX)


def test_version(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0
    assert capsys.readouterr().out.startswith(f"bsdpipe {package_version()} ")


@pytest.mark.parametrize("cmd", ["build", "graph", "run"])
def test_help_shows_the_bbox_form(cmd):
    sub = build_parser()._subparsers._group_actions[0].choices[cmd]
    text = " ".join(sub.format_help().split())
    assert "--bbox=-0.1144,51.5106,-0.0885,51.5223" in text and "negative west" in text


def test_command_table_matches_the_modules():
    """``bsdpipe CMD`` imports only the module of COMMANDS[CMD]: the table must name, for
    every command any cli module registers, the module that registers it."""
    import argparse
    import importlib

    from bsdpipe import cli

    found = {}
    for name in cli.command_modules():
        sub = argparse.ArgumentParser().add_subparsers()
        module = importlib.import_module(f"bsdpipe.cli.{name}")
        if hasattr(module, "register"):
            module.register(sub)
        found.update({c: name for c in sub.choices})
    assert found == cli.COMMANDS
    for cmd in cli.COMMANDS:  # a one-command parser has that command
        assert cmd in build_parser([cmd])._subparsers._group_actions[0].choices


def test_one_search_imports_no_frame_sql_or_orchestration_library(fixture_search_wh):
    """A one-shot ``bsdpipe search`` runs without polars, DuckDB, pandas, Prefect, torch or
    numba (the answer by numpy calls: no compiler, and not even its import), nor the build
    configuration and the route builders."""
    root, city = fixture_search_wh
    code = ("import sys; from bsdpipe.cli import main; "
            f"rc = main(['search', '--warehouse', {root!r}, '--city', {city!r}, '--bsd', "
            "'0000,0101', '--turns', '0', '--json']); "
            "heavy = sorted(m for m in ('polars', 'duckdb', 'pandas', 'prefect', 'torch', 'numba', "
            "'bsdpipe.core.config', 'bsdpipe.stages.routes.write', "
            "'bsdpipe.stages.routes.reference') if m in sys.modules); print('HEAVY', heavy); "
            "sys.exit(rc)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "HEAVY []" in r.stdout and '"results"' in r.stdout


@pytest.fixture(scope="module")
def fixture_search_wh(tmp_path_factory):
    from scale_helpers import search_grid, write_warehouse

    root = tmp_path_factory.mktemp("cli_search_wh")
    nodes, locations, edges = search_grid(4, 3, seed=2)
    write_warehouse(root, "grid", nodes, locations, edges, 4)
    return str(root), "grid"


def test_json_logs_and_quiet(tmp_path):
    osm = str(extract("london"))
    r = subprocess.run([*BSDPIPE, "build", "--city", "a", "--osm", osm, BBOX, "--warehouse",
                        str(tmp_path), "--log-format", "json"], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    lines = [json.loads(ln) for ln in r.stderr.splitlines()]  # every line is one JSON object
    assert {"time", "level", "logger", "message"} <= set(lines[0])
    assert any(x["logger"].startswith("bsdpipe.stages.routes") and "routes" in x["message"]
               for x in lines)
    assert "a v0001" in r.stdout  # the result still goes to stdout
    q = subprocess.run([*BSDPIPE, "build", "--city", "b", "--osm", osm, BBOX, "--warehouse",
                        str(tmp_path), "--quiet"], capture_output=True, text=True, timeout=300)
    assert q.returncode == 0 and q.stderr == "" and "b v0001" in q.stdout
    # errors: one line, as JSON with --log-format json
    e = subprocess.run([*BSDPIPE, "graph", "--city", "c", "--osm", str(tmp_path / "none.pbf"),
                        "--log-format", "json"], capture_output=True, text=True, timeout=60)
    assert e.returncode == 2
    err = [json.loads(ln) for ln in e.stderr.splitlines()]
    assert len(err) == 1 and err[0]["level"] == "ERROR" and "does not exist" in err[0]["message"]


@pytest.mark.skipif(shutil.which("script") is None, reason="needs util-linux `script` for a pty")
def test_rich_progress_on_a_terminal_plain_lines_off_it(tmp_path):
    cmd = " ".join([*BSDPIPE, "build", "--city", "t", "--osm", str(extract("london")), BBOX,
                    "--warehouse", str(tmp_path)])
    log = tmp_path / "tty.log"
    subprocess.run(["script", "-qfec", cmd, str(log)], capture_output=True, timeout=300,
                   check=True)
    tty = log.read_bytes().decode("utf-8", "replace")
    assert "━" in tty and "routes: write" in tty and "40/40" in tty  # a rich bar
    # off a terminal: no bar characters, no carriage-return redraws
    r = subprocess.run([*BSDPIPE, "build", "--city", "t2", "--osm", str(extract("london")), BBOX,
                        "--warehouse", str(tmp_path)], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0 and "━" not in r.stderr and "\r" not in r.stderr
