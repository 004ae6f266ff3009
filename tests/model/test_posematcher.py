import copy

import pytest
import torch

from posematcher.model import PoseMatcher, PoseMatcherConfig, build_model
from posematcher.grid import cell_centres
from posematcher.ops import num_kept
from posematcher.train import PoseMatcherLoss
from tests.conftest import requires_core
from tests.factories import count_core_calls, model_batch, tiny_model_config
from tests.tolerance import assert_close_scaled


def tiny(**parts) -> PoseMatcher:
    torch.manual_seed(0)
    return build_model(tiny_model_config(**parts))


def precomputed(model: PoseMatcher, batch: dict) -> dict:
    """The batch with its templates replaced by precomputed obj_* keys (as a Template would store them)."""
    B, T, Mt = batch["template_kpts"].shape[:3]
    with torch.no_grad():
        f = model.extract_template_features(batch["template_images"].flatten(0, 1),
                                            batch["template_kpts"].flatten(0, 1))
    d = {k: v for k, v in batch.items() if not k.startswith("template_")}
    d.update(obj_feat_c=f["feat_c"].reshape(B, T * Mt, -1), obj_feat_f=f["feat_f"].reshape(B, T * Mt, -1),
             obj_pts3d=batch["template_pts3d"].reshape(B, T * Mt, 3),
             obj_mask=batch["template_mask"].reshape(B, T * Mt))
    return d


def tensors_of(out: dict) -> dict:
    return {k: v for k, v in out.items() if isinstance(v, torch.Tensor)}


class TestShapes:
    @pytest.mark.parametrize("B", [1, 2])
    @pytest.mark.parametrize("source", ["templates", "precomputed"])
    def test_keys_and_shapes(self, B, source):
        model = tiny().eval()
        batch = model_batch(B=B, p_valid=0.6)
        data = batch if source == "templates" else precomputed(model, batch)
        with torch.no_grad():
            out = model(data)
        cc, cf = 32, 8
        M, Nc = 64, 64
        assert out["image_size"] == (64, 64) and out["hw_c"] == (8, 8)
        assert out["feat_f"].shape == (B, cf, 32, 32)
        assert out["obj_feat_f"].shape == (B, M, cf) and out["obj_pts3d"].shape == (B, M, 3)
        assert out["feat_c_i"].shape == (B, Nc, cc)
        assert [p.shape for p in out["prune_idx"]] == [(B, 32), (B, 16)]
        assert out["kept_idx"].shape == (B, 16) and out["kept_mask"].shape == (B, 16)
        assert out["feat_c_o"].shape == (B, 16, cc) and out["obj_score"].shape == (B, 16)
        assert "conf_matrix" not in out  # eval: streaming
        km = out["match_batch"].numel()
        for k, shape in (("match_idx_i", (km,)), ("match_idx_o", (km,)), ("match_conf", (km,)),
                         ("match_kpts2d_c", (km, 2)), ("match_kpts2d", (km, 2)), ("match_pts3d", (km, 3)),
                         ("fine_expec", (km, 3))):
            assert out[k].shape == shape, k
        # consistency of the indices
        b = out["match_batch"]
        assert torch.equal(out["match_idx_o"], out["kept_idx"][b, out["match_idx_kept"]])
        assert torch.equal(out["match_pts3d"], out["obj_pts3d"][b, out["match_idx_o"]])
        assert out["obj_mask"][b, out["match_idx_o"]].all()
        torch.testing.assert_close(out["match_kpts2d_c"], cell_centres(8, 8, 8)[out["match_idx_i"]])
        assert (out["match_kpts2d"] - out["match_kpts2d_c"]).abs().max() <= 4.0 + 1e-4

    def test_dense_training_keys(self):
        model = tiny()
        batch = model_batch(B=2)
        out = model(batch)
        assert out["conf_matrix"].shape == (2, 64, 16) and out["conf_matrix"].requires_grad
        # padded points have zero confidence
        assert (out["conf_matrix"] * (~out["kept_mask"])[:, None, :]).abs().max() == 0
        assert out["ref_idx_o"].shape == (2, 16) and out["dT"].shape == (2, 2) and out["dz"].shape == (2,)
        assert out["R_refined"].shape == (2, 3, 3) and out["t_refined"].shape == (2, 3)
        assert out["zoom_logits"].shape == (2, 10) and out["ref_map"].shape == (2, 6, 8, 8)

    def test_template_and_precomputed_agree(self):
        model = tiny().eval()
        batch = model_batch(B=2, p_valid=0.7)
        with torch.no_grad():
            a = model(batch)
            b = model(precomputed(model, batch))
        for k, v in tensors_of(a).items():
            assert_close_scaled(b[k], v, msg=k)

    def test_onepose_layers(self):
        model = tiny(transformer={"layer_type": "onepose"}).eval()
        with torch.no_grad():
            out = model(model_batch(B=1))
        assert out["kept_idx"].shape == (1, 16)


