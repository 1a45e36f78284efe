"""Every on-disk name of a warehouse version below its stage folders: graph files, route
partitions and their globs, scratch folders. Nothing else in the library spells them.

(The version-level layout, ``<city>/vNNNN``, ``current``, ``manifest.json``, stage folders and
atomic ``.tmp-`` stage folders, belongs to :mod:`bsdpipe.store.warehouse`.)
"""

from __future__ import annotations

import os
from pathlib import Path

GRAPH_FILES = ("locations", "nodes", "edges")
GRAPH_META = "graph.json"
#: scratch folder (inside a version) for route shards being built
ROUTES_WORK_DIR = "_routes_work"
#: scratch folder inside a graph stage being written (spilled blocks; removed before the
#: stage is renamed into place)
GRAPH_WORK_DIR = "_work"
#: prefix of a stage folder being written (renamed into place when complete)
TMP_PREFIX = ".tmp-"
ROUTE_PART = "part-0.parquet"


def graph_file(folder: Path, name: str) -> Path:
    """``graph/<name>.parquet`` (name in GRAPH_FILES) or ``graph/graph.json``."""
    return folder / (name if name.endswith(".json") else f"{name}.parquet")


def graph_work(folder: Path, name: str) -> Path:
    """``<graph stage being written>/_work/<name>.parquet``: the graph stage's scratch."""
    return folder / GRAPH_WORK_DIR / f"{name}.parquet"


def map_work(folder: Path, name: str) -> Path:
    """``<map stage being written>/_work/<name>``: the map stage's scratch."""
    return folder / GRAPH_WORK_DIR / name


def length_dir(routes_root: Path, length: int) -> Path:
    """``length=N`` (a plain integer, so that hive partitioning in DuckDB, polars and pyarrow
    types it as an integer). Versions written before used zero-padded ``length=NN``: when
    only that folder exists it is returned, so they are still read."""
    plain = routes_root / f"length={int(length)}"
    padded = routes_root / f"length={int(length):02d}"
    return padded if not plain.is_dir() and padded.is_dir() else plain


def bucket_dir(routes_root: Path, length: int, bucket: int) -> Path:
    """``length=N/bucket=B`` (plain integers; the zero-padded ``bucket=BB`` of older versions
    when only that exists)."""
    base = length_dir(routes_root, length)
    plain = base / f"bucket={int(bucket)}"
    padded = base / f"bucket={int(bucket):02d}"
    return padded if not plain.is_dir() and padded.is_dir() else plain


def route_part(routes_root: Path, length: int, bucket: int) -> Path:
    return bucket_dir(routes_root, length, bucket) / ROUTE_PART


def length_glob(routes_root: Path, length: int) -> str:
    """Glob of one length's files (hive columns ``length`` and ``bucket`` come from the path)."""
    return str(length_dir(routes_root, length) / "bucket=*" / "*.parquet")


def length_files(routes_root: Path, length: int, bucket: int | None = None) -> list[Path]:
    base = (length_dir(routes_root, length) if bucket is None
            else bucket_dir(routes_root, length, bucket))
    return sorted(base.glob("**/*.parquet")) if base.is_dir() else []


def all_routes_glob(routes_root: Path) -> str:
    return str(routes_root / "length=*" / "bucket=*" / "*.parquet")


def has_route_files(routes_root: Path) -> bool:
    return routes_root.is_dir() and any(routes_root.glob("length=*/bucket=*/*.parquet"))


def partial_routes(version_path: Path) -> list[str]:
    """Names of half-written routes folders left by an interrupted build."""
    out = sorted(p.name for p in version_path.glob(f"{TMP_PREFIX}routes-*"))
    return out + ([ROUTES_WORK_DIR] if (version_path / ROUTES_WORK_DIR).is_dir() else [])


def scratch_file(target: Path, pid: int | None = None) -> Path:
    """A hidden sibling of ``target`` to write first and rename onto it."""
    return target.with_name(f".{target.name}.tmp-{os.getpid() if pid is None else pid}")


# -- artifacts: kept per city, outside its versions ---------------------------------------
#: ``<city>/artifacts/<kind>/<name>/`` holds models, estimates, panorama sets, evaluation runs
ARTIFACTS_DIR = "artifacts"
#: each artifact folder's record of what it was made from
ARTIFACT_META = "artifact.json"
#: the estimates table inside an estimates artifact
ESTIMATES_FILE = "estimates.parquet"
ARTIFACT_KINDS = ("models", "estimates", "panoramas", "eval", "derived", "route-estimates")
#: classified captures of the city-scale evaluation's routes (one table per artifact)
ROUTE_ESTIMATES = "route-estimates"
ROUTE_ESTIMATES_FILE = "estimates.parquet"


def artifact_dir(city_path: Path, kind: str, name: str) -> Path:
    return city_path / ARTIFACTS_DIR / kind / name


def artifact_tmp(final: Path, n: int = 0) -> Path:
    """A hidden sibling of an artifact folder to write first and rename into place."""
    return final.with_name(f"{TMP_PREFIX}{final.name}-{os.getpid()}-{n}")


def legacy_artifact(version_path: Path, kind: str, name: str) -> Path:
    """Where older builds kept an artifact: inside the version it was made on."""
    if kind == "estimates":
        return version_path / "estimates" / f"{name}.parquet"
    if kind == "panoramas":
        return version_path / ("panoramas" if name == "default" else f"panoramas-{name}")
    return version_path / kind / name

#: extracts derived by applying OSM changes (``<city>/extracts/<sha256[:16]>.osm.pbf``)
EXTRACTS_DIR = "extracts"


def extracts_dir(city_path: Path) -> Path:
    return Path(city_path) / EXTRACTS_DIR
