import pytest
import torch

from posematcher.model import build_model, refinement_targets
from posematcher.train import (LossConfig, PoseMatcherLoss, coarse_targets, fine_l2_std_loss, focal_loss,
                               refinement_l1_losses)
from tests.factories import model_batch, tiny_model_config


class TestFocal:
    def test_formula(self):
        conf = torch.tensor([[0.9, 0.2], [0.3, 0.05]])
        target = torch.tensor([[True, False], [False, False]])
        a, g = 0.25, 2.0
        pos = -a * (1 - 0.9) ** g * torch.log(torch.tensor(0.9))
        neg = torch.stack([-a * c ** g * torch.log(1 - c) for c in torch.tensor([0.2, 0.3, 0.05])]).mean()
        torch.testing.assert_close(focal_loss(conf, target, alpha=a, gamma=g), pos + neg)

    def test_valid_and_weights(self):
        conf = torch.tensor([0.9, 0.2, 0.99])
        target = torch.tensor([True, False, False])
        valid = torch.tensor([True, True, False])  # the 0.99 negative is padding
        full = focal_loss(conf, target, valid, pos_weight=2.0, neg_weight=0.5)
        pos = -0.25 * 0.1 ** 2 * torch.log(torch.tensor(0.9))
        neg = -0.25 * 0.2 ** 2 * torch.log(torch.tensor(0.8))
        torch.testing.assert_close(full, 2.0 * pos + 0.5 * neg)

    def test_no_positive(self):
        conf = torch.tensor([0.1, 0.2], requires_grad=True)
        loss = focal_loss(conf, torch.tensor([False, False]))
        loss.backward()
        assert torch.isfinite(loss) and conf.grad is not None


class TestCoarseTargets:
    def test_maps_through_kept_indices(self):
        # 6 original points; kept (after pruning) = original 4, 1, 5 (last one padding)
        kept_idx = torch.tensor([[1, 4, 5]])
        kept_mask = torch.tensor([[True, True, False]])
        gt_match = torch.tensor([[4, 0, -1, 1, 5]])  # cell 1 -> pruned point 0; cell 4 -> padded kept slot
        t = coarse_targets(gt_match, kept_idx, kept_mask, 6)
        expect = torch.zeros(1, 5, 3, dtype=torch.bool)
        expect[0, 0, 1] = True
        expect[0, 3, 0] = True
        assert torch.equal(t, expect)


class TestFine:
    def test_perfect_is_zero(self):
        target = torch.rand(5, 2) - 0.5
        expec = torch.cat([target, torch.full((5, 1), 0.3)], 1)
        assert fine_l2_std_loss(expec, target) == 0

    def test_outside_window_ignored_and_weighting(self):
        target = torch.tensor([[0.5, 0.0], [0.0, 0.0], [3.0, 0.0]])
        expec = torch.tensor([[0.0, 0.0, 0.5], [0.0, 0.0, 1.0], [0.0, 0.0, 0.1]])
        # inverse stds 2 and 1 -> weights 4/3 and 2/3 over the two in-window entries
        expected = (0.25 * 4 / 3 + 0.0 * 2 / 3) / 2
        assert fine_l2_std_loss(expec, target).item() == pytest.approx(expected)
        assert fine_l2_std_loss(expec, target, torch.tensor([False, True, True])).item() == 0


class TestRefinementL1:
    def test_values(self):
        lz, l2d = refinement_l1_losses(torch.tensor([[0.1, -0.2], [0.0, 0.0]]), torch.tensor([1.1, 0.9]),
                                       torch.zeros(2, 2), torch.ones(2))
        assert lz.item() == pytest.approx(0.1) and l2d.item() == pytest.approx(0.15)


