"""``bsdpipe sql --out`` / ``--plot`` never leave a scratch file beside the output: a folder
given as the output is refused before the query runs, a failing query writes nothing, and a
write or rename that fails removes its scratch file."""

from __future__ import annotations

import errno
import os

import pytest
from warehouses import make_version

from bsdpipe.cli import main
from bsdpipe.store.warehouse import Warehouse


@pytest.fixture()
def wh(tmp_path):
    w = Warehouse(tmp_path / "wh")
    make_version(w)
    return w


def _listing(folder):
    return sorted(p.name for p in folder.iterdir())


def test_out_folder_refused_before_the_query(wh, tmp_path, capsys):
    out = tmp_path / "res"
    out.mkdir()
    before = _listing(tmp_path)
    for flag in ("--out", "--plot"):
        rc = main(["sql", "bsd_histogram", "--warehouse", str(wh.root), "--city", "tiny",
                   flag, str(out)])
        err = capsys.readouterr().err.strip()
        assert rc == 2 and len(err.splitlines()) == 1
        assert f"{flag} {out} is a folder; give a file path" in err
        assert _listing(tmp_path) == before and _listing(out) == []


def test_failing_query_writes_nothing(wh, tmp_path, capsys):
    q = tmp_path / "bad.sql"
    q.write_text("-- unknown table\nselect * from no_such_table\n")
    out = tmp_path / "o" / "x.csv"
    rc = main(["sql", str(q), "--warehouse", str(wh.root), "--city", "tiny", "--format", "csv",
               "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "no table or view 'no_such_table'" in err and len(err.splitlines()) == 1
    assert not out.exists()
    assert not out.parent.exists() or _listing(out.parent) == []


@pytest.mark.parametrize("fmt,name", [("csv", "x.csv"), ("parquet", "x.parquet"),
                                      ("table", "x.txt")])
def test_failed_rename_removes_the_scratch_file(wh, tmp_path, capsys, monkeypatch, fmt, name):
    import bsdpipe.cli.sql as sql_cli

    def full_disk(src, dst):  # the rename onto the output fails (as on a full or read-only disk)
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(dst))

    monkeypatch.setattr(sql_cli.os, "replace", full_disk)
    out = tmp_path / "o" / name
    rc = main(["sql", "route_counts", "--warehouse", str(wh.root), "--city", "tiny",
               "--format", fmt, "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "No space left" in err
    assert _listing(out.parent) == []  # neither the output nor .x.tmp-PID


def test_failed_figure_save_removes_the_scratch_file(wh, tmp_path):
    from bsdpipe.analytics import plot_result, run_sql

    target = tmp_path / "fig.png"
    target.mkdir()  # a folder where the figure should go: the rename fails
    with pytest.raises(OSError):
        plot_result(run_sql("bsd_histogram", wh.current("tiny"), {}), target)
    assert _listing(tmp_path) == ["fig.png", "wh"] and _listing(target) == []
