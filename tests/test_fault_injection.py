"""Damaged published files against every reader, through the CLI.

One copy of the small London clip (``london_small``) with one evaluation run. For each kind
of published file (routes of the query length, graph nodes, graph edges, a map layer, the
manifest) and each kind of damage (a flipped byte, truncation, deletion; for the manifest
also a non-UTF-8 byte, broken JSON and an edited value) every reader runs in-process: search
with both engines, sql, shell, evaluate, export, view. Each must either answer exactly as on
the intact copy or exit 2 with one line on stderr that names the damaged file and says to run
``bsdpipe verify``; the readers that read the file must be among the latter. ``verify
--deep`` reports the damage. (``locate`` is in test_locate_cli.py, beside its model.)
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import re
import shutil
from pathlib import Path

import pytest

from bsdpipe.cli import main
from bsdpipe.search import clear_cache
from bsdpipe.stages.routes.pack import unpack, unpack_turns
from bsdpipe.stages.routes.read import routes_table
from bsdpipe.store import integrity
from bsdpipe.store.warehouse import Warehouse

CITY = "london-small"
LENGTH = 8
SQL = (f"select (select count(*) from routes where length = {LENGTH}) as r, "
       f"(select sum(hash(start, path, d0)) % 1000003 from routes where length = {LENGTH}) as rh, "
       "(select sum(hash(node_id, bsd, heading_deg)) % 1000003 from nodes) as nh, "
       "(select sum(hash(src, dst, turn)) % 1000003 from edges) as eh, "
       "(select count(*) from roads) as roads")


@pytest.fixture(scope="module")
def wh(london_small, tmp_path_factory):
    """(warehouse root, version path, reader argvs) of a private copy of the clip."""
    root = tmp_path_factory.mktemp("fault-wh")
    shutil.copytree(london_small.path.parent, root / CITY, symlinks=True)
    v = Warehouse(root).current(CITY)
    t = routes_table(v, LENGTH)
    r = t.num_rows // 2
    bsd = unpack(*(t.column(c).to_numpy()[r:r + 1] for c in ("d0", "d1", "d2")), LENGTH)[0]
    turns = unpack_turns(t.column("tp").to_numpy()[r:r + 1], LENGTH)[0]
    w = ["--warehouse", str(root), "--city", CITY]
    assert main(["evaluate", *w, "--routes", "2", "--route-len", "10", "--seed", "1",
                 "--run", "fi", "--no-figures", "--no-tracking", "-q"]) == 0
    sql = root / "digest.sql"
    sql.write_text("-- a digest of the views\n" + SQL + "\n")
    q = ["--bsd", ",".join(format(int(b), "04b") for b in bsd),
         "--turns", "".join("1" if x else "0" for x in turns), "-k", "3"]
    out = root / "out"
    for d in "nrsv":
        (out / d).mkdir(parents=True)
    readers = {
        "search-numpy": ["search", *w, *q, "--json"],
        "search-duckdb": ["search", *w, *q, "--engine", "duckdb", "--json"],
        "sql": ["sql", str(sql), *w, "--json"],
        "shell": ["shell", *w, "-c", SQL, "--mode", "csv"],
        "evaluate": ["evaluate", *w, "--routes", "2", "--route-len", "10", "--seed", "1",
                     "--run", "fi-2", "--no-figures", "--no-tracking", "--methods",
                     "bsd+turns", "--json"],
        "export-nodes": ["export", *w, "--layer", "nodes", "--out", str(out / "n" / "n.parquet")],
        "export-roads": ["export", *w, "--layer", "roads", "--out", str(out / "r" / "r.parquet")],
        "export-routes": ["export", *w, "--layer", "routes-sample", "--length", str(LENGTH),
                          "--n", "5", "--out", str(out / "s" / "s.parquet")],
        "view": ["view", *w, "--run", "fi", "--out", str(out / "v" / "v.html")],
    }
    base = {}
    for name, argv in readers.items():  # the answers of the intact copy
        rc, base[name], err = _run(argv, None)
        assert rc == 0, (name, err)
    return root, v.path, readers, base


def _run(argv: list[str], capsys) -> tuple[int, str, str]:
    """(exit status, answer, stderr) of one CLI run in this process, its caches dropped."""
    clear_cache()
    integrity.clear_cache()
    if capsys is None:  # module fixtures have no capsys: capture by hand
        out_buf, err_buf = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(out_buf), contextlib.redirect_stderr(err_buf):
            rc = main([*argv, "-q"])
        out, err = out_buf.getvalue(), err_buf.getvalue()
    else:
        rc = main([*argv, "-q"])
        cap = capsys.readouterr()
        out, err = cap.out, cap.err
    for f in Path(argv[argv.index("--out") + 1]).parent.glob("*") if "--out" in argv else []:
        out += f"\n{f.name}:{f.stat().st_size}"  # exported files change with the answer
    return rc, _normal(out), err


_STAMP = re.compile(r"^\d{4}-\d\d-\d\dT\d\d:\d\d")  # when a run was written


def _normal(text: str) -> str:
    """The answer without the run's own timings."""
    try:
        doc = json.loads(text)
    except ValueError:
        return "\n".join(x for x in text.splitlines() if "seconds" not in x)

    def strip(x):
        if isinstance(x, dict):
            return {k: strip(v) for k, v in x.items() if "seconds" not in k
                    and not (isinstance(v, str) and _STAMP.match(v))}
        return [strip(v) for v in x] if isinstance(x, list) else x
    return json.dumps(strip(doc), sort_keys=True)


