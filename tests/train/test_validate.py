import numpy as np
import pytest
import torch

from posematcher.grid import cell_centres
from posematcher.train.validate import coarse_match_counts, pnp_pose, validate_posematcher
from tests.factories import random_rotations

K_CAM = np.array([[300.0, 0, 63.5], [0, 300.0, 63.5], [0, 0, 1]])


def _scene(seed=0, n=400, size=128, stride=8):
    """Object points on a 60 mm cube's surface seen at 400 mm; the ground truth of docs/batch_format.md."""
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-30, 30, (n, 3))
    face = rng.integers(0, 3, n)
    pts[np.arange(n), face] = rng.choice([-30.0, 30.0], n)
    R = random_rotations(1, seed)[0]
    t = np.array([0.0, 0.0, 400.0])
    cam = pts @ R.T + t
    uv = cam @ K_CAM.T
    uv = uv[:, :2] / uv[:, 2:]
    hc = wc = size // stride
    centres = cell_centres(hc, wc, stride).numpy()
    d = np.linalg.norm(uv[None] - centres[:, None], axis=-1)  # [Nc, M]
    gt_match = np.where(d.min(1) < stride / 2, d.argmin(1), -1)
    return pts, R, t, uv, gt_match, centres, (hc, wc)


class TestCoarseMatchCounts:
    def test_hand_counts(self):
        # 2x2 grid, stride 8: cell centres (3.5, 3.5), (11.5, 3.5), (3.5, 11.5), (11.5, 11.5)
        gt_kpts = torch.tensor([[[3.5, 3.5], [11.5, 3.5], [30.0, 30.0], [11.0, 12.0]]])
        gt_match = torch.tensor([[0, 1, -1, 3]])
        vis = torch.tensor([[True, True, True, False]])
        b = torch.tensor([0, 0, 0, 0])
        i = torch.tensor([0, 1, 2, 3])
        o = torch.tensor([0, 2, 0, 3])  # right; far; exactly one cell (8 px) away: wrong; 0.7 px but occluded
        c = coarse_match_counts(b, i, o, gt_kpts, gt_match, (2, 2), 8)
        assert c["coarse_precision"] == (2.0, 4.0)  # cells 0 and 3
        assert c["coarse_recall"] == (2.0, 3.0)
        c = coarse_match_counts(b, i, o, gt_kpts, gt_match, (2, 2), 8, gt_visible=vis)
        assert c["coarse_precision"] == (1.0, 4.0) and c["coarse_recall"] == (1.0, 3.0)

    def test_empty_matches(self):
        e = torch.zeros(0, dtype=torch.int64)
        c = coarse_match_counts(e, e, e, torch.zeros(1, 3, 2), torch.tensor([[0, -1, 1, -1]]), (2, 2), 8)
        assert c == {"coarse_precision": (0.0, 0.0), "coarse_recall": (0.0, 2.0)}

    def test_exceptions(self):
        e = torch.zeros(2, dtype=torch.int64)
        with pytest.raises(TypeError, match="match_idx_i"):
            coarse_match_counts(e, e.float(), e, torch.zeros(1, 3, 2), torch.zeros(1, 4, dtype=torch.int64), (2, 2), 8)
        with pytest.raises(ValueError, match="gt_match"):
            coarse_match_counts(e, e, e, torch.zeros(1, 3, 2), torch.zeros(1, 5, dtype=torch.int64), (2, 2), 8)
        with pytest.raises(ValueError, match="equal lengths"):
            coarse_match_counts(e, e[:1], e, torch.zeros(1, 3, 2), torch.zeros(1, 4, dtype=torch.int64), (2, 2), 8)


class TestPnP:
    def test_recovers_the_pose_with_outliers(self):
        pts, R, t, uv, *_ = _scene(1)
        uv = uv.copy()
        uv[:80] += np.random.default_rng(0).uniform(-40, 40, (80, 2))  # 20 % outliers
        Re, te = pnp_pose(uv, pts, K_CAM, reproj_px=2.0)
        assert np.abs(Re - R).max() < 1e-6 and np.abs(te - t).max() < 1e-4

    def test_too_few_matches(self):
        pts, R, t, uv, *_ = _scene(1)
        from posematcher.data.pnp import MIN_MATCHES

        n = MIN_MATCHES - 1                                  # the estimator's minimum, one short
        assert pnp_pose(uv[:n], pts[:n], K_CAM) is None
        assert pnp_pose(uv[:8], pts[:8], K_CAM) is not None  # exact matches: a few more are enough
        with pytest.raises(ValueError, match="same number"):
            pnp_pose(uv[:7], pts[:8], K_CAM)


class _Oracle(torch.nn.Module):
    """Fake PoseMatcher: matches each ground-truth cell to its point (``good``) or to a random point."""

    def __init__(self, good: bool):
        super().__init__()
        self.good = good
        self.w = torch.nn.Parameter(torch.zeros(()))

    def forward(self, batch):
        gm = batch["gt_match"]
        B, Nc = gm.shape
        b, i = torch.nonzero(gm >= 0, as_tuple=True)
        o = gm[b, i] if self.good else torch.randint(0, batch["gt_kpts"].shape[1], (b.numel(),),
                                                     generator=torch.Generator().manual_seed(0))
        centres = cell_centres(16, 16, 8)
        pts = batch["template_pts3d"].reshape(B, -1, 3)
        return {"image_size": (128, 128), "hw_c": (16, 16), "match_batch": b, "match_idx_i": i, "match_idx_o": o,
                "match_kpts2d": centres[i], "match_pts3d": pts[b, o]}


class TestValidatePoseMatcher:
    def _batch(self):
        scenes = [_scene(s) for s in (2, 3)]
        return {
            "K": torch.tensor(np.stack([K_CAM] * 2), dtype=torch.float32),
            "R": torch.tensor(np.stack([s[1] for s in scenes]), dtype=torch.float32),
            "t": torch.tensor(np.stack([s[2] for s in scenes]), dtype=torch.float32),
            "gt_kpts": torch.tensor(np.stack([s[3] for s in scenes]), dtype=torch.float32),
            "gt_match": torch.tensor(np.stack([s[4] for s in scenes])),
            "template_pts3d": torch.tensor(np.stack([s[0] for s in scenes]), dtype=torch.float32).reshape(2, 2, 200, 3),
            "diameter": torch.full((2,), 60.0 * 3 ** 0.5),
            "obj_id": torch.tensor([1, 2]),
        }

    def test_perfect_and_random_matches(self):
        batch = self._batch()
        good = validate_posematcher(_Oracle(True), [batch], torch.device("cpu"), reproj_px=8.0)
        assert good["coarse_precision"][0] == good["coarse_precision"][1] > 20
        assert good["coarse_recall"][0] == good["coarse_recall"][1]
        assert good["add_s_0.1d"] == (2.0, 2.0) and good["pnp_ok"] == (2.0, 2.0)
        bad = validate_posematcher(_Oracle(False), [batch], torch.device("cpu"), reproj_px=8.0)
        assert bad["coarse_precision"][0] / bad["coarse_precision"][1] < 0.2
        assert bad["add_s_0.1d"][0] == 0.0

    def test_object_points_and_symmetry_are_used(self):
        batch = self._batch()
        calls = []

        def points(obj_id):
            calls.append(obj_id)
            return batch["template_pts3d"][obj_id - 1].reshape(-1, 3).numpy(), obj_id == 2

        res = validate_posematcher(_Oracle(True), [batch], torch.device("cpu"), object_points=points)
        assert calls == [1, 2] and res["add_s_0.1d"] == (2.0, 2.0)
