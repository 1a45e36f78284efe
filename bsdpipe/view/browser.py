"""Open a viewer page in a real headless browser (Debian's Chromium driven by Playwright).

Used by ``bsdpipe view --screenshot`` and the browser test. Playwright is the PyPI package
(its own browser downloads are never used): the browser is ``$BSDPIPE_CHROMIUM`` or
``/usr/bin/chromium`` (Debian package ``chromium``), started headless with networking
features off. Every request the page makes is recorded, so callers can check that a page
loads nothing from the network.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from bsdpipe.core.errors import InputError

FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--no-first-run"]


def chromium_path() -> str | None:
    p = os.environ.get("BSDPIPE_CHROMIUM") or "/usr/bin/chromium"
    return p if Path(p).is_file() else shutil.which("chromium")


@contextmanager
def open_page(html_file: str | Path, width: int = 1280, height: int = 860):
    """Yield (page, requests): a Playwright page showing ``html_file`` and the list of URLs it
    requested besides the file itself."""
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        raise InputError("the browser check needs Playwright: `pip install playwright` "
                         "(and Debian's chromium: `apt-get install chromium`).") from None
    exe = chromium_path()
    if exe is None:
        raise InputError("no Chromium found at $BSDPIPE_CHROMIUM or /usr/bin/chromium; install "
                         "Debian's package: `apt-get install -y chromium`.")
    url = Path(html_file).resolve().as_uri()
    requests: list[str] = []
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=exe, args=FLAGS, headless=True)
        try:
            page = browser.new_page(viewport={"width": width, "height": height})
            page.on("request", lambda r: requests.append(r.url) if r.url != url else None)
            page.goto(url, wait_until="load")
            page.wait_for_function("window.bsdView !== undefined", timeout=30_000)
            yield page, requests
        finally:
            browser.close()


def screenshot(html_file: str | Path, png: str | Path, step: int | None = None,
               action: Callable[[Any], None] | None = None) -> dict[str, Any]:
    """Show ``step`` (default: the localisation step, else the last) and save a PNG."""
    png = Path(png)
    png.parent.mkdir(parents=True, exist_ok=True)
    with open_page(html_file) as (page, requests):
        if step is None:
            step = page.evaluate("window.bsdView.data.localised_at || window.bsdView.data.steps.length")
        page.evaluate(f"window.bsdView.show({int(step)})")
        if action is not None:
            action(page)
        page.wait_for_timeout(300)
        tmp = png.with_name(f".{png.stem}.tmp-{os.getpid()}.png")
        page.screenshot(path=str(tmp))
        os.replace(tmp, png)
        state = page.evaluate("window.bsdView.state()")
    return {"png": str(png), "state": state, "requests": requests}
