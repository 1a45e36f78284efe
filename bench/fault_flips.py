"""Random single-byte flips in every kind of published file, against every reader.

A small clip of real London is built (plus, for ``locate``, a second clip that trains a tiny
model on rendered panoramas, and one rendered route to localise). Then, per kind of file
(routes of the query length, graph nodes, graph edges, map layers, the manifest), ``--flips``
times: one byte of a random file of that kind is replaced by another value, every reader
runs as its own process (forked from a parent that has imported everything, so a run costs
the reader's work and not the imports), and the file is restored. Each run is classified:

* ``same``: exit 0 and output identical to the run on the intact warehouse;
* ``clear``: non-zero exit, one line on stderr naming the damaged file and `bsdpipe verify`;
* ``other_error``: non-zero exit and one line on stderr, but not the damaged-file message;
* ``wrong``: exit 0 with another answer (a silent wrong answer);
* ``traceback``: a Python traceback (or more than one stderr line, or a crash);
* ``hang``: no exit within ``--timeout`` seconds.

    python bench/fault_flips.py [--flips 100] [--seed 0] [--work DIR] [--readers a,b]
        [--kinds routes,nodes,edges,map,manifest] [--json OUT]

Map data (c) OpenStreetMap contributors, ODbL 1.0.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import os
import random
import re
import shutil
import signal
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
OSM = Path(os.environ.get("BSDPIPE_DATA", REPO.parent / "shared" / "data" / "osm")) / \
    "london-farringdon-stpauls.osm.pbf"
SMALL_BBOX = (-0.1010, 51.5125, -0.0945, 51.5155)
TRAIN_BBOX = (-0.1040, 51.5170, -0.1000, 51.5195)
CITY = "london-small"
LENGTH = 12  # query length: the routes flips hit files of this length
KINDS = ("routes", "nodes", "edges", "map", "manifest")
SQL = f"""-- fault_flips: a digest of every view the flips can reach
select (select count(*) from routes where length = {LENGTH}) as n_routes,
       (select sum(hash(start, path, tp, d0, d1, d2)) % 1000000007 from routes
         where length = {LENGTH}) as routes_hash,
       (select sum(hash(node_id, location_id, bsd, heading_deg)) % 1000000007 from nodes)
         as nodes_hash,
       (select sum(hash(src, dst, turn)) % 1000000007 from edges) as edges_hash,
       (select count(*) from roads) as n_roads,
       (select count(*) from buildings) as n_buildings,
       (select count(*) from junctions) as n_junctions
