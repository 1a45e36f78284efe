"""Peak memory of the map and graph stages, each in a fresh process, and the content digest
of what they wrote (to compare two codes or two settings row for row).

    python bench/stage_memory.py --warehouse WH --city vancouver \\
        --osm ../shared/data/osm/vancouver-2015.osm.pbf [--stages map,graph] [--json out.json]
    python bench/stage_memory.py --digest WH/vancouver/.build-<digest>   # digests only

Each stage runs as ``python bench/stage_memory.py --one STAGE ...`` in a child process;
its peak RSS is the child's ``ru_maxrss`` from ``os.wait4`` (what ``/usr/bin/time -v``
reports as "Maximum resident set size"). The build folder is the one ``bsdpipe build``
would use for these inputs with the default config (``build.plan_build``); a stage already
there is removed first so that it runs. The digest of a stage is a sha256 per table over its
columns' values in row order (the Parquet bytes also hold writer metadata, so files are not
compared byte for byte). ``--one STAGE`` alone runs the stage in this process and prints the
same figures for itself (``self_peak_rss_mb``: its ``ru_maxrss``)."""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

TABLES = {"map": ("roads", "buildings", "junctions"), "graph": ("locations", "nodes", "edges")}


def table_digest(path: Path) -> dict:
    """sha256 over every column's values in row order, and the row count. A column with
    nulls is hashed as its validity bits and its values with the nulls filled (the bytes
    under a null slot, and so the raw buffers, differ with the file's row groups); a column
    without nulls by its buffers, as before."""
    import numpy as np
    import pyarrow as pa
    import pyarrow.parquet as pq

    t = pq.read_table(path)
    h = hashlib.sha256()
    for name in t.column_names:
        h.update(name.encode())
        col = t.column(name).combine_chunks()
        if col.null_count:
            h.update(np.packbits(col.is_valid().to_numpy(zero_copy_only=False)).tobytes())
            fill = ("" if pa.types.is_string(col.type) or pa.types.is_large_string(col.type)
                    else b"" if pa.types.is_binary(col.type) or pa.types.is_large_binary(col.type)
                    else 0)
            col = col.fill_null(pa.scalar(fill, col.type))
        for buf in col.buffers():
            if buf is not None:
                h.update(memoryview(buf))
    return {"rows": t.num_rows, "sha256": h.hexdigest()}


def stage_digest(version_path: Path, stage: str) -> dict:
    return {n: table_digest(version_path / stage / f"{n}.parquet") for n in TABLES[stage]}


def _one(args) -> int:
    from bsdpipe.build import plan_build, start, step_graph, step_map
    from bsdpipe.core.config import Config

    plan = plan_build(args.warehouse, args.city, args.osm, Config())
    v = plan.version
    if v.has_stage(args.one):
        shutil.rmtree(v.stage_path(args.one))
        v.update_manifest(stages={k: s for k, s in (v.manifest().get("stages") or {}).items()
                                  if k != args.one})
    t = time.perf_counter()
    if args.one == "map":
        start(plan)
        step_map(plan)
    else:
        step_graph(plan)
    ru = resource.getrusage(resource.RUSAGE_SELF)
    print(json.dumps({"stage": args.one, "path": str(v.path),
                      "seconds": round(time.perf_counter() - t, 2),
                      "self_peak_rss_mb": round(ru.ru_maxrss / 1024, 1),
                      "self_user_s": round(ru.ru_utime, 2), "self_sys_s": round(ru.ru_stime, 2)}))
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--warehouse", type=Path)
    ap.add_argument("--city")
    ap.add_argument("--osm", type=Path)
    ap.add_argument("--stages", default="map,graph")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--digest", type=Path, help="print the stage digests of this build folder")
    ap.add_argument("--one", choices=("map", "graph"), help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.one:
        return _one(a)
    if a.digest:
        print(json.dumps({s: stage_digest(a.digest, s) for s in TABLES
                          if (a.digest / s).is_dir()}, indent=1))
        return 0
    out = {"city": a.city, "osm": str(a.osm), "load": os.getloadavg(), "stages": {}}
    for stage in a.stages.split(","):
        cmd = [sys.executable, __file__, "--one", stage, "--warehouse", str(a.warehouse),
               "--city", a.city, "--osm", str(a.osm)]
        t = time.perf_counter()
        p = subprocess.Popen(cmd, stdout=subprocess.PIPE)
        _, status, ru = os.wait4(p.pid, 0)
        wall = time.perf_counter() - t
        res = json.loads(p.stdout.read().decode().strip().splitlines()[-1])
        p.stdout.close()
        if os.waitstatus_to_exitcode(status) != 0:
            raise SystemExit(f"stage {stage} failed")
        row = {"peak_rss_mb": round(ru.ru_maxrss / 1024, 1), "wall_s": round(wall, 2),
               "user_s": round(ru.ru_utime, 2), "sys_s": round(ru.ru_stime, 2),
               "stage_s": res["seconds"], "digest": stage_digest(Path(res["path"]), stage)}
        out["stages"][stage] = row
        out["path"] = res["path"]
        print(f"{a.city} {stage}: peak RSS {row['peak_rss_mb']:.0f} MB, {row['wall_s']:.1f} s "
              f"wall ({row['user_s']:.1f} user, {row['sys_s']:.1f} sys), "
              + ", ".join(f"{n} {d['rows']} rows {d['sha256'][:12]}"
                          for n, d in row["digest"].items()), flush=True)
    out["load_after"] = os.getloadavg()
    if a.json:
        a.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
