#!/usr/bin/env bash
# Read exported GeoParquet / GeoPackage layers with DuckDB's spatial extension. The extension
# binary must match the DuckDB version exactly and cannot be downloaded offline, so this uses
# a throwaway venv with the PyPI packages duckdb==1.5.5 + duckdb-extension-spatial==1.5.5.
# Usage: scripts/check_duckdb_spatial.sh EXPORT_DIR   (files LAYER.parquet / LAYER.gpkg)
set -euo pipefail
dir=${1:?usage: $0 EXPORT_DIR}
venv=${SPATIAL_VENV:-/tmp/bsdpipe-duckdb-spatial}
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv"
  "$venv/bin/pip" install -q "duckdb==1.5.5" "duckdb-extension-spatial==1.5.5" 2>&1 | grep -v "is ignored" || true
fi
"$venv/bin/python" - "$dir" <<'PY'
import glob, sys, duckdb, duckdb_extension_spatial as s
ext = glob.glob(s.__path__[0] + "/extensions/*/spatial.duckdb_extension")[0]
con = duckdb.connect(config={"allow_unsigned_extensions": True})
con.execute(f"load '{ext}'")
d = sys.argv[1]
for f in sorted(glob.glob(f"{d}/*.parquet")):
    n, types, x0, y0 = con.sql(
        f"select count(*), string_agg(distinct st_geometrytype(geometry)::varchar, ','), "
        f"min(st_xmin(geometry)), min(st_ymin(geometry)) from read_parquet('{f}')").fetchall()[0]
    g = f[:-len(".parquet")] + ".gpkg"
    ng = con.sql(f"select count(*) from st_read('{g}')").fetchall()[0][0] if glob.glob(g) else None
    print(f"{f.split('/')[-1]:<28} rows {n:>6}  {types:<22} min lon/lat {x0:.5f} {y0:.5f}"
          f"  gpkg rows {ng}")
PY
