import pytest

from bsdpipe.core.config import Config, preset
from bsdpipe.core.errors import ConfigError


def test_unknown_keys_rejected():
    with pytest.raises(ConfigError, match="unknown key"):
        Config.from_dict({"graph": {"spacing": 10}})
    with pytest.raises(ConfigError, match="unknown key"):
        Config.from_dict({"grpah": {}})


@pytest.mark.parametrize("section,key,value,msg", [
    ("graph", "spacing_m", -5, "spacing_m must be > 0"),
    ("graph", "turn_threshold_deg", 0, "turn_threshold_deg"),
    ("descriptors", "radius_m", 0, "radius_m"),
    ("routes", "max_len", 0, "max_len"),
    ("routes", "max_len", 65, "max_len"),
    ("map", "road_classes", ["cars"], "unknown class"),
    ("graph", "spacing_m", "ten", "expected a number"),
    ("localise", "n_routes", 100_000_000, "more than 100000 test routes"),
])
def test_bad_values(section, key, value, msg):
    with pytest.raises(ConfigError, match=msg):
        Config.from_dict({section: {key: value}})


def test_presets_and_digest():
    a, b = preset("paper"), preset("paper-service")
    assert a.routes.max_len == 40 and a.descriptors.radius_m == 30 and a.graph.turn_threshold_deg == 60
    assert "service" in b.map.highways and "service" not in a.map.highways
    assert a.digest() != b.digest()
    assert a.digest("graph") == b.digest("graph")
    assert Config.from_dict(a.to_dict()) == a
    assert a.replace(graph={"spacing_m": 5}).graph.spacing_m == 5
    with pytest.raises(ConfigError, match="unknown config preset"):
        preset("nope")


def test_every_section_loads_from_toml_and_enters_the_digest(tmp_path):
    """The methods beyond the paper, off-location captures and vision are config sections:
    set from a TOML file (sub-tables merged key by key), checked, and part of the digest."""
    from bsdpipe.cli._common import load_config

    f = tmp_path / "c.toml"
    f.write_text("[extended]\nhmm_threshold = 0.9\n\n[offmap]\nposition_noise_m = 3.0\n\n"
                 "[vision.render]\nwidth = 256\nheight = 128\n")
    cfg = load_config(f)
    assert cfg.extended.hmm_threshold == 0.9 and cfg.offmap.position_noise_m == 3.0
    assert cfg.vision.render.width == 256
    assert cfg.vision.render.camera_height_m == Config().vision.render.camera_height_m  # kept
    for section in ("extended", "offmap", "vision"):
        assert cfg.digest(section) != Config().digest(section)
    f.write_text("[extended]\nhmm_threshold = 2.0\n")
    with pytest.raises(ConfigError, match="hmm_threshold"):
        load_config(f)
    f.write_text("[extended]\nno_such_key = 1\n")
    with pytest.raises(ConfigError, match="unknown key"):
        load_config(f)
