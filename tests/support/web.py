"""Shared pieces of the dashboard's browser tests: Debian's chromium through Playwright, axe-core, screenshots.

The browser is the system's ``/usr/bin/chromium`` (``apt-get install chromium``; override with
``VPRLOC_CHROMIUM``); Playwright never downloads one. axe-core is injected from an npm install
(``VPRLOC_AXE_JS``, else ``$HOME/.cache/vprloc-npm/node_modules/axe-core/axe.min.js``, which
``.ci/run`` installs); the accessibility test skips, saying so, where it is absent.
"""
from __future__ import annotations

import io
import os
import re
import zipfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

CHROMIUM = Path(os.environ.get("VPRLOC_CHROMIUM", "/usr/bin/chromium"))
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]
AXE_JS = Path(os.environ.get("VPRLOC_AXE_JS",
                             Path.home() / ".cache" / "vprloc-npm" / "node_modules" / "axe-core" / "axe.min.js"))
VIEWPORTS = {"desktop": (1280, 800), "phone": (390, 844)}
#: Executor and upload settings of the dashboard's test servers: quick polls, small limits.
WEB_TEST_ENV = {
    "VPRLOC_JOBS_POLL_S": "0.2",
    "VPRLOC_JOBS_HEARTBEAT_S": "0.5",
    "VPRLOC_JOBS_STALE_S": "10",
    "VPRLOC_JOBS_CANCEL_GRACE_S": "2",
    "VPRLOC_JOBS_PROGRESS_INTERVAL_S": "0.2",
    "VPRLOC_UPLOAD_MAX_BODY_BYTES": str(16 << 20),
    "VPRLOC_UPLOAD_MAX_IMAGES": "500",
    "VPRLOC_UPLOAD_MAX_UNCOMPRESSED_BYTES": str(64 << 20),
}


def require_browser() -> None:
    """Skip (with the reason) unless Playwright and the system chromium are both there."""
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        pytest.skip("browser tests need Playwright for Python (pip install playwright; the `test` extra has it)", allow_module_level=True)
    if not CHROMIUM.exists():
        pytest.skip(f"browser tests need Debian's chromium at {CHROMIUM} (apt-get install chromium); "
                    "Playwright's own browser download is never used", allow_module_level=True)


@contextmanager
def chromium() -> Iterator[object]:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            yield browser
        finally:
            browser.close()


def zip_bytes(entries: list[tuple[str, bytes]]) -> bytes:
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_STORED) as archive:
        for name, data in entries:
            archive.writestr(name, data)
    return buffer.getvalue()


def screenshot(page, folder: Path, name: str) -> list[Path]:
    """Full-page PNGs of the current page at every viewport (the page is left at the desktop size)."""
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for label, (w, h) in VIEWPORTS.items():
        page.set_viewport_size({"width": w, "height": h})
        page.wait_for_timeout(150)
        path = folder / f"{name}-{label}-{w}x{h}.png"
        page.screenshot(path=str(path), full_page=True)
        out.append(path)
    page.set_viewport_size({"width": VIEWPORTS["desktop"][0], "height": VIEWPORTS["desktop"][1]})
    return out


def axe_violations(page, impacts=("serious", "critical")) -> list[dict]:
    """axe-core's WCAG 2.1 A/AA and best-practice violations of the current page with one of ``impacts``."""
    if page.evaluate("typeof window.axe") == "undefined":
        page.evaluate(AXE_JS.read_text())  # evaluated through the devtools protocol: the pages' CSP stays on
    result = page.evaluate("""async () => {
        const r = await axe.run(document, {runOnly: {type: 'tag', values: ['wcag2a', 'wcag2aa', 'wcag21a', 'wcag21aa', 'best-practice']}});
        return r.violations.map(v => ({id: v.id, impact: v.impact, help: v.help,
                                      nodes: v.nodes.slice(0, 3).map(n => n.target.join(' '))}));
    }""")
    return [v for v in result if v["impact"] in impacts]


def sign_in(page, key: str) -> None:
    """Sign in through the dashboard's form (page's base URL is the server) and land on the maps page."""
    page.goto("/ui/signin")
    page.fill("#key", key)
    page.click("#signin-form button[type=submit]")
    page.wait_for_url(re.compile(r"/ui/maps"))
