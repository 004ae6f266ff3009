"""Comparison tolerances that follow the dtype and the magnitude of the compared values, so that a test holds on
every CPU (different SIMD widths and FMA contraction change the rounding, never more than a few ulps of the
largest value of a reduction)."""
from __future__ import annotations

import torch

# Relative tolerance by dtype: ~100 ulps of the type (float32 eps 1.2e-7, float64 2.2e-16, bf16 7.8e-3).
RTOL = {torch.float16: 1e-2, torch.bfloat16: 2e-2, torch.float32: 1e-5, torch.float64: 1e-12}


def tolerances(expected: torch.Tensor, rtol: float | None = None) -> dict:
    """``rtol`` of the dtype and ``atol = rtol * max(1, max |expected|)``: an element near zero of a tensor whose
    other elements are large (a translation (0.1, -2, 590) mm) is held to the rounding of the large ones, which
    produced it, not to its own magnitude."""
    rtol = RTOL[expected.dtype] if rtol is None else rtol
    scale = float(expected.detach().abs().max()) if expected.numel() else 0.0
    return dict(rtol=rtol, atol=rtol * max(1.0, scale))


def assert_close_scaled(actual: torch.Tensor, expected: torch.Tensor, *, rtol: float | None = None,
                        msg: str | None = None) -> None:
    """torch.testing.assert_close with :func:`tolerances` for floating tensors; other dtypes compare exactly."""
    kw = tolerances(expected, rtol) if expected.is_floating_point() else dict(rtol=0, atol=0)
    torch.testing.assert_close(actual, expected, **kw, msg=msg)
