"""Trained classifier pairs as named artifacts of a city: ``artifacts/models/<name>/``
(``junc.pt``, ``bgap.pt``, ``metrics.json``, ``artifact.json``), listed and resolved by name.

Metadata recorded at training (in ``artifact.json`` and, for the loader, in each ``.pt``'s
``meta``): architecture, width, input size, the training cities with the version, build digest
and graph digest each was read from, the held-out test city (same), the set, metrics, and the
torch and bsdpipe versions. Models of older builds inside a version (``<version>/models/``)
are listed too (``legacy``: their metadata is whatever their ``metrics.json`` holds).

The alias ``best`` resolves to the model with the highest held-out balanced accuracy: the mean
of the JUNC and BGAP balanced test accuracies on the test city (the train command's
``test_balanced``); ties go to the newer model, then the name in sort order. Models without a
recorded held-out accuracy never win ``best``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from bsdpipe.core.errors import InputError
from bsdpipe.store.artifacts import Artifacts, city_of, origin, warn_stale

BEST = "best"
TASK_FILES = ("junc.pt", "bgap.pt")
MULTITASK_FILE = "multitask.pt"


def is_model_folder(p: Path) -> bool:
    """A folder holding a model: both task files, or a multi-task model file."""
    return all((p / f).is_file() for f in TASK_FILES) or (p / MULTITASK_FILE).is_file()


def software_versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    import torch

    try:
        ours = version("bsdpipe")
    except PackageNotFoundError:  # running from a source tree that is not installed
        ours = "unknown"
    return {"torch": str(torch.__version__), "bsdpipe": ours}


def held_out_accuracy(metrics: dict[str, Any]) -> float | None:
    """Mean of the tasks' balanced test accuracies (the ``best`` rule), or None."""
    accs = []
    for task in ("junc", "bgap"):
        a = ((metrics.get(task) or {}).get("test_balanced") or {}).get("accuracy")
        if not isinstance(a, (int, float)) or not math.isfinite(a):
            return None
        accs.append(float(a))
    return round(sum(accs) / len(accs), 6)


def training_record(warehouse_versions: dict[str, Any], test_version: Any, result: dict[str, Any]
                    ) -> tuple[dict[str, Any], dict[str, Any]]:
    """(inputs, info) of a model's ``artifact.json`` from the train command's result."""
    inputs = {"train_cities": {c: origin(v) for c, v in warehouse_versions.items()},
              "test_city": {result["test_city"]: origin(test_version)}, "set": result["set"]}
    info = {"arch": result["arch"], "input_size": result["input_size"],
            "width": result["config"].get("width"), "set": result["set"],
            "train_cities": list(result["train_cities"]), "test_city": result["test_city"],
            "held_out_balanced_accuracy": held_out_accuracy(result["metrics"]),
            "test_balanced_accuracy": {t: m["test_balanced"]["accuracy"]
                                       for t, m in result["metrics"].items()},
            "software": software_versions()}
    return inputs, info


def _legacy_entry(folder: Path, version: Any) -> dict[str, Any]:
    try:
        metrics = json.loads((folder / "metrics.json").read_text())
    except (OSError, ValueError):
        metrics = {}
    return {"name": folder.name, "path": str(folder), "legacy": True,
            "origin": {"version": version.name}, "created": None,
            "info": {"arch": metrics.get("arch"), "input_size": metrics.get("input_size"),
                     "train_cities": metrics.get("train_cities"),
                     "test_city": metrics.get("test_city"),
                     "held_out_balanced_accuracy": held_out_accuracy(metrics.get("metrics") or {}),
                     "software": None}}


def list_models(version: Any) -> list[dict[str, Any]]:
    """Every model of the city of ``version``: the area's, then older in-version ones (a name
    in both: the area's wins). Each entry: name, path, origin, created, info, legacy."""
    out = {}
    root = Path(version.path) / "models"
    if root.is_dir():
        for p in sorted(root.iterdir()):
            if not p.name.startswith(".") and is_model_folder(p):
                out[p.name] = _legacy_entry(p, version)
    for m in Artifacts.of(version).list("models"):
        if is_model_folder(Path(m["path"])):
            out[m["name"]] = {**m, "legacy": False}
    return [out[k] for k in sorted(out)]


