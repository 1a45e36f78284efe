"""Re-evaluate trained multi-task models with and without flip test-time averaging (the
logits of each crop and of its mirror image averaged), temperatures refitted on the
validation city either way; balanced accuracy and ECE of every head on the validation and
the test city. Observations: estimated from rendered images.

    python bench/eyes_tta.py --warehouse WH --val monaco --test london --set v-train \\
        --test-set v-heldout --models jb-s0,fa-s0 [--json out.json]

The models are read from the test city's ``artifacts/models``; the mirrored crops' trunk
activations are cached beside the unmirrored ones (computed once)."""

from __future__ import annotations

import argparse
import json
import sys


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--warehouse", required=True)
    ap.add_argument("--val", required=True)
    ap.add_argument("--test", required=True)
    ap.add_argument("--set", required=True)
    ap.add_argument("--test-set")
    ap.add_argument("--models", required=True)
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    import torch

    from bsdpipe.store.artifacts import Artifacts
    from bsdpipe.store.warehouse import Warehouse
    from bsdpipe.vision import multitask as mt
    from bsdpipe.vision.eyes import EyesClassifier, cached_activations, capture_targets

    torch.set_num_threads(1)
    wh = Warehouse(a.warehouse)
    out: dict = {"observations": "estimated from rendered images", "models": {}}
    data: dict = {}
    for name in a.models.split(","):
        clf = EyesClassifier(Artifacts.of(wh.current(a.test)).path("models", name))
        size, start = clf.size, clf.spec.start
        res = {}
        for role, city, s in (("validation", a.val, a.set), ("test", a.test, a.test_set or a.set)):
            key = (city, s, size, start)
            if key not in data:
                v = wh.current(city)
                acts, nodes, _ = cached_activations(v, s, size, start, clf.trunk)
                flip, nodes_f, _ = cached_activations(v, s, size, start, clf.trunk, flip=True)
                assert (nodes == nodes_f).all()
                data[key] = (acts, flip, v, nodes)
            acts, flip, v, nodes = data[key]
            y = capture_targets(v, nodes, clf.spec)
            res[role] = {"plain": mt.predict_logits(clf.heads, acts),
                         "flip_avg": mt.predict_logits(clf.heads, acts, acts_flip=flip), "y": y}
        rep = {}
        for mode in ("plain", "flip_avg"):
            temps = mt.fit_temperatures(res["validation"][mode], res["validation"]["y"])
            rep[mode] = {role: {k: {"balanced_accuracy": r["balanced_accuracy"], "ece": r["ece"]}
                                for k, r in mt.head_report(res[role][mode], res[role]["y"],
                                                           temps).items()}
                         for role in ("validation", "test")}
            t, vv = rep[mode]["test"], rep[mode]["validation"]
            print(f"{name} {mode:8s} val junc {vv['junc']['balanced_accuracy']:.4f} gap "
                  f"{vv['gap']['balanced_accuracy']:.4f} | test junc "
                  f"{t['junc']['balanced_accuracy']:.4f} (ECE {t['junc']['ece']:.3f}) gap "
                  f"{t['gap']['balanced_accuracy']:.4f} (ECE {t['gap']['ece']:.3f})", flush=True)
        out["models"][name] = rep
    if a.json:
        with open(a.json, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
