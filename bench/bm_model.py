"""Full PoseMatcher inference: ``forward`` (backbone, IO-Layers with pruning 16k -> 8k -> 4k, coarse matching)
then ``refine`` (3D refinement of the top-512 matches from an initial pose), on one query crop against a
precomputed 16384-point template.  kernel = ``build_model(use_kernels=True)``, reference =
``use_kernels=False`` (same weights); the outputs compared are the kept indices, pruning scores, matches and
the refinement.  Random weights, so the coarse threshold is set to 0 (every mutual nearest neighbour is a
match) to give the refiner its full 512 matches as a trained model would.

Quick: cpu_small at 256x256.  Full: cpu_small and paper at 256x256 and 512x512, and cpu_small at 256x256 with the
template's object cache (``PoseMatcher.encode_object``, built once outside the timing, as a deployed estimator
does; the ``_cached`` case).
"""
from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from _harness import Case  # noqa: E402

M_TEMPLATE = 16384


def _make(preset: str, size: int, cached: bool = False):
    def make():
        import torch

        from posematcher.model import PoseMatcherConfig, build_model

        cfg = PoseMatcherConfig.preset(preset)
        cfg = dataclasses.replace(cfg, coarse=dataclasses.replace(cfg.coarse, threshold=0.0))
        torch.manual_seed(0)
        kernel = build_model(cfg, use_kernels=True).eval()
        reference = build_model(cfg, use_kernels=False).eval()
        reference.load_state_dict(kernel.state_dict())
        g = torch.Generator().manual_seed(1)
        cc, cf = cfg.backbone.coarse_dim, cfg.backbone.fine_dim
        data = {
            "image": torch.rand(1, 3, size, size, generator=g),
            "obj_feat_c": torch.randn(1, M_TEMPLATE, cc, generator=g),
            "obj_feat_f": torch.randn(1, M_TEMPLATE, cf, generator=g),
            "obj_pts3d": (torch.rand(1, M_TEMPLATE, 3, generator=g) - 0.5) * 100,
        }
        f = 1.2 * size
        K = torch.tensor([[[f, 0.0, (size - 1) / 2], [0.0, f, (size - 1) / 2], [0.0, 0.0, 1.0]]])
        R0, t0 = torch.eye(3)[None], torch.tensor([[0.0, 0.0, 200.0]])

        def run(model):
            inp = data
            if cached:
                with torch.no_grad():
                    inp = {**data, "obj_cache": model.encode_object(data)}

            def fn():
                with torch.no_grad():
                    pred = model(inp)
                    ref = model.refine(pred, K, R0, t0)
                return (pred["kept_idx"].double(), pred["obj_score"], pred["match_idx_i"].double(),
                        pred["match_idx_o"].double(), pred["match_conf"], ref["dT"], ref["dz"])
            return fn

        return run(kernel), run(reference)
    return make


def cases(quick: bool) -> list[Case]:
    grid = [("cpu_small", 256)] if quick else [("cpu_small", 256), ("cpu_small", 512), ("paper", 256),
                                                ("paper", 512)]
    cases = [Case(op="model", name=f"{p}_{s}x{s}_m16k", make=_make(p, s), tol=1e-4, repeats=5,
                  extra={"preset": p, "size": s, "points": M_TEMPLATE}) for p, s in grid]
    if not quick:
        cases.append(Case(op="model", name="cpu_small_256x256_m16k_cached", make=_make("cpu_small", 256, True),
                          tol=1e-4, repeats=5, extra={"preset": "cpu_small", "size": 256, "points": M_TEMPLATE}))
    return cases
