import math

import pytest
import torch

from posematcher import ops
from posematcher.grid import cell_centres
from posematcher.model import (CoarseMatcher, FineMatcher, IOLayer, OnePoseLayer, PositionEncoding3D,
                               PositionEncodingSine2D, ResNetFPN, coarse_expectation, correlation_refine)
from posematcher.model._utils import (run_fp32, sample_points, sample_windows,
                                      spatial_expectation)
from tests.tolerance import assert_close_scaled


class TestResNetFPN:
    @pytest.mark.parametrize("dims", [(8, 16, 32), (32, 64, 96)])
    def test_shapes(self, dims):
        net = ResNetFPN(dims[0], dims)
        fc, ff = net(torch.rand(2, 3, 64, 48))
        assert fc.shape == (2, dims[2], 8, 6) and ff.shape == (2, dims[0], 32, 24)

    def test_paper_widths(self):
        net = ResNetFPN(128, (128, 196, 256)).eval()
        with torch.no_grad():
            fc, ff = net(torch.rand(1, 3, 32, 32))
        assert fc.shape == (1, 256, 4, 4) and ff.shape == (1, 128, 16, 16)

    def test_grayscale(self):
        net = ResNetFPN(8, (8, 16, 32), grayscale=True).eval()
        assert net.conv1.in_channels == 1
        rgb = torch.rand(1, 3, 32, 32)
        gray = (rgb * torch.tensor([0.299, 0.587, 0.114]).view(1, 3, 1, 1)).sum(1, keepdim=True)
        with torch.no_grad():
            a, b = net(rgb), net(gray)
        torch.testing.assert_close(a[0], b[0])
        torch.testing.assert_close(a[1], b[1])

    def test_channels_last_same(self):
        net = ResNetFPN(8, (8, 16, 32)).eval()
        x = torch.rand(1, 3, 32, 32)
        with torch.no_grad():
            a = net(x)
            net = net.to(memory_format=torch.channels_last)
            b = net(x.contiguous(memory_format=torch.channels_last))
        assert_close_scaled(a[0], b[0])
        assert_close_scaled(a[1], b[1])