class TestPruning:
    @pytest.mark.parametrize("keep", [(0.5, 0.5), (0.75, 10), (40, 0.3)])
    def test_exact_counts(self, keep):
        model = tiny(transformer={"prune_keep": keep}).eval()
        with torch.no_grad():
            out = model(model_batch(B=2))
        m1 = num_kept(keep[0], 64)
        m2 = num_kept(keep[1], m1)
        assert [p.shape[1] for p in out["prune_idx"]] == [m1, m2]
        first, second = out["prune_idx"]
        for b in range(2):
            assert set(second[b].tolist()) <= set(first[b].tolist())  # nested
            assert torch.equal(second[b], second[b].sort().values)  # ascending original indices

    def test_valid_points_first(self):
        model = tiny().eval()
        batch = model_batch(B=2, p_valid=0.3)
        with torch.no_grad():
            out = model(batch)
        mask = batch["template_mask"].reshape(2, -1)
        for b in range(2):
            n_valid = int(mask[b].sum())
            assert int(out["kept_mask"][b].sum()) == min(16, n_valid)

    def test_gt_points_kept_in_training(self):
        batch = model_batch(B=2)
        gt = [set(g[g >= 0].tolist()) for g in batch["gt_match"]]
        assert all(0 < len(s) <= 16 for s in gt)
        out = tiny()(batch)
        for b in range(2):
            assert gt[b] <= set(out["kept_idx"][b].tolist())

    def test_gt_points_not_forced_when_the_option_is_off(self):
        """prune_keep_gt=False: the GT matches change nothing in the pruning (the same points are kept as for
        the batch without them), and here that drops some GT points that the option would keep."""
        batch = model_batch(B=2)
        gt = [set(g[g >= 0].tolist()) for g in batch["gt_match"]]
        no_gt = {k: v for k, v in batch.items() if k != "gt_match"}
        model = tiny(transformer={"prune_keep_gt": False})   # training mode, as the forced pruning needs
        with torch.no_grad():
            off, plain = model(batch), model(no_gt)
        assert torch.equal(off["kept_idx"], plain["kept_idx"])
        for a, b in zip(off["prune_idx"], plain["prune_idx"]):
            assert torch.equal(a, b)
        assert any(not gt[b] <= set(off["kept_idx"][b].tolist()) for b in range(2))

    def test_early_stop_returns_the_pruning_score(self):
        """forward(layers=k): layer k's pruning score over the points it ran on, the one the full forward prunes by
        (its top-k are the points the k-th pruning keeps)."""
        model = tiny().eval()
        batch = model_batch(B=2)
        with torch.no_grad():
            full = model(batch)
            s1, s2 = model(batch, layers=1), model(batch, layers=2)
        assert "match_idx_o" not in s1 and s1["obj_score"].shape == (2, 64)
        assert torch.equal(s1["kept_idx"], torch.arange(64).expand(2, 64))
        assert torch.equal(s2["kept_idx"], full["prune_idx"][0]) and len(s2["prune_idx"]) == 1
        for s, kept in ((s1, full["prune_idx"][0]), (s2, full["prune_idx"][1])):
            top = torch.topk(s["obj_score"], kept.shape[1], dim=1).indices.sort(dim=1).values
            assert torch.equal(s["kept_idx"].gather(1, top), kept)
        assert torch.equal(s1["backbone_feats"][0], full["backbone_feats"][0])

    @pytest.mark.parametrize("bad", [0, 3, True, 1.0])
    def test_early_stop_bad_layers(self, bad):
        model = tiny().eval()
        with pytest.raises(ValueError, match="layers: expected None or an int in \\[1, 2\\]"):
            model(model_batch(B=1), layers=bad)
        with pytest.raises(ValueError, match="layers: stopping early is for inference"):
            tiny().train()(model_batch(B=1), layers=1)

    def test_score_is_confidence_column_sum(self):
        """At the last layer obj_score is the column sum of the dense P."""
        model = tiny()
        out = model(model_batch(B=1))
        torch.testing.assert_close(out["obj_score"], out["conf_matrix"].detach().sum(1))


