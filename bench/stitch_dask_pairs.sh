#!/usr/bin/env bash
# Two alternating side-by-side pairs of stitched 100x London (120 tiles, 14 passes): one process
# (`bsdpipe stitch --workers 2`) vs a local 2-worker Dask build (`flows/stitch_city.py --dask
# local:2`), pair 1 one process first, pair 2 Dask first; prints each pair's Dask / one-process
# ratios of build wall, user and system CPU, the load, and whether the partition hashes match.
#   usage: bench/stitch_dask_pairs.sh CHECKOUT [OUT_DIR]   (SOURCES_WAREHOUSE: a warehouse with london)
#          bench/stitch_dask_pairs.sh --summary OUT_DIR       (the ratios of pairs already run into OUT_DIR)
# Each build runs under nice -n 5; ~8-20 min a pair on this machine, depending on the load.
set -euo pipefail
P=${PYTHON:-/work/main/.venv/bin/python}
SRC=${SOURCES_WAREHOUSE:-/work/scratch-perf2/whs}
if [ "${1:-}" != "--summary" ]; then
CO=$(cd "${1:?checkout}" && pwd)
OUT=${2:-$(mktemp -d)}
mkdir -p "$OUT"
export PYTHONPATH=$CO PREFECT_HOME=$OUT/prefect PREFECT_SERVER_ANALYTICS_ENABLED=false \
  PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS=90
for pair in "1 library,local" "2 local,library"; do
  set -- $pair
  echo "pair $1 ($2) start $(date -u +%H:%M:%S) $(uptime | sed 's/.*load/load/')" >&2
  nice -n 5 "$P" "$CO/bench/stitch_dask.py" --sources-warehouse "$SRC" --sources london \
    --tiles 120 --city st100 --modes "$2" --out "$OUT/pair$1" --json "$OUT/pair$1.json" \
    > "$OUT/pair$1.log" 2>&1
done
else
OUT=${2:?out dir}
fi
"$P" - "$OUT" <<'PY'
import json, sys
from pathlib import Path
out = Path(sys.argv[1])
print(f"{'pair':<5}{'one proc: build s, user, sys':<34}{'Dask: build s (x), user (x), sys (x)':<52}{'load one / Dask':<20}hash")
for k in (1, 2):
    if not (out / f"pair{k}.json").exists():
        print(f"{k:<5}(not run)")
        continue
    r = json.loads((out / f"pair{k}.json").read_text())
    b = {x["mode"]: x for x in r["builds"]}
    o, d = b["library"], b["local"]
    rat = lambda key: d[key] / o[key]
    print(f"{k:<5}{o['build_wall_s']:.1f}, {o['cpu_user_s']:.1f}, {o['cpu_sys_s']:.1f}".ljust(39)
          + f"{d['build_wall_s']:.1f} ({rat('build_wall_s'):.2f}x), {d['cpu_user_s']:.1f} "
            f"({rat('cpu_user_s'):.2f}x), {d['cpu_sys_s']:.1f} ({rat('cpu_sys_s'):.2f}x)".ljust(52)
          + f"{o['load_avg_start']}-{o['load_avg_end']} / {d['load_avg_start']}-{d['load_avg_end']}  ".ljust(22)
          + ("same " if r["same_partition_hash"] else "DIFFERENT ") + o["partition_hash"][:8])
    for name, x in (("one proc", o), ("Dask", d)):  # the breakdown, where the checkout records it
        t, pc = x.get("tasks") or {}, x.get("process_cpu") or {}
        if t:
            print(f"     {name}: passes span {t['span_s']} s, tail alone {t['tail_alone_s']} s, "
                  f"in passes user {t['user_s']} sys {t['sys_s']}; gaps per process "
                  f"{[q['gaps_s'] for q in t['processes']]} s; "
                  + "; ".join(f"{role} user/sys before|during|after "
                              f"{v['before'][0]}/{v['before'][1]}|{v['during'][0]}/{v['during'][1]}|"
                              f"{v['after'][0]}/{v['after'][1]}"
                              for role, v in pc.items() if role in ("main", "worker", "prefect_server")))
        if x.get("flow"):
            print(f"     {name}: flow " + ", ".join(f"{k} {v}" for k, v in x["flow"].items()))
PY
