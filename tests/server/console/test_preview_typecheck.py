"""The preview's TypeScript (server/console/src/preview/) type-checks under the console's strict settings: the fast
check of the preview that needs no browser and no build (skipped without node_modules, failed under CI=true)."""

from __future__ import annotations

import subprocess

from tests.server.console.preview_page import CONSOLE, missing


def test_preview_sources_typecheck():
    tsc = CONSOLE / "node_modules" / ".bin" / "tsc"
    if not tsc.exists():
        missing(f"{tsc} is missing: run npm ci in server/console")
    run = subprocess.run(
        [str(tsc), "--noEmit", "-p", "src/preview/tsconfig.json"],
        cwd=CONSOLE,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 0, run.stdout + run.stderr
