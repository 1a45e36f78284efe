"""Scheduled updates from an OSM replication server (minutely / hourly / daily diffs).

A replication server publishes ``state.txt`` (the newest sequence number and its timestamp)
and, per sequence N, ``AAA/BBB/CCC.osc.gz`` and ``AAA/BBB/CCC.state.txt`` (N = AAABBBCCC).
:func:`fetch_update` asks the server (``osmium.replication.server.ReplicationServer``) for
every diff after the sequence an extract is at, merges them into the extract
(:func:`bsdpipe.ingest.changes.merge_into`, header box kept) and records the new state in the
file header (``osmosis_replication_*``, as ``pyosmium-up-to-date`` does) and in the result.

The sequence an extract is at comes from, in order: the replication state recorded by the
version built from it (``manifest.change_set.replication``), the extract's header, or the
caller (``--sequence``).
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any

from bsdpipe.core.errors import InputError
from bsdpipe.ingest.changes import merge_into
from bsdpipe.store.warehouse import sha256_file as sha256

log = logging.getLogger(__name__)

HEADER_URL = "osmosis_replication_base_url"
HEADER_SEQ = "osmosis_replication_sequence_number"
HEADER_TIME = "osmosis_replication_timestamp"


def header_state(extract: str | Path) -> dict[str, Any] | None:
    """The replication state in an extract's header ({server, sequence, timestamp}) or None."""
    import osmium
    import osmium.io as oio

    try:
        r = oio.Reader(str(extract), osmium.osm.NOTHING)
        try:
            h = r.header()
            url, seq, ts = h.get(HEADER_URL), h.get(HEADER_SEQ), h.get(HEADER_TIME)
        finally:
            r.close()
    except RuntimeError as e:
        raise InputError(f"OSM extract {extract}: cannot read its header ({e}).") from None
    if not seq:
        return None
    try:
        return {"server": url or None, "sequence": int(seq), "timestamp": ts or None}
    except ValueError:
        return None


def fetch_update(server: str, sequence: int, base: str | Path, out_dir: str | Path,
                 max_kb: int = 100 * 1024) -> tuple[Path, dict[str, Any]] | None:
    """(new extract, state) with every diff after ``sequence`` (up to ``max_kb`` of unpacked
    changes) applied to ``base``; None when the server has nothing newer. The new file is
    ``<sha256[:16]>.osm.pbf`` under ``out_dir``."""
    from osmium.replication.server import ReplicationServer

    with ReplicationServer(server) as svr:
        newest = svr.get_state_info()
        if newest is None:
            raise InputError(f"replication server {server}: no readable state.txt; check the "
                             "URL (the folder holding state.txt and 000/000/001.osc.gz ...).")
        if sequence >= newest.sequence:
            log.info("replication server %s: at sequence %d, nothing newer", server, sequence)
            return None
        try:
            diffs = svr.collect_diffs(sequence + 1, max_size=max_kb)
        except Exception as e:  # requests' HTTPError for a missing first diff
            raise InputError(f"replication server {server}: diff {sequence + 1} could not be "
                             f"downloaded ({e}); check the URL and `sequence`.") from None
        if diffs is None:
            raise InputError(f"replication server {server}: no diff after sequence {sequence} "
                             "could be downloaded; check the URL and `sequence`.")
        state = svr.get_state_info(diffs.id)
    ts = state.timestamp.strftime("%Y-%m-%dT%H:%M:%SZ") if state is not None else None
    headers = {HEADER_URL: server, HEADER_SEQ: str(diffs.id)}
    if ts:
        headers[HEADER_TIME] = ts
    out_dir = Path(out_dir)
    staged = merge_into(diffs.reader, base, out_dir / f".staged-{os.getpid()}.osm.pbf", headers)
    sha = sha256(staged)
    final = out_dir / f"{sha[:16]}.osm.pbf"
    os.replace(staged, final)
    rec = {"server": server, "from_sequence": sequence + 1, "sequence": int(diffs.id),
           "newest": int(diffs.newest), "timestamp": ts,
           "extract": {"path": str(final), "sha256": sha}, "base": str(Path(base).resolve())}
    log.info("replication %s: applied diffs %d..%d (newest %d) -> %s", server, sequence + 1,
             diffs.id, diffs.newest, final)
    return final, rec
