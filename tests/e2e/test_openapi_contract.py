"""The served OpenAPI document against the real server: Schemathesis runs every check (stateful links
included) on loopback with a bearer token, and a client generated from the document by openapi-python-client
drives a tiny job end to end with nothing but the generated code."""

from __future__ import annotations

import hashlib
import importlib
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from tests.support.assets import write_test_glb
from tests.support.processes import REPO
from tests.support.service import fast_config

pytestmark = pytest.mark.slow
SCHEMATHESIS_BUDGET_S = 150
"""Fuzzing and stateful phases repeat until this is spent (CI's whole run has 90 minutes)."""


@pytest.fixture
def served(tmp_path) -> Iterator[tuple[str, str]]:
    """(base URL, bearer token) of an in-process server that requires tokens: two worker slots, and few active
    jobs per tenant, so that fuzzed submissions queue briefly and the rest are refused with 429."""
    from nbvh.server.app import BackgroundServer
    from nbvh.server.auth import create_token

    # Webhooks only to loopback, checked before any DNS lookup: the random hosts Schemathesis tries are refused
    # (400) without a query leaving the machine.
    config = fast_config(tmp_path / "data", workers=2, max_active_jobs_per_tenant=4)
    config.webhook_allow_private, config.webhook_allowed_hosts = True, "127.0.0.1"
    background = BackgroundServer(config)
    with background as endpoints:
        assert background.server is not None
        token = create_token(background.server.core.store, "contract")
        yield endpoints.http_url, token.secret


def _tool(name: str) -> str:
    path = Path(sys.executable).with_name(name)
    if not path.exists():
        pytest.skip(f"{name} is not installed (pip install -e '.[test]')")
    return str(path)


def test_schemathesis_all_checks_pass(served, tmp_path):
    url, token = served
    command = [
        _tool("schemathesis"),
        "run",
        f"{url}/openapi.json",
        "--header",
        f"Authorization: Bearer {token}",
        "--checks",
        "all",
        "--max-examples",
        "15",
        "--max-time",
        str(SCHEMATHESIS_BUDGET_S),
        "--request-timeout",
        "30",
        "--seed",
        os.environ.get("NBVH_SCHEMATHESIS_SEED", "14"),
        "--no-color",
        "--output-truncate",
        "true",
    ]
    env = {**os.environ, "SCHEMATHESIS_HOOKS": "tests.e2e.schemathesis_hooks", "PYTHONPATH": str(REPO)}
    started = time.monotonic()
    run = subprocess.run(
        command, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=SCHEMATHESIS_BUDGET_S + 180
    )
    (tmp_path / "schemathesis.txt").write_text(run.stdout + run.stderr)
    # The failures (with the request bodies, binary assets included) are in the file; the summary is the tail.
    summary = run.stdout[run.stdout.rfind("SUMMARY") :].encode("ascii", "replace").decode()
    print(f"schemathesis: {time.monotonic() - started:.0f} s, report {tmp_path / 'schemathesis.txt'}\n{summary}")
    assert run.returncode == 0, summary
    assert " failures" not in summary.splitlines()[-1] and "passed" in summary, summary


def _generate(url: str, out: Path) -> object:
    """openapi-python-client on the served document; the generated package, imported."""
    (out / "openapi.json").write_bytes(httpx.get(f"{url}/openapi.json").content)
    subprocess.run(
        [
            _tool("openapi-python-client"),
            "generate",
            "--path",
            "openapi.json",
            "--meta",
            "none",
            "--output-path",
            "nbvh_rest",
        ],
        cwd=out,
        check=True,
        capture_output=True,
        timeout=300,
    )
    sys.path.insert(0, str(out))
    return importlib.import_module("nbvh_rest")


def test_generated_client_runs_a_tiny_job(served, tmp_path):
    url, token = served
    client_pkg = _generate(url, tmp_path)
    from nbvh_rest import AuthenticatedClient  # type: ignore[import-not-found]
    from nbvh_rest.api.default import bundle, create_job, get_job, report  # type: ignore[import-not-found]
    from nbvh_rest.models import CreateJobFilesBody, JobState  # type: ignore[import-not-found]
    from nbvh_rest.types import File  # type: ignore[import-not-found]

    assert client_pkg is not None
    asset = write_test_glb(tmp_path / "generated.glb", seed=21)
    client = AuthenticatedClient(base_url=url, token=token, timeout=httpx.Timeout(60))
    body = CreateJobFilesBody(
        file=File(payload=asset.open("rb"), file_name="generated.glb", mime_type="model/gltf-binary"),
        spec='{"preset": "tiny", "steps": 20}',
    )
    job = create_job.sync(client=client, body=body)
    assert job is not None and job.state == JobState.QUEUED, job
    deadline = time.monotonic() + 240
    while job.state in (JobState.QUEUED, JobState.RUNNING):
        assert time.monotonic() < deadline, f"job still {job.state}"
        time.sleep(0.5)
        job = get_job.sync(job.id, client=client)
    assert job.state == JobState.SUCCEEDED, job
    downloaded = bundle.sync_detailed(job.id, client=client)
    assert downloaded.status_code == 200
    assert hashlib.sha256(downloaded.content).hexdigest() == job.bundle.sha256
    assert len(downloaded.content) == int(job.bundle.size)
    summary = report.sync(job.id, client=client)
    assert summary is not None and summary.job_id == job.id and summary.metrics.additional_properties
