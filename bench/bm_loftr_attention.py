"""Benchmark of kornia's LoFTR coarse transformer (``LocalFeatureTransformer``: 4 x (self, cross) encoder layers,
d_model 256, 8 heads) with kornia's own ``LinearAttention`` (reference) vs ``posematcher.nn.LinearAttention``
swapped in (kernel), inference (``torch.inference_mode``), batch 1, float32, random weights (same for both).

Token counts are the 1/8-resolution grids of LoFTR inputs: 480 x 640 -> 4800, 240 x 320 -> 1200,
160 x 240 -> 600, 120 x 160 -> 300 tokens per image.  The error column is the max abs difference of the two
transformed feature maps.  Quick mode: 300 tokens (120 x 160 images) only.  Needs kornia (``pip install kornia``);
without it the module returns no cases.
"""
from __future__ import annotations

import copy

import torch

from _harness import Case


def _have_kornia() -> bool:
    try:
        import kornia.feature.loftr.loftr_module.transformer  # noqa: F401
    except ImportError:
        return False
    return True


def _make(L: int):
    def make():
        from kornia.feature.loftr.loftr import default_cfg
        from kornia.feature.loftr.loftr_module.transformer import LocalFeatureTransformer

        from posematcher.nn import swap_linear_attention

        torch.manual_seed(0)
        ref = LocalFeatureTransformer(copy.deepcopy(default_cfg["coarse"])).eval()
        ours = copy.deepcopy(ref)
        assert swap_linear_attention(ours) == len(ref.layers)
        g = torch.Generator().manual_seed(1)
        f0, f1 = torch.randn(1, L, 256, generator=g), torch.randn(1, L, 256, generator=g)

        def run(model):
            def fn():
                with torch.inference_mode():
                    return model(f0, f1)
            return fn
        return run(ours), run(ref)
    return make


def cases(quick: bool) -> list[Case]:
    # Not in --quick: importing kornia in four subprocesses costs ~20 s of the 2-minute quick budget that the
    # kernels' own cases need (tests/nn checks the same swap for parity).
    if quick:
        return []
    if not _have_kornia():
        print("bm_loftr_attention: kornia is not installed (pip install kornia); no cases")
        return []
    sizes = [300, 1200, 4800]
    return [Case("loftr_coarse_transformer", f"L=S={L}", _make(L), tol=1e-4, extra={"L": L, "C": 256})
            for L in sizes]
