"""The DuckDB engine: ``sql/search/*.sql`` over the Parquet partitions, every value bound."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from bsdpipe.core.resources import load_sql
from bsdpipe.search.query import pack_descriptors, pack_turns, parse_descriptor, parse_turns
from bsdpipe.search.stage import CACHE_LOCK, RoutesStage, bucket_for, routes_stage
from bsdpipe.store import integrity, layout
from bsdpipe.store.warehouse import Version

# -- duckdb engine --------------------------------------------------------------------------
_con = None


def connection():
    global _con
    import duckdb

    with CACHE_LOCK:
        if _con is None:
            _con = duckdb.connect()
            # Parquet footers cached across queries: a point query then costs one row group
            # read instead of re-parsing the file metadata (measured ~13 -> ~4.5 ms, London
            # length 40). Versions are immutable folders, so the cache cannot go stale.
            _con.execute("SET parquet_metadata_cache = true")
        return _con


def close_connection() -> None:
    """Close the process's DuckDB connection (a new one opens at the next query)."""
    global _con
    with CACHE_LOCK:
        if _con is not None:
            _con.close()
        _con = None


def _execute(con, sql: str, params: dict[str, Any], stage: RoutesStage, n: int):
    """``con.execute`` of a search over the route files of length n; a file DuckDB cannot
    read becomes the one damaged-file error."""
    import duckdb

    try:
        return con.execute(sql, params).fetchnumpy()
    except duckdb.Error as e:
        raise integrity.damaged(stage.length_dir(n), f"DuckDB cannot read it: "
                                f"{str(e).splitlines()[0]}", stage.version.path) from None


def duckdb_one(stage: RoutesStage, n: int, q: np.ndarray, tp: int | None, k: int
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if stage.rows(n) == 0:
        return np.empty(0, np.uint32), np.empty(0, np.uint64), np.empty(0, np.int32)
    params: dict[str, Any] = {"glob": stage.glob(n), "length": int(n), "q0": int(q[0]),
                              "q1": int(q[1]), "q2": int(q[2]), "k": int(k)}
    if tp is None:
        sql = load_sql("search/candidates_any.sql")
    else:
        sql = load_sql("search/candidates.sql")
        params.update(bucket=bucket_for(tp, stage.n_buckets(n)), tp=int(tp))
    # DuckDB does not verify Parquet page checksums: the files are compared with the
    # manifest's record instead (the one bucket a turn-filtered query reads)
    integrity.check_read(stage.length_dir(n) if tp is None else
                         layout.bucket_dir(stage.root, n, params["bucket"]))
    con = connection()
    with CACHE_LOCK:
        res = _execute(con, sql, params, stage, n)
    return (res["start"].astype(np.uint32), res["path"].astype(np.uint64),
            res["hamming"].astype(np.int32))


def explain(version: Version | str | Path, descriptor: Any, turns: Any = None, k: int = 10) -> str:
    """EXPLAIN ANALYZE of the DuckDB query for one search (files and row groups scanned)."""
    import duckdb

    stage = routes_stage(version)
    bsd = parse_descriptor(descriptor)
    n = len(bsd)
    stage.check_length(n)
    t = parse_turns(turns, n)
    if stage.rows(n) == 0:
        return f"no routes of length {n} in {stage.version.path}: nothing to scan."
    q = pack_descriptors(bsd[None, :])[0]
    params: dict[str, Any] = {"glob": stage.glob(n), "length": n, "q0": int(q[0]),
                              "q1": int(q[1]), "q2": int(q[2]), "k": int(k)}
    if t is None:
        sql = load_sql("search/candidates_any.sql")
    else:
        tp = int(pack_turns(t[None, :])[0])
        sql = load_sql("search/candidates.sql")
        params.update(bucket=bucket_for(tp, stage.n_buckets(n)), tp=tp)
    integrity.check_read(stage.length_dir(n))
    con = connection()
    with CACHE_LOCK:
        try:
            rows = con.execute("EXPLAIN ANALYZE " + sql, params).fetchall()
        except duckdb.Error as e:
            raise integrity.damaged(stage.length_dir(n), f"DuckDB cannot read it: "
                                    f"{str(e).splitlines()[0]}", stage.version.path) from None
    return "\n".join(str(r[1]) for r in rows)


def duckdb_batch(stage: RoutesStage, n: int, qw: np.ndarray, tps: np.ndarray | None, k: int
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    import pyarrow as pa

    if stage.rows(n) == 0:
        e = np.empty(0, np.int64)
        return e, e.astype(np.uint32), e.astype(np.uint64), e.astype(np.int32)
    cols = {"qid": pa.array(np.arange(len(qw), dtype=np.int32)),
            "q0": pa.array(qw[:, 0]), "q1": pa.array(qw[:, 1]), "q2": pa.array(qw[:, 2])}
    if tps is not None:
        cols["tp"] = pa.array(np.asarray(tps, dtype=np.uint64))
        sql = load_sql("search/candidates_batch.sql")
    else:
        sql = load_sql("search/candidates_any_batch.sql")
    integrity.check_read(stage.length_dir(n))
    con = connection()
    with CACHE_LOCK:
        con.register("search_queries", pa.table(cols))
        try:
            res = _execute(con, sql, {"glob": stage.glob(n), "length": int(n), "k": int(k)},
                           stage, n)
        finally:
            con.unregister("search_queries")
    qid = res["qid"].astype(np.int64)
    start = res["start"].astype(np.uint32)
    path = res["path"].astype(np.uint64)
    ham = res["hamming"].astype(np.int32)
    o = np.lexsort((path, start, ham, qid))
    return qid[o], start[o], path[o], ham[o]
