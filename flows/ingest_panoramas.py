"""Prefect flow: panoramas -> a city's ``panoramas[-<set>]`` stage. Thin: each task calls one
bsdpipe function.

    python flows/ingest_panoramas.py --city london --folder /data/gsv/london      # real images
    python flows/ingest_panoramas.py --city london --render default --n 500       # rendered

With ``--render PRESET`` the panoramas are first rendered from the city's own map
(``<city>/renders/<version>/render-<PRESET>/``, JPEG + manifest) and then ingested exactly like real ones
(panorama set ``render-<PRESET>``, as ``bsdpipe render`` + ``ingest-panoramas --rendered``
name it; ``train --set render-<PRESET>``). Runs offline with no Prefect server configured.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _prefect_env  # noqa: E402,F401,I001  (settings before Prefect is imported)

from prefect import flow, task  # noqa: E402

from bsdpipe.core.errors import BsdpipeError, InputError  # noqa: E402
from bsdpipe.core.logfilter import one_line_input_errors  # noqa: E402
from bsdpipe.core.vision_config import CropConfig, SnapConfig, render_preset  # noqa: E402
from bsdpipe.store.warehouse import Warehouse  # noqa: E402
from bsdpipe.vision.panorama import ingest_panoramas  # noqa: E402
from bsdpipe.vision.render import render_stage  # noqa: E402


@task
def render(warehouse: str, city: str, preset: str, name: str, n: int | None, seed: int) -> str:
    v = Warehouse(warehouse).current(city)
    return render_stage(v, render_preset(preset, seed=seed), name=name, n=n)["folder"]


@task(retries=2, retry_delay_seconds=5)  # reads files: a flaky network share may recover
def ingest(warehouse: str, city: str, folder: str, manifest: str | None, set_name: str | None,
           crop: dict, snap: dict) -> dict:
    v = Warehouse(warehouse).current(city)
    return ingest_panoramas(v, folder, manifest=manifest, crop=CropConfig(**crop),
                            snap=SnapConfig(**snap), set_name=set_name)


@flow(name="ingest_panoramas")
def ingest_panoramas_flow(city: str, folder: str | None = None, manifest: str | None = None,
                          render_preset_name: str | None = None, n: int | None = None,
                          seed: int = 0, set_name: str | None = None,
                          warehouse: str = "warehouse", crop: dict | None = None,
                          snap: dict | None = None) -> dict:
    if (folder is None) == (render_preset_name is None):
        raise InputError("pass exactly one of --folder (real panoramas) or "
                         "--render PRESET (rendered from the city's map).")
    if render_preset_name is not None:
        # one name from render to train: the render set <name> -> panorama set <name>
        name = set_name or f"render-{render_preset_name}"
        folder = render(warehouse, city, render_preset_name, name, n, seed)
        set_name = name
    return ingest(warehouse, city, folder, manifest, set_name, crop or {}, snap or {})


def check_inputs(a: argparse.Namespace) -> None:
    """What can be checked before the flow starts: one source, the city's published version,
    the folder / manifest, the render preset and --n."""
    if (a.folder is None) == (a.render is None):
        raise InputError("pass exactly one of --folder (real panoramas) or "
                         "--render PRESET (rendered from the city's map).")
    Warehouse(a.warehouse).current(a.city)
    if a.folder is not None and not Path(a.folder).is_dir():
        raise InputError(f"--folder {a.folder}: no such folder; pass the folder holding the "
                         "panorama images.")
    if a.manifest is not None and not Path(a.manifest).is_file():
        raise InputError(f"--manifest {a.manifest}: no such file.")
    if a.render is not None:
        render_preset(a.render, seed=a.seed)
    if a.n is not None and a.n < 1:
        raise InputError(f"--n {a.n}: render at least 1 panorama.")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--city", required=True)
    ap.add_argument("--folder")
    ap.add_argument("--manifest")
    ap.add_argument("--render", help="render preset (default | hard) instead of --folder")
    ap.add_argument("--n", type=int)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--set")
    ap.add_argument("--warehouse", default=os.environ.get("BSDPIPE_WAREHOUSE", "warehouse"))
    a = ap.parse_args(argv)
    one_line_input_errors("prefect.task_runs", "prefect.flow_runs")
    try:
        check_inputs(a)
        out = ingest_panoramas_flow(city=a.city, folder=a.folder, manifest=a.manifest,
                                    render_preset_name=a.render, n=a.n, seed=a.seed,
                                    set_name=a.set, warehouse=a.warehouse)
    except BsdpipeError as e:  # bad input: one line, not the flow engine's traceback
        print(f"ingest_panoramas: error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(out, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