def best_model(models: list[dict[str, Any]]) -> dict[str, Any] | None:
    scored = [m for m in models if (m.get("info") or {}).get("held_out_balanced_accuracy")
              is not None]
    if not scored:
        return None
    # highest accuracy; then newest (created, ISO text sorts in time order); then name
    scored.sort(key=lambda m: m["name"])
    scored.sort(key=lambda m: m.get("created") or "", reverse=True)
    scored.sort(key=lambda m: m["info"]["held_out_balanced_accuracy"], reverse=True)
    return scored[0]


def find_model(version: Any, name: str | None) -> tuple[Path, dict[str, Any]]:
    """(folder, entry) of model ``name`` of the city of ``version``; ``best`` by the module's
    rule; with no name, the only model there. Logs a warning when it was made on an older
    version (entry ``stale``)."""
    models = list_models(version)
    have = [m["name"] for m in models]
    city = city_of(version).name
    if name is None:
        if len(models) != 1:
            raise InputError(f"city {city!r}: {'no trained models' if not models else 'models ' + str(have)}"
                             "; pass `model` NAME (or `model` best; train one with `bsdpipe train`).")
        entry = models[0]
    elif name == BEST:
        entry = best_model(models)
        if entry is None:
            raise InputError(f"city {city!r}: no model with a recorded held-out accuracy "
                             f"(have {have or 'none'}); train one with `bsdpipe train`.")
    else:
        entry = next((m for m in models if m["name"] == name), None)
        if entry is None:
            raise InputError(f"no model {name!r} in city {city!r}; have {have or 'none'} (train "
                             "one with `bsdpipe train`, or pass `model_dir`).")
    entry = dict(entry)
    entry["stale"] = None if entry.get("legacy") else \
        warn_stale(version, "models", entry["name"], entry)
    return Path(entry["path"]), entry


def warehouse_models(warehouse: Any) -> list[tuple[str, Any, dict[str, Any]]]:
    """Every model of every city of ``warehouse``: [(city, current version, entry)]."""
    out = []
    for c in warehouse.cities():
        try:
            v = warehouse.current(c)
        except Exception:  # noqa: BLE001 - a city without a usable version holds no models
            continue
        out += [(c, v, m) for m in list_models(v)]
    return out


def resolve_model(warehouse: Any, name: str | None, city: str | None = None,
                  model_city: str | None = None) -> tuple[Path, dict[str, Any]]:
    """(folder, entry) of model ``name`` anywhere in ``warehouse``: under ``model_city``
    when given; else the city ``city``'s model of that name if it has one, else the one
    city holding it (several: an error naming them). ``best``: the best model of the
    warehouse (of ``model_city`` when given). No name: the only model of the warehouse."""
    if model_city:
        return find_model(warehouse.current(model_city), name)
    found = warehouse_models(warehouse)
    if city is not None and name not in (None, BEST):
        mine = [(c, v, m) for c, v, m in found if c == city and m["name"] == name]
        if mine:
            return find_model(mine[0][1], name)
    listing = sorted(f"{c}/{m['name']}" for c, _, m in found)
    if name is None:
        if len(found) != 1:
            raise InputError(("no trained models in the warehouse" if not found else
                              f"models {listing}") + "; pass `model` NAME (or `model` best; "
                             "`bsdpipe models list`; train one with `bsdpipe train`).")
        return find_model(found[0][1], found[0][2]["name"])
    if name == BEST:
        b = best_model([{**m, "_city": c} for c, _, m in found])
        if b is None:
            raise InputError(f"no model with a recorded held-out accuracy in the warehouse "
                             f"(have {listing or 'none'}); train one with `bsdpipe train`.")
        v = next(v for c, v, m in found if c == b["_city"] and m["name"] == b["name"])
        return find_model(v, b["name"])
    hits = [(c, v) for c, v, m in found if m["name"] == name]
    if not hits:
        raise InputError(f"no model {name!r} in the warehouse; have {listing or 'none'} "
                         "(`bsdpipe models list`; train one with `bsdpipe train`, or pass "
                         "`model_dir`).")
    if len(hits) > 1:
        raise InputError(f"model {name!r} is in several cities ({[c for c, _ in hits]}); pass "
                         "`model_city` C.")
    return find_model(hits[0][1], name)
