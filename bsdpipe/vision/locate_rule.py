"""The tracker and declaration rule of ``bsdpipe locate`` fitted on tuning sequences.

``bsdpipe locate --calibrate-radius FILE --calibrate-foreign DIR`` locates tuning sequences of
this map (with truth) and sequences from somewhere else (``DIR``: they are in no place of
this map), classifies each capture once and replays the tracker (:class:`~bsdpipe.vision.
locate.Track`, the code ``bsdpipe locate`` runs) over every combination of :data:`GRID`: the
in-map model's prior log-odds (``prior_nats``), the challenger threshold (``challenge_below``;
None: the one fitted by ``locate_radius.challenge_threshold``) and the captures a challenger
runs before the track may beat it (``challenger_min``). Per combination, each declaration
rule (a fix when the mass near the best location reaches ``mass_min`` and P(in this map)
reaches ``p_in_min``, or, ``mass_min`` None, when their product reaches the filter's
localisation threshold, the rule without a fit) is scored:

- it qualifies when no tuning sequence of this map is declared at a place more than
  :data:`WRONG_M` from the truth at any capture, no foreign sequence is declared at any
  capture, and on the tuning sequences spliced into jumps (:func:`splice`: one sequence's
  first :data:`JUMP_AT` captures, then the next one's) no more are declared wrongly after
  the jump than with the tracker as the radius calibration leaves it (the prior of
  ``evidence_nats``, the fitted challenger threshold, ``challenger_min`` 20, the product
  rule): the fit may not buy fixes with jumps held wrongly;
- among those that qualify, the most tuning sequences of this map declared correctly at
  their last capture wins; ties go to the more cautious setting, in the order of
  :data:`CAUTION` (a larger prior, a higher challenger threshold, a longer challenger
  minimum, a higher P(in map), a higher mass).

The chosen values go into the radius calibration's ``tracker`` (``RadiusCalibration.tracker``)
and ``bsdpipe locate --radius-calibration FILE`` then runs with them. No test sequence is
read. With no qualifying combination the calibration keeps the tracker unchanged.
"""

from __future__ import annotations

import itertools
from typing import Any

import numpy as np

#: the grid of tracker settings (None: the value fitted by the radius calibration)
GRID: dict[str, tuple] = {"prior_nats": (12.0, 9.0, 6.0, 3.0),
                          "challenge_below": (None, -4.0, -6.0, -8.0),
                          "challenger_min": (20, 10)}
#: declaration rules: (mass_min, p_in_min); (None, None): mass x P(in map) >= the threshold
DECLARE = ((None, None),) + tuple(itertools.product((0.9, 0.95, 0.99, 0.999),
                                                    (0.5, 0.8, 0.9, 0.95)))
#: a declared fix farther than this from the truth is wrong
WRONG_M = 20.0
#: the spliced tuning sequences jump after this many captures
JUMP_AT = 20
RULE = ("qualifies: no tuning sequence of this map declared more than 20 m from the truth at "
        "any capture, no foreign sequence declared at any capture, and no more tuning "
        "sequences spliced into jumps (20 captures of one, then the next one's) declared "
        "wrongly after the jump than with the unfitted tracker; then the most tuning "
        "sequences declared correctly at their last capture; ties: the larger prior, the "
        "higher challenger threshold, the longer challenger minimum, the higher P(in map) "
        "and mass thresholds")
#: ties: the more cautious value of each key first (in this order of keys)
CAUTION = ("prior_nats", "challenge_below", "challenger_min", "p_in_min", "mass_min")


def classify(loc: Any, items: list) -> dict[str, tuple]:
    """{sequence: (captures, probabilities, seen views)} of a dataset's readable sequences
    (``locate_batch.read_dataset`` items), each capture through the nets once."""
    out = {}
    for name, seq, _err, _ in items:
        if seq is None:
            continue
        caps, probs, seen, _rej, _secs = loc.classify(seq)
        out[name] = (caps, probs, seen)
    return out


