"""PoseMatcher: one-shot object-image matching with IO-Layers, pruning and 3D refinement (Castro & Kim 2023)."""
from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
import torch.nn as nn

from .. import ops
from ..ops._validate import check_tensor
from ..grid import cell_centres
from ._utils import backend_of, run_fp32, sample_points
from .backbone import ResNetFPN
from .xfeat_backbone import XFeatBackbone
from .coarse_matcher import CoarseMatcher
from .config import PoseMatcherConfig
from .fine_matcher import FineMatcher
from .io_layer import IOLayer
from .onepose_layer import OnePoseLayer
from .pose_refinement import apply_refinement
from .position_encoding_2d import PositionEncodingSine2D
from .position_encoding_3d import PositionEncoding3D
from .refiner3d import Refiner3D

__all__ = ["PoseMatcher"]

_TEMPLATE_KEYS = ("template_images", "template_kpts", "template_pts3d", "template_mask")
_OBJ_KEYS = ("obj_feat_c", "obj_feat_f", "obj_pts3d", "obj_mask")
_GT_BONUS = 10.0  # added to the pruning score of GT-matched points (scores are column sums of P, in [0, 1])


def _tensor(data: Mapping, key: str, shape: str, ndim: int, dtype: str = "float") -> torch.Tensor:
    """``data[key]`` checked by :func:`posematcher.ops._validate.check_tensor`, plus bool/int64 dtypes."""
    x = check_tensor(data[key], key, shape, ndim, floating=dtype == "float")
    if dtype == "bool" and x.dtype != torch.bool:
        raise TypeError(f"{key}: expected a bool tensor (True = valid) of shape {shape}, got dtype {x.dtype}")
    if dtype == "long" and x.dtype != torch.int64:
        raise TypeError(f"{key}: expected an int64 tensor of shape {shape}, got dtype {x.dtype}")
    return x


def _expect(key: str, x: torch.Tensor, want: tuple, shape: str) -> None:
    """``want``: expected sizes, None = any."""
    if any(w is not None and s != w for s, w in zip(x.shape, want)):
        spelled = "[" + ", ".join("*" if w is None else str(w) for w in want) + "]"
        raise ValueError(f"{key}: expected shape {shape} = {spelled}, got {list(x.shape)}")


