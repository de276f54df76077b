"""Shared helpers of the native-runtime tests (client/runtime, docs/runtime.md)."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[3]
RUNTIME_SOURCE = REPO / "client" / "runtime"
PARITY_EXE = "nbvh_runtime_parity"


def runtime_build_dir() -> Path:
    """The CMake build folder of client/runtime: $NBVH_RUNTIME_BUILD, default build/runtime (relative to the repo)."""
    path = Path(os.environ.get("NBVH_RUNTIME_BUILD", "build/runtime"))
    return path if path.is_absolute() else REPO / path


@pytest.fixture(scope="session")
def parity_exe() -> Path:
    exe = runtime_build_dir() / PARITY_EXE
    if not exe.is_file() or not os.access(exe, os.X_OK):
        pytest.skip(
            f"the native runtime is not built ({exe} missing): run "
            f"`cmake -S client/runtime -B build/runtime -DCMAKE_BUILD_TYPE=Release && "
            f"cmake --build build/runtime -j2`, or set NBVH_RUNTIME_BUILD"
        )
    return exe


@pytest.fixture(scope="session")
def cmake() -> str:
    exe = shutil.which("cmake")
    if exe is None:
        pytest.skip("cmake is not installed")
    return exe


@pytest.fixture(scope="session")
def runtime_source() -> Path:
    """client/runtime, the CMake project of the native runtime."""
    return RUNTIME_SOURCE


@pytest.fixture(scope="session")
def trace_exe() -> Path:
    """The nbvh-trace example path tracer of the build folder (built with the Embree adapter)."""
    exe = runtime_build_dir() / "nbvh-trace"
    if not exe.is_file() or not os.access(exe, os.X_OK):
        pytest.skip(
            f"nbvh-trace is not built ({exe} missing; it needs Embree, nlohmann-json, tinyobjloader, stb and "
            f"OpenEXR: scripts/build_runtime.sh installs them)"
        )
    return exe
