"""Precision by CPU: bf16 only where the CPU has native bf16 (AMX / AVX512-BF16)."""
from __future__ import annotations

import pytest

from posematcher.ops import cpu


@pytest.mark.parametrize("flags, want", [({"avx2", "fma"}, "fp32"), ({"avx512f", "avx512_bf16"}, "bf16"),
                                         ({"amx_bf16", "amx_tile"}, "bf16"), (set(), "fp32")])
def test_auto_follows_the_cpu_flags(monkeypatch, flags, want):
    monkeypatch.setattr(cpu, "cpu_flags", lambda: frozenset(flags))
    assert cpu.resolve_precision("auto") == want
    assert cpu.resolve_precision("fp32") == "fp32" and cpu.resolve_precision("bf16") == "bf16"


def test_this_cpu_reads_its_flags():
    flags = cpu.cpu_flags()
    assert isinstance(flags, frozenset)
    assert cpu.has_native_bf16() == bool({"amx_bf16", "avx512_bf16"} & flags)


def test_bad_precision():
    with pytest.raises(ValueError, match="precision: expected one of"):
        cpu.resolve_precision("fp16")


def test_trainer_and_estimator_resolve_auto(monkeypatch):
    from posematcher.pose.estimator import EstimatorConfig
    from posematcher.train.config import TrainConfig

    monkeypatch.setattr(cpu, "cpu_flags", lambda: frozenset({"avx2"}))
    assert TrainConfig.preset("cpu_small").precision == "auto"
    assert EstimatorConfig(precision="auto").precision == "auto"


def test_cpu_model_name_is_the_cpuinfo_model_name():
    from pathlib import Path

    from posematcher.ops.cpu import cpu_model_name

    name = cpu_model_name()
    assert isinstance(name, str) and name
    p = Path("/proc/cpuinfo")
    if p.is_file():
        want = next((ln.split(":", 1)[1].strip() for ln in p.read_text().splitlines()
                     if ln.startswith("model name")), "unknown") or "unknown"
        assert name == want


@pytest.mark.parametrize("flags, want", [({"avx2", "fma"}, "AVX2"), ({"avx2", "avx512f"}, "AVX-512"),
                                         ({"avx512f", "amx_tile", "amx_bf16"}, "AMX"), ({"sse2"}, "baseline")])
def test_simd_level_follows_the_cpu_flags(monkeypatch, flags, want):
    monkeypatch.setattr(cpu, "cpu_flags", lambda: frozenset(flags))
    assert cpu.simd_level() == want
