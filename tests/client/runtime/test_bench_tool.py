"""nbvh_runtime_bench, the C++ timing tool of bench/runtime.py (client/runtime/tools/bench_main.cpp): every row runs
and the rows that answer the same rays agree on the hits (native, each kernel path, the Embree adapter's three
ways); its SIGPROF sampler writes program counters."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

from tests.client.runtime.conftest import REPO, runtime_build_dir


def _bundle() -> Path:
    path = Path(os.environ.get("NBVH_TEST_BUNDLE", REPO / "build" / "test-bundles" / "sample_scene.nbvh"))
    if not path.is_file():
        pytest.skip(f"no trained bundle at {path} (scripts/test.sh writes one)")
    return path


@pytest.fixture(scope="module")
def tool() -> Path:
    exe = runtime_build_dir() / "nbvh_runtime_bench"
    if not exe.is_file():
        pytest.skip(f"{exe} is not built (scripts/build_runtime.sh)")
    return exe


def _rays(folder: Path, bundle: Path) -> Path:
    from nbvh.client.bundle import read_bundle

    root = read_bundle(bundle).nodes[0]
    lo, hi = np.asarray(root["bmin"], float), np.asarray(root["bmax"], float)
    rng = np.random.default_rng(3)
    n = 3000
    centre, radius = (lo + hi) / 2, float(np.linalg.norm(hi - lo))
    v = rng.normal(size=(n, 3))
    o = centre + radius * v / np.linalg.norm(v, axis=1, keepdims=True)
    d = rng.uniform(lo, hi, (n, 3)) - o
    folder.mkdir()
    o.astype(np.float32).tofile(folder / "origins.f32")
    (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32).tofile(folder / "directions.f32")
    return folder


def test_every_row_runs_and_the_hits_agree(tool, tmp_path):
    bundle = _bundle()
    rays = _rays(tmp_path / "rays", bundle)
    rows = "native,native@portable,native@avx2,native@avx512,adapter-callback,adapter-stream,adapter-batch"
    proc = subprocess.run(
        [str(tool), str(bundle), "--rays", f"r={rays}", "--rows", rows, "--threads", "1,2", "--seconds", "0.01"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    got = {(r["row"], r["threads"]): r for r in out["rows"]}
    assert out["kernels"] in ("portable", "avx2-fma-f16c", "avx512-fma-f16c")
    assert got[("native@portable", 1)]["kernels"] == "portable"
    native = got[("native", 1)]
    assert native["hits"] > 0.05 * native["count"] and native["segments"] > 0
    # Blocks of 64 chords: at least the minimum, and nearly full.
    assert native["segments"] / 64 <= native["blocks"] <= native["segments"] / 64 * 1.5 + 2
    for key, row in got.items():
        assert row["rays_per_s"] > 0, key
        if key[0].startswith(("native", "adapter")):
            assert row["hits"] == native["hits"], key


def test_the_sampler_writes_program_counters(tool, tmp_path):
    bundle = _bundle()
    rays = _rays(tmp_path / "rays", bundle)
    samples = tmp_path / "samples.txt"
    args = [str(tool), str(bundle), "--rays", f"r={rays}", "--threads", "1", "--seconds", "0.5", "--repeat", "1"]
    proc = subprocess.run(
        [*args, "--sample-out", str(samples)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    lines = [x for x in samples.read_text().splitlines() if not x.startswith("#")]
    assert len(lines) >= 10 and all(int(x, 16) >= 0 for x in lines)
