"""Saved eyes models in float32 and in bfloat16 on held-out captures: junction / gap balanced
accuracy, ECE (after each model's own temperatures) and the BSD decisions that change.
Observations: estimated from rendered images.

    python bench/eyes_precision.py --warehouse WH --models DIR[,DIR...] \\
        --test london:v-heldout0-224 --threads 2 --json precision.json

The speed of each precision is timed by ``bsdpipe bench vision --only inference``."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from eyes_calibration import bsd_logits  # noqa: E402


def one_model(folder: str, warehouse: str, city_set: str, threads: int) -> dict:
    from bsdpipe.vision import multitask as mt
    from bsdpipe.vision.eyes import EyesClassifier
    from bsdpipe.vision.fused import PRECISIONS

    out: dict = {"model": Path(folder).name, "test": city_set}
    decisions = {}
    for prec in PRECISIONS:
        clf = EyesClassifier(folder, threads, prec)
        z, y = bsd_logits(clf, warehouse, city_set)
        p = clf.calibrated({"bsd": z})["bsd"]
        decisions[prec] = z >= 0
        out[prec] = {"junc": mt.balanced_accuracy(y[:, :2], z[:, :2] >= 0),
                     "gap": mt.balanced_accuracy(y[:, 2:], z[:, 2:] >= 0),
                     "ece_junc": mt.expected_calibration_error(p[:, :2], y[:, :2]),
                     "ece_gap": mt.expected_calibration_error(p[:, 2:], y[:, 2:])}
    out["decisions"] = int(decisions["fp32"].size)
    out["decisions_differing"] = int((decisions["fp32"] != decisions["bf16"]).sum())
    return out


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--warehouse", required=True)
    ap.add_argument("--models", required=True, help="model folders, comma-separated")
    ap.add_argument("--test", required=True, help="CITY:SET of labelled captures")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    rows = [one_model(m, a.warehouse, a.test, a.threads) for m in a.models.split(",")]
    for r in rows:
        f, b = r["fp32"], r["bf16"]
        print(f"{r['model']} {r['test']}: junction / gap {f['junc']:.4f} / {f['gap']:.4f} fp32, "
              f"{b['junc']:.4f} / {b['gap']:.4f} bf16; ECE {f['ece_junc']:.4f} / "
              f"{f['ece_gap']:.4f} -> {b['ece_junc']:.4f} / {b['ece_gap']:.4f}; "
              f"{r['decisions_differing']} of {r['decisions']} decisions differ", flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps({"observations": "estimated from rendered images",
                                            "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
