"""One method grammar for every evaluation: the filters' two spellings are one method, each
driver accepts both, and names outside the grammar are one clear error."""

from __future__ import annotations

import pytest

from bsdpipe.core import methods as m
from bsdpipe.core.errors import ConfigError


@pytest.mark.parametrize("a,b", [("hmm+heading", "bsd+heading"), ("hmm", "bsd+signed"),
                                 ("hmm+odometry", "bsd+heading+odometry"),
                                 ("hmm+odometry+compass", "bsd+heading+odometry+compass"),
                                 ("hmm+edge", "bsd+heading+odometry+edge"),
                                 ("hmm+field", "bsd+heading+odometry+field"),
                                 ("bsd+road+heading", "hmm+heading+road")])
def test_two_spellings_are_one_method(a, b):
    assert m.same_method(a, b) and m.canonical(a) == m.canonical(b)


def test_different_filters_differ_and_paper_methods_keep_their_names():
    assert not m.same_method("hmm+heading", "hmm+odometry")
    assert not m.same_method("bsd+heading", "bsd+heading+lastfix")
    assert m.canonical("bsd+turns") == "bsd+turns" and m.canonical("ll+signed") == "ll+signed"
    assert m.extended_name("bsd+heading") == "hmm+heading"
    assert m.check_methods(["bsd+turns", "bsd+heading+odometry"]) == ["bsd+turns", "hmm+odometry"]
    spec = m.parse("bsd+road+oneway+heading+compass+lastfix")
    assert (spec["layers"], spec["motion"], spec["prior"]) == (
        ["road", "oneway"], ["heading", "compass"], "lastfix")


@pytest.mark.parametrize("name", ["bsd", "hmm+nope", "hmm+heading+heading",
                                  "hmm+signed+heading", "bsd+lastfix+district", "ll+signed",
                                  "xyz+heading"])
def test_names_outside_the_grammar_are_one_error(name):
    with pytest.raises(ConfigError):
        m.parse(name)


def test_layer_names_are_the_stages_layers():
    from bsdpipe.stages.layers import LAYERS

    assert set(m.LAYER_NAMES) == set(LAYERS)


def test_every_driver_takes_either_spelling():
    from bsdpipe.evaluate.cityscale import CONFIGS, config_spec
    from bsdpipe.evaluate.robust import FILTER_METHODS, RobustConfig, filter_spec

    assert config_spec("hmm+heading") == CONFIGS["bsd+heading"]
    assert config_spec("hmm+odometry") == CONFIGS["bsd+heading+odometry"]
    assert filter_spec("bsd+heading+odometry+compass") == FILTER_METHODS["hmm+odometry+compass"]
    RobustConfig(methods=("bsd+heading", "bsd+heading+odometry+field"))
    with pytest.raises(ConfigError, match="unknown filter method"):
        RobustConfig(methods=("bsd+road+heading",))
    with pytest.raises(ConfigError, match="node states"):
        config_spec("hmm+edge")
