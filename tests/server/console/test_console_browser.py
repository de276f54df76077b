"""The web console in headless Chromium (Playwright) against a real ``nbvh-server serve`` on loopback, with two
tenants' tokens: sign in, submit a tiny job from the page, watch its events to the end, open its quality report
and switch what it shows, cancel a second job, and find the other tenant's job unreachable (API and page).

Skips, saying why, without Chromium, Playwright or the console build; with CI=true those are failures instead.
Screenshots go to out/console-screenshots/ (tests/support/browser.py). About 1 to 2 minutes on a 2-core machine,
most of it the two trainings (docs/console.md)."""

from __future__ import annotations

import base64
import json
import os
import re
import subprocess
import sys
import zipfile
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from tests.support.assets import write_test_glb
from tests.support.processes import MissingBinary
from tests.support.service import ONE_SLOT, ServerProcess

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]

JOB_TIMEOUT_MS = 240_000
"""A tiny job trains in seconds, but the machine may be busy."""
FITS_WIDTH = "() => document.documentElement.scrollWidth <= window.innerWidth"


def _require(find):
    try:
        return find()
    except (MissingBinary, ImportError) as exc:
        if os.environ.get("CI") == "true":
            pytest.fail(f"CI must run the console's browser tests: {exc}")
        pytest.skip(str(exc))


def make_token(data_dir: Path, tenant: str) -> str:
    cli = [sys.executable, "-m", "nbvh.server.cli"]
    done = subprocess.run(
        [*cli, "token", "create", "--tenant", tenant, "-q", "--data-dir", str(data_dir)],
        capture_output=True,
        text=True,
        check=True,
    )
    return done.stdout.strip()


@pytest.fixture(scope="module")
def browser() -> Iterator:
    from tests.support import browser as support

    _require(support.console_built)
    _require(support.chromium_path)
    sync_api = _require(lambda: __import__("playwright.sync_api", fromlist=["sync_playwright"]))
    with sync_api.sync_playwright() as pw:
        chromium = _require(lambda: support.launch(pw))
        try:
            yield chromium
        finally:
            chromium.close()


@pytest.fixture
def service(tmp_path) -> Iterator[tuple[ServerProcess, dict[str, str]]]:
    data = tmp_path / "data"
    tokens = {t: make_token(data, t) for t in ("studio-a", "studio-b")}
    server = ServerProcess(data, *ONE_SLOT, "--report-views", "1")  # each job renders one report view
    try:
        server.start(ready=True)
        yield server, tokens
    finally:
        server.stop()


def drop_file(page, path: Path) -> None:
    """Drops ``path`` on the submit page's drop zone, as a drag from the desktop does (a DataTransfer holding it)."""
    page.evaluate(
        """([name, b64]) => {
            const bytes = Uint8Array.from(atob(b64), (c) => c.charCodeAt(0));
            const data = new DataTransfer();
            data.items.add(new File([bytes], name));
            const zone = document.getElementById("dropzone");
            for (const type of ["dragenter", "dragover", "drop"]) {
                zone.dispatchEvent(new DragEvent(type, { dataTransfer: data, bubbles: true, cancelable: true }));
            }
        }""",
        [path.name, base64.b64encode(path.read_bytes()).decode()],
    )


def sign_in(page, url: str, token: str) -> None:
    page.goto(f"{url}/ui/")
    page.get_by_label("API token").fill(token)
    page.get_by_role("button", name="Sign in").click()