class PoseMatcher(nn.Module):
    """The PoseMatcher network (build it with :func:`posematcher.model.build_model`).

    Pipeline: the backbone (:class:`ResNetFPN`, or :class:`XFeatBackbone` for ``backbone.kind="xfeat"``) on the query crop (and on the template crops, whose coarse and fine features
    are bilinearly sampled at the template keypoints) -> 2D sine encoding of the image tokens, 3D MLP encoding
    of the object points -> ``n_layers`` :class:`IOLayer` (or :class:`OnePoseLayer`), pruning the object points
    after each but the last (score = confidence summed over the image, :func:`posematcher.ops.topk_prune`)
    -> :class:`CoarseMatcher` -> optional :class:`FineMatcher` (2D) -> optional :class:`Refiner3D` when the
    batch carries an initial pose (training); at inference the estimator runs PnP on the matches and calls
    :meth:`refine`.

    ``forward(data, dense=None, layers=None)`` never mutates ``data``.  ``layers = k`` (eval mode, ``1 <= k <
    L``) stops after the first ``k`` IO-Layers and returns only ``image_size``, ``hw_c``, ``backbone_feats``,
    ``prune_idx`` (the prunings before layer ``k``), ``kept_idx`` / ``kept_mask [B, M_k]`` (the points layer ``k``
    ran on) and ``obj_score [B, M_k]``: layer ``k``'s pruning score (0 on masked points), e.g. to rank views.  In eval mode the query-independent object side (3D
    encoding, the first IO-Layer's object projections, self-attention and static update terms,
    :meth:`encode_object`) is taken from ``data["obj_cache"]`` or computed in the call the same way, and the first
    layer runs as :meth:`IOLayer.forward_prepared` (the training-mode fused layer to float rounding).  ``dense`` (default: ``self.training``) materialises
    the differentiable confidence matrix and uses the dense P's column sums for pruning; otherwise the
    streaming kernel gives matches and pruning scores.

    Input keys (docs/batch_format.md; ``B`` batch, ``H, W`` the query crop, divisible by 8):

    * ``image``: float ``[B, 3, H, W]`` RGB in [0, 1] (or ``[B, 1, H, W]`` for a grayscale backbone).
    * either ``template_images [B, T, 3, Ht, Wt]``, ``template_kpts [B, T, Mt, 2]`` (pixels),
      ``template_pts3d [B, T, Mt, 3]`` (mm), optional ``template_mask [B, T, Mt]`` bool (then ``M = T * Mt``),
    * or precomputed ``obj_feat_c [B, M, Cc]``, ``obj_feat_f [B, M, Cf]`` (needed by the fine matcher and the
      refiner), ``obj_pts3d [B, M, 3]``, optional ``obj_mask [B, M]`` bool, and optionally ``obj_cache``: their
      :meth:`encode_object` (eval mode; skips the object side's query-independent work, same outputs).
    * ``image_feats`` (optional, eval mode, with precomputed ``obj_*``): ``(feat_c [B, Cc, H/8, W/8], feat_f
      [B, Cf, H/2, W/2])``, the backbone's output for this ``image`` from an earlier forward (its
      ``backbone_feats``): the backbone is skipped, same outputs (e.g. a second pass over other object points).
    * training options: ``gt_match`` int64 ``[B, Nc]`` (``transformer.prune_keep_gt``, the fine matcher's
      ground-truth padding and ``refiner.pad_gt``), ``gt_visible [B, M]`` (refiner padding);
      ``K [B, 3, 3]``, ``R_init [B, 3, 3]``, ``t_init [B, 3]``: run the 3D refinement in ``forward`` (ignored
      when the refiner is disabled).

    Output keys (``Nc = H/8 * W/8``; ``M_L`` points left after pruning; ``Km`` matches; indices into the ``M``
    object points of the input are "original" indices):

    * ``image_size`` ``(H, W)``, ``hw_c`` ``(H/8, W/8)``; ``backbone_feats``: ``(feat_c, feat_f)`` of the query
      (the backbone's output, for ``image_feats`` of a later forward on the same image).
    * ``feat_f`` ``[B, Cf, H/2, W/2]``: the query fine map.  ``obj_feat_f [B, M, Cf]`` (or None),
      ``obj_pts3d [B, M, 3]``, ``obj_mask [B, M]``: the object points as used (for :meth:`refine`).
    * ``feat_c_i [B, Nc, Cc]``, ``feat_c_o [B, M_L, Cc]``: the last layer's image / object features.
    * ``prune_idx``: list (one per pruning) of int64 ``[B, M_l]`` original indices kept after it;
      ``kept_idx [B, M_L]`` (original indices, ascending) and ``kept_mask [B, M_L]`` of the matched set.
    * ``conf_matrix [B, Nc, M_L]`` (dense only): the dual-softmax confidences, with gradient.
    * ``layer_conf`` (training with dense only): one dict per pruning, ``conf_matrix [B, Nc, M_l]`` (with
      gradient; its column sums are the pruning score), ``kept_idx`` / ``kept_mask [B, M_l]`` of the points it
      scores (original indices) -- for a loss on the pruning score.
    * ``obj_score [B, M_L]``: confidence summed over the image at the last layer.
    * ``match_batch``, ``match_idx_i`` (coarse cell, row-major), ``match_idx_o`` (original index),
      ``match_idx_kept`` (index into ``kept_idx``): int64 ``[Km]``; ``match_conf [Km]``; ``match_kpts2d_c
      [Km, 2]`` (cell centres, pixels), ``match_kpts2d [Km, 2]`` (fine-refined when the fine matcher runs),
      ``match_pts3d [Km, 3]`` (mm): the 2D-3D correspondences for PnP.
    * fine matcher: ``fine_batch``, ``fine_idx_i``, ``fine_idx_o`` (original) ``[Kf]``, ``fine_center [Kf, 2]``,
      ``fine_expec [Kf, 3]`` (x, y in [-1, 1], std), ``fine_radius_px``; in training the set is the
      predicted matches followed by the ground-truth matches of kept points that were not predicted.
    * 3D refinement (when run): ``ref_idx_o [B, R]`` (original), ``ref_mask [B, R]``, ``ref_center``,
      ``ref_valid``, ``ref_expec``, ``ref_kpts``, ``ref_radius_px``, ``ref_map``, ``dT [B, 2]``, ``dz [B]``,
      ``zoom_logits [B, K]``, ``R_refined [B, 3, 3]``, ``t_refined [B, 3]`` (see :class:`Refiner3D`).

    Example:
        >>> from posematcher.model import build_model
        >>> model = build_model("cpu_small").eval()
        >>> data = {"image": torch.rand(1, 3, 64, 64), "obj_feat_c": torch.randn(1, 100, 96),
        ...         "obj_feat_f": torch.randn(1, 100, 32), "obj_pts3d": torch.randn(1, 100, 3) * 50}
        >>> with torch.no_grad():
        ...     out = model(data)
        >>> out["kept_idx"].shape, out["match_pts3d"].shape[1]
        (torch.Size([1, 25]), 3)
    """

    def __init__(self, config: PoseMatcherConfig | None = None, use_kernels: bool = True) -> None:
        super().__init__()
        cfg = PoseMatcherConfig() if config is None else config
        if not isinstance(cfg, PoseMatcherConfig):
            raise TypeError(f"config: expected a PoseMatcherConfig, got {type(cfg).__name__}")
        self.config = cfg
        backend = backend_of(use_kernels)
        b, tr = cfg.backbone, cfg.transformer
        cc, cf = b.coarse_dim, b.fine_dim
        if b.kind == "xfeat":
            self.backbone: nn.Module = XFeatBackbone(cc, cf, frozen=b.frozen)
        else:
            self.backbone = ResNetFPN(b.initial_dim, b.block_dims, b.grayscale)
        self.pe2d = PositionEncodingSine2D(cc)
        self.pe3d = PositionEncoding3D(cc, tr.pe3d_hidden)
        layer_cls = IOLayer if tr.layer_type == "io" else OnePoseLayer
        self.layers = nn.ModuleList(layer_cls(cc, tr.nhead, backend) for _ in range(tr.n_layers))
        c = cfg.coarse
        self.coarse_matcher = CoarseMatcher(c.temperature, c.threshold, c.scale, backend)
        f = cfg.fine
        self.fine_matcher = FineMatcher(cc, cf, f.window, f.nhead, f.concat_coarse, backend) if f.enabled else None
        r = cfg.refiner
        self.refiner = Refiner3D(cf, r.window, r.nhead, r.cnn_channels, r.hidden, r.zoom_bins, r.zoom_range,
                                 backend) if r.enabled else None
        for mod in [self.layers, self.fine_matcher, self.refiner.layer if self.refiner is not None else None]:
            if mod is None:
                continue
            for p in mod.parameters():
                if p.dim() > 1:
                    nn.init.xavier_uniform_(p)  # LoFTR's transformer initialisation
        self._use_kernels = bool(use_kernels)
        # inference settings recorded with the weights (crop size, template points, rotations, ...: the keys of
        # posematcher.pose.weights.INFERENCE_KEYS); saved and loaded with them, read by the pose estimator
        self.inference: dict[str, Any] = {}

    # ---- kernel switch -------------------------------------------------------------------------------------
    @property
    def use_kernels(self) -> bool:
        """True: ops run with ``backend="auto"`` (C++ kernels when built); False: ``backend="torch"``."""
        return self._use_kernels

    @use_kernels.setter
    def use_kernels(self, flag: bool) -> None:
        self._use_kernels = bool(flag)
        for m in self.modules():
            if m is not self and hasattr(m, "backend"):
                m.backend = backend_of(flag)

    @property
    def backend(self) -> str:
        return backend_of(self._use_kernels)

    # ---- weights -------------------------------------------------------------------------------------------
    def save_weights(self, path: str | Path) -> None:
        """Writes the state dict to a safetensors file, with the config JSON (and :attr:`inference`, the
        inference settings, when set) in its metadata."""
        import json

        from safetensors.torch import save_file

        sd = {k: v.detach().contiguous().cpu() for k, v in self.state_dict().items()}
        meta = {"config": self.config.to_json(indent=None)}
        if self.inference:
            meta["inference"] = json.dumps(self.inference, sort_keys=True)
        save_file(sd, str(path), metadata=meta)

    def load_weights(self, path: str | Path) -> None:
        """Loads a safetensors state dict (strict); a config in its metadata must equal this model's (up to
        :meth:`PoseMatcherConfig.weights_layout`: whether the backbone is frozen or pretrained may differ)."""
        from safetensors import safe_open
        from safetensors.torch import load_file

        p = Path(path)
        if not p.is_file():
            raise ValueError(f"weights: no such file {str(p)!r}")
        with safe_open(str(p), framework="pt") as fh:
            meta = fh.metadata() or {}
        if "config" in meta:
            saved = PoseMatcherConfig.from_json(meta["config"])
            if saved.weights_layout() != self.config.weights_layout():
                raise ValueError(f"weights: {str(p)!r} was saved for config {saved.name!r} {saved.to_dict()}, "
                                 f"which differs from this model's {self.config.name!r} {self.config.to_dict()}")
        missing, unexpected = self.load_state_dict(load_file(str(p)), strict=False)
        if missing or unexpected:
            raise ValueError(f"weights: {str(p)!r} does not fit this model: missing {missing[:5]}, unexpected "
                             f"{unexpected[:5]}")
        import json

        self.inference = json.loads(meta["inference"]) if "inference" in meta else {}

    # ---- template features ---------------------------------------------------------------------------------
    def extract_template_features(self, images: torch.Tensor, kpts: torch.Tensor) -> dict:
        """Backbone features of template crops sampled at their keypoints (what a precomputed Template stores).

        Args:
            images: float ``[N, 3, Ht, Wt]`` RGB in [0, 1] (Ht, Wt divisible by 8).
            kpts: float ``[N, P, 2]`` (u, v) pixels in the template crops.

        Returns:
            ``{"feat_c": [N, P, Cc], "feat_f": [N, P, Cf]}``: bilinear samples of the coarse (1/8) and fine
            (1/2) maps, zeros outside the crop.  Run it under ``torch.inference_mode()`` when building templates.
        """
        d = {"images": images, "kpts": kpts}
        images = _tensor(d, "images", "[N, 3, Ht, Wt]", 4)
        self._check_image("images", images, "[N, 3, Ht, Wt]")
        kpts = _tensor(d, "kpts", "[N, P, 2]", 3)
        _expect("kpts", kpts, (images.shape[0], None, 2), "[N, P, 2]")
        fc, ff = self.backbone(images)
        return self._sample(fc, ff, kpts, tuple(images.shape[-2:]))

    def _sample(self, fc, ff, kpts, size) -> dict:
        return {"feat_c": sample_points(fc, kpts, size), "feat_f": sample_points(ff, kpts, size)}

    # ---- input checks --------------------------------------------------------------------------------------
    def _check_image(self, key: str, x: torch.Tensor, shape: str) -> None:
        c = x.shape[-3]
        b = self.config.backbone
        ok = (1, 3) if b.grayscale or b.kind == "xfeat" else (3,)
        if c not in ok:
            kind = "RGB or gray" if len(ok) > 1 else "RGB"
            raise ValueError(f"{key}: expected {' or '.join(map(str, ok))} channels ({kind}) in shape {shape}, got "
                             f"{c} channels in {list(x.shape)}")
        h, w = x.shape[-2:]
        if h < 8 or w < 8 or h % 8 or w % 8:
            raise ValueError(f"{key}: expected height and width divisible by 8 (coarse stride), got {h} x {w}")

    def _check_image_feats(self, feats: Any, image: torch.Tensor, has_o: bool) -> tuple:
        """``image_feats`` = ``(feat_c [B, Cc, H/8, W/8], feat_f [B, Cf, H/2, W/2])`` for ``image`` (eval mode,
        precomputed object only)."""
        if self.training or not has_o:
            raise ValueError("image_feats: only for inference (model.eval()) with precomputed obj_* keys")
        if not isinstance(feats, (tuple, list)) or len(feats) != 2 or not all(isinstance(f, torch.Tensor)
                                                                             for f in feats):
            raise TypeError(f"image_feats: expected (feat_c, feat_f) tensors (a forward's backbone_feats), got "
                            f"{type(feats).__name__}")
        B, _, H, W = image.shape
        b = self.config.backbone
        for name, f, c, s in (("feat_c", feats[0], b.coarse_dim, 8), ("feat_f", feats[1], b.fine_dim, 2)):
            want = (B, c, H // s, W // s)
            if tuple(f.shape) != want:
                raise ValueError(f"image_feats: expected {name} of shape {list(want)} for an image of "
                                 f"{list(image.shape)}, got {list(f.shape)}")
        return tuple(feats)

    def _parse(self, data: Any) -> dict:
        if not isinstance(data, Mapping):
            raise TypeError(f"data: expected a dict of tensors (docs/batch_format.md), got {type(data).__name__}")
        if "image" not in data:
            raise ValueError("image: missing key (float [B, 3, H, W] query crop)")
        image = _tensor(data, "image", "[B, 3, H, W]", 4)
        self._check_image("image", image, "[B, 3, H, W]")
        B = image.shape[0]
        has_t = any(data.get(k) is not None for k in _TEMPLATE_KEYS)
        has_o = any(data.get(k) is not None for k in _OBJ_KEYS)
        if has_t and has_o:
            raise ValueError("data: expected either template_* keys or precomputed obj_* keys, got both")
        if data.get("obj_cache") is not None and not has_o:
            raise ValueError("obj_cache: given without the precomputed obj_* keys it was encoded from")
        out: dict[str, Any] = {"image": image}
        if data.get("image_feats") is not None:
            out["image_feats"] = self._check_image_feats(data["image_feats"], image, has_o)
        if has_t:
            for k in ("template_images", "template_kpts", "template_pts3d"):
                if k not in data:
                    raise ValueError(f"{k}: missing key (template_images, template_kpts, template_pts3d go together)")
            ti = _tensor(data, "template_images", "[B, T, 3, Ht, Wt]", 5)
            if ti.shape[0] != B:
                raise ValueError(f"template_images: expected batch B = {B} (as image), got {list(ti.shape)}")
            self._check_image("template_images", ti, "[B, T, 3, Ht, Wt]")
            T = ti.shape[1]
            if T < 1:
                raise ValueError(f"template_images: expected T >= 1 templates, got {list(ti.shape)}")
            tk = _tensor(data, "template_kpts", "[B, T, Mt, 2]", 4)
            _expect("template_kpts", tk, (B, T, None, 2), "[B, T, Mt, 2]")
            Mt = tk.shape[2]
            if Mt == 0:
                raise ValueError(f"template_kpts: empty point cloud (Mt = 0) in {list(tk.shape)}")
            tp = _tensor(data, "template_pts3d", "[B, T, Mt, 3]", 4)
            _expect("template_pts3d", tp, (B, T, Mt, 3), "[B, T, Mt, 3]")
            tm = None
            if data.get("template_mask") is not None:
                tm = _tensor(data, "template_mask", "[B, T, Mt]", 3, "bool")
                _expect("template_mask", tm, (B, T, Mt), "[B, T, Mt]")
            out.update(template_images=ti, template_kpts=tk, pts3d=tp.reshape(B, T * Mt, 3),
                       mask=None if tm is None else tm.reshape(B, T * Mt), mask_key="template_mask")
        elif has_o:
            for k in ("obj_feat_c", "obj_pts3d"):
                if k not in data:
                    raise ValueError(f"{k}: missing key (a precomputed template needs obj_feat_c, obj_feat_f, "
                                     f"obj_pts3d, obj_mask)")
            fc, pts, om = self._check_object_points(data, B)
            M, cf = fc.shape[1], self.config.backbone.fine_dim
            ff = None
            if data.get("obj_feat_f") is not None:
                ff = _tensor(data, "obj_feat_f", "[B, M, Cf]", 3)
                _expect("obj_feat_f", ff, (B, M, cf), "[B, M, Cf]")
            elif self.fine_matcher is not None:
                raise ValueError("obj_feat_f: missing key (float [B, M, Cf]; the fine matcher needs it)")
            out.update(feat_c_o=fc, feat_f_o=ff, pts3d=pts, mask=om, mask_key="obj_mask")
            if data.get("obj_cache") is not None:
                out["obj_cache"] = self._check_cache(data["obj_cache"], data)
        else:
            raise ValueError("data: expected template_images/template_kpts/template_pts3d or precomputed "
                             "obj_feat_c/obj_feat_f/obj_pts3d keys, got neither")
        M = out["pts3d"].shape[1]
        if out["mask"] is None:
            out["mask"] = torch.ones(B, M, dtype=torch.bool, device=image.device)
        elif not bool(out["mask"].any(dim=1).all()):
            empty = (~out["mask"].any(dim=1)).nonzero()[:, 0].tolist()
            raise ValueError(f"{out['mask_key']}: empty point cloud (no valid point) in batch entries {empty}")
        nc = (image.shape[2] // 8) * (image.shape[3] // 8)
        if data.get("gt_match") is not None:
            gm = _tensor(data, "gt_match", "[B, Nc]", 2, "long")
            _expect("gt_match", gm, (B, nc), "[B, Nc]")
            if gm.numel() and (int(gm.min()) < -1 or int(gm.max()) >= M):
                raise ValueError(f"gt_match: expected values in [-1, M) = [-1, {M}), got [{int(gm.min())}, "
                                 f"{int(gm.max())}]")
            out["gt_match"] = gm
        if data.get("gt_visible") is not None:
            gv = _tensor(data, "gt_visible", "[B, M]", 2, "bool")
            _expect("gt_visible", gv, (B, M), "[B, M]")
            out["gt_visible"] = gv
        if data.get("R_init") is not None and self.refiner is not None:
            out["pose"] = self._check_pose(data.get("K"), data["R_init"], data.get("t_init"), B)
        return out

    @staticmethod
    def _check_pose(K, R_init, t_init, B: int):
        d = {"K": K, "R_init": R_init, "t_init": t_init}
        for k, shape, want in (("K", "[B, 3, 3]", (B, 3, 3)), ("R_init", "[B, 3, 3]", (B, 3, 3)),
                               ("t_init", "[B, 3]", (B, 3))):
            if d[k] is None:
                raise ValueError(f"{k}: missing (float {shape}; the 3D refinement needs K, R_init, t_init)")
            _expect(k, _tensor(d, k, shape, len(want)), want, shape)
        return K, R_init, t_init

    # ---- object cache --------------------------------------------------------------------------------------
    def encode_object(self, data: Mapping[str, Any]) -> dict:
        """The query-independent part of :meth:`forward` for a precomputed object, to compute once per template.

        Args:
            data: ``obj_feat_c [B, M, Cc]``, ``obj_pts3d [B, M, 3]``, optional ``obj_mask [B, M]`` (as for
                :meth:`forward`; other keys are ignored).

        Returns:
            The cache to pass as ``data["obj_cache"]`` to :meth:`forward` with the *same* ``obj_*`` tensors: the
            3D position encoding of the points and, for IO-Layers, the first layer's object-side Q/K/V,
            self-attention and the terms of its update that depend only on the object
            (:meth:`IOLayer.prepare_object`).  Eval mode only.  :meth:`forward` in eval mode computes the same
            cache itself when none is given, so the outputs are identical with and without it; a cache of other
            tensors, of changed weights or of the other ``use_kernels`` setting is a ValueError.  Run it under
            ``torch.inference_mode()`` (and under the same autocast setting as the queries).  Memory: about
            ``7 * Cc`` floats a point (42 MiB for 16384 points of cpu_small, 112 MiB for the paper's Cc = 256).

        Example:
            >>> from posematcher.model import build_model
            >>> model = build_model("cpu_small").eval()
            >>> obj = {"obj_feat_c": torch.randn(1, 100, 96), "obj_feat_f": torch.randn(1, 100, 32),
            ...        "obj_pts3d": torch.randn(1, 100, 3) * 50}
            >>> img = torch.rand(1, 3, 64, 64)
            >>> with torch.inference_mode():
            ...     cache = model.encode_object(obj)
            ...     a, b = model({"image": img, **obj, "obj_cache": cache}), model({"image": img, **obj})
            >>> torch.equal(a["match_conf"], b["match_conf"]), model.cache_is_current(cache)
            (True, True)
        """
        if self.training:
            raise ValueError("encode_object: the object cache is for inference (call model.eval() first)")
        if not isinstance(data, Mapping):
            raise TypeError(f"data: expected a dict with obj_feat_c, obj_pts3d, obj_mask, got {type(data).__name__}")
        for k in ("obj_feat_c", "obj_pts3d"):
            if data.get(k) is None:
                raise ValueError(f"{k}: missing key (encode_object needs the precomputed obj_feat_c, obj_pts3d)")
        fc, pts, om = self._check_object_points(data, None)
        B, M = fc.shape[:2]
        mask = torch.ones(B, M, dtype=torch.bool, device=fc.device) if om is None else om
        dev = fc.device.type  # forward encodes the points in the query features' dtype
        dt = torch.get_autocast_dtype(dev) if torch.is_autocast_enabled(dev) else self.pe3d.mlp[0].weight.dtype
        cache = self._encode_object(fc.to(dt), pts, mask)
        cache["source"] = (data["obj_feat_c"], data["obj_pts3d"], data.get("obj_mask"))
        return cache

    def _check_object_points(self, data: Mapping[str, Any], B: int | None) -> tuple:
        """``(obj_feat_c [B, M, Cc], obj_pts3d [B, M, 3], obj_mask [B, M] bool or None)`` of a precomputed object
        (``B`` None: any batch size), each checked (ValueError naming the key and the expected shape)."""
        fc = _tensor(data, "obj_feat_c", "[B, M, Cc]", 3)
        _expect("obj_feat_c", fc, (B, None, self.config.backbone.coarse_dim), "[B, M, Cc]")
        B, M = fc.shape[:2]
        if M == 0:
            raise ValueError(f"obj_feat_c: empty point cloud (M = 0) in {list(fc.shape)}")
        pts = _tensor(data, "obj_pts3d", "[B, M, 3]", 3)
        _expect("obj_pts3d", pts, (B, M, 3), "[B, M, 3]")
        om = None
        if data.get("obj_mask") is not None:
            om = _tensor(data, "obj_mask", "[B, M]", 2, "bool")
            _expect("obj_mask", om, (B, M), "[B, M]")
        return fc, pts, om

    def cache_is_current(self, cache: Mapping[str, Any]) -> bool:
        """Whether an :meth:`encode_object` cache still fits this model (same weights and ``use_kernels``)."""
        return isinstance(cache, Mapping) and cache.get("key") == self._cache_key()

    def _cache_key(self) -> tuple:
        """Identifies the weights (their in-place version counters) and backend an object cache depends on."""
        mods = [self.pe3d] + ([self.layers[0]] if isinstance(self.layers[0], IOLayer) else [])
        return (id(self), self.backend, tuple(p._version for m in mods for p in m.parameters()))

    def _encode_object(self, obj_c: torch.Tensor, pts: torch.Tensor, mask: torch.Tensor) -> dict:
        x_o = self.pe3d(obj_c, pts, mask)
        first = self.layers[0]
        mo = None if bool(mask.all()) else mask
        layer0 = first.prepare_object(x_o, mo) if isinstance(first, IOLayer) else None
        return {"x_o": x_o, "layer0": layer0, "key": self._cache_key(), "source": None}

    def _check_cache(self, cache: Any, data: Mapping) -> dict:
        if not isinstance(cache, dict) or "key" not in cache or "x_o" not in cache:
            raise TypeError(f"obj_cache: expected the dict returned by PoseMatcher.encode_object, got "
                            f"{type(cache).__name__}")
        if self.training:
            raise ValueError("obj_cache: the object cache is for inference (model.eval()), not training")
        src = cache["source"]
        if src is None or any(a is not b for a, b in zip(src, (data.get("obj_feat_c"), data.get("obj_pts3d"),
                                                                 data.get("obj_mask")))):
            raise ValueError("obj_cache: encoded from other obj_feat_c / obj_pts3d / obj_mask tensors than this "
                             "batch's (pass the same tensors to encode_object and forward)")
        if not self.cache_is_current(cache):
            raise ValueError("obj_cache: stale (encoded by another model, before its weights changed or with the "
                             "other use_kernels setting); encode the object again")
        return cache

    # ---- forward -------------------------------------------------------------------------------------------
    def forward(self, data: Mapping[str, Any], dense: bool | None = None, layers: int | None = None) -> dict:
        if layers is not None:
            L = len(self.layers)
            if isinstance(layers, bool) or not isinstance(layers, int) or not 1 <= layers < L:
                raise ValueError(f"layers: expected None or an int in [1, {L - 1}] (stop after that many of the "
                                 f"{L} IO-Layers), got {layers!r}")
            if self.training:
                raise ValueError("layers: stopping early is for inference (model.eval()), not training")
        inp = self._parse(data)
        dense = self.training if dense is None else bool(dense)
        image = inp["image"]
        B, _, H, W = image.shape
        size = (H, W)
        if "template_images" in inp:
            ti, tk = inp["template_images"], inp["template_kpts"]
            T, Mt = tk.shape[1], tk.shape[2]
            timg = ti.flatten(0, 1)
            if tuple(timg.shape[1:]) == tuple(image.shape[1:]):
                fc_all, ff_all = self.backbone(torch.cat([image, timg.to(image.dtype)], dim=0))
                feat_c, feat_f, tfc, tff = fc_all[:B], ff_all[:B], fc_all[B:], ff_all[B:]
            else:
                feat_c, feat_f = self.backbone(image)
                tfc, tff = self.backbone(timg)
            s = self._sample(tfc, tff, tk.flatten(0, 1), tuple(timg.shape[-2:]))
            obj_c = s["feat_c"].reshape(B, T * Mt, -1)
            obj_f = s["feat_f"].reshape(B, T * Mt, -1)
        else:
            if "image_feats" in inp:
                feat_c, feat_f = inp["image_feats"]
            else:
                if not self.training:  # channels_last convolutions (oneDNN): ~20% faster, the same to rounding
                    image = image.contiguous(memory_format=torch.channels_last)
                feat_c, feat_f = self.backbone(image)
            obj_c, obj_f = inp["feat_c_o"], inp["feat_f_o"]
        pts, mask = inp["pts3d"], inp["mask"]
        M = pts.shape[1]
        hc, wc = feat_c.shape[-2:]
        stride = H // hc

        x_i = self.pe2d(feat_c).flatten(2).transpose(1, 2)  # [B, Nc, Cc]
        # eval: the query-independent object side (3D encoding, first layer's object projections, self-attention
        # and static update terms) from the cache, or computed here the same way; training: the fused layer
        prep = None
        if not self.training:
            prep = inp.get("obj_cache")
            if prep is None:
                prep = self._encode_object(obj_c.to(x_i.dtype), pts, mask)
            elif prep["x_o"].dtype != x_i.dtype:
                raise ValueError(f"obj_cache: encoded in {prep['x_o'].dtype}, but this forward runs in {x_i.dtype} "
                                 f"(encode it under the same autocast setting)")
            x_o = prep["x_o"]
        else:
            x_o = self.pe3d(obj_c.to(x_i.dtype), pts, mask)

        gt_match = inp.get("gt_match")
        gt_hit = None
        if gt_match is not None:
            gt_hit = torch.zeros(B, M + 1, dtype=torch.bool, device=pts.device)
            gt_hit.scatter_(1, torch.where(gt_match >= 0, gt_match, M), True)
            gt_hit = gt_hit[:, :M] & mask
        use_gt_prune = self.training and self.config.transformer.prune_keep_gt and gt_hit is not None

        idx = torch.arange(M, device=pts.device).expand(B, M)
        m_cur = mask
        prune_idx = []
        layer_conf: list[dict] = []
        L = len(self.layers)
        for li, layer in enumerate(self.layers):
            mo = None if bool(m_cur.all()) else m_cur  # no mask = the ops' unmasked fast path
            if li == 0 and prep is not None and prep["layer0"] is not None:
                x_i, x_o = layer.forward_prepared(x_i, prep["layer0"])
            else:
                x_i, x_o = layer(x_i, x_o, None, mo)
            if li == L - 1:
                break
            if self.training and dense:
                # the dense P of this layer, with gradient: its column sums rank the pruning, and the loss may
                # supervise it (``layer_conf``; PoseMatcherLoss's prune_weight)
                cmat = self.coarse_matcher
                P_l = run_fp32(ops.dual_softmax_dense, x_i, x_o, cmat.temperature, None, mo, scale=cmat.scale)
                layer_conf.append({"conf_matrix": P_l, "kept_idx": idx, "kept_mask": m_cur})
                score = P_l.detach().sum(dim=1).float()
            else:
                score = self.coarse_matcher.obj_score(x_i, x_o, None, mo, dense=dense).float()
            if layers is not None and li == layers - 1:
                # early stop: this layer's pruning score over the points it ranks, no pruning and no matching
                return {"image_size": size, "hw_c": (hc, wc), "backbone_feats": (feat_c, feat_f),
                        "obj_score": score.masked_fill(~m_cur, 0.0), "kept_idx": idx, "kept_mask": m_cur,
                        "prune_idx": prune_idx}
            score = score.masked_fill(~m_cur, float("-inf"))
            if use_gt_prune:
                score = torch.where(gt_hit.gather(1, idx) & m_cur, score + _GT_BONUS, score)
            sel, x_o = run_fp32(ops.topk_prune, score, self.config.transformer.prune_keep[li], x_o,
                                backend=self.backend)
            idx, m_cur = idx.gather(1, sel), m_cur.gather(1, sel)
            prune_idx.append(idx)

        cm = self.coarse_matcher(x_i, x_o, None, None if bool(m_cur.all()) else m_cur, dense=dense)
        m = cm["matches"]
        centers = cell_centres(hc, wc, stride, pts.device, torch.float32)  # [Nc, 2]
        match_o = idx[m.batch, m.idx_o]
        out: dict[str, Any] = {
            "image_size": size, "hw_c": (hc, wc), "backbone_feats": (feat_c, feat_f), "feat_f": feat_f,
            "obj_feat_f": obj_f, "obj_pts3d": pts,
            "obj_mask": mask, "feat_c_i": x_i, "feat_c_o": x_o, "prune_idx": prune_idx, "kept_idx": idx,
            "kept_mask": m_cur, "obj_score": m.obj_score, "match_batch": m.batch, "match_idx_i": m.idx_i,
            "match_idx_o": match_o, "match_idx_kept": m.idx_o, "match_conf": m.conf,
            "match_kpts2d_c": centers[m.idx_i], "match_kpts2d": centers[m.idx_i], "match_pts3d": pts[m.batch, match_o],
        }
        if "conf_matrix" in cm:
            out["conf_matrix"] = cm["conf_matrix"]
        if layer_conf:
            out["layer_conf"] = layer_conf

        if self.fine_matcher is not None:
            fb, fi, fk = m.batch, m.idx_i, m.idx_o
            if self.training and gt_match is not None:
                fb, fi, fk = self._fine_gt_union(fb, fi, fk, gt_match, idx, m_cur, M)
            fo = self.fine_matcher(feat_f, size, fb, centers[fi], obj_f[fb, idx[fb, fk]], x_i[fb, fi], x_o[fb, fk])
            out.update(fine_batch=fb, fine_idx_i=fi, fine_idx_o=idx[fb, fk], fine_center=centers[fi],
                       fine_expec=fo["expec"], fine_radius_px=fo["radius_px"])
            out["match_kpts2d"] = fo["kpts"][: m.batch.numel()]

        if "pose" in inp:
            K, R_init, t_init = inp["pose"]
            pad = None
            if self.training and self.config.refiner.pad_gt and gt_hit is not None:
                pad = torch.zeros_like(gt_hit).scatter_(1, idx, m_cur) & gt_hit  # GT-matched and kept
                if "gt_visible" in inp:
                    pad = pad & inp["gt_visible"]
            out.update(self._run_refiner(out, K, R_init, t_init, pad))
        return out

    @staticmethod
    def _fine_gt_union(fb, fi, fk, gt_match, idx, m_cur, M: int):
        """Predicted matches followed by the GT matches (of kept points) that were not predicted."""
        B, Nc = gt_match.shape
        Mk = idx.shape[1]
        inv = torch.full((B, M), -1, dtype=torch.long, device=idx.device)
        inv.scatter_(1, idx, torch.where(m_cur, torch.arange(Mk, device=idx.device).expand(B, Mk), -1))
        gb, gi = (gt_match >= 0).nonzero(as_tuple=True)
        gk = inv[gb, gt_match[gb, gi]]
        ok = gk >= 0
        gb, gi, gk = gb[ok], gi[ok], gk[ok]
        key_p = (fb * Nc + fi) * Mk + fk
        key_g = (gb * Nc + gi) * Mk + gk
        new = ~torch.isin(key_g, key_p)
        return torch.cat([fb, gb[new]]), torch.cat([fi, gi[new]]), torch.cat([fk, gk[new]])

    # ---- 3D refinement -------------------------------------------------------------------------------------
    def _select_for_refinement(self, pred: dict, pad: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """Top ``refiner.num_matches`` matches by confidence per sample (original indices ``[B, R]`` and a mask),
        padded with the ``pad [B, M]`` candidates (ascending index) when given."""
        B, M = pred["obj_mask"].shape
        R = self.config.refiner.num_matches
        dev = pred["obj_mask"].device
        sel = torch.zeros(B, R, dtype=torch.long, device=dev)
        msk = torch.zeros(B, R, dtype=torch.bool, device=dev)
        mb, mo, mc = pred["match_batch"], pred["match_idx_o"], pred["match_conf"]
        for b in range(B):
            on = mb == b
            o = mo[on][torch.sort(mc[on], descending=True, stable=True).indices][:R]
            if pad is not None and o.numel() < R:
                cand = pad[b].clone()
                cand[o] = False
                o = torch.cat([o, cand.nonzero()[:, 0][: R - o.numel()]])
            sel[b, : o.numel()] = o
            msk[b, : o.numel()] = True
        return sel, msk

    def _run_refiner(self, pred: dict, K, R_init, t_init, pad=None) -> dict:
        sel, msk = self._select_for_refinement(pred, pad)
        obj_f = pred["obj_feat_f"]
        if obj_f is None:
            raise ValueError("obj_feat_f: missing key (float [B, M, Cf]; the 3D refinement needs it)")
        pts = pred["obj_pts3d"].gather(1, sel[..., None].expand(-1, -1, 3))
        feat = obj_f.gather(1, sel[..., None].expand(-1, -1, obj_f.shape[-1]))
        msk = msk & pred["obj_mask"].gather(1, sel)
        size = pred["image_size"]
        # The refiner's work is per slot (R * window**2 image tokens): run it on the slots up to the last one any
        # sample uses (the selected matches come first) and pad its per-slot outputs back to R; the unused,
        # masked slots contribute nothing (zeros / False, as the refiner gives them).
        R = sel.shape[1]
        used = msk.any(dim=0).nonzero()
        Rk = max(1, int(used[-1, 0]) + 1 if used.numel() else 1)
        r = self.refiner(pred["feat_f"], size, K, R_init, t_init, pts[:, :Rk], feat[:, :Rk], msk[:, :Rk])
        if Rk < R:
            r = {**r, **{k: torch.cat([r[k], r[k].new_zeros(r[k].shape[0], R - Rk, *r[k].shape[2:])], dim=1)
                         for k in ("center", "valid", "expec", "kpts")}}
        R_ref, t_ref = apply_refinement(R_init.float(), t_init.float(), K.float(), r["dT"], r["dz"], size)
        return {"ref_idx_o": sel, "ref_mask": msk, "ref_center": r["center"], "ref_valid": r["valid"],
                "ref_expec": r["expec"], "ref_kpts": r["kpts"], "ref_radius_px": r["radius_px"], "ref_map": r["map"],
                "dT": r["dT"], "dz": r["dz"], "zoom_logits": r["zoom_logits"], "R_refined": R_ref, "t_refined": t_ref}

    def refine(self, pred: Mapping[str, Any], K: torch.Tensor, R_init: torch.Tensor, t_init: torch.Tensor) -> dict:
        """3D refinement of an initial pose (e.g. PnP on ``pred``'s matches) with ``pred = self(data)``.

        Args:
            pred: the output of :meth:`forward` for the same batch.
            K: ``[B, 3, 3]`` query crop intrinsics.  R_init: ``[B, 3, 3]``, t_init: ``[B, 3]`` (mm), object to
                camera.

        Returns:
            The ``ref_*``, ``dT``, ``dz``, ``zoom_logits``, ``R_refined``, ``t_refined`` keys of :meth:`forward`
            (top ``refiner.num_matches`` matches by confidence, no ground-truth padding).  A sample without
            any valid re-projected match (``ref_valid[b].sum() == 0``) still gets finite ``dT, dz`` (the CNN on
            an empty map): the caller should keep its initial pose then.
        """
        if self.refiner is None:
            raise ValueError("refine: this model was built with refiner.enabled = False")
        if not isinstance(pred, Mapping) or "feat_f" not in pred or "match_idx_o" not in pred:
            raise TypeError("pred: expected the dict returned by PoseMatcher.forward")
        B = pred["obj_mask"].shape[0]
        self._check_pose(K, R_init, t_init, B)
        return self._run_refiner(dict(pred), K, R_init, t_init, None)
