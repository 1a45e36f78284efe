"""One observed sequence run through a method beyond the paper (``bsdpipe localise --method``)."""

from __future__ import annotations

from dataclasses import asdict
from typing import Any, Sequence

import numpy as np

from bsdpipe.core.config import LOCALISE_METHODS, LocaliseConfig
from bsdpipe.core.errors import ConfigError, InputError
from bsdpipe.search import parse_descriptor, parse_turns
from bsdpipe.store.graph_io import GraphArrays, load_graph_arrays

# --------------------------------------------------------------------------------------------
# the extended methods over one observed sequence
# --------------------------------------------------------------------------------------------
#: what each extended method's motion model needs besides the BSDs
EXTENDED_NEEDS = {"turn": "turn flags (`turns`) or heading changes (`headings`)",
              "signed": "signed turns, i.e. heading changes (`headings`, degrees, + = right)",
              "heading": "heading changes (`headings`, degrees, + = right)"}


def float_list(values: Any, n: int, what: str, flag: str) -> np.ndarray | None:
    if values is None:
        return None
    if isinstance(values, str):
        parts = [p.strip() for p in values.split(",") if p.strip()]
    else:
        parts = list(values)
    try:
        out = np.asarray([float(p) for p in parts], np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{what} {values!r}: expected {n - 1} numbers separated by commas "
                         f"({flag} 0,90,-5 ...).") from None
    if out.size != n - 1:
        raise InputError(f"{what}: {n} BSDs need {n - 1} values between consecutive captures, "
                         f"got {out.size} ({flag}).")
    if not np.isfinite(out).all():
        raise InputError(f"{what}: every value must be a finite number ({flag}).")
    return out


def localise_extended(version: Any, method: str, bsds: Sequence[int | str] | str,
                      turns: Sequence[bool] | str | None = None,
                      headings: Sequence[float] | str | None = None,
                      distances: Sequence[float] | str | None = None,
                      config: LocaliseConfig | None = None, ext_config: Any = None,
                      index: GraphArrays | None = None) -> dict[str, Any]:
    """Run extended method ``method`` (``bsdpipe.localise.beyond.runner``) over one observed
    sequence; one entry per step, each computed from the observations up to that step only
    (forward filter: the posterior after the step; route database: the query ending at the
    step; Viterbi: the best path of the prefix), so the list is what an online localiser
    reports step by step.

    Inputs: ``bsds`` (n estimated BSDs), and per move between captures (n - 1 values)
    ``turns`` (0/1 flags: enough for ``ll+turns`` only), ``headings`` (observed heading
    changes in degrees, positive clockwise: their signed turn class (graph's tau) feeds the
    signed methods, the values themselves the ``heading`` methods) and ``distances``
    (metres travelled, ``hmm+odometry``). A method whose inputs are missing is one clear
    InputError. The observation model is symmetric with the config's q (q_junction/q_gap).
    """

    from bsdpipe.core.methods import EXTENDED_METHODS
    from bsdpipe.localise.beyond.observation import ObservationModel, turn_class
    from bsdpipe.localise.beyond.runner import ExtendedContext, method_rule, run_method

    cfg = config or LocaliseConfig()
    if method not in EXTENDED_METHODS:
        raise ConfigError(f"method {method!r} is not an extended method; choose from "
                          f"{list(EXTENDED_METHODS)} (the paper's {list(LOCALISE_METHODS)} "
                          "run through Localiser).")
    spec = EXTENDED_METHODS[method]
    seq = parse_descriptor(bsds)
    n = len(seq)
    if n == 0:
        raise InputError("observed BSDs: the sequence is empty (`bsd` 0000,0101,...).")
    tr = parse_turns(turns, n)
    heads = float_list(headings, n, "heading changes", "`headings`")
    dists = float_list(distances, n, "travelled distances", "`distances`")
    if dists is not None and (dists < 0).any():
        raise InputError("travelled distances: must be >= 0 metres (`distances`).")
    motion = spec["motion"]
    if n > 1:
        if motion == "turn" and tr is None and heads is None:
            raise InputError(f"method {method} needs {EXTENDED_NEEDS['turn']}.")
        if motion in ("signed", "heading") and heads is None:
            extra = (" (0/1 turn flags do not say left or right)" if tr is not None else "")
            raise InputError(f"method {method} needs {EXTENDED_NEEDS[motion]}{extra}.")
        if spec.get("odometry") == "yes" and dists is None:
            raise InputError(f"method {method} needs the travelled distances between captures "
                             "(`distances`, metres).")
    qj, qg = cfg.bit_accuracy()
    ctx = ExtendedContext.from_version(version, ObservationModel.symmetric(qj, qg), ext_config)
    index = index or load_graph_arrays(version)
    signs = None
    if n > 1:
        if heads is not None:
            signs = turn_class(heads, ctx.ga.turn_threshold_deg,
                               ctx.ga.turn_strict).astype(np.int8)
            if tr is not None and not np.array_equal(signs != 0, tr):
                bad = np.flatnonzero((signs != 0) != tr) + 1
                raise InputError(f"`turns` and `headings` disagree at move(s) {bad[:5].tolist()} "
                                 f"(a heading change of at least tau = "
                                 f"{ctx.ga.turn_threshold_deg:g} deg is a turn); pass one of them.")
        else:
            signs = np.asarray(tr, np.int8)  # binary pattern (ll+turns only)
    else:
        signs = np.zeros(0, np.int8)
    trace = run_method(method, ctx, np.asarray(seq, np.uint8), signs,
                       heads if motion == "heading" else None, distances=dists)
    steps = []
    first = None
    for i in range(n):
        node = int(trace.node[i])
        found = node >= 0
        loc = int(trace.location[i]) if found else None
        holds = bool(trace.localised[i])
        if holds and first is None:
            first = i + 1
        path = trace.paths[i] if trace.paths is not None and i < len(trace.paths) else None
        steps.append({
            "step": i + 1, "found": found, "node_id": node if found else None,
            "location_id": loc,
            "lon": float(index.loc_lon[loc]) if found else None,
            "lat": float(index.loc_lat[loc]) if found else None,
            "confidence": float(trace.confidence[i]) if found else None,
            "criterion_holds": holds, "localised": first is not None, "localised_at": first,
            "path": [] if path is None else [int(x) for x in path],
            "blocked": bool(trace.info["blocked"][i]) if "blocked" in trace.info else False,
        })
    return {"method": method, "rule": method_rule(method, {"config": asdict(ctx.cfg)}),
            "q_junction": qj, "q_gap": qg, "localised_at": first, "steps": steps}
