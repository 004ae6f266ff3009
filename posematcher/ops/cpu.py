"""What this CPU computes natively, for choosing a precision (one home for the trainer and the estimator).

bf16 autocast pays only where the CPU has bf16 matrix instructions (Intel AMX ``amx_bf16`` or ``avx512_bf16``):
on an AVX2-only CPU, oneDNN emulates them and a bf16 training step is an order of magnitude slower than fp32
(measurements in ``docs/training.md``).  ``"auto"`` resolves to ``"bf16"`` only where they exist.

Example:
    >>> resolve_precision("fp32")
    'fp32'
    >>> resolve_precision("auto") in ("fp32", "bf16")
    True
"""
from __future__ import annotations

import functools
from pathlib import Path

__all__ = ["PRECISIONS", "ISA_LEVELS", "cpu_flags", "isa_levels", "cpu_model_name", "has_native_bf16", "resolve_precision", "simd_level"]

PRECISIONS = ("auto", "fp32", "bf16")
# The x86-64 levels the kernels are built for (a wheel carries one module each), best first, and the CPU flags
# (``/proc/cpuinfo`` names; the kernel lists AVX ones only where the OS saves their state) each needs.
ISA_LEVELS = ("avx512", "avx2", "baseline")
_V3 = frozenset({"avx", "avx2", "bmi1", "bmi2", "f16c", "fma", "abm", "movbe", "xsave"})
_ISA_FLAGS = {"avx512": _V3 | {"avx512f", "avx512bw", "avx512cd", "avx512dq", "avx512vl"}, "avx2": _V3,
              "baseline": frozenset()}
_BF16_FLAGS = ("amx_bf16", "avx512_bf16")


@functools.lru_cache(maxsize=None)
def cpu_flags() -> frozenset[str]:
    """The ``flags`` of ``/proc/cpuinfo``'s first processor (empty where there is no such file)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return frozenset()
    for line in text.splitlines():
        if line.startswith("flags"):
            return frozenset(line.split(":", 1)[1].split())
    return frozenset()


@functools.lru_cache(maxsize=None)
def cpu_model_name() -> str:
    """The CPU's model name as ``lscpu`` prints it (``/proc/cpuinfo``'s ``model name``; "unknown" without it),
    for naming the machine that a benchmark or evaluation ran on."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return "unknown"
    for line in text.splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip() or "unknown"
    return "unknown"


def isa_levels(flags: frozenset[str] | None = None) -> tuple[str, ...]:
    """The :data:`ISA_LEVELS` this CPU runs (``flags``: a ``/proc/cpuinfo`` flag set, default this CPU's), best
    first; ``("baseline",)`` where the flags are unknown.

    Example:
        >>> isa_levels(frozenset({"avx", "avx2", "bmi1", "bmi2", "f16c", "fma", "abm", "movbe", "xsave"}))
        ('avx2', 'baseline')
    """
    f = cpu_flags() if flags is None else frozenset(flags)
    return tuple(lv for lv in ISA_LEVELS if _ISA_FLAGS[lv] <= f)


def simd_level() -> str:
    """The widest vector extension of this CPU: ``"AMX"``, ``"AVX-512"``, ``"AVX2"`` or ``"baseline"``."""
    f = cpu_flags()
    return ("AMX" if "amx_tile" in f or "amx_bf16" in f else "AVX-512" if "avx512f" in f else
            "AVX2" if "avx2" in f else "baseline")


def has_native_bf16() -> bool:
    """Whether the CPU has bf16 matrix instructions (AMX-BF16 or AVX512-BF16)."""
    return any(f in cpu_flags() for f in _BF16_FLAGS)


def resolve_precision(precision: str, name: str = "precision") -> str:
    """``"fp32"`` / ``"bf16"`` as given; ``"auto"`` -> ``"bf16"`` on a CPU with native bf16, else ``"fp32"``."""
    if precision not in PRECISIONS:
        raise ValueError(f"{name}: expected one of {PRECISIONS}, got {precision!r}")
    if precision == "auto":
        return "bf16" if has_native_bf16() else "fp32"
    return precision
