"""Train the multi-task model over several seeds and report the held-out city's per-head
balanced accuracy and calibration error: the mean over seeds with a 95 % t-interval, and each
seed's value. Observations: estimated from rendered images.

    python bench/eyes.py --warehouse WH --train munich,nyc --val monaco --test london \\
        --set train-look --test-set heldout-look --seeds 0,1,2 --json eyes.json [-- TRAIN OPTIONS]

Options after ``--`` are ``bsdpipe train`` config keys as KEY=VALUE (e.g. epochs=4
max_per_class=300 finetune_blocks=5 layers=tree,open input_size=128)."""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

import numpy as np

T975 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262}


def interval(xs: list[float]) -> dict[str, float]:
    a = np.asarray(xs, float)
    m = float(a.mean())
    if len(a) < 2:
        return {"mean": round(m, 4), "lo": float("nan"), "hi": float("nan")}
    h = T975.get(len(a) - 1, 1.96) * float(a.std(ddof=1)) / math.sqrt(len(a))
    return {"mean": round(m, 4), "lo": round(m - h, 4), "hi": round(m + h, 4)}


def main(argv: list[str]) -> int:
    extra = []
    if "--" in argv:
        i = argv.index("--")
        argv, extra = argv[:i], argv[i + 1:]
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--warehouse", required=True)
    ap.add_argument("--train", required=True)
    ap.add_argument("--val", required=True)
    ap.add_argument("--test", required=True)
    ap.add_argument("--set", required=True)
    ap.add_argument("--test-set")
    ap.add_argument("--train-sets", help="the training cities' sets, comma-separated (default --set)")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--name", default="eyes")
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    from bsdpipe.core.vision_config import TrainConfig, from_dict
    from bsdpipe.vision.eyes import train_eyes

    over: dict = {"arch": "effnet-lite0"}
    for kv in extra:
        k, v = kv.split("=", 1)
        over[k] = tuple(x for x in v.split(",") if x) if k == "layers" else \
            tuple(float(x) for x in v.split(",") if x) if k == "junction_bands" else json.loads(v)
    runs = []
    for s in [int(x) for x in a.seeds.split(",")]:
        cfg = from_dict(TrainConfig, {**over, "seed": s}, "train")
        t0 = time.perf_counter()
        r = train_eyes(a.warehouse, a.train.split(","), a.val, a.test, a.set, cfg,
                       name=f"{a.name}-s{s}", test_set=a.test_set,
                       train_sets=a.train_sets.split(",") if a.train_sets else None)
        runs.append({"seed": s, "wall_s": round(time.perf_counter() - t0, 1),
                     "seconds": r["seconds"], "model_bytes": r["model_bytes"],
                     "train_captures": r["train_captures"], "temperatures": r["temperatures"],
                     "val_score_history": r["val_score_history"], "epoch_kept": r["epoch_kept"],
                     "test": {k: {"balanced_accuracy": v["balanced_accuracy"], "ece": v["ece"],
                                  "n": v["n"]} for k, v in r["test"].items()},
                     "validation": {k: {"balanced_accuracy": v["balanced_accuracy"],
                                        "ece": v["ece"]} for k, v in r["validation"].items()}})
        print(f"seed {s}: " + ", ".join(f"{k} {v['balanced_accuracy']:.3f}/{v['ece']:.3f}"
                                      for k, v in runs[-1]["test"].items()), flush=True)
    heads = list(runs[0]["test"])
    summary = {k: {"balanced_accuracy": interval([r["test"][k]["balanced_accuracy"] for r in runs]),
                   "ece": interval([r["test"][k]["ece"] for r in runs])} for k in heads}
    out = {"observations": "estimated from rendered images", "train": a.train, "val": a.val,
           "test": a.test, "set": a.set, "train_sets": a.train_sets or a.set, "test_set": a.test_set or a.set, "config": over,
           "summary": summary, "runs": runs,
           "train_minutes": interval([r["wall_s"] / 60 for r in runs])}
    print(f"{'head':10s} {'bal.acc mean [95% t]':28s} {'ECE mean [95% t]':26s}")
    for k, v in summary.items():
        b, e = v["balanced_accuracy"], v["ece"]
        print(f"{k:10s} {b['mean']:.3f} [{b['lo']:.3f}, {b['hi']:.3f}]        "
              f"{e['mean']:.3f} [{e['lo']:.3f}, {e['hi']:.3f}]")
    print(f"training wall time per seed (min): {out['train_minutes']}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