def _route_file(vp: Path) -> Path:
    return sorted((vp / "routes").glob(f"length={LENGTH}/bucket=*/*.parquet"))[0]


FILES = {  # kind -> (path in the version, readers that must notice its damage)
    "routes": (_route_file, {"search-numpy", "search-duckdb", "sql", "shell", "export-routes"}),
    "nodes": (lambda vp: vp / "graph" / "nodes.parquet",
              {"search-numpy", "search-duckdb", "sql", "shell", "evaluate", "export-nodes",
               "export-routes", "view"}),
    "edges": (lambda vp: vp / "graph" / "edges.parquet",
              {"search-numpy", "search-duckdb", "sql", "shell", "evaluate", "export-routes",
               "view"}),
    "map": (lambda vp: vp / "map" / "roads.parquet", {"sql", "shell", "export-roads"}),
}
ALL = {"search-numpy", "search-duckdb", "sql", "shell", "evaluate", "export-nodes",
       "export-roads", "export-routes", "view"}


def _flip(data: bytes) -> bytes:
    i = len(data) // 3  # inside the data pages
    return data[:i] + bytes([data[i] ^ 0x5A]) + data[i + 1:]


DAMAGE = {
    "flip": lambda f, data: f.write_bytes(_flip(data)),
    "truncate": lambda f, data: f.write_bytes(data[: len(data) // 2]),
    "delete": lambda f, data: f.unlink(),
}


def _check_readers(wh, capsys, damaged: Path, must_fail: set[str]) -> None:
    root, vp, readers, base = wh
    failed = set()
    for name, argv in readers.items():
        rc, ans, err = _run(argv, capsys)
        lines = [x for x in err.splitlines() if x.strip()]
        if rc == 0:
            assert ans == base[name], f"{name}: a silent wrong answer with {damaged} damaged"
            continue
        failed.add(name)
        assert rc == 2 and len(lines) == 1, (name, rc, err)
        assert "Traceback" not in err and "bsdpipe verify" in lines[0], (name, err)
        assert damaged.name in lines[0], (name, err)
    assert must_fail <= failed, f"readers of {damaged.name} that did not notice: " \
                                f"{sorted(must_fail - failed)}"
    rc = main(["verify", "--warehouse", str(root), "--city", CITY, "--deep", "--json"])
    rep = json.loads(capsys.readouterr().out)
    assert rc == 1 and not rep["ok"] and damaged.name in " ".join(rep["problems"]), rep


@pytest.mark.parametrize("damage", sorted(DAMAGE))
@pytest.mark.parametrize("kind", sorted(FILES))
def test_damaged_file_every_reader(wh, capsys, kind, damage):
    vp = wh[1]
    where, must_fail = FILES[kind]
    f = where(vp)
    data, st = f.read_bytes(), f.stat()
    try:
        DAMAGE[damage](f, data)
        _check_readers(wh, capsys, f, must_fail)
    finally:
        f.write_bytes(data)
        os.utime(f, ns=(st.st_atime_ns, st.st_mtime_ns))


def _edit_value(text: str) -> str:
    m = json.loads(text)
    n = m["stages"]["routes"]["lengths"][str(LENGTH)]
    n["rows"] = int(n["rows"]) + 1  # a digit changed, the JSON still valid
    return json.dumps(m, indent=2, sort_keys=True)


MANIFEST_DAMAGE = {
    "non-utf8": lambda t: t.encode()[:200] + b"\xff" + t.encode()[201:],
    "broken-json": lambda t: t[: len(t) // 2].encode(),
    "edited-value": lambda t: _edit_value(t).encode(),
    "flip": lambda t: _flip(t.encode()),
}


@pytest.mark.parametrize("damage", sorted(MANIFEST_DAMAGE))
def test_damaged_manifest_every_reader(wh, capsys, damage):
    vp = wh[1]
    f = vp / "manifest.json"
    text, st = f.read_text(), f.stat()
    try:
        f.write_bytes(MANIFEST_DAMAGE[damage](text))
        _check_readers(wh, capsys, f, ALL)
    finally:
        f.write_text(text)
        os.utime(f, ns=(st.st_atime_ns, st.st_mtime_ns))


def test_checks_can_be_measured_off(wh, capsys, monkeypatch):
    """BSDPIPE_READ_CHECKS=0 (for the A/B cost benchmark only) turns the checks off: the
    damaged file is read without its checksum being compared (whatever the reader makes of
    it), and the checks come back when the variable goes."""
    vp, readers = wh[1], wh[2]
    f = _route_file(vp)
    data, st = f.read_bytes(), f.stat()
    monkeypatch.setenv(integrity.READ_CHECKS_ENV, "0")
    try:
        f.write_bytes(_flip(data))
        rc, _, err = _run(readers["search-numpy"], capsys)
        assert "checksum differs" not in err, err
        monkeypatch.delenv(integrity.READ_CHECKS_ENV)
        rc, _, err = _run(readers["search-numpy"], capsys)
        assert rc == 2 and "checksum differs" in err and f.name in err, err
    finally:
        f.write_bytes(data)
        os.utime(f, ns=(st.st_atime_ns, st.st_mtime_ns))
