"""The preview's orbit camera under the keyboard, the mouse and the wheel, in headless Chromium: each input moves
the camera as server/console/src/preview/controls.ts says, the progressive renderer abandons the view in progress
and finishes the latest one (every pixel traced), and the canvas is reachable with the keyboard."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tests.server.console.preview_page import (
    built_console,
    launch_chromium,
    open_preview,
    orbit_view,
    random_bundle,
    serve,
)

pytestmark = pytest.mark.slow  # a browser and a console build: seconds

ORBIT_STEP = math.pi / 24
ZOOM_STEP = 1.15


@pytest.fixture(scope="module")
def preview(tmp_path_factory, random_cut_tree):
    with serve(built_console(), tmp_path_factory.mktemp("bundles")) as site, launch_chromium() as browser:
        random_bundle(site.bundles / "tree.nbvh", random_cut_tree(np.random.default_rng(2), 30))
        page = open_preview(browser, site, "tree.nbvh")
        yield page
        page.page.close()


def _settled(preview) -> dict:
    state = preview.call("settled")
    assert state["traced"] == state["pixels"], state  # the latest view is complete
    assert state["status"].startswith("Done"), state
    return state


def test_keys_orbit_zoom_pan_and_reset(preview):
    page = preview.page
    home = _settled(preview)
    assert page.evaluate("() => document.querySelector('canvas').tabIndex") == 0
    page.focus("canvas")
    for _ in range(3):  # quick presses: each abandons the render the previous one started
        page.keyboard.press("ArrowLeft")
    moved = _settled(preview)
    assert moved["yaw"] == pytest.approx((home["yaw"] + 3 * ORBIT_STEP) % (2 * math.pi))
    assert moved["pitch"] == home["pitch"]
    page.keyboard.press("ArrowUp")
    assert _settled(preview)["pitch"] == pytest.approx(home["pitch"] + ORBIT_STEP)
    page.keyboard.press("+")
    assert _settled(preview)["distance"] == pytest.approx(home["distance"] / ZOOM_STEP)
    page.keyboard.press("Shift+ArrowRight")
    assert _settled(preview)["target"] != home["target"]
    page.keyboard.press("0")
    back = _settled(preview)
    assert {k: back[k] for k in ("yaw", "pitch", "distance", "target")} == {
        k: home[k] for k in ("yaw", "pitch", "distance", "target")
    }
    page.keyboard.press("Tab")  # keys the preview does not use stay the page's: focus moves on
    assert page.evaluate("() => document.activeElement.tagName") != "CANVAS"


def test_drag_orbits_and_wheel_zooms(preview):
    page = preview.page
    home = _settled(preview)
    box = page.locator("canvas").bounding_box()
    x, y = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    page.mouse.move(x, y)
    page.mouse.down()
    page.mouse.move(x + box["height"] / 4, y, steps=5)  # a quarter of the height: a quarter turn (pi / 4)
    page.mouse.up()
    dragged = _settled(preview)
    assert (home["yaw"] - dragged["yaw"]) % (2 * math.pi) == pytest.approx(math.pi / 4, abs=1e-6)
    page.mouse.wheel(0, 100)
    assert _settled(preview)["distance"] == pytest.approx(dragged["distance"] * ZOOM_STEP)
    page.keyboard.press("0")
    _settled(preview)


def test_the_console_entry_point_renders_a_given_view_and_ends_on_abort(preview):
    """renderPreview, as src/preview_mount.ts calls it: the given view rendered into the caller's canvas (the same
    pixels as renderView's), the controls right after the canvas, everything but the canvas gone on abort."""
    nodes = preview.call("inspect")["nodes"]
    view = orbit_view(nodes["bmin"][:3], nodes["bmax"][:3], yaw=2.0, pitch=-0.2).js()
    shown = preview.call("consoleContract", view, 80, 60)
    expected = sum(preview.call("render", view, 80, 60, 0)["hit"])
    assert expected > 0
    assert shown == {
        "hits": expected,
        "traced": 80 * 60,
        "controlsAfterCanvas": True,
        "focusable": True,
        "elementsAfterAbort": 1,
    }
