"""Fixtures of the in-page preview's browser tests: the built console served on loopback, and one Chromium."""

from __future__ import annotations

import pytest

from tests.server.console.preview_page import built_console, launch_chromium, serve


@pytest.fixture(scope="module")
def preview_site(tmp_path_factory):
    """The console build and a folder of bundles, served on loopback (``preview_page.serve``)."""
    with serve(built_console(), tmp_path_factory.mktemp("bundles")) as site:
        yield site


@pytest.fixture(scope="module")
def chromium_browser(preview_site):
    """Headless Chromium (Debian's), launched once the site is up."""
    with launch_chromium() as browser:
        yield browser
