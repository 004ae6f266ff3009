"""LoFTR's FinePreprocess for image-to-object fine matching: fine windows merged with the coarse features."""
from __future__ import annotations

import torch
import torch.nn as nn

__all__ = ["FinePreprocess"]


class FinePreprocess(nn.Module):
    """Merges each match's coarse (transformer) features into its fine features, as LoFTR's
    ``cat_c_feat``: ``merge_feat([fine, down_proj(coarse)])`` with one ``down_proj: Linear(Cc, Cf)`` and
    one ``merge_feat: Linear(2 Cf, Cf)`` shared by both sides.  Identity when ``concat_coarse`` is False.

    Forward: ``win [K, WW, Cf]`` (image windows), ``obj [K, 1, Cf]`` (the matched points' fine features),
    ``coarse_i [K, Cc]``, ``coarse_o [K, Cc]`` -> ``(win [K, WW, Cf], obj [K, 1, Cf])``.

    Example:
        >>> pre = FinePreprocess(32, 16)
        >>> w, o = pre(torch.randn(3, 25, 16), torch.randn(3, 1, 16), torch.randn(3, 32), torch.randn(3, 32))
        >>> tuple(w.shape), tuple(o.shape)
        ((3, 25, 16), (3, 1, 16))
    """

    def __init__(self, d_coarse: int, d_fine: int, concat_coarse: bool = True) -> None:
        super().__init__()
        self.concat_coarse = concat_coarse
        if concat_coarse:
            self.down_proj = nn.Linear(d_coarse, d_fine, bias=True)
            self.merge_feat = nn.Linear(2 * d_fine, d_fine, bias=True)

    def forward(self, win: torch.Tensor, obj: torch.Tensor, coarse_i: torch.Tensor | None = None,
                coarse_o: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        if not self.concat_coarse:
            return win, obj
        c_i = self.down_proj(coarse_i)[:, None, :].expand(-1, win.shape[1], -1)
        c_o = self.down_proj(coarse_o)[:, None, :]
        win = self.merge_feat(torch.cat([win, c_i.to(win.dtype)], dim=-1))
        obj = self.merge_feat(torch.cat([obj, c_o.to(obj.dtype)], dim=-1))
        return win, obj
