"""Route build without scratch (``bsdpipe.stages.passes``): equal to brute force; the same
content hash AND file bytes as the frontier reference builder (``stages.routes.reference``)
whatever the number of passes; the fine ranges of a bucket hold exactly its rows; every
(length, bucket) in exactly one pass within the row limit; no scratch written; a failure
leaves no stage; a key overflow is one clear error."""

from __future__ import annotations

import numpy as np
import pytest
from scale_helpers import (
    SMALL_GRAPHS,
    cfg_m,
    file_digests,
    grid_graph,
    new_version,
    stored_rows,
)

from bsdpipe.core.errors import InputError
from bsdpipe.stages import passes as P
from bsdpipe.stages import routes as R
from bsdpipe.stages.routedfs import FINE, FINE_BITS, fine_range


@pytest.mark.parametrize("make,m", SMALL_GRAPHS)
def test_equals_brute_force(tmp_path, make, m):
    ga = make()
    v = new_version(tmp_path, ga)
    P.build_routes(v, cfg_m(m, bucket_rows=50), workers=2)
    want = R.brute_force_routes(ga, m)
    assert stored_rows(v) == want
    info = R.routes_info(v)
    assert info["builder"] == "stages.passes" and info["total"] == len(want)


def test_same_hash_and_bytes_as_reference_builder_for_any_pass_count(tmp_path, monkeypatch):
    ga = grid_graph(4, 3, 3, seed=2)
    cfg = cfg_m(11, bucket_rows=100)
    ref = new_version(tmp_path / "ref", ga)
    R.write_routes(ref, cfg)  # the frontier reference: other code, other search order
    want_hash, want_files = R.content_hash(ref), file_digests(ref)
    assert len(want_files) > 8
    total = R.routes_info(ref)["total"]
    seen = []
    for i, (limit, workers) in enumerate([(10**9, 1), (total // 2, 2), (total // 5, 2),
                                          (total // 50, 1)]):
        monkeypatch.setattr(P, "pass_rows_limit", lambda cfg, r=limit: r)
        v = new_version(tmp_path / f"p{i}", ga)
        P.build_routes(v, cfg, workers=workers)
        info = R.routes_info(v)
        seen.append(info["n_passes"])
        assert R.content_hash(v) == want_hash
        assert file_digests(v) == want_files
        assert info["max_code_bits"] == R.routes_info(ref)["max_code_bits"]
        assert info["max_path_bits"] == R.routes_info(ref)["max_path_bits"]
        assert not v.stage_path(R.WORK_DIR).exists()  # no scratch at any time (never made)
    assert seen[0] == 1 and len(set(seen)) == len(seen)


def test_pass_plan_covers_every_bucket_once_within_the_limit():
    rng = np.random.default_rng(3)
    m = 9
    totals = rng.integers(0, 40, (m, FINE)).astype(np.int64)
    nbs = {j + 1: 1 << int(rng.integers(6, 10)) for j in range(m)}  # small partitions
    for limit in (totals.sum() + 1, totals.sum() // 5, totals.sum() // 37):
        passes = P.plan_passes(totals, nbs, int(limit))
        biggest = max(u[4] for units in passes for u in units)
        assert -(-int(totals.sum()) // int(limit)) <= len(passes) \
            <= -(-int(totals.sum()) // (int(limit) - biggest))  # next fit: < 1 unit lost a pass
        lengths = [u[0] for units in passes for u in units]
        assert lengths == sorted(lengths, reverse=True)  # longest first: passes stop early
        seen = [(u[0], u[1]) for units in passes for u in units]
        want = [(j + 1, b) for j in range(m) for b in range(nbs[j + 1])]
        assert sorted(seen) == sorted(want)  # every (length, bucket) once
        for units in passes:
            for length, b, a, z, rows in units:
                assert (a, z) == fine_range(b, nbs[length])
                assert rows == int(totals[length - 1, a:z].sum())
            assert sum(u[4] for u in units) <= limit
    # a partition over the limit gets a pass of its own
    nbs[1] = 1
    big = int(totals[0].sum())
    passes = P.plan_passes(totals, nbs, big // 2)
    alone = [units for units in passes if (1, 0) in [(u[0], u[1]) for u in units]]
    assert len(alone) == 1 and len(alone[0]) == 1
    assert all(sum(u[4] for u in units) <= big // 2 for units in passes if units != alone[0])


def test_fine_ranges_hold_exactly_the_bucket():
    rng = np.random.default_rng(0)
    tp = rng.integers(0, 2**63, 5000, dtype=np.uint64)
    h = R.splitmix64(tp) & np.uint64(FINE - 1)
    fine = np.array([int(format(int(x), f"0{FINE_BITS}b")[::-1], 2) for x in h])
    for nb in (1, 2, 8, 64, 1024, 4096):
        b = R.bucket_of(tp, nb)
        for bucket in sorted({0, min(1, nb - 1), nb // 2, nb - 1}):
            lo, hi = fine_range(bucket, nb)
            assert np.array_equal((fine >= lo) & (fine < hi), b == bucket)


def test_failure_while_writing_leaves_no_stage(tmp_path, monkeypatch):
    ga = grid_graph(3, 2, 3, seed=3)
    v = new_version(tmp_path, ga)
    cfg = cfg_m(8, bucket_rows=40)
    calls = []
    orig = P.write_bucket

    def failing(*a, **k):
        calls.append(1)
        if len(calls) == 5:
            raise OSError("disk full")
        return orig(*a, **k)

    monkeypatch.setattr(P, "write_bucket", failing)
    with pytest.raises(OSError, match="disk full"):
        P.build_routes(v, cfg)
    assert not v.has_stage("routes") and not list(v.path.glob(".tmp-routes-*"))
    monkeypatch.setattr(P, "write_bucket", orig)
    P.build_routes(v, cfg)
    assert stored_rows(v) == R.brute_force_routes(ga, 8)


def test_overflow_is_a_clear_error(tmp_path):
    k = 40  # complete digraph: the radix 39^13 of a 14-node route overflows uint64
    src, dst = np.nonzero(~np.eye(k, dtype=bool))
    ga = R.graph_arrays(np.arange(k), np.arange(k), np.zeros(k), src, dst, np.zeros(src.size))
    with pytest.raises(InputError, match="route key overflow"):
        P.count_cells(ga, 15, np.array([0, k // 2, k]), workers=2)