def _loftr_pe(d_model, max_shape):
    """LoFTR's PositionEncodingSine (temp_bug_fix=True), verbatim."""
    pe = torch.zeros((d_model, *max_shape))
    y_position = torch.ones(max_shape).cumsum(0).float().unsqueeze(0)
    x_position = torch.ones(max_shape).cumsum(1).float().unsqueeze(0)
    div_term = torch.exp(torch.arange(0, d_model // 2, 2).float() * (-math.log(10000.0) / (d_model // 2)))
    div_term = div_term[:, None, None]
    pe[0::4, :, :] = torch.sin(x_position * div_term)
    pe[1::4, :, :] = torch.cos(x_position * div_term)
    pe[2::4, :, :] = torch.sin(y_position * div_term)
    pe[3::4, :, :] = torch.cos(y_position * div_term)
    return pe.unsqueeze(0)


class TestPositionEncoding:
    def test_sine_matches_loftr(self):
        pe = PositionEncodingSine2D(32)
        torch.testing.assert_close(pe.encoding(6, 9), _loftr_pe(32, (6, 9)))
        x = torch.randn(2, 32, 6, 9)
        torch.testing.assert_close(pe(x), x + _loftr_pe(32, (6, 9)))

    def test_sine_bad(self):
        with pytest.raises(ValueError, match="d_model"):
            PositionEncodingSine2D(30)
        with pytest.raises(ValueError, match="x: expected shape"):
            PositionEncodingSine2D(8)(torch.zeros(1, 4, 2, 2))

    def test_3d_normalisation(self):
        pts = torch.tensor([[[0.0, 0, 0], [100, 20, 10], [50, 10, 5], [1e6, -1e6, 3e5]]])
        mask = torch.tensor([[True, True, True, False]])
        n = PositionEncoding3D.normalize(pts, mask)
        assert n[0, :3].abs().max() == pytest.approx(1.0)
        torch.testing.assert_close(n[0, 2], torch.zeros(3))  # the box centre
        # scale invariance: the template's extent is divided out
        torch.testing.assert_close(PositionEncoding3D.normalize(pts * 7 + 3, mask)[:, :3], n[:, :3])

    def test_3d_forward(self):
        pe = PositionEncoding3D(16, (8, 8))
        f = torch.randn(2, 5, 16)
        pts = torch.randn(2, 5, 3) * 40
        out = pe(f, pts)
        assert out.shape == f.shape
        torch.testing.assert_close(out - f, pe.mlp(PositionEncoding3D.normalize(pts)))


class TestIOLayer:
    def _inputs(self, B=2, N=12, M=7, C=16, seed=0):
        g = torch.Generator().manual_seed(seed)
        mask_o = torch.ones(B, M, dtype=torch.bool)
        mask_o[1, -3:] = False
        return torch.randn(B, N, C, generator=g), torch.randn(B, M, C, generator=g), mask_o

    def test_shapes(self):
        layer = IOLayer(16, 4)
        xi, xo, mo = self._inputs()
        a, b = layer(xi, xo, None, mo)
        assert a.shape == xi.shape and b.shape == xo.shape

    def test_matches_manual(self):
        """Q/K/V once per modality; cross attention uses the other modality's K and V; one merge of
        [self, cross] per modality."""
        layer = IOLayer(16, 4)
        xi, xo, mo = self._inputs()
        B, N, C = xi.shape
        M = xo.shape[1]
        qi, ki, vi = layer.image.qkv(xi).view(B, N, 3, 4, 4).unbind(2)
        qo, ko, vo = layer.object.qkv(xo).view(B, M, 3, 4, 4).unbind(2)
        si = ops.linear_attention_ref(qi, ki, vi)
        ci = ops.linear_attention_ref(qi, ko, vo, None, mo)
        so = ops.linear_attention_ref(qo, ko, vo, mo, mo)
        co = ops.linear_attention_ref(qo, ki, vi, mo, None)

        def upd(br, x, s, c):
            L = x.shape[1]
            m = br.norm1(br.merge(torch.cat([s.reshape(B, L, C), c.reshape(B, L, C)], -1)))
            return x + br.norm2(br.mlp(torch.cat([x, m], -1)))

        a, b = layer(xi, xo, None, mo)
        torch.testing.assert_close(a, upd(layer.image, xi, si, ci))
        torch.testing.assert_close(b, upd(layer.object, xo, so, co))

    def test_same_input_state(self):
        """The object update reads the image's input state: the image's merge/MLP/norm weights do not
        affect it (no sequential dependency)."""
        layer = IOLayer(16, 4)
        xi, xo, mo = self._inputs()
        _, b0 = layer(xi, xo, None, mo)
        with torch.no_grad():
            for mod in (layer.image.merge, layer.image.mlp, layer.image.norm1, layer.image.norm2):
                for p in mod.parameters():
                    p.add_(torch.randn_like(p))
        a1, b1 = layer(xi, xo, None, mo)
        torch.testing.assert_close(b1, b0)

    def test_modality_weights_distinct(self):
        layer = IOLayer(16, 4)
        names = {n for n, _ in layer.named_parameters()}
        assert {"image.qkv.weight", "object.qkv.weight", "image.merge.weight", "object.merge.weight"} <= names
        assert layer.image.qkv.weight.data_ptr() != layer.object.qkv.weight.data_ptr()

    def test_padded_points_ignored(self):
        layer = IOLayer(16, 4)
        xi, xo, mo = self._inputs()
        a0, b0 = layer(xi, xo, None, mo)
        xo2 = xo.clone()
        xo2[1, -3:] = 1e3 * torch.randn(3, 16)
        a1, b1 = layer(xi, xo2, None, mo)
        torch.testing.assert_close(a1, a0)
        torch.testing.assert_close(b1[mo], b0[mo])


class TestOnePoseLayer:
    def test_shapes_and_sharing(self):
        layer = OnePoseLayer(16, 4)
        xi, xo = torch.randn(1, 9, 16), torch.randn(1, 5, 16)
        a, b = layer(xi, xo)
        assert a.shape == xi.shape and b.shape == xo.shape
        # one self and one cross EncoderLayer shared by both modalities
        assert sum(p.numel() for p in layer.parameters()) == 2 * sum(
            p.numel() for p in layer.self_layer.parameters())

    def test_padded_points_ignored(self):
        layer = OnePoseLayer(16, 4)
        xi, xo = torch.randn(1, 9, 16), torch.randn(1, 5, 16)
        mo = torch.tensor([[True, True, True, False, False]])
        a0, b0 = layer(xi, xo, None, mo)
        xo[0, 3:] = 100.0
        a1, b1 = layer(xi, xo, None, mo)
        torch.testing.assert_close(a1, a0)
        torch.testing.assert_close(b1[mo], b0[mo])


def _synthetic_correspondence(B=2, hc=8, wc=8, C=32, n_extra=40, n_pad=5, seed=0):
    """Image tokens of an hc x wc grid, and object points = the back-projected cells (features equal to their
    cell's), shuffled, plus distractor points and padding."""
    g = torch.Generator().manual_seed(seed)
    N = hc * wc
    feat_i = torch.nn.functional.layer_norm(torch.randn(B, N, C, generator=g), (C,))
    perm = torch.stack([torch.randperm(N, generator=g) for _ in range(B)])
    obj = torch.cat([feat_i.gather(1, perm[..., None].expand(-1, -1, C)),
                     torch.nn.functional.layer_norm(torch.randn(B, n_extra, C, generator=g), (C,)),
                     1e3 * torch.randn(B, n_pad, C, generator=g)], dim=1)
    mask_o = torch.ones(B, N + n_extra + n_pad, dtype=torch.bool)
    mask_o[:, N + n_extra:] = False
    return feat_i, obj, mask_o, perm


class TestCoarseMatcher:
    @pytest.mark.parametrize("dense", [True, False])
    @pytest.mark.parametrize("scale", ["cosine", "sqrt_dim"])
    def test_synthetic_correspondence(self, dense, scale):
        feat_i, feat_o, mask_o, perm = _synthetic_correspondence()
        cm = CoarseMatcher(temperature=0.1, threshold=0.1, scale=scale)
        out = cm(feat_i, feat_o, None, mask_o, dense=dense)
        m = out["matches"]
        B, N = perm.shape
        truth = torch.full((B, feat_o.shape[1]), -1)
        truth[torch.arange(B)[:, None], torch.arange(N)[None].expand(B, N)] = perm
        correct = (truth[m.batch, m.idx_o] == m.idx_i).sum().item()
        assert correct >= 0.95 * B * N
        assert (m.conf >= 0.1).all() and mask_o[m.batch, m.idx_o].all()
        assert ("conf_matrix" in out) == dense

    def test_obj_score_is_column_sum(self):
        feat_i, feat_o, mask_o, _ = _synthetic_correspondence(seed=1)
        cm = CoarseMatcher()
        P = ops.dual_softmax_dense(feat_i, feat_o, 0.1, None, mask_o, scale="cosine")
        torch.testing.assert_close(cm.obj_score(feat_i, feat_o, None, mask_o, dense=True), P.sum(1))
        torch.testing.assert_close(cm.obj_score(feat_i, feat_o, None, mask_o, dense=False), P.sum(1))

    def test_dense_has_gradient(self):
        feat_i, feat_o, mask_o, _ = _synthetic_correspondence()
        feat_i.requires_grad_(True)
        out = CoarseMatcher()(feat_i, feat_o, None, mask_o, dense=True)
        out["conf_matrix"].sum().backward()
        assert feat_i.grad is not None


class TestSampling:
    def test_cell_centres_exact(self):
        fmap = torch.randn(2, 5, 4, 6)  # stride 8 of a 32 x 48 image
        c = cell_centres(4, 6, 8)
        s = sample_points(fmap, c[None].expand(2, -1, -1), (32, 48))
        torch.testing.assert_close(s, fmap.flatten(2).transpose(1, 2))

    def test_windows_centre_and_step(self):
        fmap = torch.randn(1, 3, 16, 16)  # stride 2 of 32 x 32
        centers = torch.tensor([[[8.5, 12.5]]])  # fine pixel (4, 6)
        w = sample_windows(fmap, centers, 5, 2.0, (32, 32))
        assert w.shape == (1, 1, 25, 3)
        torch.testing.assert_close(w[0, 0, 12], fmap[0, :, 6, 4])  # centre
        torch.testing.assert_close(w[0, 0, 13], fmap[0, :, 6, 5])  # one to the right = next fine pixel
        torch.testing.assert_close(w[0, 0, 7], fmap[0, :, 5, 4])  # one up

    def test_spatial_expectation(self):
        sim = torch.full((2, 25), -1e4)
        sim[0, 0] = 0.0  # top-left
        sim[1, 13] = 0.0  # right of centre
        e = spatial_expectation(sim, 5)
        torch.testing.assert_close(e[:, :2], torch.tensor([[-1.0, -1.0], [0.5, 0.0]]))
        assert (e[:, 2] < 1e-3).all()
        assert spatial_expectation(torch.zeros(1, 25), 5)[0, 2] > 1.0  # flat heatmap: large std

    def test_run_fp32_under_autocast(self):
        seen = []

        def fn(a, b, scale=1.0):
            seen.append((a.dtype, b.dtype, torch.is_autocast_enabled("cpu")))
            return a * scale

        a = torch.randn(3)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            run_fp32(fn, a.bfloat16(), a, scale=2.0)
        run_fp32(fn, a, a)
        assert seen == [(torch.float32, torch.float32, False), (torch.float32, torch.float32, False)]


class TestFineMatcher:
    def test_shapes(self):
        fm = FineMatcher(32, 16, 5, 2)
        K = 4
        batch = torch.tensor([0, 0, 1, 1])
        out = fm(torch.randn(2, 16, 32, 32), (64, 64), batch, torch.rand(K, 2) * 60, torch.randn(K, 16),
                 torch.randn(K, 32), torch.randn(K, 32))
        assert out["expec"].shape == (K, 3) and out["kpts"].shape == (K, 2) and out["radius_px"] == 4.0
        assert out["expec"][:, :2].abs().max() <= 1.0

    def test_empty(self):
        fm = FineMatcher(32, 16, 5, 2)
        e = torch.zeros(0, dtype=torch.long)
        out = fm(torch.randn(1, 16, 8, 8), (16, 16), e, torch.zeros(0, 2), torch.zeros(0, 16), torch.zeros(0, 32),
                 torch.zeros(0, 32))
        assert out["expec"].shape == (0, 3) and out["kpts"].shape == (0, 2)


class TestCorrelationRefine:
    """posematcher.model.correlation_refine: the soft-argmax of a template feature over the query's fine map."""

    @staticmethod
    def _map_with_peaks(peaks, C=16, size=64, seed=0):
        """A fine map (stride 2 of a ``size`` crop) of weak noise with one distinct feature at each peak pixel
        (crop pixels; bilinear sampling makes the fine cell centred nearest to it the maximum)."""
        g = torch.Generator().manual_seed(seed)
        fmap = 0.05 * torch.randn(1, C, size // 2, size // 2, generator=g)
        feats = torch.nn.functional.normalize(torch.randn(len(peaks), C, generator=g), dim=-1)
        for (u, v), f in zip(peaks, feats):
            j, i = int(round((u - 0.5) / 2)), int(round((v - 0.5) / 2))   # fine cell centred at 2j + 0.5
            fmap[0, :, i, j] = f * 4
        return fmap, feats

    def test_moves_to_the_peak(self):
        """Cell centres 2-3 px from the feature's pixel: the refined keypoints land within 1 px of it, closer
        than the centres were; the spread is small where the peak is sharp."""
        peaks = [(20.5, 30.5), (40.5, 12.5), (50.5, 50.5)]
        fmap, feats = self._map_with_peaks(peaks)
        centers = torch.tensor([[19.5 + 3, 27.5 + 0], [43.5 - 1, 11.5 + 3], [51.5 - 3, 51.5 - 1]])
        kp, std = correlation_refine(fmap, (64, 64), centers, feats, window=9, temperature=0.02)
        want = torch.tensor(peaks)
        err_new = (kp - want).norm(dim=1)
        assert (err_new < 1.0).all(), err_new
        assert (err_new < (centers - want).norm(dim=1)).all()
        assert kp.shape == (3, 2) and std.shape == (3,) and (std >= 0).all()

    def test_stays_in_the_window_and_flat_map_stays_put(self):
        """A constant map: the heatmap is flat, the expectation is the window's centre (no move); the output
        never leaves the window."""
        fmap = torch.ones(1, 8, 16, 16)
        c = torch.tensor([[10.0, 12.0], [3.5, 27.0]])
        kp, std = correlation_refine(fmap, (32, 32), c, torch.ones(2, 8), window=5, step_px=1.0)
        assert torch.allclose(kp[0], c[0], atol=1e-5)
        assert ((kp - c).abs() <= 2.0 + 1e-5).all() and (std > 0).all()

    def test_empty(self):
        kp, std = correlation_refine(torch.randn(1, 4, 8, 8), (16, 16), torch.zeros(0, 2), torch.zeros(0, 4))
        assert kp.shape == (0, 2) and std.shape == (0,)

    @pytest.mark.parametrize("kw,match", [
        ({"feat_f": torch.randn(2, 4, 8, 8)}, "feat_f"), ({"feat_f": torch.randn(4, 8, 8)}, "feat_f"),
        ({"centers": torch.zeros(3)}, "centers"), ({"obj_feat": torch.zeros(2, 5)}, "obj_feat"),
        ({"window": 4}, "window"), ({"window": 1}, "window"), ({"window": True}, "window"),
        ({"step_px": 0.0}, "step_px"), ({"temperature": 0}, "temperature")])
    def test_bad_input(self, kw, match):
        args = {"feat_f": torch.randn(1, 4, 8, 8), "size": (16, 16), "centers": torch.zeros(2, 2),
                "obj_feat": torch.zeros(2, 4), **kw}
        with pytest.raises(ValueError, match=match):
            correlation_refine(**args)


class TestCoarseExpectation:
    """posematcher.model.coarse_expectation: sub-cell keypoints from the 3 x 3 cells around each coarse match."""

    @staticmethod
    def _grid(hc=5, wc=6, C=16, seed=0):
        g = torch.Generator().manual_seed(seed)
        return torch.nn.functional.normalize(torch.randn(hc * wc, C, generator=g), dim=-1)

    def test_follows_the_similar_neighbour(self):
        """A point whose feature is the right-hand neighbour's: at a low temperature the keypoint is that cell's
        centre; halfway between two equal neighbours it is their midpoint; far from every neighbour it stays on the
        matched cell's centre."""
        f = self._grid()
        centres = cell_centres(5, 6, 8)
        i = torch.tensor([2 * 6 + 2])                         # cell (2, 2)
        kp = coarse_expectation(f, (5, 6), 8, i, f[2 * 6 + 3][None], temperature=0.01)
        assert torch.allclose(kp[0], centres[2 * 6 + 3], atol=1e-3)
        mix = torch.nn.functional.normalize(f[2 * 6 + 1] + f[2 * 6 + 3], dim=-1)
        f2 = f.clone()
        f2[2 * 6 + 2] = 0.0                                   # the matched cell itself neutral
        kp = coarse_expectation(f2, (5, 6), 8, i, mix[None], temperature=0.01)
        assert torch.allclose(kp[0], centres[2 * 6 + 2], atol=0.5)   # (1) and (3) pull equally: the middle
        kp = coarse_expectation(f, (5, 6), 8, i, f[i], temperature=0.01)
        assert torch.allclose(kp[0], centres[i[0]], atol=1e-3)

    def test_inside_the_window_and_the_grid(self):
        """Keypoints stay within a cell of the matched centre and inside the grid (off-grid cells left out),
        also at corner cells and a high temperature."""
        f = self._grid(seed=1)
        centres = cell_centres(5, 6, 8)
        i = torch.arange(30)
        kp = coarse_expectation(f, (5, 6), 8, i, torch.randn(30, 16), temperature=10.0)
        assert ((kp - centres[i]).abs() <= 8 + 1e-5).all()
        assert (kp >= centres.min(0).values - 1e-5).all() and (kp <= centres.max(0).values + 1e-5).all()
        assert kp[0, 0] > centres[0, 0] and kp[0, 1] > centres[0, 1]   # the corner cell's mean is pulled inwards

    def test_cardinality(self):
        f = self._grid()
        assert coarse_expectation(f, (5, 6), 8, torch.zeros(0, dtype=torch.int64), torch.zeros(0, 16)).shape == (0, 2)
        kp = coarse_expectation(f, (5, 6), 8, torch.tensor([0, 7, 29]), f[[0, 7, 29]], scale="sqrt_dim")
        assert kp.shape == (3, 2) and kp.dtype == torch.float32

    @pytest.mark.parametrize("bad, match", [({"feat_i": torch.zeros(29, 16)}, "feat_i"),
                                            ({"idx_i": torch.tensor([30])}, "idx_i"),
                                            ({"idx_i": torch.tensor([1.0])}, "idx_i"),
                                            ({"feat_o": torch.zeros(1, 8)}, "feat_o"),
                                            ({"temperature": 0.0}, "temperature"),
                                            ({"scale": "dot"}, "scale")])
    def test_exceptions(self, bad, match):
        kw = {"feat_i": self._grid(), "hw_c": (5, 6), "stride": 8, "idx_i": torch.tensor([3]),
              "feat_o": torch.zeros(1, 16), **bad}
        with pytest.raises(ValueError, match=match):
            coarse_expectation(**kw)