def fit_graded_model(loc: Any, classified: dict[str, tuple], truths: dict[str, Any],
                     source: str) -> Any:
    """The classifier's logit per grade (``graded.fit_graded``, the seen views' bits only)
    on the tuning sequences ``classified`` (:func:`classify`) against the graded BSDs
    (``Locator.graded_codes``) of their true nodes (the truth's ``node_id`` column)."""
    from bsdpipe.core.errors import InputError
    from bsdpipe.core.vision_config import VIEWS
    from bsdpipe.localise.beyond.graded import fit_graded

    codes = loc.graded_codes()
    probs, seen, nodes = [], [], []
    for name, (caps, p, views) in classified.items():
        rows = {str(t.get("capture_id")): t for t in (truths.get(name) or [])}
        for i, c in enumerate(caps):
            t = rows.get(str(c.capture_id))
            node = None if t is None else t.get("node_id")
            if node is None or str(node).strip() == "":
                raise InputError(f"graded observation model: tuning sequence {name!r} capture "
                                 f"{c.capture_id!r} has no true node_id; the fit needs a "
                                 "truth table with a node_id column (rendered sequences have "
                                 "one).")
            nodes.append(int(node))
            probs.append(p[i])
            seen.append([v in views[i] for v in VIEWS])
    nodes_a = np.asarray(nodes, np.int64)
    if nodes_a.size == 0 or nodes_a.min() < 0 or nodes_a.max() >= codes.size:
        raise InputError("graded observation model: no tuning captures, or true node ids "
                         f"outside the graph's 0..{codes.size - 1}.")
    return fit_graded(np.asarray(probs), codes[nodes_a], seen=np.asarray(seen),
                      source=f"{nodes_a.size} tuning captures of {source}")


def replay(loc: Any, classified: dict[str, tuple], truths: dict[str, Any]
           ) -> list[list[tuple]]:
    """Per sequence, per capture (mass near the best location, 0 while in doubt; P(in this
    map); misfit; error in m or None) of the tracker as ``loc`` sets it."""
    from bsdpipe.vision.locate import Track

    out = []
    for name, (caps, probs, seen) in classified.items():
        tr = Track(loc, truths.get(name))
        rows = []
        for i, c in enumerate(caps):
            rec = tr.push(c, probs[i], seen[i])
            rows.append((tr.mass, rec["p_in_map"], tr.misfit, rec.get("error_m")))
        out.append(rows)
    return out


def splice(home: dict[str, tuple], truths: dict[str, Any], at: int = JUMP_AT
           ) -> tuple[dict[str, tuple], dict[str, list]]:
    """(classified, truths) of jumps made of tuning sequences: sequence i's first ``at``
    captures, then sequence i+1's (cyclically) from capture ``at`` on; sequences without
    truth or with no more than ``at`` captures are left out."""
    names = [n for n, v in home.items() if len(v[0]) > at and truths.get(n)]
    out, tru = {}, {}
    for i, a in enumerate(names if len(names) > 1 else []):
        b = names[(i + 1) % len(names)]
        (ca, pa, sa), (cb, pb, sb) = home[a], home[b]
        ta = {str(t.get("capture_id")): t for t in truths[a]}
        tb = {str(t.get("capture_id")): t for t in truths[b]}
        caps = list(ca[:at]) + list(cb[at:])
        if len({c.capture_id for c in caps}) != len(caps):
            continue  # the truth is looked up by capture id
        name = f"{a}+{b}"
        out[name] = (caps, list(pa[:at]) + list(pb[at:]), list(sa[:at]) + list(sb[at:]))
        tru[name] = ([ta[str(c.capture_id)] for c in ca[:at] if str(c.capture_id) in ta]
                     + [tb[str(c.capture_id)] for c in cb[at:] if str(c.capture_id) in tb])
    return out, tru


def jump_wrong(jumped: list[list[tuple]], mass_min: float | None, p_in_min: float | None,
               threshold: float, at: int = JUMP_AT) -> int:
    """Spliced sequences declared more than WRONG_M from the truth after the jump."""
    return sum(any(declared(s, mass_min, p_in_min, threshold) and (s[3] or 0.0) > WRONG_M
                   for s in q[at:]) for q in jumped)