def test_console_end_to_end(browser, service, tmp_path):
    from playwright.sync_api import expect

    from tests.support.browser import LAPTOP, TABLET, screenshot, screenshot_dir

    server, tokens = service
    url = server.url
    asset = write_test_glb(tmp_path / "parts.glb")
    other_asset = write_test_glb(tmp_path / "other.glb", seed=1)
    context = browser.new_context(viewport=LAPTOP)
    page = context.new_page()
    failures: list[str] = []
    page.on("pageerror", lambda exc: failures.append(str(exc)))
    # The page's Content-Security-Policy must not be refusing any of its own parts (styles, scripts, images).
    page.on("console", lambda m: failures.append(m.text) if "Content Security Policy" in m.text else None)

    # Sign in: a wrong token shows the problem's title and detail; the right one shows the tenant.
    sign_in(page, url, "nbvh_not_a_token")
    alert = page.get_by_role("alert")
    expect(alert).to_contain_text("Unauthenticated")
    expect(alert).to_contain_text("unknown or revoked token")
    screenshot(page, "01-sign-in-refused")
    page.get_by_label("API token").fill(tokens["studio-a"])
    page.get_by_role("button", name="Sign in").click()
    expect(page.locator("#tenant")).to_have_text("studio-a")
    assert tokens["studio-a"] not in page.url
    assert page.evaluate("() => sessionStorage.getItem('nbvh.console.token')") == tokens["studio-a"]

    # Submit a tiny job from the page: the upload, then the job page following its events to the end.
    page.get_by_role("link", name="Submit", exact=True).click()
    page.locator("#asset-file").set_input_files(str(asset))
    expect(page.locator("#chosen")).to_contain_text("parts.glb")
    page.get_by_label("Preset").select_option("tiny")
    page.get_by_label("Training steps (optional)").fill("40")
    page.get_by_label("Labels (optional)").fill("suite=console\nrun=first")
    page.get_by_role("button", name="Upload and start").click()
    page.wait_for_url(re.compile(r"#/jobs/[0-9a-f]{23}$"), timeout=60_000)
    job_id = page.url.rsplit("/", 1)[1]
    expect(page.locator(".stream-status")).to_contain_text("ended", timeout=JOB_TIMEOUT_MS)
    expect(page.locator("h1 [data-state]")).to_have_attribute("data-state", "SUCCEEDED")
    expect(page.locator('.events li[data-type="done"]')).to_have_count(1)
    assert page.locator('.events li[data-type="progress"]').count() >= 1
    screenshot(page, "02-job-succeeded")

    # The list: filtered by label, the job with its state word, stage and size.
    page.goto(f"{url}/ui/#/jobs?label=suite%3Dconsole")
    row = page.locator(f'tr[data-job="{job_id}"]')
    expect(row).to_contain_text("succeeded")
    expect(row).to_contain_text("suite=console")
    page.goto(f"{url}/ui/#/jobs?state=FAILED")
    expect(page.locator(f'tr[data-job="{job_id}"]')).to_have_count(0)
    expect(page.get_by_text("No job matches these filters.")).to_be_visible()

    # The quality report: its views, the panels, the slider and the flip-book, the numbers.
    page.goto(f"{url}/ui/#/jobs/{job_id}")
    page.get_by_role("link", name="Quality report").click()
    tabs = page.get_by_role("tab")
    expect(tabs.first).to_have_attribute("aria-selected", "true")
    panel = page.get_by_role("tabpanel")
    expect(panel.locator("figure img").first).to_be_visible()
    for k in range(tabs.count()):  # every view, by keyboard
        tabs.nth(k).focus() if k == 0 else page.keyboard.press("ArrowRight")
        expect(tabs.nth(k)).to_have_attribute("aria-selected", "true")
        expect(panel.locator("img[alt^='Reference render']")).to_be_visible()
        # The job's report view: every panel an image, the decimated mesh at the bundle's bytes and both FLIP maps.
        for label in ("FLIP map (neural)", "Decimated, same bytes", "FLIP map (decimated)"):
            expect(panel.locator(f"img[alt^='{label}']")).to_be_visible()
        expect(panel.get_by_text("not in this report")).to_have_count(0)
    slider = page.locator("#compare-slider")
    slider.fill("20")
    expect(page.locator("#compare-output")).to_contain_text("neural on the left 20%")
    page.get_by_role("button", name="Flip-book").click()
    expect(page.locator(".which")).to_contain_text("Showing:")
    page.get_by_role("button", name="Flip-book").click()
    metrics = page.locator("table.metrics")
    expect(metrics).to_contain_text("Triangles")
    expect(metrics).to_contain_text("mean FLIP of the decimated mesh at the same bytes")
    expect(page.locator("table.sizes")).to_contain_text("Neural bundle")
    screenshot(page, "03-report")
    # The bundle preview's mount (src/preview_mount.ts), when the console was built with src/preview/.
    start_preview = page.get_by_role("button", name="Render the bundle in this page")
    if start_preview.count():
        start_preview.click()
        expect(page.locator("#preview-mount")).to_contain_text("Rendered in this page", timeout=120_000)
        expect(start_preview).to_be_hidden()
        page.locator("#preview-mount").screenshot(path=str(screenshot_dir() / "03-report-preview.png"))

    # A refused upload shows the server's problem: bytes that are no glTF binary, under a .glb name.
    page.goto(f"{url}/ui/#/submit")
    broken = tmp_path / "broken.glb"
    broken.write_bytes(b"these bytes are not a glTF binary" * 4)
    page.locator("#asset-file").set_input_files(str(broken))
    page.get_by_role("button", name="Upload and start").click()
    refusal = page.get_by_role("alert")
    expect(refusal).to_contain_text("The upload was refused")
    expect(refusal).to_contain_text("ASSET_")
    assert "#/submit" in page.url

    # A second bundle of the same asset, dropped on the page with a byte budget under the first bundle's size:
    # the report then plots FLIP against bytes for both. It trains longer, so the next job queues behind it.
    page.goto(f"{url}/ui/#/submit")
    drop_file(page, asset)
    expect(page.locator("#chosen")).to_contain_text("parts.glb")
    page.get_by_label("Name (optional)").fill("smaller")
    page.get_by_label("Preset").select_option("tiny")
    page.get_by_label("Byte budget (optional)").fill("100000")
    page.get_by_label("Training steps (optional)").fill("300")
    page.get_by_role("button", name="Upload and start").click()
    page.wait_for_url(re.compile(r"#/jobs/[0-9a-f]{23}$"), timeout=60_000)
    smaller_id = page.url.rsplit("/", 1)[1]
    expect(page.locator(".facts")).to_contain_text("97.7 KiB")  # the byte budget, as the job records it

    # Cancel another job while it waits: a folder, zipped in the page (one worker slot: it queues).
    folder = tmp_path / "kit"
    folder.mkdir()
    other_asset.rename(folder / "other.glb")
    (folder / "notes.txt").write_text("not an asset")
    write_test_glb(folder / "props" / "alt.glb", seed=2)
    page.goto(f"{url}/ui/#/submit")
    page.locator("#asset-folder").set_input_files(str(folder))
    expect(page.locator("#chosen")).to_contain_text("kit.zip")
    # Two asset files in it: the upload names the one to import (the server refuses the zip otherwise).
    page.get_by_label("Asset file inside the archive").select_option("other.glb")
    page.get_by_label("Preset").select_option("tiny")
    page.get_by_role("button", name="Upload and start").click()
    page.wait_for_url(re.compile(r"#/jobs/[0-9a-f]{23}$"), timeout=60_000)
    cancelled_id = page.url.rsplit("/", 1)[1]
    expect(page.locator(".facts")).to_contain_text("kit.zip")
    page.get_by_role("button", name="Cancel job").click()
    dialog = page.get_by_role("dialog")
    expect(dialog).to_contain_text("Cancel this job?")
    expect(dialog.get_by_role("button", name="Keep")).to_be_focused()
    page.keyboard.press("Escape")  # Escape keeps the job
    expect(dialog).to_have_count(0)
    page.get_by_role("button", name="Cancel job").click()
    page.get_by_role("dialog").get_by_role("button", name="Cancel job").click()
    expect(page.locator("h1 [data-state]")).to_have_attribute("data-state", "CANCELLED")
    expect(page.locator('.events li[data-type="cancelled"]')).to_have_count(1)
    screenshot(page, "04-cancelled")
    jobs = httpx.get(f"{url}/v1/jobs/{cancelled_id}", headers={"Authorization": f"Bearer {tokens['studio-a']}"})
    assert jobs.json()["asset_filename"] == "kit.zip" and jobs.json()["state"] == "CANCELLED"

    # Paging, one job a page: forward through all three, and back.
    page.goto(f"{url}/ui/#/jobs?size=1")
    seen = []
    for _ in range(3):
        expect(page.locator("tbody tr")).to_have_count(1)
        seen.append(page.locator("tbody tr").get_attribute("data-job"))
        if len(seen) < 3:
            page.get_by_role("link", name="Next page →").click()
            expect(page.locator("tbody tr")).not_to_have_attribute("data-job", seen[-1])
    assert set(seen) == {job_id, smaller_id, cancelled_id}
    expect(page.get_by_role("link", name="Next page →")).to_have_count(0)
    page.get_by_role("link", name="← Previous page").click()
    expect(page.locator("tbody tr")).to_have_attribute("data-job", seen[1])

    # The downloads: the bundle, byte for byte, and the report as a zip of metrics.json and its images.
    page.goto(f"{url}/ui/#/jobs/{job_id}")
    with page.expect_download() as got:
        page.get_by_role("button", name="Download bundle").click()
    bundle = httpx.get(f"{url}/v1/jobs/{job_id}/bundle", headers={"Authorization": f"Bearer {tokens['studio-a']}"})
    assert Path(got.value.path()).read_bytes() == bundle.content and got.value.suggested_filename.endswith(".nbvh")
    with page.expect_download() as got:
        page.get_by_role("button", name="Download report (.zip)").click()
    with zipfile.ZipFile(got.value.path()) as report_zip:
        names = set(report_zip.namelist())
        assert {"metrics.json", "preview.png", "view00_nbvh_flip.png", "view00_decimated.png"} <= names
        assert json.loads(report_zip.read("metrics.json"))["bundle_bytes"] == len(bundle.content)

    # The plot, once the second bundle exists.
    page.goto(f"{url}/ui/#/jobs")
    expect(page.locator(f'tr[data-job="{smaller_id}"]')).to_contain_text("succeeded", timeout=JOB_TIMEOUT_MS)
    page.goto(f"{url}/ui/#/jobs/{job_id}/report")
    expect(page.locator("svg.plot")).to_be_visible(timeout=30_000)
    expect(page.locator("table.plot-table tbody tr")).to_have_count(2)
    page.set_viewport_size({"width": 1100, "height": 760})
    page.locator("#views-title").scroll_into_view_if_needed()
    screenshot(page, "readme-report", full_page=False)  # the README's (docs/images/console_report.png)
    page.set_viewport_size(TABLET)
    screenshot(page, "05-report-tablet")
    assert page.evaluate(FITS_WIDTH), "the report scrolls sideways at tablet width"
    page.goto(f"{url}/ui/#/jobs")
    expect(page.locator("tbody tr")).to_have_count(3)
    assert page.evaluate(FITS_WIDTH), "the jobs list scrolls sideways at tablet width"
    screenshot(page, "05-jobs-tablet")
    page.set_viewport_size(LAPTOP)

    # Delete the cancelled job, confirming.
    page.goto(f"{url}/ui/#/jobs/{cancelled_id}")
    page.get_by_role("button", name="Delete job").click()
    page.get_by_role("dialog").get_by_role("button", name="Delete job").click()
    page.wait_for_url(re.compile(r"#/jobs$"))
    expect(page.locator(f'tr[data-job="{cancelled_id}"]')).to_have_count(0)

    # The other tenant: the API answers 404 for studio-a's job, and so does the page, with the problem's words.
    other = httpx.get(f"{url}/v1/jobs/{job_id}", headers={"Authorization": f"Bearer {tokens['studio-b']}"})
    assert other.status_code == 404 and other.json()["code"] == "JOB_NOT_FOUND"
    page.get_by_role("button", name="Sign out").click()
    assert page.evaluate("() => sessionStorage.getItem('nbvh.console.token')") is None
    page.get_by_label("API token").fill(tokens["studio-b"])
    page.get_by_role("button", name="Sign in").click()
    expect(page.locator("#tenant")).to_have_text("studio-b")
    page.goto(f"{url}/ui/#/jobs/{job_id}")
    expect(page.get_by_role("alert")).to_contain_text("Not found")
    expect(page.get_by_role("alert")).to_contain_text("JOB_NOT_FOUND")
    page.goto(f"{url}/ui/#/jobs/{job_id}/report")
    expect(page.get_by_role("alert")).to_contain_text("JOB_NOT_FOUND")
    page.goto(f"{url}/ui/#/jobs")
    expect(page.get_by_text("No jobs yet.")).to_be_visible()
    screenshot(page, "06-other-tenant")
    assert not failures, failures
    context.close()


