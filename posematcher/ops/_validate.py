"""Argument checks shared by the ops' Python wrappers.

Errors name the argument and the expected shape/dtype: ``TypeError`` for a wrong type or dtype,
``ValueError`` for a wrong shape or value.
"""
from __future__ import annotations

from typing import Sequence

import torch

__all__ = ["check_tensor", "check_mask", "check_backend", "use_core", "BACKENDS", "is_non_finite_error"]

# The message of every op's check of floating inputs (csrc/common.h expect_finite, topk_prune's score check).
_NON_FINITE = ("contains NaN",)


def is_non_finite_error(exc: BaseException) -> bool:
    """Whether ``exc`` is an op's ValueError for NaN / Inf inputs (``"<arg>: contains NaN or Inf"``), which a
    trainer treats as a non-finite step rather than a bug."""
    return isinstance(exc, ValueError) and any(m in str(exc) for m in _NON_FINITE)

BACKENDS = ("auto", "core", "torch")
_FLOATS = (torch.float32, torch.float64)


def check_tensor(x: object, name: str, shape: str, ndim: int, floating: bool = True) -> torch.Tensor:
    """Checks that ``x`` is a tensor with ``ndim`` dims (and a float dtype); ``shape`` is the doc string."""
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor of shape {shape}, got {type(x).__name__}")
    if x.dim() != ndim:
        raise ValueError(f"{name}: expected shape {shape} ({ndim} dims), got {list(x.shape)}")
    if floating and not x.is_floating_point():
        raise TypeError(f"{name}: expected a floating-point tensor of shape {shape}, got dtype {x.dtype}")
    return x


def check_mask(mask: object, name: str, shape: Sequence[int], shape_doc: str) -> torch.Tensor | None:
    """Checks an optional boolean mask of exactly ``shape``."""
    if mask is None:
        return None
    if not isinstance(mask, torch.Tensor):
        raise TypeError(f"{name}: expected a bool torch.Tensor of shape {shape_doc}, got {type(mask).__name__}")
    if mask.dtype != torch.bool:
        raise TypeError(f"{name}: expected dtype torch.bool (True = valid) of shape {shape_doc}, got {mask.dtype}")
    if tuple(mask.shape) != tuple(shape):
        raise ValueError(f"{name}: expected shape {shape_doc} = {list(shape)}, got {list(mask.shape)}")
    return mask


def check_backend(backend: str) -> str:
    if backend not in BACKENDS:
        raise ValueError(f"backend: expected one of {BACKENDS}, got {backend!r}")
    return backend


def use_core(backend: str, *tensors: torch.Tensor | None) -> bool:
    """Whether to run the C++ kernel: 'core' forces it (errors if impossible), 'torch' never, 'auto' when
    the extension is built and every tensor is a CPU float32/float64 tensor of one dtype."""
    from ._core import HAS_CORE, require_core

    check_backend(backend)
    if backend == "torch":
        return False
    ts = [t for t in tensors if t is not None and t.is_floating_point()]
    ok = HAS_CORE and all(t.device.type == "cpu" for t in tensors if t is not None) and all(
        t.dtype in _FLOATS for t in ts) and len({t.dtype for t in ts}) <= 1
    if backend == "core" and not ok:
        require_core()
        raise TypeError("backend='core' needs CPU float32 or float64 tensors of one dtype, got "
                        + ", ".join(f"{t.device}/{t.dtype}" for t in tensors if t is not None))
    return ok