def declared(step: tuple, mass_min: float | None, p_in_min: float | None,
             threshold: float) -> bool:
    m, p, misfit, _ = step
    if misfit or p is None:
        return False
    return m * p >= threshold if mass_min is None else (m >= mass_min and p >= p_in_min)


def score(home: list[list[tuple]], foreign: list[list[tuple]], mass_min: float | None,
          p_in_min: float | None, threshold: float) -> dict[str, Any]:
    """Counts of one declaration rule over replayed sequences (see the module docstring)."""
    def dec(s: tuple) -> bool:
        return declared(s, mass_min, p_in_min, threshold)

    wrong = sum(any(dec(s) and (s[3] or 0.0) > WRONG_M for s in q) for q in home)
    right = sum(dec(q[-1]) and (q[-1][3] or 0.0) <= WRONG_M for q in home if q)
    fdec = sum(any(dec(s) for s in q) for q in foreign)
    return {"right_at_end": right, "wrong_ever": wrong, "foreign_ever": fdec,
            "qualified": wrong == 0 and fdec == 0}


def fit(loc: Any, home: dict[str, tuple], truths: dict[str, Any], foreign: dict[str, tuple],
        grid: dict[str, tuple] | None = None) -> tuple[dict[str, Any] | None, list[dict]]:
    """(chosen tracker settings or None, every scored row) by the module docstring's rule;
    ``loc.calibration`` holds the radius calibration (its ``tracker`` is set per try and put
    back after)."""
    from dataclasses import replace

    grid = grid or GRID
    cal0 = loc.calibration
    thr = float(loc.ff.cfg.localise_threshold)
    rows = []
    keys = list(grid)
    jumps, jtruth = splice(home, truths)
    try:
        loc.calibration = replace(cal0, tracker=None)
        ref = jump_wrong(replay(loc, jumps, jtruth), None, None, thr)
        for combo in itertools.product(*(grid[k] for k in keys)):
            t = {k: v for k, v in zip(keys, combo, strict=True) if v is not None}
            loc.calibration = replace(cal0, tracker=t or None)
            h = replay(loc, home, truths)
            f = replay(loc, foreign, {})
            j = replay(loc, jumps, jtruth)
            for mm, pm in DECLARE:
                sc = score(h, f, mm, pm, thr)
                jw = jump_wrong(j, mm, pm, thr)
                rows.append({**dict(zip(keys, combo, strict=True)), "mass_min": mm,
                             "p_in_min": pm, **sc, "jump_wrong": jw, "jump_wrong_ref": ref,
                             "jumps": len(j), "qualified": sc["qualified"] and jw <= ref})
    finally:
        loc.calibration = cal0
    return choose(rows, 0.0 if cal0.challenge_below is None else cal0.challenge_below), rows


def choose(rows: list[dict], fitted_below: float) -> dict[str, Any] | None:
    """The chosen row's settings (None-valued keys left out; None: no row qualifies):
    qualifying rows, the most right at the end, ties to the more cautious (``CAUTION``; the
    challenger threshold None is ``fitted_below``, the product rule the most cautious)."""
    ok = [r for r in rows if r["qualified"]]
    if not ok:
        return None

    def caution(r: dict) -> tuple:
        vals = {"prior_nats": r["prior_nats"],
                "challenge_below": (fitted_below if r["challenge_below"] is None
                                    else r["challenge_below"]),
                "challenger_min": r["challenger_min"],
                "p_in_min": 2.0 if r["p_in_min"] is None else r["p_in_min"],
                "mass_min": 2.0 if r["mass_min"] is None else r["mass_min"]}
        return tuple(vals[k] for k in CAUTION)

    best = max(ok, key=lambda r: (r["right_at_end"], caution(r)))
    return {k: best[k] for k in (*GRID, "mass_min", "p_in_min") if best.get(k) is not None}
