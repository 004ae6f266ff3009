"""examples/kornia_loftr_swap.py's swap on small images: kornia's LoFTR gives the same matches with our attention."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
import torch

pytest.importorskip("kornia", reason="kornia not installed (optional test dependency)")

from posematcher.nn import LinearAttention  # noqa: E402

_EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "kornia_loftr_swap.py"


def _example():
    spec = importlib.util.spec_from_file_location("kornia_loftr_swap", _EXAMPLE)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


class TestKorniaLoFTRSwap:
    def test_same_matches(self):
        ex = _example()
        ref, ours, n = ex.build_pair(seed=0)
        assert n == 10  # 8 coarse + 2 fine encoder layers
        assert not any(type(m).__name__ == "LinearAttention" and not isinstance(m, LinearAttention)
                       for m in ours.modules())
        img0, img1 = ex.texture_pair(64, 96, shift=(8, 16))
        with torch.inference_mode():
            a = ref({"image0": img0, "image1": img1})
            b = ours({"image0": img0, "image1": img1})
        assert a["keypoints0"].shape[0] > 0
        assert torch.equal(a["batch_indexes"], b["batch_indexes"])
        for key in ("keypoints0", "keypoints1", "confidence"):
            torch.testing.assert_close(b[key], a[key], atol=1e-4, rtol=1e-5)

    def test_texture_pair_shift(self):
        img0, img1 = _example().texture_pair(32, 40, shift=(4, 6))
        assert img0.shape == img1.shape == (1, 1, 32, 40)
        assert torch.equal(img1[..., :-4, :-6], img0[..., 4:, 6:])
