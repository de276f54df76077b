"""Which CPUs train the MLPs under bfloat16 autocast, and the override benchmarks use."""

import torch

from nbvh.worker.engine.config import TrainConfig
from nbvh.worker.engine.cpu_features import cpu_flags, cpu_has_native_bfloat16
from nbvh.worker.engine.trainer import uses_mixed_precision

SAPPHIRE_RAPIDS = "processor\t: 0\nvendor_id\t: GenuineIntel\nflags\t\t: fpu sse2 avx2 fma avx512f amx_bf16 amx_tile\n"
SKYLAKE = "processor\t: 0\nflags\t\t: fpu sse2 avx2 fma avx512f\n"


def test_flags_come_from_the_first_processor(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text(SAPPHIRE_RAPIDS + "\nprocessor\t: 1\nflags\t\t: fpu\n")
    assert {"amx_bf16", "avx512f"} <= cpu_flags(info)
    assert "amx_bf16" not in cpu_flags(tmp_path / "missing")  # no /proc: no flags, never an error


def test_native_bf16_needs_amx_or_avx512_bf16(tmp_path, monkeypatch):
    monkeypatch.delenv("NBVH_CPU_BF16", raising=False)
    for text, native in ((SAPPHIRE_RAPIDS, True), (SKYLAKE, False)):
        info = tmp_path / f"cpuinfo{native}"
        info.write_text(text)
        monkeypatch.setattr("nbvh.worker.engine.cpu_features.cpu_flags", lambda path=info: cpu_flags(path))
        assert cpu_has_native_bfloat16() is native


def test_override_and_the_config_decide_autocast(monkeypatch):
    cpu, on, off = torch.device("cpu"), TrainConfig(), TrainConfig(mixed_precision=False)
    monkeypatch.setenv("NBVH_CPU_BF16", "1")
    assert uses_mixed_precision(cpu, on) and not uses_mixed_precision(cpu, off)
    monkeypatch.setenv("NBVH_CPU_BF16", "0")
    assert not uses_mixed_precision(cpu, on)
    assert uses_mixed_precision(torch.device("cuda"), on)  # CUDA: always native
