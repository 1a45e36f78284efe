"""Calibration of saved eyes models on other cities: the BSD bits' expected calibration error
under five ways of turning logits into probabilities, each fitted on a validation city's
labels, then measured on held-out cities. Observations: estimated from rendered images.

    python bench/eyes_calibration.py --warehouse WH --models DIR[,DIR...] --val nyc:v300 \\
        --test london:v-heldout,vancouver:v-heldout --json cal.json

Methods (junction = F and B pooled, gap = L and R pooled):

- ``temperature``: one temperature for the four bits (what ``train`` saves);
- ``task-temperature``: one for F / B and one for L / R;
- ``platt``: per bit, ``sigmoid(a z + b)``;
- ``platt+em-prior`` and ``temperature+em-prior``: then each bit's base rate re-estimated on
  the held-out city's own unlabelled captures by EM (Saerens, Latinne & Decaestecker 2002),
  starting from the validation city's rate, and the probabilities moved to it.

Balanced accuracy is reported beside (the decision ``z >= 0`` is the same for every method).
Means over the models with 95 % t-intervals (the models: e.g. the seeds of one recipe)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from eyes import interval  # noqa: E402

# per bit, (a, b) of sigmoid(a z + b) by maximum likelihood
from bsdpipe.localise.beyond.calibration import logistic_fit as platt  # noqa: E402

METHODS = ("temperature", "task-temperature", "platt", "platt+em-prior", "temperature+em-prior")


def em_prior(p: np.ndarray, prior: float, iters: int = 500) -> tuple[np.ndarray, float]:
    """Probabilities calibrated under base rate ``prior`` moved to the base rate that EM
    estimates from them (the fixed point of rate = mean of the moved probabilities)."""
    rate = prior
    for _ in range(iters):
        r1, r0 = rate / prior, (1 - rate) / (1 - prior)
        new = float(np.mean(r1 * p / (r1 * p + r0 * (1 - p))))
        done = abs(new - rate) < 1e-9
        rate = new
        if done:
            break
    r1, r0 = rate / prior, (1 - rate) / (1 - prior)
    return r1 * p / (r1 * p + r0 * (1 - p)), rate


def bsd_logits(model, warehouse, city_set: str) -> tuple[np.ndarray, np.ndarray]:
    from bsdpipe.store.warehouse import Warehouse
    from bsdpipe.vision.eyes import capture_crops, capture_targets

    city, set_name = city_set.split(":", 1)
    v = Warehouse(warehouse).current(city)
    x, nodes, _ = capture_crops(v, set_name, model.size)
    z = model.logits(x)["bsd"].astype(np.float64)
    return z, capture_targets(v, nodes, model.spec).bsd.astype(np.int64)


def one_model(folder: str, warehouse: str, val: str, tests: list[str]) -> dict:
    from bsdpipe.vision import multitask as mt
    from bsdpipe.vision.eyes import EyesClassifier

    model = EyesClassifier(folder)
    zv, yv = bsd_logits(model, warehouse, val)
    prior = yv.mean(0)
    t_all = mt.fit_temperature(zv, yv, multi=False)
    t_task = [mt.fit_temperature(zv[:, s], yv[:, s], multi=False) for s in (slice(0, 2), slice(2, 4))]
    ab = [platt(zv[:, i], yv[:, i]) for i in range(4)]
    out = {"temperature": t_all, "task_temperatures": t_task, "platt": ab,
           "val_base_rate": prior.round(4).tolist(), "cities": {}}
    for cs in [val, *tests]:
        z, y = (zv, yv) if cs == val else bsd_logits(model, warehouse, cs)
        pt = mt.sigmoid(z / t_all)
        pp = np.stack([mt.sigmoid(a * z[:, i] + b) for i, (a, b) in enumerate(ab)], 1)
        moved = {k: [em_prior(p[:, i], float(prior[i])) for i in range(4)]
                 for k, p in (("platt", pp), ("temperature", pt))}
        probs = {"temperature": pt,
                 "task-temperature": np.concatenate(
                     [mt.sigmoid(z[:, :2] / t_task[0]), mt.sigmoid(z[:, 2:] / t_task[1])], 1),
                 "platt": pp,
                 "platt+em-prior": np.stack([m[0] for m in moved["platt"]], 1),
                 "temperature+em-prior": np.stack([m[0] for m in moved["temperature"]], 1)}
        row = {"base_rate": y.mean(0).round(4).tolist(),
               "em_base_rate": [round(m[1], 4) for m in moved["platt"]],
               "balanced_accuracy": {
                   "junc": mt.balanced_accuracy(y[:, :2], z[:, :2] >= 0),
                   "gap": mt.balanced_accuracy(y[:, 2:], z[:, 2:] >= 0)}}
        for k, p in probs.items():
            row[k] = {"junc": mt.expected_calibration_error(p[:, :2], y[:, :2]),
                      "gap": mt.expected_calibration_error(p[:, 2:], y[:, 2:])}
        out["cities"][cs] = row
        print(f"{Path(folder).name} {cs}: " + ", ".join(
            f"{k} {row[k]['junc']:.3f}/{row[k]['gap']:.3f}" for k in METHODS), flush=True)
    return out


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--warehouse", required=True)
    ap.add_argument("--models", required=True, help="model folders, comma-separated")
    ap.add_argument("--val", required=True, help="CITY:SET whose labels fit each method")
    ap.add_argument("--test", required=True, help="CITY:SET[,CITY:SET...] held out")
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    tests = a.test.split(",")
    runs = {m: one_model(m, a.warehouse, a.val, tests) for m in a.models.split(",")}
    summary = {}
    for cs in [a.val, *tests]:
        rows = [r["cities"][cs] for r in runs.values()]
        summary[cs] = {"balanced_accuracy": {t: interval([r["balanced_accuracy"][t] for r in rows])
                                             for t in ("junc", "gap")},
                       "ece": {k: {t: interval([r[k][t] for r in rows]) for t in ("junc", "gap")}
                               for k in METHODS}}
        print(f"\n{cs} (ECE junction / gap, mean [95% t] over {len(rows)} models)")
        for k in METHODS:
            j, g = summary[cs]["ece"][k]["junc"], summary[cs]["ece"][k]["gap"]
            print(f"  {k:22s} {j['mean']:.3f} [{j['lo']:.3f}, {j['hi']:.3f}]   "
                  f"{g['mean']:.3f} [{g['lo']:.3f}, {g['hi']:.3f}]")
    if a.json:
        Path(a.json).write_text(json.dumps({
            "observations": "estimated from rendered images", "val": a.val, "test": tests,
            "summary": summary, "models": runs}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
