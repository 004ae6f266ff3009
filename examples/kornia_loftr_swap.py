"""Swap posematcher's C++ ``LinearAttention`` into kornia's LoFTR and check that nothing changes but the speed.

Builds ``kornia.feature.LoFTR(pretrained=None)`` (random weights: nothing is downloaded), runs it on two crops of
one procedural texture shifted by a known offset, then replaces every ``LoFTREncoderLayer``'s attention with
:class:`posematcher.nn.LinearAttention` and runs it again: the matches are the same and the coarse transformer
(``loftr_coarse``, where the attention runs) is timed both ways.

Run: ``PYTHONPATH=. python examples/kornia_loftr_swap.py [--height 240 --width 320 --threads 2]``
(needs ``pip install kornia``).
"""
from __future__ import annotations

import argparse
import copy
import time

import torch


def texture_pair(height: int, width: int, shift: tuple[int, int] = (12, 20), seed: int = 0):
    """Two ``[1, 1, height, width]`` crops of one smooth random texture, the second shifted by ``shift`` =
    (dy, dx) pixels: pixel (y, x) of image1 shows pixel (y + dy, x + dx) of image0's texture."""
    g = torch.Generator().manual_seed(seed)
    dy, dx = shift
    big = torch.rand(1, 1, (height + dy) // 4 + 2, (width + dx) // 4 + 2, generator=g)
    big = torch.nn.functional.interpolate(big, scale_factor=4, mode="bicubic", align_corners=False)
    big = big + 0.5 * torch.rand(big.shape, generator=g)  # fine detail
    big = (big - big.min()) / (big.max() - big.min())
    return big[..., :height, :width].contiguous(), big[..., dy:dy + height, dx:dx + width].contiguous()


def build_pair(seed: int = 0, thr: float = 0.0, border_rm: int = 0):
    """``(kornia_loftr, swapped_loftr, n_swapped)``: the same random weights, kornia's and our attention.

    ``thr``: the coarse match threshold (random weights give flat dual-softmax scores: kornia's 0.2 keeps none;
    0 keeps every mutual nearest neighbour); ``border_rm``: coarse border cells dropped (kornia: 2)."""
    import kornia.feature as KF
    from kornia.feature.loftr.loftr import default_cfg

    from posematcher.nn import swap_linear_attention

    cfg = copy.deepcopy(default_cfg)
    cfg["match_coarse"]["thr"] = thr
    cfg["match_coarse"]["border_rm"] = border_rm
    torch.manual_seed(seed)
    ref = KF.LoFTR(pretrained=None, config=cfg).eval()
    ours = copy.deepcopy(ref)
    n = swap_linear_attention(ours)
    return ref, ours, n


def _time(fn, repeats: int = 5) -> float:
    fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return sorted(ts)[len(ts) // 2] * 1e3


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)

    ref, ours, n = build_pair()
    img0, img1 = texture_pair(args.height, args.width)
    data = {"image0": img0, "image1": img1}
    with torch.inference_mode():
        out_ref, out_ours = ref(dict(data)), ours(dict(data))
    same = all(torch.equal(out_ref[k], out_ours[k]) if k == "batch_indexes" else
               out_ref[k].shape == out_ours[k].shape and torch.allclose(out_ref[k], out_ours[k], atol=1e-4)
               for k in ("keypoints0", "keypoints1", "confidence", "batch_indexes"))
    print(f"swapped {n} attention modules; {out_ref['keypoints0'].shape[0]} matches (kornia) vs "
          f"{out_ours['keypoints0'].shape[0]} (posematcher); identical: {same}")

    # The coarse transformer alone, on the 1/8-resolution features of the pair.
    with torch.inference_mode():
        c0, c1 = (ref.extract_features(im)["coarse"].flatten(2).transpose(1, 2).contiguous() for im in (img0, img1))
    with torch.inference_mode():
        t_ref = _time(lambda: ref.loftr_coarse(c0, c1), args.repeats)
        t_ours = _time(lambda: ours.loftr_coarse(c0, c1), args.repeats)
        t_full_ref = _time(lambda: ref(dict(data)), max(3, args.repeats // 2))
        t_full_ours = _time(lambda: ours(dict(data)), max(3, args.repeats // 2))
    print(f"{args.threads} thread(s), {c0.shape[1]} coarse tokens: coarse transformer {t_ref:.1f} ms (kornia) -> "
          f"{t_ours:.1f} ms (posematcher), {t_ref / t_ours:.2f}x; whole LoFTR {t_full_ref:.0f} ms -> "
          f"{t_full_ours:.0f} ms")


if __name__ == "__main__":
    main()