class TestPoseMatcherLoss:
    def test_total_and_parts(self):
        torch.manual_seed(0)
        model = build_model(tiny_model_config())
        batch = model_batch(B=2)
        out = model(batch)
        losses = PoseMatcherLoss()(out, batch)
        total = (losses["loss_c"] + losses["loss_f2d"] + losses["loss_f3d"]
                 + 100 * (losses["loss_z"] + losses["loss_2d"]))
        torch.testing.assert_close(losses["loss"].detach(), total)
        dT, dz = refinement_targets(batch["R_init"], batch["t_init"], batch["R"], batch["t"], batch["K"], (64, 64))
        lz, l2d = refinement_l1_losses(out["dT"], out["dz"], dT, dz)
        torch.testing.assert_close(losses["loss_z"], lz.detach())
        torch.testing.assert_close(losses["loss_2d"], l2d.detach())
        custom = PoseMatcherLoss(LossConfig(refine_weight=0.0, fine_weight=0.0))(out, batch)
        torch.testing.assert_close(custom["loss"].detach(), losses["loss_c"])

    def test_pruning_score_loss(self):
        """prune_weight: the focal loss on each pruned layer's dense confidences (whose column sums are the
        pruning score), with gradient into the layers before the pruning."""
        torch.manual_seed(0)
        model = build_model(tiny_model_config())
        batch = model_batch(B=2)
        out = model(batch)
        n_pruned = len(model.layers) - 1
        assert len(out["layer_conf"]) == n_pruned and n_pruned >= 1
        lc = out["layer_conf"][0]
        M = batch["template_pts3d"].shape[1] * batch["template_pts3d"].shape[2]
        # Lp: the mean over the pruned layers of each one's focal loss on its own kept points
        want = torch.stack([focal_loss(c["conf_matrix"], coarse_targets(batch["gt_match"], c["kept_idx"],
                                                                        c["kept_mask"], M),
                                       c["kept_mask"][:, None, :].expand_as(c["conf_matrix"]))
                            for c in out["layer_conf"]]).mean()
        off = PoseMatcherLoss()(out, batch)
        on = PoseMatcherLoss(LossConfig(prune_weight=2.0))(out, batch)
        assert off["loss_p"] == 0 and on["loss_p"] > 0
        torch.testing.assert_close(on["loss_p"], want.detach())
        torch.testing.assert_close(on["loss"].detach(), off["loss"].detach() + 2.0 * on["loss_p"])
        # the pruned layer's score gets a gradient from Lp alone
        model.zero_grad()
        PoseMatcherLoss(LossConfig(prune_weight=1.0, coarse_weight=0.0, fine_weight=0.0, refine_weight=0.0))(
            out, batch)["loss"].backward()
        g = [p.grad for p in model.layers[0].parameters() if p.grad is not None]
        assert g and any(float(x.abs().sum()) > 0 for x in g)
        # the score that ranks the pruning is the column sums of that matrix
        torch.testing.assert_close(out["prune_idx"][0].shape[1],
                                   int(round(model.config.transformer.prune_keep[0] * lc["kept_idx"].shape[1])))

    def test_missing_gt(self):
        torch.manual_seed(0)
        model = build_model(tiny_model_config())
        batch = model_batch(B=1)
        out = model(batch)
        for key in ("gt_match", "gt_kpts", "t"):
            d = {k: v for k, v in batch.items() if k != key}
            with pytest.raises(ValueError, match=f"{key}: missing ground-truth key"):
                PoseMatcherLoss()(out, d)

    def test_few_steps_reduce_loss(self):
        torch.manual_seed(0)
        model = build_model(tiny_model_config())
        batch = model_batch(B=2)
        crit = PoseMatcherLoss()
        opt = torch.optim.Adam(model.parameters(), lr=1e-3)
        first = None
        for _ in range(8):
            loss = crit(model(batch), batch)["loss"]
            first = loss.item() if first is None else first
            opt.zero_grad()
            loss.backward()
            opt.step()
        assert crit(model(batch), batch)["loss"].item() < 0.8 * first
