"""What hardware a job process on this machine would get, asked without loading the engine into the asker."""

from __future__ import annotations

import functools
import subprocess
import sys

_PROBE = "import sys, torch; sys.exit(0 if torch.cuda.is_available() else 1)"


@functools.lru_cache(maxsize=1)
def cuda_available() -> bool:
    """Whether a job process started from here would see a CUDA device. Asked once, in a child interpreter with
    this process's environment (CUDA_VISIBLE_DEVICES included): the server never imports torch itself, which
    would cost it seconds and a few hundred MB for a yes or no."""
    try:
        return subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, timeout=120).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False