class TestGradients:
    @pytest.mark.parametrize("layer_type", ["io", "onepose"])
    def test_every_parameter(self, layer_type):
        model = tiny(transformer={"layer_type": layer_type})
        batch = model_batch(B=2)
        losses = PoseMatcherLoss()(model(batch), batch)
        assert all(float(losses[k]) > 0 for k in ("loss_c", "loss_f2d", "loss_f3d", "loss_z", "loss_2d"))
        losses["loss"].backward()
        dead = [n for n, p in model.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
        assert dead == []


class TestDeterminism:
    def test_eval_deterministic(self):
        model = tiny().eval()
        batch = model_batch(B=2)
        with torch.no_grad():
            a, b = model(batch), model(batch)
        for k, v in tensors_of(a).items():
            assert torch.equal(v, b[k]), k

    def test_image_feats_skip_the_backbone(self, monkeypatch):
        """A forward's backbone_feats given back as image_feats (e.g. a second pass over other object points):
        the backbone does not run again and every output is the same."""
        model = tiny().eval()
        data = precomputed(model, model_batch(B=2))
        with torch.no_grad():
            a = model(data)
            calls = []
            real = model.backbone.forward
            monkeypatch.setattr(model.backbone, "forward", lambda x: calls.append(1) or real(x))
            b = model({**data, "image_feats": a["backbone_feats"]})
        assert not calls
        for k, v in tensors_of(a).items():
            assert torch.equal(v, b[k]), k
        fc, ff = a["backbone_feats"]
        assert fc.shape[-2:] == (data["image"].shape[2] // 8, data["image"].shape[3] // 8)
        assert ff.shape[-2:] == (data["image"].shape[2] // 2, data["image"].shape[3] // 2)

    def test_bad_image_feats(self):
        model = tiny().eval()
        batch = model_batch(B=2)
        data = precomputed(model, batch)
        with torch.no_grad():
            fc, ff = model(data)["backbone_feats"]
            for bad, exc in (((fc[:1], ff), ValueError), ((fc, ff[..., :-2]), ValueError), ((fc,), TypeError),
                             ("feats", TypeError)):
                with pytest.raises(exc, match="image_feats"):
                    model({**data, "image_feats": bad})
            with pytest.raises(ValueError, match="image_feats"):      # templates: the backbone must run on them
                model({**batch, "image_feats": (fc, ff)})
        with pytest.raises(ValueError, match="image_feats"):          # training
            model.train()({**data, "image_feats": (fc, ff)})

    def test_input_not_mutated(self):
        model = tiny()
        batch = model_batch(B=2)
        before = copy.deepcopy(batch)
        out = model(batch)
        PoseMatcherLoss()(out, batch)["loss"].backward()
        assert set(batch) == set(before)
        for k, v in before.items():
            assert torch.equal(batch[k], v), k


@pytest.fixture(scope="module")
def model():
    return tiny().eval()


class TestBadInput:

    def _raises(self, model, data, exc, key):
        with pytest.raises(exc, match=key):
            with torch.no_grad():
                model(data)

    def test_size_not_divisible(self, model):
        d = model_batch(B=1)
        d["image"] = torch.rand(1, 3, 60, 64)
        self._raises(model, d, ValueError, "image: expected height and width divisible by 8")

    def test_template_size_not_divisible(self, model):
        d = model_batch(B=1)
        d["template_images"] = torch.rand(1, 2, 3, 64, 62)
        self._raises(model, d, ValueError, "template_images: expected height and width divisible by 8")

    def test_wrong_channels(self, model):
        d = model_batch(B=1)
        d["image"] = torch.rand(1, 4, 64, 64)
        self._raises(model, d, ValueError, "image: expected 3 channels")
        d = model_batch(B=1)
        d["template_images"] = torch.rand(1, 2, 1, 64, 64)
        self._raises(model, d, ValueError, "template_images: expected 3 channels")

    def test_empty_point_cloud(self, model):
        d = model_batch(B=1)
        d["template_kpts"] = torch.zeros(1, 2, 0, 2)
        d["template_pts3d"] = torch.zeros(1, 2, 0, 3)
        d["template_mask"] = torch.zeros(1, 2, 0, dtype=torch.bool)
        self._raises(model, d, ValueError, "template_kpts: empty point cloud")
        p = precomputed(model, model_batch(B=2))
        p = {**p, "obj_feat_c": p["obj_feat_c"][:, :0], "obj_feat_f": p["obj_feat_f"][:, :0],
             "obj_pts3d": p["obj_pts3d"][:, :0], "obj_mask": p["obj_mask"][:, :0]}
        self._raises(model, p, ValueError, "obj_feat_c: empty point cloud")

    def test_all_points_masked(self, model):
        d = model_batch(B=2)
        d["template_mask"] = d["template_mask"].clone()
        d["template_mask"][1] = False
        self._raises(model, d, ValueError, r"template_mask: empty point cloud .* \[1\]")

    def test_mismatched_batch(self, model):
        d = model_batch(B=2)
        d["template_images"] = d["template_images"][:1]
        self._raises(model, d, ValueError, "template_images: expected batch B = 2")
        d = model_batch(B=2)
        d["template_pts3d"] = d["template_pts3d"][:, :, :5]
        self._raises(model, d, ValueError, "template_pts3d: expected shape")
        p = precomputed(model, model_batch(B=2))
        p["obj_pts3d"] = p["obj_pts3d"][:1]
        self._raises(model, p, ValueError, "obj_pts3d: expected shape")

    def test_wrong_feature_width(self, model):
        p = precomputed(model, model_batch(B=1))
        p["obj_feat_c"] = torch.zeros(1, 64, 31)
        self._raises(model, p, ValueError, r"obj_feat_c: expected shape \[B, M, Cc\] = \[1, \*, 32\]")

    def test_types(self, model):
        self._raises(model, [1, 2], TypeError, "data")
        d = model_batch(B=1)
        d["template_mask"] = d["template_mask"].float()
        self._raises(model, d, TypeError, "template_mask: expected a bool tensor")
        d = model_batch(B=1)
        d["image"] = d["image"].numpy()
        self._raises(model, d, TypeError, "image: expected a torch.Tensor")

    def test_key_sets(self, model):
        self._raises(model, {"image": torch.rand(1, 3, 64, 64)}, ValueError, "got neither")
        d = model_batch(B=1)
        both = {**precomputed(model, d), "template_images": d["template_images"]}
        self._raises(model, both, ValueError, "got both")
        d = model_batch(B=1)
        del d["template_kpts"]
        self._raises(model, d, ValueError, "template_kpts: missing key")

    def test_gt_and_pose_keys(self, model):
        d = model_batch(B=1)
        d["gt_match"] = torch.full((1, 64), 64)
        self._raises(model, d, ValueError, "gt_match: expected values in")
        d = model_batch(B=1)
        del d["K"]
        self._raises(model, d, ValueError, "K: missing")

    def test_extract_template_features(self, model):
        with pytest.raises(ValueError, match="kpts: expected shape"):
            model.extract_template_features(torch.rand(2, 3, 64, 64), torch.rand(3, 5, 2))
        with pytest.raises(ValueError, match="images: expected height and width"):
            model.extract_template_features(torch.rand(2, 3, 63, 64), torch.rand(2, 5, 2))

    def test_build_model(self, tmp_path):
        with pytest.raises(ValueError, match="preset"):
            build_model("big")
        with pytest.raises(TypeError, match="preset"):
            build_model(3)
        with pytest.raises(ValueError, match="weights: no such file"):
            build_model("cpu_small", weights=tmp_path / "none.safetensors")


class TestSyntheticCorrespondence:
    def test_template_of_the_query_matches_its_cells(self):
        """Object points = the back-projected query cells, features sampled from the same image at the cell
        centres: the template features are exactly the query's coarse tokens, and on such features the coarse
        matcher recovers the cells (the >= 95% bar on discriminative features is in test_modules)."""
        model = tiny().eval()
        img = torch.rand(1, 3, 64, 64)
        centers = cell_centres(8, 8, 8)[None]
        with torch.no_grad():
            fc, ff = model.backbone(img)
            t = model.extract_template_features(img, centers)
        torch.testing.assert_close(t["feat_c"], fc.flatten(2).transpose(1, 2), atol=1e-6, rtol=0)
        fine_at_centres = torch.nn.functional.interpolate(ff, scale_factor=0.25, mode="bilinear",
                                                          align_corners=False)  # fine cells 4j+1.5 = pixel 8j+3.5
        assert_close_scaled(t["feat_f"], fine_at_centres.flatten(2).transpose(1, 2))
        m = model.coarse_matcher(t["feat_c"], t["feat_c"], dense=False)["matches"]
        assert torch.equal(m.idx_i, m.idx_o)  # only ever the true cell


class TestKernelSwitch:
    @requires_core
    @pytest.mark.parametrize("train", [True, False])
    def test_same_outputs_and_grads(self, train, monkeypatch):
        a = tiny()
        b = build_model(tiny_model_config(), use_kernels=False)
        b.load_state_dict(a.state_dict())
        assert a.use_kernels and not b.use_kernels
        assert {m.backend for m in b.modules() if hasattr(m, "backend")} == {"torch"}
        assert {m.backend for m in a.modules() if hasattr(m, "backend")} == {"auto"}
        batch = model_batch(B=2)
        a.train(train)
        b.train(train)
        calls = count_core_calls(monkeypatch)
        ob = b(batch)
        assert not calls, f"the torch path called the kernels: {dict(calls)}"
        oa = a(batch)
        # the kernel path ran the kernels: the IO-Layers' attention, and at inference the matcher and the pruning
        assert calls["io_attention_fwd"] > 0, dict(calls)
        if not train:
            # every matcher call went to the kernel: each pruned layer's score and the final matching
            L = len(a.layers)
            assert calls["dual_softmax_match"] == L and calls["topk_prune"] == L - 1, dict(calls)
        for k, v in tensors_of(oa).items():
            torch.testing.assert_close(ob[k], v, atol=1e-4, rtol=1e-4, msg=k)
        if train:
            crit = PoseMatcherLoss()
            crit(oa, batch)["loss"].backward()
            crit(ob, batch)["loss"].backward()
            pb = dict(b.named_parameters())
            for n, p in a.named_parameters():
                torch.testing.assert_close(pb[n].grad, p.grad, atol=1e-4, rtol=1e-4, msg=n)

    def test_switch_propagates(self):
        m = tiny()
        m.use_kernels = False
        assert {x.backend for x in m.modules() if hasattr(x, "backend")} == {"torch"}


class TestAutocast:
    def test_bf16_channels_last_training_step(self, monkeypatch):
        """Under CPU autocast bf16 with a channels_last model, the attention/matching ops get float32 inputs
        (the C++ kernels' dtypes) and the step gives a finite loss and gradients."""
        from posematcher import ops

        seen = []
        real = ops.io_attention

        def spy(*args, **kw):
            seen.append({a.dtype for a in args if isinstance(a, torch.Tensor) and a.is_floating_point()})
            return real(*args, **kw)

        monkeypatch.setattr(ops, "io_attention", spy)
        model = tiny().to(memory_format=torch.channels_last)
        batch = model_batch(B=2)
        batch["image"] = batch["image"].contiguous(memory_format=torch.channels_last)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out = model(batch)
            loss = PoseMatcherLoss()(out, batch)["loss"]
        loss.backward()
        assert seen and all(s == {torch.float32} for s in seen)
        assert torch.isfinite(loss)
        assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)
        assert out["conf_matrix"].dtype == torch.float32


class TestRefine:
    def test_refine_after_forward(self):
        model = tiny().eval()
        batch = model_batch(B=2)
        data = {k: v for k, v in batch.items() if k not in ("R_init", "t_init")}
        with torch.no_grad():
            pred = model(data)
            assert "dT" not in pred
            r = model.refine(pred, batch["K"], batch["R_init"], batch["t_init"])
        n = torch.bincount(pred["match_batch"], minlength=2).clamp(max=16)
        assert r["ref_mask"].sum(1).tolist() == n.tolist()  # top matches, no GT padding at inference
        assert r["R_refined"].shape == (2, 3, 3) and r["t_refined"].shape == (2, 3)
        with pytest.raises(ValueError, match="t_init"):
            model.refine(pred, batch["K"], batch["R_init"], batch["t_init"][:1])

    def test_unused_slots_are_skipped(self):
        """Fewer matches than refiner.num_matches: the refiner runs on the used slots only; the result equals the
        refiner on all (masked) slots, and the unused slots are zeros / False."""
        model = tiny().eval()
        batch = model_batch(B=2)
        data = {k: v for k, v in batch.items() if k not in ("R_init", "t_init")}
        with torch.no_grad():
            pred = model(data)
            r = model.refine(pred, batch["K"], batch["R_init"], batch["t_init"])
            sel, msk = r["ref_idx_o"], r["ref_mask"]
            assert 0 < int(msk.sum(1).max()) < sel.shape[1]                 # some slots unused
            cf = pred["obj_feat_f"].shape[-1]
            full = model.refiner(pred["feat_f"], pred["image_size"], batch["K"], batch["R_init"], batch["t_init"],
                                 pred["obj_pts3d"].gather(1, sel[..., None].expand(-1, -1, 3)),
                                 pred["obj_feat_f"].gather(1, sel[..., None].expand(-1, -1, cf)), msk)
        for k in ("center", "valid", "expec", "kpts"):
            assert r["ref_" + k].shape == full[k].shape
            assert_close_scaled(r["ref_" + k], full[k], msg=k)
            assert not r["ref_" + k][~msk].any(), k
        for k in ("map", "dT", "dz", "zoom_logits"):
            assert_close_scaled(r["ref_" + k] if k == "map" else r[k], full[k], msg=k)

    def test_gt_padding_in_training(self):
        model = tiny()
        batch = model_batch(B=2)
        out = model(batch)
        gt = batch["gt_match"]
        for b in range(2):
            cand = set(gt[b][gt[b] >= 0].tolist())  # GT-matched (all visible and kept here)
            on = out["match_batch"] == b
            order = torch.sort(out["match_conf"][on], descending=True, stable=True).indices
            pred = out["match_idx_o"][on][order][:16].tolist()
            chosen = out["ref_idx_o"][b][out["ref_mask"][b]].tolist()
            assert chosen[:len(pred)] == pred  # the top matches first
            assert set(chosen[len(pred):]) <= cand - set(pred)  # then GT padding
            assert len(chosen) == min(16, len(pred) + len(cand - set(pred)))

    def test_disabled(self):
        model = tiny(refiner={"enabled": False}).eval()
        with torch.no_grad():
            pred = model(model_batch(B=1))
        assert "dT" not in pred
        with pytest.raises(ValueError, match="refiner.enabled"):
            model.refine(pred, torch.eye(3)[None], torch.eye(3)[None], torch.zeros(1, 3))


class TestObjectCache:
    """encode_object: the query-independent object side computed once; forward with it gives the same outputs."""

    @pytest.mark.parametrize("layer_type", ["io", "onepose"])
    def test_same_outputs_as_without(self, layer_type):
        model = tiny(transformer={"layer_type": layer_type}).eval()
        data = precomputed(model, model_batch(B=2, p_valid=0.7))
        with torch.inference_mode():
            cache = model.encode_object(data)
            a = model(data)
            b = model({**data, "obj_cache": cache})
            c = model({**data, "obj_cache": cache, "image": data["image"].flip(-1)})  # another query, same cache
            d = model({**data, "image": data["image"].flip(-1)})
            ra = model.refine(a, data["K"], data["R_init"], data["t_init"])
            rb = model.refine(b, data["K"], data["R_init"], data["t_init"])
        assert (cache["layer0"] is None) == (layer_type == "onepose")
        assert a["match_conf"].numel() > 0
        for x, y in ((a, b), (d, c), (ra, rb)):
            for k, v in tensors_of(x).items():
                assert torch.equal(v, y[k]), k

    def test_prepared_first_layer_matches_the_fused_one(self):
        """Eval mode runs layer 0 as IOLayer.forward_prepared; it agrees with the training-mode fused layer."""
        model = tiny()
        data = precomputed(model, model_batch(B=2, p_valid=0.7))
        with torch.no_grad():
            obj_c, pts, mask = data["obj_feat_c"], data["obj_pts3d"], data["obj_mask"]
            x_o = model.pe3d(obj_c, pts, mask)
            x_i = torch.randn(2, 64, obj_c.shape[-1])
            layer = model.layers[0]
            a_i, a_o = layer(x_i, x_o, None, mask)
            b_i, b_o = layer.forward_prepared(x_i, layer.prepare_object(x_o, mask))
        assert_close_scaled(b_i, a_i)
        assert_close_scaled(b_o[mask], a_o[mask])

    @requires_core
    def test_kernel_and_torch_caches_agree(self, monkeypatch):
        a = tiny().eval()
        b = build_model(tiny_model_config(), use_kernels=False).eval()
        b.load_state_dict(a.state_dict())
        data = precomputed(a, model_batch(B=2, p_valid=0.7))
        calls = count_core_calls(monkeypatch)
        with torch.inference_mode():
            ob = b({**data, "obj_cache": b.encode_object(data)})
            assert not calls, dict(calls)
            oa = a({**data, "obj_cache": a.encode_object(data)})
        L = len(a.layers)
        assert calls["dual_softmax_match"] == L and calls["io_attention_fwd"] + calls["linear_attention_fwd"] > 0, \
            dict(calls)
        for k, v in tensors_of(oa).items():
            torch.testing.assert_close(ob[k], v, atol=1e-4, rtol=1e-4, msg=k)

    def test_stale_or_foreign_cache_is_refused(self):
        model = tiny().eval()
        data = precomputed(model, model_batch(B=1))
        with torch.inference_mode():
            cache = model.encode_object(data)
        assert model.cache_is_current(cache)
        other = {**data, "obj_feat_c": data["obj_feat_c"].clone(), "obj_cache": cache}
        with pytest.raises(ValueError, match="obj_cache: encoded from other"):
            model(other)
        with pytest.raises(ValueError, match="obj_cache: stale"):
            tiny().eval()({**data, "obj_cache": cache})                      # another model
        model.use_kernels = False
        with pytest.raises(ValueError, match="obj_cache: stale"):
            model({**data, "obj_cache": cache})
        model.use_kernels = True
        with torch.no_grad():
            model.layers[0].object.qkv.weight.mul_(1.01)                    # weights changed in place
        assert not model.cache_is_current(cache)
        with pytest.raises(ValueError, match="obj_cache: stale"):
            model({**data, "obj_cache": cache})
        model.train()
        with pytest.raises(ValueError, match="inference"):
            model({**data, "obj_cache": cache})
        with pytest.raises(ValueError, match="eval"):
            model.encode_object(data)

    def test_bad_input(self):
        model = tiny().eval()
        batch = model_batch(B=1)
        data = precomputed(model, batch)
        with pytest.raises(TypeError, match="obj_cache"):
            model({**data, "obj_cache": {"x": 1}})
        with pytest.raises(ValueError, match="obj_cache: given without"):
            model({**batch, "obj_cache": {"key": None, "x_o": None}})
        with pytest.raises(ValueError, match="obj_pts3d"):
            model.encode_object({"obj_feat_c": data["obj_feat_c"]})
        with pytest.raises(ValueError, match="obj_feat_c"):
            model.encode_object({**data, "obj_feat_c": data["obj_feat_c"][..., :5]})
        with pytest.raises(TypeError, match="data"):
            model.encode_object([1, 2])


class TestWeights:
    def test_round_trip(self, tmp_path):
        a = tiny().eval()
        path = tmp_path / "w.safetensors"
        a.save_weights(path)
        b = build_model(tiny_model_config(), weights=path).eval()
        batch = model_batch(B=1)
        with torch.no_grad():
            oa, ob = a(batch), b(batch)
        for k, v in tensors_of(oa).items():
            assert torch.equal(v, ob[k]), k

    def test_config_mismatch(self, tmp_path):
        path = tmp_path / "w.safetensors"
        tiny().save_weights(path)
        with pytest.raises(ValueError, match="weights: .* differs"):
            build_model(tiny_model_config(coarse={"temperature": 0.2}), weights=path)

    def test_state_free_fields_may_differ(self, tmp_path):
        # the match threshold (inference-only) and the pruning's GT protection (training-only) leave the state
        # dict as it is: such a file loads
        path = tmp_path / "w.safetensors"
        tiny().save_weights(path)
        m = build_model(tiny_model_config(coarse={"threshold": 0.01}, transformer={"prune_keep_gt": False}),
                        weights=path)
        assert m.config.coarse.threshold == 0.01 and m.config.transformer.prune_keep_gt is False

    def test_config_kept(self):
        assert isinstance(tiny().config, PoseMatcherConfig)
