"""Unsafe or malformed inputs end in one clear error (exit 2 on the CLI), never in code run
from a model file, a huge decode, a traceback, or a silent mix-up of estimates tables."""

from __future__ import annotations

import struct
import zlib

import pytest

from bsdpipe.cli import main as cli_main
from bsdpipe.core.errors import InputError


class _Payload:
    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):  # unpickling this runs open(path, "w"): code from the file
        return (open, (self.path, "w"))


def test_malicious_model_file_refused(tmp_path):
    torch = pytest.importorskip("torch")
    from bsdpipe.vision.classify import load_model

    marker = tmp_path / "pwned"
    torch.save({"meta": _Payload(marker), "state_dict": {}}, tmp_path / "junc.pt")
    with pytest.raises(InputError, match="junc.pt: not a bsdpipe model"):
        load_model(tmp_path, "junc")
    assert not marker.exists()


def test_corrupt_and_wrong_schema_model_files(tmp_path):
    torch = pytest.importorskip("torch")
    from bsdpipe.vision.classify import load_model

    (tmp_path / "junc.pt").write_bytes(b"\x80\x02garbage" * 10)
    with pytest.raises(InputError, match="not a bsdpipe model"):
        load_model(tmp_path, "junc")
    torch.save({"meta": {"arch": "resnet", "width": 1.0, "input_size": 64, "mean": [0.0],
                         "std": [1.0]}, "state_dict": {}}, tmp_path / "bgap.pt")
    with pytest.raises(InputError, match="bad metadata.*resnet"):
        load_model(tmp_path, "bgap")


def _png_header_only(w: int, h: int) -> bytes:
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", b"") + chunk(b"IEND", b"")


def test_oversized_panorama_rejected_from_header():
    import resource

    from bsdpipe.core.vision_config import CropConfig, SnapConfig
    from bsdpipe.vision.panorama import BadImage, decode_panorama

    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with pytest.raises(BadImage, match="20000 x 10000 pixels is over the limit"):
        decode_panorama(_png_header_only(20000, 10000), CropConfig(), SnapConfig())
    grown_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024
    assert grown_mb < 200  # a 600 MB decode never started


def test_estimates_names_colliding_as_sql_views(tmp_path, london_small):
    import polars as pl

    from bsdpipe.analytics import view_statements

    for name in ("a-b", "a_b"):
        pl.DataFrame({"node_id": [0], "bsd": [1]}).write_parquet(tmp_path / f"{name}.parquet")
    with pytest.raises(InputError, match="'a-b' and 'a_b' would both be the SQL view estimates_a_b"):
        view_statements(london_small, {"a-b": tmp_path / "a-b.parquet",
                                       "a_b": tmp_path / "a_b.parquet"})


def test_non_parquet_estimates_is_a_clear_error(tmp_path):
    from bsdpipe.evaluate.inputs import load_estimates
    from bsdpipe.store.warehouse import Warehouse

    v = Warehouse(tmp_path).city("t").build_dir("d")
    (v.path / "estimates").mkdir()
    (v.path / "estimates" / "bad.parquet").write_text("node_id,bsd\n1,2\n")
    with pytest.raises(InputError, match="bad.parquet: not a readable Parquet file"):
        load_estimates(v, "bad", None)


@pytest.mark.parametrize("engine", ["numpy", "duckdb"])
def test_search_huge_k_exit_2(london_small, capsys, engine):
    root = str(london_small.path.parents[1])
    rc = cli_main(["search", "--warehouse", root, "--city", "london-small", "--bsd",
                   "0101,0000,1111", "-k", "99999999999999999999", "--engine", engine])
    err = capsys.readouterr().err
    assert rc == 2 and "at most 2,147,483,647 routes" in err and err.count("\n") == 1
