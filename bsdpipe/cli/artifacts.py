"""``bsdpipe models list``, ``bsdpipe estimates import|list`` and ``bsdpipe artifacts list``:
a city's artifacts kept outside its versions (``<city>/artifacts/<kind>/<name>/``)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from bsdpipe.cli import command, common
from bsdpipe.core.errors import InputError


def _version(args):
    from bsdpipe.store.warehouse import Warehouse

    return Warehouse(args.warehouse).current(args.city)


def _group(sub, name: str, help: str, actions: str):
    p = sub.add_parser(name, help=help, description=help)
    common(p)

    def no_action(args: argparse.Namespace) -> Any:
        raise InputError(f"give an action: {actions} (see `bsdpipe {name} -h`).")

    p.set_defaults(_handler=no_action, render_build=None)
    return p.add_subparsers(dest=f"{name}_command", metavar="ACTION")


# -- models --------------------------------------------------------------------------------
def models_list(args) -> dict[str, Any]:
    from bsdpipe.store.artifacts import staleness
    from bsdpipe.store.warehouse import Warehouse
    from bsdpipe.vision.models import BEST, best_model, list_models, warehouse_models

    if args.city is None:  # every city of the warehouse
        found = [(c, v, {**m, "_city": c}) for c, v, m in warehouse_models(Warehouse(args.warehouse))]
    else:
        v = _version(args)
        found = [(args.city, v, {**m, "_city": args.city}) for m in list_models(v)]
    models = [m for _, _, m in found]
    best = best_model(models)
    rows = []
    for (city, v, m) in found:
        info = m.get("info") or {}
        stale = None if m.get("legacy") else staleness(m, v, f"model {m['name']!r}")
        rows.append({"city": city, "name": m["name"], "path": m["path"], "legacy": bool(m.get("legacy")),
                     "made_on": (m.get("origin") or {}).get("version"),
                     "created": m.get("created"), "arch": info.get("arch"),
                     "input_size": info.get("input_size"),
                     "train_cities": info.get("train_cities"),
                     "train_versions": (m.get("inputs") or {}).get("train_cities"),
                     "test_city": info.get("test_city"),
                     "held_out_balanced_accuracy": info.get("held_out_balanced_accuracy"),
                     "test_balanced_accuracy": info.get("test_balanced_accuracy"),
                     "software": info.get("software"), "stale": stale,
                     "best": best is not None and m is best})
    return {"city": args.city, "version": v.name if args.city else None, "models": rows,
            "best": best["name"] if best else None,
            "best_city": best["_city"] if best else None,
            "best_rule": f"`--model {BEST}`: highest held-out balanced accuracy (mean of the "
                         "JUNC and BGAP balanced test accuracies on the held-out test city); "
                         "ties: newest, then name"}


def _acc(x) -> str:
    return "-" if x is None else f"{x:.3f}"


def models_render(r: dict[str, Any]) -> str:
    where = r["city"] or "warehouse"
    if not r["models"]:
        return f"{where}: no trained models (train one with `bsdpipe train`)."
    head = f"{r['city']} ({r['version']})" if r["city"] else "warehouse (every city)"
    lines = [f"{head}: {len(r['models'])} model(s); best = {r['best_city']}/{r['best']}",
             f"  {'city/name':<32} {'arch':<8} {'px':>4} {'held-out':>8}  {'made on':<8} "
             "train cities"]
    for m in r["models"]:
        mark = "*" if m["best"] else " "
        lines.append(f"{mark} {m['city'] + '/' + m['name']:<32} {str(m['arch']):<8} {str(m['input_size']):>4} "
                     f"{_acc(m['held_out_balanced_accuracy']):>8}  {str(m['made_on']):<8} "
                     f"{','.join(m['train_cities'] or [])}"
                     + (" (legacy, in version)" if m["legacy"] else "")
                     + (" (older version)" if m["stale"] else ""))
        sw = m.get("software") or {}
        data = ", ".join(f"{c} {o.get('version')} (build {o.get('build_digest')})"
                         for c, o in (m.get("train_versions") or {}).items())
        if sw or data:
            lines.append(f"    torch {sw.get('torch', '?')}, bsdpipe {sw.get('bsdpipe', '?')}"
                         + (f"; trained on {data}" if data else ""))
    lines.append(f"  {r['best_rule']}")
    return "\n".join(lines)


# -- estimates -----------------------------------------------------------------------------
def estimates_import(args) -> dict[str, Any]:
    from bsdpipe.evaluate.estimates_import import import_estimates

    return import_estimates(_version(args), args.file, args.name)


def estimates_import_render(r: dict[str, Any]) -> str:
    return (f"{r['city']}: imported {r['rows']} estimates ({r['id_column']} -> node_id of "
            f"{r['version']}) as {r['name']!r} -> {r['path']}\n"
            f"  next: bsdpipe evaluate --city {r['city']} --estimates {r['name']}")


def artifacts_list(args, kinds: tuple[str, ...] | None = None) -> dict[str, Any]:
    from bsdpipe.store.artifacts import Artifacts, available, staleness
    from bsdpipe.store.layout import ARTIFACT_KINDS

    v = _version(args)
    area = Artifacts.of(v)
    out: dict[str, list[dict[str, Any]]] = {}
    for kind in kinds or ARTIFACT_KINDS:
        rows = []
        for n in available(v, kind):
            meta = area.meta(kind, n) if area.exists(kind, n) else None
            rows.append({"name": n, "legacy": meta is None,
                         "made_on": (meta.get("origin") or {}).get("version") if meta
                         else v.name,
                         "created": meta.get("created") if meta else None,
                         "stale": staleness(meta, v, f"{kind} {n!r}") if meta else None})
        out[kind] = rows
    return {"city": args.city, "version": v.name, "artifacts": out}


def artifacts_render(r: dict[str, Any]) -> str:
    lines = [f"{r['city']} (current {r['version']}):"]
    for kind, rows in r["artifacts"].items():
        lines.append(f"  {kind}: {len(rows)}")
        for a in rows:
            lines.append(f"    {a['name']:<32} made on {a['made_on']}"
                         + (" (legacy, in version)" if a["legacy"] else "")
                         + (" (older version)" if a["stale"] else ""))
    return "\n".join(lines)


def register(sub) -> None:
    msub = _group(sub, "models", "a city's trained models (named artifacts)", "`list`")
    p = command(msub, "list", models_list, "list a city's trained models with their metadata "
                "(architecture, input size, training cities and versions, held-out accuracy, "
                "torch / bsdpipe versions) and which one `--model best` picks", models_render)
    p.add_argument("--city", help="only this city's models (default: every city of the "
                   "warehouse; `--model NAME` finds a model in any of them)")

    esub = _group(sub, "estimates", "a city's estimates tables (named artifacts)",
                  "`import FILE` or `list`")
    p = command(esub, "import", estimates_import, "import an outside estimates table "
                "(Parquet/CSV: node_id = the graph's input ids, bsd, optional p_front..p_right) "
                "as a named estimates artifact of the city", estimates_import_render)
    p.add_argument("--city", required=True)
    p.add_argument("file", type=Path)
    p.add_argument("--name", help="estimates name (default: the file's stem)")
    p = command(esub, "list", lambda a: artifacts_list(a, ("estimates",)),
                "list a city's estimates tables", artifacts_render)
    p.add_argument("--city", required=True)

    asub = _group(sub, "artifacts", "a city's artifacts kept across rebuilds", "`list`")
    p = command(asub, "list", artifacts_list, "list a city's models, estimates, panorama sets "
                "and evaluation runs, and the version each was made on", artifacts_render)
    p.add_argument("--city", required=True)
