"""The GPU probe answers what a job process would see, without loading torch into the asking process."""

import subprocess
import sys

import pytest


@pytest.mark.slow  # starts an interpreter that imports torch
def test_cuda_probe_agrees_with_torch_and_leaves_the_caller_light():
    code = (
        "import sys\n"
        "from nbvh.worker.jobs.devices import cuda_available\n"
        "answer = cuda_available()\n"
        "assert 'torch' not in sys.modules, 'the probe imported torch into the caller'\n"
        "import torch\n"
        "assert answer == torch.cuda.is_available(), (answer, torch.cuda.is_available())\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
