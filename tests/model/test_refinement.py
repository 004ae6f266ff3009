import pytest
import torch

from posematcher.model import Refiner3D, apply_refinement, project_centroid, refinement_targets
from posematcher.model._utils import sample_points
from posematcher.train import fine_l2_std_loss, refinement_l1_losses
from tests.factories import pose_inputs


def _K(B, f=200.0, c=31.5, dtype=torch.float64):
    return torch.tensor([[f, 0, c], [0, f, c], [0, 0, 1]], dtype=dtype).expand(B, 3, 3).clone()


class TestParametrisation:
    def test_round_trip_recovers_gt(self):
        _, R_init, t_init, R_gt, t_gt = (torch.from_numpy(a) for a in pose_inputs(16, 10, seed=3, noise_mm=40))
        K = _K(16)
        K[:, 0, 1] = 0.5  # a skewed camera too
        dT, dz = refinement_targets(R_init, t_init, R_gt, t_gt, K, image_size=(64, 80))
        R, t = apply_refinement(R_init, t_init, K, dT, dz, image_size=(64, 80))
        torch.testing.assert_close(t, t_gt, atol=1e-9, rtol=1e-12)
        assert torch.equal(R, R_init)
        # with the right rotation the whole GT pose is recovered
        R2, t2 = apply_refinement(R_gt, t_init, K, dT, dz, image_size=(64, 80))
        assert torch.equal(R2, R_gt)
        torch.testing.assert_close(t2, t_gt, atol=1e-9, rtol=1e-12)

    def test_units(self):
        """dT is the centroid shift in crop pixels / crop size; dz the depth ratio."""
        K = _K(1)
        t_init = torch.tensor([[0.0, 0.0, 1000.0]], dtype=torch.float64)
        t_gt = torch.tensor([[40.0, -20.0, 800.0]], dtype=torch.float64)  # projects to (41.5, 26.5)
        R = torch.eye(3, dtype=torch.float64)[None]
        dT, dz = refinement_targets(R, t_init, R, t_gt, K, (64, 80))
        torch.testing.assert_close(dT, torch.tensor([[10.0 / 80, -5.0 / 64]], dtype=torch.float64))
        torch.testing.assert_close(dz, torch.tensor([0.8], dtype=torch.float64))
        torch.testing.assert_close(project_centroid(t_gt, K), torch.tensor([[41.5, 26.5]], dtype=torch.float64))

    def test_identity(self):
        _, R, t, _, _ = (torch.from_numpy(a) for a in pose_inputs(4, 10))
        zero, one = torch.zeros(4, 2, dtype=torch.float64), torch.ones(4, dtype=torch.float64)
        _, t2 = apply_refinement(R, t, _K(4), zero, one, (64, 64))
        torch.testing.assert_close(t2, t)

    def test_differentiable(self):
        _, R, t, _, _ = (torch.from_numpy(a) for a in pose_inputs(2, 10))
        dT = torch.zeros(2, 2, dtype=torch.float64, requires_grad=True)
        dz = torch.ones(2, dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(lambda a, b: apply_refinement(R, t, _K(2), a, b, (64, 64))[1], (dT, dz))

    def test_errors(self):
        R, t, K = torch.eye(3)[None], torch.zeros(1, 3), _K(1, dtype=torch.float32)
        with pytest.raises(ValueError, match="dT"):
            apply_refinement(R, t, K, torch.zeros(1, 3), torch.ones(1), (64, 64))
        with pytest.raises(ValueError, match="dz"):
            apply_refinement(R, t, K, torch.zeros(1, 2), torch.ones(2), (64, 64))
        with pytest.raises(ValueError, match="image_size"):
            apply_refinement(R, t, K, torch.zeros(1, 2), torch.ones(1), 64)
        with pytest.raises(ValueError, match="t_gt"):
            refinement_targets(R, t, R, torch.zeros(2, 3), K, (64, 64))
        with pytest.raises(TypeError, match="K"):
            refinement_targets(R, t, R, t, K.numpy(), (64, 64))


def _scene(seed=0):
    """A planar textured object patch seen fronto-parallel at 500 mm; 4 initial poses with known 2D offsets and
    zooms.  Point features are the fine map sampled at the points' true projections."""
    g = torch.Generator().manual_seed(seed)
    H = W = 64
    Cf = 16
    coarse = torch.randn(1, Cf, 8, 8, generator=g)
    feat_f = torch.nn.functional.interpolate(coarse, size=(32, 32), mode="bilinear", align_corners=False)
    feat_f = feat_f + 0.3 * torch.randn(1, Cf, 32, 32, generator=g)
    B = 4
    feat_f = feat_f.expand(B, -1, -1, -1).contiguous()
    K = _K(B, dtype=torch.float32)
    R = torch.eye(3).expand(B, 3, 3).clone()
    t_gt = torch.tensor([[0.0, 0.0, 500.0]]).expand(B, 3).clone()
    ys, xs = torch.meshgrid(torch.linspace(-60, 60, 7), torch.linspace(-60, 60, 7), indexing="ij")
    pts = torch.stack([xs.reshape(-1), ys.reshape(-1), torch.zeros(49)], -1).expand(B, -1, -1).clone()
    uv = torch.einsum("bij,bmj->bmi", K, pts + t_gt[:, None])
    uv = uv[..., :2] / uv[..., 2:]
    obj_f = sample_points(feat_f, uv, (H, W))
    dT = torch.tensor([[2.5, 0.0], [0.0, -2.5], [-2.0, 2.0], [0.0, 0.0]]) / W
    dz = torch.tensor([1.05, 0.95, 1.0, 1.08])
    # t_init = the pose that dT, dz move onto t_gt
    uv_c = project_centroid(t_gt, K) - dT * W
    z_init = t_gt[:, 2] / dz
    ray = torch.linalg.solve(K, torch.cat([uv_c, torch.ones(B, 1)], 1)[..., None])[..., 0]
    t_init = ray / ray[:, 2:] * z_init[:, None]
    return dict(feat_f=feat_f, K=K, R=R, t_gt=t_gt, t_init=t_init, pts=pts, obj_f=obj_f, uv=uv, dT=dT, dz=dz,
                size=(H, W))


class TestRefiner3D:
    def test_shapes_and_validity(self):
        s = _scene()
        ref = Refiner3D(16, 5, 2, 8, 32, 20, 0.1)
        mask = torch.ones(4, 49, dtype=torch.bool)
        mask[0, -9:] = False
        pts = s["pts"].clone()
        pts[1, 0] = torch.tensor([0.0, 0.0, -1000.0])  # behind the camera
        pts[2, 0] = torch.tensor([1e4, 0.0, 0.0])  # outside the crop
        out = ref(s["feat_f"], s["size"], s["K"], s["R"], s["t_init"], pts, s["obj_f"], mask)
        assert out["dT"].shape == (4, 2) and out["dz"].shape == (4,) and out["zoom_logits"].shape == (4, 20)
        assert out["map"].shape == (4, 6, 8, 8) and out["expec"].shape == (4, 49, 3)
        assert out["valid"].sum(1).tolist() == [40, 48, 48, 49]
        assert ((out["dz"] >= 0.9) & (out["dz"] <= 1.1)).all()
        occupied = out["map"][:, 3].flatten(1).sum(1)
        assert (occupied > 0).all()

    def test_targets_of_scene(self):
        s = _scene()
        dT, dz = refinement_targets(s["R"], s["t_init"], s["R"], s["t_gt"], s["K"], s["size"])
        torch.testing.assert_close(dT, s["dT"], atol=1e-6, rtol=1e-5)
        torch.testing.assert_close(dz, s["dz"], atol=1e-6, rtol=1e-5)

    def test_overfit_undoes_perturbation(self):
        torch.manual_seed(0)
        s = _scene()
        ref = Refiner3D(16, 5, 2, 8, 32, 20, 0.1)
        mask = torch.ones(4, 49, dtype=torch.bool)
        opt = torch.optim.Adam(ref.parameters(), lr=3e-3)

        def step():
            out = ref(s["feat_f"], s["size"], s["K"], s["R"], s["t_init"], s["pts"], s["obj_f"], mask)
            lz, l2d = refinement_l1_losses(out["dT"], out["dz"], s["dT"], s["dz"])
            tgt = (s["uv"] - out["center"]) / out["radius_px"]
            lf = fine_l2_std_loss(out["expec"], tgt, out["valid"])
            return out, lf + 100 * (lz + l2d)

        def t_error(out):
            _, t = apply_refinement(s["R"], s["t_init"], s["K"], out["dT"].detach(), out["dz"].detach(), s["size"])
            return (t - s["t_gt"]).norm(dim=1).mean().item()

        init_err = (s["t_init"] - s["t_gt"]).norm(dim=1).mean().item()
        out, _ = step()
        assert t_error(out) > 0.5 * init_err  # untrained: no free lunch
        for _ in range(60):
            out, loss = step()
            opt.zero_grad()
            loss.backward()
            opt.step()
        out, _ = step()
        assert t_error(out) < 0.2 * init_err
        torch.testing.assert_close(out["dz"].detach(), s["dz"], atol=0.01, rtol=0)