def test_event_stream_resumes_from_the_last_event_after_a_server_restart(browser, service, tmp_path):
    """The job page's stream (fetch + Last-Event-ID, src/events.ts) across a crash of the server: it says it is
    reconnecting, comes back by itself, and shows each event once, in order, to the end."""
    from playwright.sync_api import expect

    from tests.support.browser import LAPTOP, screenshot

    server, tokens = service
    url = server.url
    auth = {"Authorization": f"Bearer {tokens['studio-a']}"}
    asset = write_test_glb(tmp_path / "long.glb", seed=5)
    made = httpx.post(
        f"{url}/v1/jobs",
        headers=auth,
        files={"file": ("long.glb", asset.read_bytes())},
        data={"spec": '{"preset": "tiny", "steps": 300}'},
        timeout=60,
    )
    job_id = made.json()["id"]
    context = browser.new_context(viewport=LAPTOP)
    page = context.new_page()
    resumed_from: list[str] = []
    page.on(
        "request",
        lambda r: resumed_from.append(r.headers.get("last-event-id", "")) if r.url.endswith("/events") else None,
    )
    sign_in(page, url, tokens["studio-a"])
    expect(page.locator("#tenant")).to_have_text("studio-a")
    # The list redraws itself while the job is active; the keyboard focus stays on the link it was on.
    link = page.locator(f'tr[data-job="{job_id}"] a')
    link.focus()
    page.evaluate("() => { document.querySelector('table.jobs').dataset.stale = '1'; }")
    expect(page.locator("table.jobs:not([data-stale])")).to_have_count(1, timeout=30_000)
    expect(link).to_be_focused()
    link.press("Enter")
    page.wait_for_url(f"**/#/jobs/{job_id}")
    progress = page.locator('.events li[data-type="progress"]')
    expect(progress.first).to_be_visible(timeout=JOB_TIMEOUT_MS)
    # Progress events redraw the page's facts, not its buttons: the focus stays where the keyboard put it.
    cancel = page.get_by_role("button", name="Cancel job")
    cancel.focus()
    expect(progress.nth(progress.count())).to_be_attached(timeout=60_000)
    expect(cancel).to_be_focused()

    server.kill()  # SIGKILL, mid-training: the stream breaks without a final event
    expect(page.locator(".stream-status")).to_have_attribute("data-status", "reconnecting", timeout=30_000)
    screenshot(page, "07-reconnecting")
    server.start(ready=True)  # the same ports; the job runs again (a retry)
    expect(page.locator(".stream-status")).to_have_attribute("data-status", "ended", timeout=JOB_TIMEOUT_MS)
    expect(page.locator("h1 [data-state]")).to_have_attribute("data-state", "SUCCEEDED")
    expect(page.locator('.events li[data-type="retry"]')).to_have_count(1)
    expect(page.locator('.events li[data-type="done"]')).to_have_count(1)

    shown = [int(t.lstrip("#")) for t in page.locator(".events .seq").all_inner_texts()]
    assert shown == sorted(set(shown)), "an event shown twice, or out of order"
    replayed = httpx.get(f"{url}/v1/jobs/{job_id}/events", headers=auth, timeout=30).text
    assert len(shown) == replayed.count("\nevent: "), "the page missed events the server has"
    assert resumed_from[0] == "" and any(r.isdigit() and int(r) > 0 for r in resumed_from[1:]), resumed_from
    context.close()
