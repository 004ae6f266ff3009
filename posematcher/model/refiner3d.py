"""3D refinement: the 2D centroid offset and zoom that align an initial pose (PoseMatcher Sec. 3.4)."""
from __future__ import annotations

import math

import torch
import torch.nn as nn

from ..grid import cell_centres
from ._utils import sample_windows, spatial_expectation
from .io_layer import IOLayer
from .patch_pnp import PatchPnPNet
from .pose_refinement import project_centroid

__all__ = ["Refiner3D"]


class Refiner3D(nn.Module):
    """Predicts ``(dT, dz)`` for an initial pose ``(R_init, t_init)`` from a set of matched object points.

    1. Re-project the points ``pts3d [B, R, 3]`` with the initial pose; a point is used (``valid``) when it is
       in ``mask``, in front of the camera and inside the crop.
    2. Crop a ``window x window`` fine window (samples one fine pixel apart, bilinear) at each projection.
    3. One :class:`IOLayer` over the crops and the points' fine features: per sample, the image side is all
       ``R * window**2`` crop samples and the object side the ``R`` points (masked), so the layer also
       shares context across matches (with one object token per crop, a per-crop layer would leave the object
       keys without gradient).
    4. Per point, ``heatmap = softmax(<point, its crop> / sqrt(Cf))`` -> expectation (x, y) in [-1, 1] and std
       (LoFTR): where the point really is relative to its re-projection, ``expec * radius_px`` pixels.
    5. A pixel-wise map at coarse resolution ``[B, 6, H/8, W/8]``: in the coarse cell of each re-projection, the
       mean offset ``(dx / W, dy / H) * OFFSET_GAIN``, the mean confidence ``exp(-std)`` and an occupancy flag;
       everywhere, the cell centre relative to the initial centroid projection, ``2 (u - u_c) / W, 2 (v - v_c)
       / H`` (so the CNN can read the radial, zoom-like part of the offsets).
    6. :class:`PatchPnPNet` -> ``dT = out[:2] / OFFSET_GAIN`` (units of
       :mod:`posematcher.model.pose_refinement`) and ``dz = sum_k softmax(out[2:])_k c_k`` over
       ``K = zoom_bins`` classes ``c = linspace(1 - zoom_range, 1 + zoom_range, K)``.

    Forward: ``feat_f [B, Cf, Hf, Wf]`` (query fine map), ``image_size (H, W)``, ``K [B, 3, 3]``,
    ``R_init [B, 3, 3]``, ``t_init [B, 3]`` (mm), ``pts3d [B, R, 3]`` (mm, object frame),
    ``obj_feat_f [B, R, Cf]``, ``mask [B, R]`` bool -> dict:

    * ``center [B, R, 2]``: re-projections (pixels, 0 where not valid); ``valid [B, R]`` bool;
    * ``expec [B, R, 3]``: (x, y, std) in the window; ``kpts [B, R, 2] = center + expec[..., :2] * radius_px``;
      ``radius_px`` float;
    * ``map [B, 6, H/8, W/8]``; ``dT [B, 2]``; ``zoom_logits [B, K]``; ``dz [B]``.

    Example:
        >>> ref = Refiner3D(16, nhead=2, cnn_channels=8, hidden=16, zoom_bins=10)
        >>> K = torch.tensor([[[80., 0, 31.5], [0, 80, 31.5], [0, 0, 1]]])
        >>> out = ref(torch.randn(1, 16, 32, 32), (64, 64), K, torch.eye(3)[None], torch.tensor([[0., 0, 500]]),
        ...           torch.randn(1, 7, 3) * 30, torch.randn(1, 7, 16), torch.ones(1, 7, dtype=torch.bool))
        >>> tuple(out["dT"].shape), tuple(out["dz"].shape), tuple(out["map"].shape)
        ((1, 2), (1,), (1, 6, 8, 8))
    """

    OFFSET_GAIN = 32.0
    MAP_CHANNELS = 6
    COARSE_STRIDE = 8

    def __init__(self, d_fine: int, window: int = 5, nhead: int = 8, cnn_channels: int = 128, hidden: int = 256,
                 zoom_bins: int = 100, zoom_range: float = 0.25, backend: str = "auto") -> None:
        super().__init__()
        self.window = window
        self.layer = IOLayer(d_fine, nhead, backend)
        self.cnn = PatchPnPNet(self.MAP_CHANNELS, cnn_channels, hidden, 2 + zoom_bins)
        self.register_buffer("zoom_centers", torch.linspace(1.0 - zoom_range, 1.0 + zoom_range, zoom_bins),
                             persistent=False)

    def build_map(self, center: torch.Tensor, expec: torch.Tensor, valid: torch.Tensor, centroid: torch.Tensor,
                  image_size: tuple[int, int], radius_px: float) -> torch.Tensor:
        """The pixel-wise map ``[B, 6, H/8, W/8]`` (see the class docstring, step 5)."""
        H, W = image_size
        s = self.COARSE_STRIDE
        hc, wc = H // s, W // s
        B, R, _ = center.shape
        cx = torch.floor((center[..., 0] + 0.5) / s).clamp(0, wc - 1).long()
        cy = torch.floor((center[..., 1] + 0.5) / s).clamp(0, hc - 1).long()
        idx = cy * wc + cx  # [B, R]
        vm = valid.to(expec.dtype)
        off = expec[..., :2] * radius_px / expec.new_tensor([W, H]) * self.OFFSET_GAIN
        vals = torch.cat([off, torch.exp(-expec[..., 2:3]), torch.ones_like(off[..., :1])], dim=-1) * vm[..., None]
        acc = expec.new_zeros(B, hc * wc, 4).scatter_add(1, idx[..., None].expand(-1, -1, 4), vals)
        cnt = acc[..., 3:4]
        mean = acc[..., :3] / cnt.clamp(min=1.0)
        cells = cell_centres(hc, wc, s, expec.device, expec.dtype)  # [Nc, 2]
        rel = (cells[None] - centroid[:, None, :]) * (2.0 / expec.new_tensor([W, H]))
        m = torch.cat([mean, (cnt > 0).to(expec.dtype), rel], dim=-1)  # [B, Nc, 6]
        return m.transpose(1, 2).reshape(B, self.MAP_CHANNELS, hc, wc)

    def forward(self, feat_f: torch.Tensor, image_size: tuple[int, int], K: torch.Tensor, R_init: torch.Tensor,
                t_init: torch.Tensor, pts3d: torch.Tensor, obj_feat_f: torch.Tensor, mask: torch.Tensor) -> dict:
        B, Cf, Hf, Wf = feat_f.shape
        H, W = image_size
        R = pts3d.shape[1]
        Wn = self.window
        step = H / Hf
        radius_px = float((Wn // 2) * step)
        f32 = torch.float32
        K, R_init, t_init, pts3d = K.to(f32), R_init.to(f32), t_init.to(f32), pts3d.to(f32)
        with torch.no_grad():
            cam = torch.einsum("bij,brj->bri", R_init, pts3d) + t_init[:, None, :]
            p = torch.einsum("bij,brj->bri", K, cam)
            z = p[..., 2]
            uv = p[..., :2] / torch.where(z.abs() > 1e-6, z, torch.ones_like(z))[..., None]
            inside = (uv[..., 0] >= -0.5) & (uv[..., 0] < W - 0.5) & (uv[..., 1] >= -0.5) & (uv[..., 1] < H - 0.5)
            valid = mask & (cam[..., 2] > 1e-6) & inside & torch.isfinite(uv).all(-1)
            center = torch.where(valid[..., None], uv, torch.zeros_like(uv))
            centroid = project_centroid(t_init, K)
        win = sample_windows(feat_f, center, Wn, step, image_size)  # [B, R, WW, Cf]
        x_i = win.reshape(B, R * Wn * Wn, Cf)
        mask_i = valid[:, :, None].expand(-1, -1, Wn * Wn).reshape(B, R * Wn * Wn)
        x_i, x_o = self.layer(x_i, obj_feat_f.to(x_i.dtype), mask_i, valid)
        with torch.autocast(feat_f.device.type, enabled=False):
            sim = torch.einsum("brc,brwc->brw", x_o.float(), x_i.float().view(B, R, Wn * Wn, Cf)) / math.sqrt(Cf)
            expec = spatial_expectation(sim, Wn)
            expec = expec * valid[..., None].to(expec.dtype)
        fmap = self.build_map(center, expec, valid, centroid, image_size, radius_px)
        out = self.cnn(fmap).float()
        logits = out[:, 2:]
        dz = torch.softmax(logits, dim=-1) @ self.zoom_centers.to(logits.dtype)
        return {"center": center, "valid": valid, "expec": expec, "kpts": center + expec[..., :2] * radius_px,
                "radius_px": radius_px, "map": fmap, "dT": out[:, :2] / self.OFFSET_GAIN, "zoom_logits": logits,
                "dz": dz}
