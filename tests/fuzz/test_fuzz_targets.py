"""The fuzz targets (fuzz/, scripts/fuzz.sh): every seed and every kept finding replays as a clean answer (the
product's refusal or a result, never another exception), and a short fuzzing run of each target finds nothing."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.support.fuzz_targets import NATIVE_TARGETS, PYTHON_TARGET_NAMES, python_targets

ROOT = Path(__file__).resolve().parents[2]
REGRESSIONS = ROOT / "fuzz" / "regressions"
SHORT_RUNS = {"bundle_reader": 100_000, "bundle_query": 100_000, "scene_manifest": 20_000, "bundle": 100_000}
"""Inputs per target in the test command's short runs (the importers and the intake: 1,500, a few seconds each).
A count and a fixed seed, from a fresh corpus, so the run is the same on every machine: a time limit let a
faster or slower machine explore differently (CI's first run found a PLY bug here that this machine's had not)."""
SHORT_RUN_CAP_S = 120
"""A time cap per target in case a machine is far slower than this one (the runs above take seconds)."""


@pytest.fixture(scope="module")
def targets():
    return python_targets()


@pytest.mark.parametrize("name", PYTHON_TARGET_NAMES)
def test_seeds_and_findings_replay_cleanly(targets, name):
    target = targets[name]
    inputs = dict(target.seeds())
    assert inputs, f"{name} has no seeds"
    folder = REGRESSIONS / name
    for path in sorted(folder.iterdir()) if folder.is_dir() else []:
        inputs[f"regressions/{name}/{path.name}"] = path.read_bytes()
    refused = []
    for label, data in inputs.items():
        try:
            target.run(data)
        except target.refusals as exc:
            refused.append((label, exc))
    # Seeds are valid inputs, except the bundle target's two cut-short copies of its one valid bundle.
    seeds_refused = [label for label, _ in refused if not label.startswith("regressions/")]
    assert seeds_refused == (["small_truncated.nbvh", "header_only.nbvh"] if name == "bundle" else []), refused


def test_findings_are_specific_refusals(targets):
    """What the fuzzer found, each now a named error (docs/fuzzing.md lists them)."""
    expected = {
        "intake/utf8_flagged_local_name.zip": "file name is flagged UTF-8 but is not",
        "obj/short_vertex_line.obj": "malformed vertex positions",
        "ply/scalar_vertex_indices.ply": "declares vertex_indices as one number per face, not a list",
        "usda/invalid_utf8_in_error.usda": "not valid UTF-8",
        "usda/unregistered_index_type.usda": "is not an array of 1-component numbers",
        "usda/xform_op_value_mismatch.usda": "Invalid combination of opType",
    }
    for rel, message in expected.items():
        target = targets[rel.split("/")[0]]
        with pytest.raises(target.refusals, match=re.escape(message)):
            target.run((REGRESSIONS / rel).read_bytes())


def _required() -> bool:
    return os.environ.get("NBVH_REQUIRE_FUZZ") == "1"


@pytest.mark.slow
@pytest.mark.timeout(600)
@pytest.mark.parametrize("name", [*PYTHON_TARGET_NAMES, *NATIVE_TARGETS])
def test_short_fuzzing_run_finds_nothing(name, tmp_path):
    if name in NATIVE_TARGETS and not shutil.which("clang++") and not (os.geteuid() == 0 and shutil.which("apt-get")):
        if _required():
            pytest.fail("NBVH_REQUIRE_FUZZ=1 but clang (libFuzzer) is not installed and cannot be")
        pytest.skip("the native fuzz targets need clang (apt-get install clang)")
    if name not in NATIVE_TARGETS:
        try:
            import atheris  # noqa: F401
        except ImportError:
            if _required():
                pytest.fail("NBVH_REQUIRE_FUZZ=1 but atheris is not installed (pip install atheris)")
            pytest.skip("atheris is not installed (pip install atheris): the Python fuzz targets need it")
    before = set((REGRESSIONS / name).glob("*")) if (REGRESSIONS / name).is_dir() else set()
    env = {
        **os.environ,
        "PATH": f"{Path(sys.executable).parent}:{os.environ['PATH']}",
        "NBVH_FUZZ_SEED": "1",
        "PYTHONHASHSEED": "0",  # the Python targets' iteration orders too
        "NBVH_FUZZ_RUNS": str(SHORT_RUNS.get(name, 1500)),
        "NBVH_FUZZ_CORPUS": str(tmp_path / "corpus"),
    }
    out = subprocess.run(
        ["scripts/fuzz.sh", name, str(SHORT_RUN_CAP_S)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=580,
        env=env,
    )
    found = set((REGRESSIONS / name).glob("*")) - before
    for path in found:  # a finding belongs in a commit with its fix, not in the tree of a test run
        path.unlink()
    assert out.returncode == 0, f"fuzz.sh {name} found something:\n{out.stderr[-4000:]}"
    stats = re.search(r"#(\d+)\s+DONE\s+cov: (\d+)", out.stderr)
    assert stats, out.stderr[-2000:]
    executions, coverage = int(stats.group(1)), int(stats.group(2))
    assert executions > 20 and coverage > 50, (executions, coverage)
