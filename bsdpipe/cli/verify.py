"""``bsdpipe verify``: check a published version against its manifest's file record."""

from __future__ import annotations

from typing import Any

from bsdpipe.cli import command


def _run(args) -> dict[str, Any]:
    from bsdpipe.core.errors import WarehouseError
    from bsdpipe.store import integrity
    from bsdpipe.store.warehouse import Version, Warehouse

    city = Warehouse(args.warehouse).city(args.city)
    if args.version is None:
        try:
            v = city.current()
        except WarehouseError:
            link = city.path / "current"
            if not link.exists():
                raise
            v = Version(link.resolve())  # its manifest is what is damaged: reported below
    else:
        v = next((x for x in city.versions() if x.name == args.version), None)
        if v is None:
            have = ", ".join(x.name for x in city.versions()) or "none"
            raise WarehouseError(f"city {args.city!r} has no version {args.version!r} under "
                                 f"{city.root} (published: {have}).")
    try:
        m = v.manifest()
    except WarehouseError as e:
        rep = {"path": str(v.path), "deep": args.deep, "ok": False, "n_problems": 1,
               "problems": [f"{integrity.MANIFEST}: {getattr(e, 'what', e)}"],
               "checked": {"files": 0, "bytes": 0, "rows": 0, "checksums": 0}}
    else:
        rep = integrity.verify(v.path, m, deep=args.deep)
    rep.update(city=args.city, version=v.name)
    if not rep["ok"]:
        args._exit_code = 1
    return rep


def _render(r: dict[str, Any]) -> str:
    c = r["checked"]
    head = (f"{r['city']} {r['version']}: {'OK' if r['ok'] else 'DAMAGED'} "
            f"({'deep' if r['deep'] else 'fast'}: {c['files']} files, {c['bytes']:,} bytes, "
            f"{c['rows']:,} Parquet rows, {c['checksums']} checksums)")
    lines = [head] + [f"  - {p}" for p in r["problems"]]
    if r["n_problems"] > len(r["problems"]):
        lines.append(f"  ... and {r['n_problems'] - len(r['problems'])} more")
    if not r["ok"]:
        lines.append("  rebuild it with `bsdpipe build --city CITY --force`")
    return "\n".join(lines)


def register(sub) -> None:
    p = command(sub, "verify", _run, "check a version's files against its manifest (fast: sizes + "
                "Parquet row counts; --deep: checksums too); exit 1 if damaged", _render)
    p.add_argument("--city", required=True, help="city name")
    p.add_argument("--version", help="vNNNN (default: current)")
    p.add_argument("--deep", action="store_true", help="also compare every file's checksum")
