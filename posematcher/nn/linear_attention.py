"""Drop-in replacement of LoFTR's / kornia's ``LinearAttention`` module backed by the C++ kernel."""
from __future__ import annotations

import torch
from torch import nn

from ..ops._validate import check_backend
from ..ops.attention import EPS, linear_attention

__all__ = ["LinearAttention", "swap_linear_attention"]

_HALF = (torch.float16, torch.bfloat16)


def _as_bool_mask(mask: torch.Tensor | None) -> torch.Tensor | None:
    """kornia multiplies by the mask, so 0/1 float or int masks work there too: non-zero = valid."""
    if mask is None or not isinstance(mask, torch.Tensor) or mask.dtype == torch.bool:
        return mask
    return mask != 0


class LinearAttention(nn.Module):
    """Linear attention (Katharopoulos et al. 2020) with phi(x) = elu(x) + 1, as in LoFTR and
    ``kornia.feature.loftr.loftr_module.linear_attention.LinearAttention`` (same constructor, same ``forward``
    signature, same outputs to float rounding; kornia's ``values / S ... * S`` rescaling cancels exactly).

    CPU float32/float64 inputs run the C++ kernel (``posematcher::linear_attention``, differentiable in the
    queries, keys and values, ``torch.compile``-traceable); other devices use the torch reference; float16 and
    bfloat16 are evaluated in float32 and rounded back (as kornia does).

    Args:
        eps: added to the normaliser. Default: 1e-6.
        backend: ``"auto"`` (the kernel where it applies), ``"core"`` or ``"torch"`` (the reference), as
            :func:`posematcher.ops.linear_attention`.  Every path returns a contiguous tensor.

    Shapes:
        queries ``[N, L, H, D]``, keys ``[N, S, H, D]``, values ``[N, S, H, Dv]``, q_mask ``[N, L]``,
        kv_mask ``[N, S]`` (bool, True = valid; other dtypes: non-zero = valid) -> ``[N, L, H, Dv]``.
        Masked queries give zero rows; masked keys/values do not contribute.

    Example:
        >>> attn = LinearAttention()
        >>> q = k = v = torch.randn(2, 6, 8, 4)
        >>> attn(q, k, v).shape
        torch.Size([2, 6, 8, 4])
    """

    def __init__(self, eps: float = EPS, *, backend: str = "auto") -> None:
        super().__init__()
        check_backend(backend)
        self.eps = eps
        self.backend = backend

    def forward(self, queries: torch.Tensor, keys: torch.Tensor, values: torch.Tensor,
                q_mask: torch.Tensor | None = None, kv_mask: torch.Tensor | None = None) -> torch.Tensor:
        q_mask, kv_mask = _as_bool_mask(q_mask), _as_bool_mask(kv_mask)
        dtype = queries.dtype if isinstance(queries, torch.Tensor) else None
        if dtype in _HALF:
            out = linear_attention(queries.float(), keys.float(), values.float(), q_mask, kv_mask,
                                   backend=self.backend, eps=self.eps)
            return out.to(dtype)
        return linear_attention(queries, keys, values, q_mask, kv_mask, backend=self.backend, eps=self.eps)

    def extra_repr(self) -> str:
        return f"eps={self.eps}" + ("" if self.backend == "auto" else f", backend={self.backend!r}")


def swap_linear_attention(model: nn.Module) -> int:
    """Replaces, in place, every submodule of ``model`` that is kornia's / LoFTR's ``LinearAttention`` (a module
    of that class name with an ``eps`` attribute, not already ours) by :class:`LinearAttention` with the same
    ``eps``; returns the number replaced.  No weights move: linear attention has no parameters.

    Example:
        >>> from torch import nn
        >>> class LinearAttention(nn.Module):  # stands in for kornia's
        ...     eps = 1e-6
        >>> layer = nn.Module(); layer.attention = LinearAttention()
        >>> swap_linear_attention(layer), type(layer.attention).__module__
        (1, 'posematcher.nn.linear_attention')
    """
    n = 0
    for parent in list(model.modules()):
        for name, child in list(parent.named_children()):
            if (type(child).__name__ == "LinearAttention" and not isinstance(child, LinearAttention)
                    and hasattr(child, "eps")):
                setattr(parent, name, LinearAttention(eps=float(child.eps)))
                n += 1
    return n
