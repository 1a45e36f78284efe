import json
import os

import pytest

from bsdpipe.core.errors import InputError, WarehouseError
from bsdpipe.store import integrity
from bsdpipe.store.warehouse import SCHEMA_VERSION, Warehouse, check_city


@pytest.mark.parametrize("bad", ["../x", "a/b", "", "London", ".hidden", "x" * 80, "a b", "/abs"])
def test_city_slug_rejected(bad, tmp_path):
    with pytest.raises(InputError, match="not a plain slug"):
        Warehouse(tmp_path).city(bad)
    assert list(tmp_path.iterdir()) == []


def test_check_city_accepts_slug():
    assert check_city("london-service_2") == "london-service_2"


def test_stage_write_is_atomic_and_failure_keeps_old(tmp_path):
    city = Warehouse(tmp_path).city("t")
    v = city.build_dir("abc")
    with v.write_stage("graph", {"rows": 1}) as tmp:
        (tmp / "a.txt").write_text("old")
    assert (v.stage_path("graph") / "a.txt").read_text() == "old"
    with pytest.raises(RuntimeError):
        with v.write_stage("graph") as tmp:
            (tmp / "a.txt").write_text("new")
            raise RuntimeError("killed mid-way")
    # old content intact, no temp folders left behind
    assert (v.stage_path("graph") / "a.txt").read_text() == "old"
    assert not [p for p in v.path.iterdir() if p.name.startswith(".tmp-")]
    assert v.manifest()["stages"]["graph"]["rows"] == 1


def test_publish_flips_current_and_old_reader_keeps_old(tmp_path):
    city = Warehouse(tmp_path).city("t")
    b1 = city.build_dir("d1")
    with b1.write_stage("graph") as tmp:
        (tmp / "x").write_text("1")
    v1 = city.publish(b1)
    reader = city.current()
    assert reader.name == "v0001"
    b2 = city.build_dir("d2")
    with b2.write_stage("graph") as tmp:
        (tmp / "x").write_text("2")
    city.publish(b2)
    assert city.current().name == "v0002"
    assert (reader.stage_path("graph") / "x").read_text() == "1"  # old reader unaffected
    assert city.find_published("d1").name == v1.name
    for i in range(3, 6):
        b = city.build_dir(f"d{i}")
        city.publish(b, keep=2)
    assert [v.name for v in city.versions()] == ["v0004", "v0005"]
    assert city.current().name == "v0005"


def test_missing_and_bad_manifest(tmp_path):
    wh = Warehouse(tmp_path)
    with pytest.raises(WarehouseError, match="has no warehouse"):
        wh.current("nowhere")
    city = wh.city("half")
    city.build_dir("d")  # a build that never published
    with pytest.raises(WarehouseError, match="no published version"):
        city.current()
    b = city.build_dir("d")
    v = city.publish(b)
    m = json.loads(v.manifest_path.read_text())
    m["schema_version"] = SCHEMA_VERSION + 99
    v.manifest_path.write_text(json.dumps(integrity.seal(m)))
    with pytest.raises(WarehouseError, match="schema_version"):
        city.current()


def test_stage_names_cannot_escape(tmp_path):
    v = Warehouse(tmp_path).city("t").build_dir("d")
    for bad in ["../x", "eval/../../x", ".hidden", ""]:
        with pytest.raises(InputError):
            v.stage_path(bad)
    assert os.listdir(tmp_path) == ["t"]
