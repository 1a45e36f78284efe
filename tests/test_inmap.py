"""The "not in this map" model (bsdpipe.localise.beyond.inmap) on real clipped maps: the
background's histogram equals the exact one-step predictive, sequences of the map localise,
sequences of another city are declared neither localised nor in the map, and a teleport half
way is followed by a fresh fix at the new place."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import extract
from osm_maps import SMALL

from bsdpipe.core.errors import ConfigError
from bsdpipe.evaluate import cityscale as cs
from bsdpipe.evaluate.longroutes import draw_long_routes
from bsdpipe.localise.beyond.inmap import (
    LOCALISED,
    NOT_IN_MAP,
    Background,
    InMapConfig,
    InMapFilter,
)
from bsdpipe.localise.beyond.observation import ObservationModel
from bsdpipe.store.graph_io import load_graph_arrays

SIM = cs.Simulation()
ASS = cs.Assumptions(prune_mass=1e-7, localise_radius_m=0.0)


@pytest.fixture(scope="module")
def munich_small(tmp_path_factory):
    from bsdpipe.build import build_city
    from bsdpipe.core.config import preset
    from bsdpipe.store.warehouse import Warehouse

    root = tmp_path_factory.mktemp("wh-munich")
    build_city(root, "munich-small", extract("munich"), preset("paper"), SMALL["munich"])
    return Warehouse(root).current("munich-small")


def _setup(version, config="bsd+heading+odometry"):
    ga = load_graph_arrays(version)
    ff = cs.make_filter(ga, ObservationModel.symmetric(0.75), config, ASS, [], SIM)
    return ga, ff


def _routes(ga, n, length, seed):
    routes, info = draw_long_routes(ga, n, length, seed)
    return cs.simulate(ga, routes.nodes, SIM, seed, [], info)


def test_background_histogram_equals_the_exact_one_step_predictive(london_small):
    ga, ff = _setup(london_small)
    bg = Background(ff)
    rs = _routes(ga, 2, 25, 5)
    for r in range(2):
        obs = cs.observations(rs, r, [], ["heading", "odometry"])
        for i in range(1, 25):
            exact = ff.step(ff.initial(obs[i - 1]), obs[i])[1]
            # heading changes in 2 deg and lengths in 1 m bins: within a few hundredths of a nat
            assert bg.log_z(obs[i], obs[i - 1]) == pytest.approx(exact, abs=0.05)


def test_in_map_wrong_map_and_a_jump(london_small, munich_small):
    ga, ff = _setup(london_small)
    im = InMapFilter(ff, InMapConfig(evidence_nats=8.0))
    thr = 0.9
    rs = _routes(ga, 12, 80, 11)
    fixed, correct = 0, 0
    for r in range(12):
        run = im.run(cs.observations(rs, r, [], ["heading", "odometry"]), threshold=thr)
        assert run.p_in[0] < 0.01  # nothing known before the evidence
        hit = np.flatnonzero(run.state == LOCALISED)
        if hit.size:
            fixed += 1
            correct += int(run.location[hit[0]] == ga.node_location[rs.nodes[r, hit[0]]])
    assert fixed >= 9 and correct == fixed, (fixed, correct)

    gm = load_graph_arrays(munich_small)
    foreign = _routes(gm, 12, 80, 11)
    declared = lost = 0
    for r in range(12):
        run = im.run(cs.observations(foreign, r, [], ["heading", "odometry"]), threshold=thr)
        declared += int((run.state == LOCALISED).any())
        lost += int((run.state[40:] == NOT_IN_MAP).any())
        assert not (run.state[:20] == NOT_IN_MAP).any()  # a sequence just begun is searching
    assert declared == 0 and lost >= 10, (declared, lost)
    # without the model the same filter fixes most of them somewhere in London
    plain = 0
    for r in range(12):
        obs = cs.observations(foreign, r, [], ["heading", "odometry"])
        b = ff.initial(obs[0])
        for o in obs[1:]:
            nb_, lz = ff.step(b, o)
            b = nb_ if np.isfinite(lz) else ff.initial(o)
            if ff.best(b)[2] >= thr:
                plain += 1
                break
    assert plain >= 6, plain


def test_a_teleport_is_followed_by_a_fix_at_the_new_place(london_small):
    from bsdpipe.evaluate.knowing import _jumped

    ga, ff = _setup(london_small)
    im = InMapFilter(ff, InMapConfig(evidence_nats=8.0))
    rs = _jumped(_routes(ga, 10, 100, 12), 50, 12)
    relocalised = 0
    for r in range(10):
        run = im.run(cs.observations(rs, r, [], ["heading", "odometry"]), threshold=0.9)
        truth = ga.node_location[rs.nodes[r]]
        after = (run.state[50:] == LOCALISED) & (run.location[50:] == truth[50:])
        relocalised += int(after[:40].any())
        assert run.restarts.size >= 1 or not after.any()
    assert relocalised >= 7, relocalised


def test_a_sequence_that_leaves_the_map_ends_not_in_this_map(london_small, munich_small):
    from bsdpipe.evaluate.knowing import _jumped, _leave, _spliced

    ga, ff = _setup(london_small)
    im = InMapFilter(ff, InMapConfig(evidence_nats=8.0))
    rs = _routes(ga, 10, 100, 12)
    away = _routes(load_graph_arrays(munich_small), 10, 100, 12)
    left = _spliced(rs, away, 40, 12)
    assert (left.nodes[:, :40] == rs.nodes[:, :40]).all()
    assert (left.nodes[:, 40:] == away.nodes[:, :60]).all()
    assert (left.heads[:, 40:] == away.heads[:, :59]).all()
    lost = 0
    for r in range(10):
        run = im.run(cs.observations(left, r, [], ["heading", "odometry"]), threshold=0.9)
        assert not (run.state[80:] == LOCALISED).any()  # 40 captures after leaving
        lost += int(run.state[-1] == NOT_IN_MAP)
    assert lost == 10, lost
    out = _leave(im, ga, rs, away, [], ["heading", "odometry"], 0.9, 0.5, 40, 12)
    assert out["declared_40_after"]["k"] == 0 and out["not_in_map_at_end"]["k"] == lost
    # a jump is the same splice with the map's own routes as the donor
    j = _jumped(rs, 40, 12)
    assert (j.nodes[:, :40] == rs.nodes[:, :40]).all() and j.nodes.shape == rs.nodes.shape


def test_a_replacing_track_starts_p_in_map_again(london_small, munich_small):
    """After leaving the map a challenger that fits the foreign captures to some street
    replaces the track; with P(in map) carried on from the old track it is declared, with P
    restarted from the prior and its own evidence it mostly is not."""
    from bsdpipe.evaluate.knowing import _leave

    ga, ff = _setup(london_small)
    rs = _routes(ga, 30, 100, 12)
    away = _routes(load_graph_arrays(munich_small), 30, 100, 12)
    new = {}
    for ho in (False, True):
        im = InMapFilter(ff, InMapConfig(evidence_nats=8.0, handover_from_prior=ho))
        out = _leave(im, ga, rs, away, [], ["heading", "odometry"], 0.9, 0.5, 40, 12)
        new[ho] = out["new_fix_after_leaving"]["k"]
    assert new[True] <= 2 < new[False], new


def test_bad_in_map_settings_are_one_error():
    with pytest.raises(ConfigError, match="evidence_nats"):
        InMapConfig(evidence_nats=0)
    with pytest.raises(ConfigError, match="min_track"):
        InMapConfig(min_track=0)
    with pytest.raises(ConfigError, match="challenger_min"):
        InMapConfig(challenger_min=-1)
    with pytest.raises(ConfigError, match="prior_nats"):
        InMapConfig(prior_nats=float("nan"))
    with pytest.raises(ConfigError, match="challenge_below"):
        InMapConfig(challenge_below=float("-inf"))
    assert InMapConfig(prior_nats=6.0).prior_in == pytest.approx(1 / (1 + np.exp(6.0)))
    assert InMapConfig().prior_in == InMapConfig().hazard


def test_two_thresholds_are_fitted_on_each_kind_apart():
    from bsdpipe.evaluate.knowing import choose_rule

    R, W = 100, 50
    # this city's routes: mass 0.999 from capture 10 at the true place, P(in map) rising
    # above 0.5 at capture 10 and 0.9 at capture 30 -> P >= 0.9 misses "within 40" on none,
    # but fixes later; a foreign kind whose P reaches 0.6 (not 0.9) on 5 of 100 with mass 1
    own = {"mass": np.where(np.arange(W) >= 10, 0.999, 0.1)[None].repeat(R, 0),
           "p_in": np.where(np.arange(W) >= 30, 0.95, np.where(np.arange(W) >= 10, 0.6,
                                                              0.001))[None].repeat(R, 0),
           "correct": np.ones((R, W), bool)}
    p = np.full((R, W), 0.001)
    p[:5, 20:] = 0.6
    foreign = {"mass": np.ones((R, W)), "p_in": p, "correct": np.zeros((R, W), bool)}
    ch = choose_rule([("own", "in_map", own), ("other", "foreign", foreign)], 1.0)
    # 5 of 100 foreign sequences exceed 1 %: P(in map) must pass 0.6, so the pair is
    # (0.7 <= p <= 0.95); the objective ties within 40 and prefers within 20 -> none at 20,
    # the highest pair among the ties
    assert ch["qualified"] and 0.6 < ch["p_in_min"] <= 0.95
    assert ch["per_kind"][1]["false_k"] == 0 and ch["per_kind"][0]["within40_k"] == R
    # without the foreign kind the lower P(in map) threshold localises within 20
    ch2 = choose_rule([("own", "in_map", own)], 1.0)
    assert ch2["p_in_min"] <= 0.6 and ch2["per_kind"][0]["within20_k"] == R
    # a bound that nothing meets: the highest pair, not qualified
    bad = {**foreign, "p_in": np.ones((R, W))}
    ch3 = choose_rule([("own", "in_map", own), ("other", "foreign", bad)], 1.0)
    assert not ch3["qualified"]


def test_a_challenger_started_before_a_jump_hands_over_at_the_jump(london_small):
    """The track's fresh successor starts at the change point (the jump), not where the
    challenger began: its first capture is at or after the jump."""
    from bsdpipe.evaluate.knowing import _jumped
    from bsdpipe.localise.beyond.inmap import InMapTracker

    ga, ff = _setup(london_small)
    rs = _jumped(_routes(ga, 10, 100, 12), 50, 12)
    bg = Background(ff)
    starts = []
    for r in range(10):
        obs = cs.observations(rs, r, [], ["heading", "odometry"])
        tr = InMapTracker(ff, InMapConfig(evidence_nats=8.0, min_track=10, window=3), bg)
        for i, o in enumerate(obs):
            tr.push(o)
            if i == 47 and tr.challenger is None:  # a challenger runs from before the jump
                tr.challenger = [ff.initial(o), i, 0.0, 0.0, [o], []]
        starts += [s for s in tr.restarts if s >= 45]
    assert starts and all(s >= 50 for s in starts), starts


def test_challengers_and_the_way_out_of_doubt(london_small):
    """A challenger starts only against an established track (P held >= restart_below for
    min_track captures), and after beating one the track leaves doubt only once its last
    window's evidence reaches confirm_nats with no suffix of it below 0; with the old rules
    (any track of min_track captures; None: a fixed probation) both happen earlier."""
    from bsdpipe.evaluate.knowing import _jumped
    from bsdpipe.localise.beyond.inmap import InMapTracker

    ga, ff = _setup(london_small)
    rs = _jumped(_routes(ga, 8, 100, 12), 50, 12)
    bg = Background(ff)

    def run(confirm, established, suffixes=True):
        exits, starts = [], []
        for r in range(8):
            obs = cs.observations(rs, r, [], ["heading", "odometry"])
            # challengers start often (a high challenge_below) and are beaten soon
            tr = InMapTracker(ff, InMapConfig(evidence_nats=8.0, min_track=10, window=3,
                                              challenger_min=3, challenge_below=3.0,
                                              confirm_nats=confirm,
                                              challenge_established=established,
                                              confirm_suffixes=suffixes), bg)
            was, had = False, None
            for i, o in enumerate(obs):
                _, restarted = tr.push(o)
                if was and not tr.in_doubt and not restarted:
                    exits.append((sum(tr.recent), min(np.cumsum(tr.recent[::-1]))))
                if tr.challenger is not None and tr.challenger[1] == i and had is None:
                    starts.append(tr.above)
                was, had = tr.in_doubt, tr.challenger
        return exits, starts

    held, starts = run(4.0, True)
    assert held and min(h[0] for h in held) >= 4.0 and min(h[1] for h in held) >= 0, held
    assert starts and min(starts) >= 10, starts
    old_exits, old_starts = run(None, False, False)
    assert min(h[0] for h in old_exits) < 4.0 and min(old_starts) < 10, (old_exits, old_starts)
    assert min(h[1] for h in old_exits) < 0, old_exits


def test_a_lost_fix_is_declared_again_only_where_the_recent_captures_fit(london_small):
    """The recent captures fit where the window's evidence reaches confirm_nats and no suffix
    of it is below 0. A track's first fix and a fix held on are declared where the thresholds
    are met; a fix the same track lost is declared again only where its recent captures fit;
    a fresh track (a restart) starts over."""
    from bsdpipe.localise.beyond.inmap import InMapTracker, declared

    _, ff = _setup(london_small)
    bg = Background(ff)
    for recent, whole, sums in (([3.0, 3.0, -0.5], False, True), ([-0.5, 3.0, 3.0], True, True),
                                ([1.0, 1.0, 1.0], False, False)):
        for suffixes, want_fit in ((True, whole and sums), (False, sums)):
            tr = InMapTracker(ff, InMapConfig(window=3, confirm_suffixes=suffixes), bg)
            tr.recent = recent
            assert tr.recent_fits is want_fit, (recent, suffixes)

    raw = np.array([0, 1, 1, 0, 1, 1, 0, 1], bool)
    fits = np.array([0, 0, 0, 0, 0, 1, 0, 0], bool)
    track = np.array([0, 0, 0, 0, 0, 0, 0, 1])
    want = np.array([0, 1, 1, 0, 0, 1, 0, 1], bool)
    assert (declared(raw, fits, track) == want).all()
    assert (declared(np.stack([raw, raw]), np.stack([fits, fits]), np.stack([track, track]))
            == want).all()
    assert (declared(raw) == raw).all()  # without the tracker's fits: the thresholds alone
    with pytest.raises(ConfigError, match="redeclare_on_evidence"):
        InMapConfig(redeclare_on_evidence=1)


def test_confirm_nats_must_be_finite():
    with pytest.raises(ConfigError, match="confirm_nats"):
        InMapConfig(confirm_nats=float("nan"))
    assert InMapConfig(confirm_nats=None).confirm_nats is None
