"""Step through a localisation in the browser (``bsdpipe view``).

``write_view(version, run, out, route=None, ...)`` gathers ``bsdpipe.view.data.view_data``
for one test route of an evaluation run and writes one self-contained HTML page
(``bsdpipe.view.page``): the warehouse's roads and buildings, the true route, the candidates'
end locations coloured by Hamming distance, the best route at each step with a slider and a
play button, and the step at which the run's criterion localised. The page needs no network.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from bsdpipe.store.warehouse import Version
from bsdpipe.view.data import view_data
from bsdpipe.view.page import render_page

__all__ = ["default_out", "render_page", "view_data", "write_locate_view", "write_view"]


def default_out(city: str, run: str, route: int) -> Path:
    return Path(f"{city}-{run}-route{route}.html")


def write_view(version: Version, run: str, out: str | Path | None = None,
               route: int | None = None, **opts: Any) -> dict[str, Any]:
    """Write the page; returns {out, bytes, route, method, setting, steps, localised_at, ...}."""
    data = view_data(version, run, route, **opts)
    out = Path(out) if out is not None else default_out(str(data["city"]), run, data["route"])
    return _write(data, out, run)


def write_locate_view(version: Version, result: dict[str, Any], out: str | Path
                      ) -> dict[str, Any]:
    """The page of a ``bsdpipe locate`` run (its ``locate.json`` content)."""
    from bsdpipe.view.locate import locate_view_data

    return _write(locate_view_data(version, result), Path(out), "locate")


def _write(data: dict[str, Any], out: Path, run: str) -> dict[str, Any]:
    page = render_page(data)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    try:
        tmp.write_text(page, encoding="utf-8")
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
    return {"out": str(out), "bytes": out.stat().st_size, "city": data["city"],
            "version": data["version"], "run": run, "route": data["route"],
            "method": data["method"], "setting": data["setting"],
            "criterion": data["criterion"], "steps": len(data["steps"]),
            "localised_at": data["localised_at"], "correct": data["correct"],
            "candidates_per_step": [len(s["candidates"]) for s in data["steps"]],
            "attribution": data["attribution"]}