"""


def _main_quiet(argv: list[str]) -> int:
    from bsdpipe.cli import main

    with open(os.devnull, "w") as null, contextlib.redirect_stdout(null):
        return main(argv)


def setup(work: Path) -> dict:
    """The warehouse, a query, an evaluation run for ``view``, a model and a route for
    ``locate``; reused when ``work`` already holds them."""
    from bsdpipe.build import build_city
    from bsdpipe.core.config import preset
    from bsdpipe.store.warehouse import Warehouse

    wh = work / "wh"
    done = work / "setup.json"
    if done.is_file():
        return json.loads(done.read_text())
    if wh.exists():
        shutil.rmtree(wh)
    cfg = preset("paper")
    build_city(wh, CITY, OSM, cfg, SMALL_BBOX)
    build_city(wh, "lon-train", OSM, cfg, TRAIN_BBOX)
    w = ["--warehouse", str(wh)]
    for city in ("lon-train", CITY):
        assert _main_quiet(["render", *w, "--city", city, "--n", "40", "--size", "256",
                            "--set", "t", "--workers", "1", "-q"]) == 0
        assert _main_quiet(["ingest-panoramas", *w, "--city", city, "--rendered", "t",
                            "--set", "t", "--crop-size", "48", "--workers", "1", "-q"]) == 0
    assert _main_quiet(["train", *w, "--train-cities", "lon-train", "--test-city", CITY,
                        "--set", "t", "--name", "tiny", "--arch", "small", "--epochs", "1",
                        "--input-size", "32", "--width", "0.5", "--threads", "1", "-q"]) == 0
    seq = work / "seq"
    assert _main_quiet(["render-routes", *w, "--city", CITY, "--out", str(seq), "--routes",
                        "1", "--length", "8", "--size", "256", "--front-hfov", "90",
                        "--seed", "3", "--workers", "1", "-q"]) == 0
    assert _main_quiet(["evaluate", *w, "--city", CITY, "--routes", "4", "--route-len", "15",
                        "--seed", "2", "--run", "view-run", "--no-figures", "-q"]) == 0
    # a query: a stored route of LENGTH with its turns
    from bsdpipe.stages.routes.pack import unpack, unpack_turns
    from bsdpipe.stages.routes.read import routes_table

    v = Warehouse(wh).current(CITY)
    t = routes_table(v, LENGTH)
    r = t.num_rows // 3
    bsd = unpack(*(t.column(c).to_numpy()[r:r + 1] for c in ("d0", "d1", "d2")), LENGTH)[0]
    turns = unpack_turns(t.column("tp").to_numpy()[r:r + 1], LENGTH)[0]
    info = {"warehouse": str(wh), "images": str(seq / "route-000"),
            "bsd": ",".join(format(int(b), "04b") for b in bsd),
            "turns": "".join("1" if x else "0" for x in turns)}
    done.write_text(json.dumps(info))
    return info


def readers(info: dict, work: Path) -> dict[str, tuple[list[str], Path | None]]:
    """name -> (argv, output file whose bytes are part of the answer)."""
    w = ["--warehouse", info["warehouse"], "--city", CITY]
    out = work / "out"
    q = ["--bsd", info["bsd"], "--turns", info["turns"], "-k", "5"]
    return {
        "search-numpy": (["search", *w, *q, "--engine", "numpy", "--json"], None),
        "search-duckdb": (["search", *w, *q, "--engine", "duckdb", "--json"], None),
        "search-numpy-any": (["search", *w, "--bsd", info["bsd"], "-k", "5", "--json"], None),
        "sql": (["sql", str(work / "flip.sql"), *w, "--json"], None),
        "sql-named": (["sql", "route_counts", *w, "--json"], None),
        "shell": (["shell", *w, "-c", SQL, "--mode", "csv"], None),
        "evaluate": (["evaluate", *w, "--routes", "3", "--route-len", "12", "--seed", "1",
                      "--run", "flip-eval", "--no-figures", "--no-tracking", "--json"], None),
        "export-nodes": (["export", *w, "--layer", "nodes", "--out",
                          str(out / "nodes.parquet"), "--json"], out / "nodes.parquet"),
        "export-roads": (["export", *w, "--layer", "roads", "--out",
                          str(out / "roads.parquet"), "--json"], out / "roads.parquet"),
        "export-routes": (["export", *w, "--layer", "routes-sample", "--length", str(LENGTH),
                           "--n", "20", "--out", str(out / "routes.parquet"), "--json"],
                          out / "routes.parquet"),
        "locate": (["locate", *w, "--images", info["images"], "--model", "tiny",
                    "--json"], None),
        "view": (["view", *w, "--run", "view-run", "--out", str(out / "view.html"),
                  "--json"], out / "view.html"),
    }


_VOLATILE = ("seconds", "seconds_per_capture", "elapsed", "time_s", "wall_s", "created", "finished", "written",
             "timings", "timing", "started", "updated")


def _normal(text: str) -> str:
    """The output without values that differ between runs of the same answer."""
    try:
        doc = json.loads(text)
    except ValueError:
        return text

    def strip(x):
        if isinstance(x, dict):
            return {k: strip(v) for k, v in x.items() if k not in _VOLATILE
                    and not (isinstance(v, str) and re.match(r"^\d{4}-\d\d-\d\dT\d\d:", v))}
        if isinstance(x, list):
            return [strip(v) for v in x]
        return x
    return json.dumps(strip(doc), sort_keys=True)


def run_reader(argv: list[str], out_file: Path | None, work: Path, timeout: float
               ) -> tuple[str, int, str, str]:
    """(status, rc, answer, stderr) of one reader in a forked child."""
    so, se = work / "child.out", work / "child.err"
    if out_file is not None and out_file.exists():
        out_file.unlink()
    pid = os.fork()
    if pid == 0:  # child
        code = 1
        try:
            fo = os.open(so, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
            fe = os.open(se, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
            os.dup2(fo, 1)
            os.dup2(fe, 2)
            sys.stdout = os.fdopen(1, "w", closefd=False)
            sys.stderr = os.fdopen(2, "w", closefd=False)
            from bsdpipe.cli import main

            code = main(argv + ["-q"])
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else 1
        except BaseException:  # noqa: BLE001 - what the user would see
            import traceback

            traceback.print_exc()
            code = 99
        finally:
            with contextlib.suppress(Exception):
                sys.stdout.flush()
                sys.stderr.flush()
            os._exit(code)
    t0 = time.monotonic()
    while True:
        wpid, status = os.waitpid(pid, os.WNOHANG)
        if wpid:
            break
        if time.monotonic() - t0 > timeout:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
            return "hang", -9, "", ""
        time.sleep(0.005)
    rc = os.waitstatus_to_exitcode(status)
    out = _normal(so.read_text(errors="replace"))
    if out_file is not None and out_file.is_file():
        out += "\n" + hashlib.sha256(out_file.read_bytes()).hexdigest()
    return "", rc, out, se.read_text(errors="replace")


def classify(rc: int, out: str, err: str, base: str, damaged_rel: str) -> str:
    lines = [x for x in err.splitlines() if x.strip()]
    if "Traceback" in err or rc < 0 or rc >= 99:
        return "traceback"
    if rc == 0:
        return "same" if out == base and not lines else ("same" if out == base else "wrong")
    if len(lines) != 1:
        return "traceback"
    name = Path(damaged_rel).name
    return "clear" if ("bsdpipe verify" in lines[0] and name in lines[0]) else "other_error"


def kind_files(version: Path, kind: str) -> list[Path]:
    if kind == "routes":
        return sorted((version / "routes").glob(f"length={LENGTH}/bucket=*/*.parquet"))
    if kind == "nodes":
        return [version / "graph" / "nodes.parquet"]
    if kind == "edges":
        return [version / "graph" / "edges.parquet"]
    if kind == "map":
        return sorted(p for p in (version / "map").iterdir() if p.is_file())
    return [version / "manifest.json"]


def preload() -> None:
    """Import what the readers import, once, before the children fork."""
    import duckdb  # noqa: F401
    import torch  # noqa: F401

    import bsdpipe.evaluate  # noqa: F401
    import bsdpipe.export.layers  # noqa: F401
    import bsdpipe.search.index  # noqa: F401
    import bsdpipe.view  # noqa: F401
    from bsdpipe.cli import build_parser

    build_parser()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--flips", type=int, default=100, help="flips per kind of file")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--work", type=Path, default=Path("/tmp/bsdpipe-fault-flips"))
    ap.add_argument("--readers", help="comma-separated subset of the readers")
    ap.add_argument("--kinds", default=",".join(KINDS))
    ap.add_argument("--timeout", type=float, default=120.0)
    ap.add_argument("--json", type=Path, help="also write the report here")
    ap.add_argument("--setup-only", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    a.work.mkdir(parents=True, exist_ok=True)
    (a.work / "out").mkdir(exist_ok=True)
    if a.setup_only:
        setup(a.work)
        return
    if not (a.work / "setup.json").is_file():  # in its own process: training uses OpenMP,
        import subprocess  # and a process that used it must not fork

        subprocess.run([sys.executable, __file__, "--work", str(a.work), "--setup-only"],
                       check=True)
    info = setup(a.work)
    (a.work / "flip.sql").write_text(SQL)
    rd = readers(info, a.work)
    preload()
    if a.readers:
        rd = {k: rd[k] for k in a.readers.split(",")}
    from bsdpipe.store.warehouse import Warehouse

    version = Warehouse(info["warehouse"]).city(CITY).current().path
    # the answers on the intact warehouse (each reader twice: they must agree)
    base = {}
    for name, (argv, of) in rd.items():
        answers = []
        for _ in range(2):
            st, rc, out, err = run_reader(argv, of, a.work, a.timeout)
            if rc != 0:
                sys.exit(f"{name} fails on the intact warehouse (rc {rc}): {err[-2000:]}")
            answers.append(out)
        if answers[0] != answers[1]:
            sys.exit(f"{name}: two runs on the intact warehouse differ; cannot compare")
        base[name] = answers[0]
    rng = random.Random(a.seed)
    report: dict = {"flips_per_kind": a.flips, "seed": a.seed, "readers": list(rd),
                    "counts": {}, "examples": []}
    t_start = time.time()
    for kind in a.kinds.split(","):
        files = kind_files(version, kind)
        counts = {r: dict.fromkeys(("same", "clear", "other_error", "wrong", "traceback",
                                    "hang"), 0) for r in rd}
        for i in range(a.flips):
            f = rng.choice(files)
            data = f.read_bytes()
            off = rng.randrange(len(data))
            new = data[off] ^ rng.randrange(1, 256)
            st = f.stat()
            try:
                with open(f, "r+b") as fh:
                    fh.seek(off)
                    fh.write(bytes([new]))
                rel = str(f.relative_to(version))
                for name, (argv, of) in rd.items():
                    status, rc, out, err = run_reader(argv, of, a.work, a.timeout)
                    c = status or classify(rc, out, err, base[name], rel)
                    counts[name][c] += 1
                    if c not in ("same", "clear") and len(report["examples"]) < 60:
                        report["examples"].append({"kind": kind, "file": rel, "offset": off,
                                                   "reader": name, "class": c, "rc": rc,
                                                   "stderr": err[-600:]})
            finally:
                f.write_bytes(data)
                os.utime(f, ns=(st.st_atime_ns, st.st_mtime_ns))
            print(f"{kind} {i + 1}/{a.flips} {time.time() - t_start:.0f}s", file=sys.stderr,
                  flush=True)
        report["counts"][kind] = counts
    tot = {c: sum(v[c] for k in report["counts"].values() for v in k.values())
           for c in ("same", "clear", "other_error", "wrong", "traceback", "hang")}
    report["totals"] = tot
    report["seconds"] = round(time.time() - t_start, 1)
    text = json.dumps(report, indent=1)
    print(text)
    if a.json:
        a.json.write_text(text)


if __name__ == "__main__":
    main()
