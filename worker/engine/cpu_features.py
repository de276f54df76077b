"""What the CPU offers the trainer: whether bfloat16 matrix products run natively (AMX tiles or AVX512_BF16).

On such CPUs oneDNN runs PyTorch's bf16 matmuls two to three times faster than fp32 ones; elsewhere bf16 is
emulated and slower than fp32, so the trainer uses autocast on the CPU only where this says yes."""

from __future__ import annotations

import functools
import os
from pathlib import Path

NATIVE_BF16_FLAGS = frozenset({"amx_bf16", "avx512_bf16"})
"""/proc/cpuinfo flags of an instruction set that multiplies bfloat16 matrices in hardware."""

OVERRIDE_ENV = "NBVH_CPU_BF16"
"""Set to 0 or 1 to override the detection (benchmarks side by side, tests of either path)."""


@functools.cache
def cpu_flags(cpuinfo: Path = Path("/proc/cpuinfo")) -> frozenset[str]:
    """The first processor's feature flags (empty where /proc/cpuinfo is not there: macOS, Windows)."""
    try:
        text = cpuinfo.read_text(errors="replace")
    except OSError:
        return frozenset()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip() == "flags":
            return frozenset(value.split())
    return frozenset()


def cpu_has_native_bfloat16() -> bool:
    """True where bf16 matrix products are native (see the module's docstring), or as ``NBVH_CPU_BF16`` says."""
    override = os.environ.get(OVERRIDE_ENV, "").strip()
    if override in ("0", "1"):
        return override == "1"
    return bool(cpu_flags() & NATIVE_BF16_FLAGS)
