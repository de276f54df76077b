"""The web console in a headless browser: Debian's ``chromium`` driven through Playwright, and where its
screenshots go. Nothing here depends on pytest: a missing browser, Playwright or console build raises
``MissingBinary`` (the tests turn it into a skip, or a failure under CI=true)."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from tests.support.processes import REPO, MissingBinary

SCREENSHOTS = Path(os.environ.get("NBVH_CONSOLE_SCREENSHOTS") or REPO / "out" / "console-screenshots")
"""Where the console tests leave their screenshots (out/ is ignored by git); NBVH_CONSOLE_SCREENSHOTS moves it."""
LAPTOP = {"width": 1366, "height": 900}
TABLET = {"width": 820, "height": 1180}


def chromium_path() -> str:
    """The system Chromium (Debian's ``chromium`` package; CHROMIUM overrides), or MissingBinary."""
    for candidate in (os.environ.get("CHROMIUM"), "/usr/bin/chromium", shutil.which("chromium")):
        if candidate and Path(candidate).is_file() and os.access(candidate, os.X_OK):
            return candidate
    raise MissingBinary(
        "no chromium found (apt-get install chromium, or set CHROMIUM); scripts/bootstrap.sh installs it"
    )


def console_built() -> Path:
    """The built console the server will serve (NBVH_CONSOLE_DIST, else server/console/dist), or MissingBinary
    saying how to build it."""
    from nbvh.server.console_app import console_dist

    dist = console_dist()
    if not (dist / "index.html").is_file():
        raise MissingBinary(
            f"the web console is not built ({dist} has no index.html): "
            "npm ci && npm run build in server/console (scripts/bootstrap.sh does it when npm exists)"
        )
    return dist


def launch(playwright):
    """Headless Chromium through Playwright's CDP driver (its own browser downloads are not needed)."""
    try:
        return playwright.chromium.launch(executable_path=chromium_path(), headless=True, args=["--no-sandbox"])
    except MissingBinary:
        raise
    except Exception as exc:  # a Chromium that Playwright cannot drive (too old, crashing): say so
        raise MissingBinary(f"chromium at {chromium_path()} did not start under Playwright: {exc}") from exc


def screenshot_dir() -> Path:
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    return SCREENSHOTS


def screenshot(page, name: str, full_page: bool = True) -> Path:
    path = screenshot_dir() / f"{name}.png"
    page.screenshot(path=str(path), full_page=full_page)
    return path
