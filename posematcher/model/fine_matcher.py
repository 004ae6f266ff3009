"""2D fine refinement of coarse matches on the 1/2 feature map (LoFTR's FinePreprocess + FineMatching)."""
from __future__ import annotations

import math

import torch
import torch.nn as nn

from ._utils import sample_windows, spatial_expectation
from .fine_preprocess import FinePreprocess
from .onepose_layer import OnePoseLayer

__all__ = ["FineMatcher"]


class FineMatcher(nn.Module):
    """Refines each match's image position inside a ``window x window`` window of the fine map.

    For match k (image cell centre ``centers[k]``, object point with fine feature ``obj_feat_f[k]``): the window
    of fine-map samples one fine pixel apart centred at ``centers[k]`` (bilinear; LoFTR's unfold centred at the
    cell) and the point's feature are merged with the coarse features (:class:`FinePreprocess`), go through one
    shared-weight self + cross layer (:class:`OnePoseLayer`; OnePose++'s fine transformer: the object side is a
    single token), then ``heatmap = softmax(<obj, win> / sqrt(Cf))`` gives the expectation (x, y) in [-1, 1] and
    the std (LoFTR).  ``kpts = centers + (x, y) * radius_px`` with ``radius_px = (window // 2) * stride_f``.

    Args:
        d_coarse, d_fine: Cc, Cf.  window: odd window size.  nhead: heads.  concat_coarse: LoFTR's
        ``cat_c_feat``.  backend: ops backend.

    Forward: ``feat_f [B, Cf, Hf, Wf]``, ``image_size (H, W)``, ``batch [K]`` int64, ``centers [K, 2]`` pixels,
    ``obj_feat_f [K, Cf]``, ``coarse_i [K, Cc]``, ``coarse_o [K, Cc]`` -> dict ``expec [K, 3]`` (x, y, std),
    ``kpts [K, 2]`` pixels, ``radius_px`` float.

    Example:
        >>> fm = FineMatcher(32, 16, nhead=2)
        >>> out = fm(torch.randn(1, 16, 32, 32), (64, 64), torch.zeros(3, dtype=torch.long),
        ...          torch.full((3, 2), 31.5), torch.randn(3, 16), torch.randn(3, 32), torch.randn(3, 32))
        >>> tuple(out["expec"].shape), tuple(out["kpts"].shape), out["radius_px"]
        ((3, 3), (3, 2), 4.0)
    """

    def __init__(self, d_coarse: int, d_fine: int, window: int = 5, nhead: int = 8, concat_coarse: bool = True,
                 backend: str = "auto") -> None:
        super().__init__()
        self.window = window
        self.preprocess = FinePreprocess(d_coarse, d_fine, concat_coarse)
        self.layer = OnePoseLayer(d_fine, nhead, backend)

    def forward(self, feat_f: torch.Tensor, image_size: tuple[int, int], batch: torch.Tensor, centers: torch.Tensor,
                obj_feat_f: torch.Tensor, coarse_i: torch.Tensor | None = None,
                coarse_o: torch.Tensor | None = None) -> dict:
        B, Cf, Hf, Wf = feat_f.shape
        W, K = self.window, centers.shape[0]
        step = image_size[0] / Hf
        radius_px = float((W // 2) * step)
        win = feat_f.new_zeros(K, W * W, Cf)
        for b in torch.unique(batch).tolist():
            sel = (batch == b).nonzero(as_tuple=True)[0]
            win[sel] = sample_windows(feat_f[b:b + 1], centers[sel][None], W, step, image_size)[0].to(win.dtype)
        if K == 0:
            expec = centers.new_zeros(0, 3) + feat_f.sum() * 0  # keeps the graph connected
            return {"expec": expec, "kpts": centers.clone(), "radius_px": radius_px}
        win, obj = self.preprocess(win, obj_feat_f[:, None, :].to(win.dtype), coarse_i, coarse_o)
        win, obj = self.layer(win, obj)
        with torch.autocast(feat_f.device.type, enabled=False):
            sim = torch.einsum("kc,kwc->kw", obj[:, 0].float(), win.float()) / math.sqrt(Cf)
            expec = spatial_expectation(sim, W)
        return {"expec": expec, "kpts": centers + expec[:, :2] * radius_px, "radius_px": radius_px}
