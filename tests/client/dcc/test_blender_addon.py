"""The Blender add-on, headless, against a real server on loopback: bpy from the package registry in its own
environment (scripts/blender_env.sh), the add-on installed from the zip that build_addon.py makes, and
blender_session.py driving it in that environment's Python. Skipped, saying why, where bpy cannot be installed.

Set NBVH_BLENDER_SCREENSHOT=docs/images/blender_preview.png to also refresh the README's picture."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.support.service import fast_config

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[3]
VENV = ROOT / "build" / "blender-venv"
BUDGET_S = 240
"""The whole test, install from a warm pip cache included, stays under this."""


@pytest.fixture(scope="module")
def blender_python() -> Path:
    started = time.monotonic()
    env = scripts_env()
    out = subprocess.run(
        ["bash", str(ROOT / "scripts" / "blender_env.sh"), str(VENV)],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    # CI sets NBVH_REQUIRE_BLENDER: there a missing bpy is a failure, not a silent skip.
    unavailable = pytest.fail if os.environ.get("NBVH_REQUIRE_BLENDER") else pytest.skip
    if out.returncode == 3:
        unavailable(f"bpy cannot be installed here: {out.stderr.strip().splitlines()[-1]}")
    if out.returncode != 0 and "No matching distribution" in out.stderr + out.stdout:
        unavailable(f"bpy cannot be installed here (no wheel for this platform): {out.stderr.strip()[-300:]}")
    assert out.returncode == 0, out.stderr
    print(f"blender env in {time.monotonic() - started:.0f} s: {out.stderr.strip()}")
    return VENV / "bin" / "python"


def scripts_env() -> dict[str, str]:
    env = dict(os.environ)
    env.setdefault("PIP_DISABLE_PIP_VERSION_CHECK", "1")
    return env


def test_addon_compresses_the_selection_and_previews_the_bundle(blender_python, tmp_path):
    from nbvh.client.api import Client
    from nbvh.server.app import BackgroundServer
    from nbvh.server.auth import create_token
    from nbvh.server.store.jobs import JobStore

    started = time.monotonic()
    addon_zip = tmp_path / "nbvh_blender.zip"
    subprocess.run(
        [sys.executable, str(ROOT / "client/dcc/blender/build_addon.py"), "-o", str(addon_zip)], check=True, timeout=60
    )
    data = tmp_path / "data"
    data.mkdir()
    token = create_token(JobStore(f"sqlite:///{data / 'jobs.sqlite'}"), "lighting").secret
    work = tmp_path / "shot"
    work.mkdir()
    render = work / "blender_preview.png"
    with BackgroundServer(fast_config(data, http_port=-1)) as server:
        config = tmp_path / "config.toml"
        config.write_text(
            f'[default]\nserver = "127.0.0.1:1"\n\n[studio]\nserver = "{server.grpc_target}"\ntoken = "{token}"\n'
        )
        env = {**os.environ, "NBVH_CONFIG": str(config), "BLENDER_USER_RESOURCES": str(tmp_path / "blender-user")}
        for name in ("NBVH_SERVER", "NBVH_TOKEN", "NBVH_PROFILE"):
            env.pop(name, None)
        session = subprocess.run(
            [
                str(blender_python),
                str(Path(__file__).with_name("blender_session.py")),
                "--zip",
                str(addon_zip),
                "--sdk",
                str(VENV / "nbvh-sdk"),
                "--work",
                str(work),
                "--profile",
                "studio",
                "--render",
                str(render),
            ],
            capture_output=True,
            text=True,
            env=env,
            timeout=BUDGET_S,
            cwd=tmp_path,
        )
        assert session.returncode == 0, session.stdout[-3000:] + session.stderr[-5000:]
        report = json.loads((work / "session.json").read_text())
        print(json.dumps(report, indent=2))
        with Client(server.grpc_target, token) as client:
            long_job = client.get(report["cancel"]["job_id"])
            from nbvh.proto.nbvh.v1 import service_pb2 as pb

            assert pb.JobState.Name(long_job.state) == "CANCELLED"

    assert "blender-user" in report["addon_file"]  # the add-on came from the installed zip
    assert report["gltf_operator"] == ["FINISHED"], report["gltf"]
    for run, name in (("gltf", "gltf"), ("usd", "usd")):
        got = report[run]
        assert got["bundle"] == str(work / f"shot_{name}.nbvh") and got["bundle_exists"], got
        preview = got["preview"]
        assert preview["points"] > 1000, preview
        assert preview["within_0.1"] > 0.8 and preview["median_distance"] < 0.05, preview  # on the surfaces
        assert {"nbvh_albedo", "nbvh_normal"} <= set(preview["attributes"]) and preview["modifier"] == "NODES"
        assert got["image"]["name"] == f"NBVH report {name}" and got["image"]["size"][0] > 0, got
        assert (work / f"shot_{name}_report" / "metrics.json").is_file()
    usd = report["usd"]
    assert usd["state"] == "SUCCEEDED" and usd["events"] > 3
    assert usd["fractions"] == sorted(usd["fractions"]) and 0.1 < max(usd["fractions"]) <= 1.0, usd["fractions"]
    cancel = report["cancel"]
    assert cancel["cancel_pressed"] and cancel["state"] == "CANCELLED", cancel
    assert "preview" not in cancel and not cancel["bundle_exists"]

    shot = report["render"]
    assert shot["size"] == [2 * 360 + 8, 270] and shot["preview_coverage"] > 0.05, shot
    if os.environ.get("NBVH_BLENDER_SCREENSHOT"):
        shutil.copyfile(render, ROOT / os.environ["NBVH_BLENDER_SCREENSHOT"])
    elapsed = time.monotonic() - started
    print(f"blender session {elapsed:.0f} s (render {shot['seconds']:.1f} s)")
    assert elapsed < BUDGET_S
