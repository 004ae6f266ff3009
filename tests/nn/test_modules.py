"""posematcher.nn modules: smoke, exceptions, gradcheck (float64), kornia parity."""
from __future__ import annotations

import pytest
import torch

from posematcher.nn import DualSoftmaxMatcher, IOAttention, LinearAttention, TopKPrune, swap_linear_attention
from posematcher.ops import dual_softmax_dense, io_attention_ref, linear_attention_ref, topk_prune_ref
from tests.conftest import requires_core
from tests.factories import io_inputs, match_features, qkv, random_mask


def kornia_la():
    """kornia's linear attention module; skips the calling test (only it) when kornia is not installed."""
    return pytest.importorskip("kornia.feature.loftr.loftr_module.linear_attention",
                               reason="kornia not installed (optional test dependency)")


class TestLinearAttentionModule:
    def test_smoke(self):
        q, k, v = qkv(2, 5, 7, 3, 4)
        out = LinearAttention()(q, k, v)
        assert out.shape == (2, 5, 3, 4)
        torch.testing.assert_close(out, linear_attention_ref(q, k, v))

    @requires_core
    def test_uses_core_on_cpu(self):
        q, k, v = qkv(1, 4, 6, 2, 8, requires_grad=True)
        assert "Core" in type(LinearAttention()(q, k, v).grad_fn).__name__

    def test_eps_is_used(self):
        q, k, v = qkv(1, 4, 6, 2, 8)
        a, b = LinearAttention(eps=1e-6)(q, k, v), LinearAttention(eps=10.0)(q, k, v)
        torch.testing.assert_close(b, linear_attention_ref(q, k, v, eps=10.0))
        assert (a - b).abs().max() > 1e-3

    def test_half_precision_in_float32(self):
        q, k, v = qkv(1, 5, 6, 2, 4)
        out = LinearAttention()(q.bfloat16(), k.bfloat16(), v.bfloat16())
        assert out.dtype == torch.bfloat16
        torch.testing.assert_close(out.float(), linear_attention_ref(*(t.bfloat16().float() for t in (q, k, v))),
                                   atol=1e-2, rtol=1e-2)

    def test_float_masks_like_kornia(self):
        q, k, v = qkv(2, 5, 7, 2, 4)
        qm, km = random_mask(2, 5, 0.6, seed=1, min_valid=1), random_mask(2, 7, 0.6, seed=2, min_valid=1)
        torch.testing.assert_close(LinearAttention()(q, k, v, qm.float(), km.long()),
                                   LinearAttention()(q, k, v, qm, km))

    def test_exceptions(self):
        q, k, v = qkv(1, 4, 6, 2, 8)
        with pytest.raises(TypeError, match="q"):
            LinearAttention()(q.numpy(), k, v)
        with pytest.raises(ValueError, match="k"):
            LinearAttention()(q, k[:, :, :1], v)
        with pytest.raises(ValueError, match="kv_mask"):
            LinearAttention()(q, k, v, kv_mask=torch.ones(1, 5, dtype=torch.bool))

    def test_gradcheck(self):
        q, k, v = qkv(1, 3, 4, 2, 3, dtype=torch.float64, requires_grad=True)
        qm, km = torch.tensor([[True, False, True]]), torch.tensor([[True, True, False, True]])
        assert torch.autograd.gradcheck(lambda a, b, c: LinearAttention()(a, b, c, qm, km), (q, k, v))

    @pytest.mark.parametrize("backend", ["torch", pytest.param("core", marks=requires_core)])
    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.bfloat16])
    def test_output_is_contiguous(self, backend, dtype):
        """kornia's LoFTR layers ``.view`` the attention output: every path returns a contiguous [N, L, H, D]."""
        q, k, v = (t.to(dtype) for t in qkv(2, 5, 7, 3, 4))
        m = random_mask(2, 7, 0.7, seed=1, min_valid=1)
        for masks in ((None, None), (None, m)):
            out = LinearAttention(backend=backend)(q, k, v, *masks)
            assert out.shape == (2, 5, 3, 4) and out.dtype == dtype
            assert out.is_contiguous()
            assert out.view(2, 5, 12).shape == (2, 5, 12)
        want = linear_attention_ref(*(t.float() for t in (q, k, v)), None, m)
        tol = {"atol": 1e-2, "rtol": 1e-2} if dtype == torch.bfloat16 else {}
        torch.testing.assert_close(out.float(), want, **tol)

    def test_backend_is_checked(self):
        with pytest.raises(ValueError, match="backend"):
            LinearAttention(backend="cuda")


class TestKorniaParity:
    @pytest.fixture(autouse=True)
    def _needs_kornia(self):
        kornia_la()

    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    @pytest.mark.parametrize("masks", [False, True])
    @pytest.mark.parametrize("L,S", [(7, 9), (40, 300)])  # S > H*D takes kornia's dense-GEMM branch
    def test_forward_and_grad(self, dtype, masks, L, S):
        q, k, v = qkv(2, L, S, 8, 32 if S > 256 else 4, dtype=dtype, seed=L + S, requires_grad=True)
        qm = random_mask(2, L, 0.7, seed=1, min_valid=1) if masks else None
        km = random_mask(2, S, 0.7, seed=2, min_valid=1) if masks else None
        ref = kornia_la().LinearAttention()(q, k, v, qm, km)
        ours = LinearAttention()(q, k, v, qm, km)
        assert (ours - ref).abs().max() <= 1e-5
        g = torch.randn_like(ref)
        gr = torch.autograd.grad(ref, (q, k, v), g)
        go = torch.autograd.grad(ours, (q, k, v), g)
        for a, b in zip(go, gr):
            assert (a - b).abs().max() <= 1e-5 * max(1.0, b.abs().max().item())

    @staticmethod
    def _transformers():
        """kornia's LocalFeatureTransformer twice, with the same weights."""
        from kornia.feature.loftr.loftr_module.transformer import LocalFeatureTransformer

        cfg = {"d_model": 32, "d_ffn": 32, "nhead": 4, "layer_names": ["self", "cross"], "attention": "linear"}
        torch.manual_seed(0)
        ref = LocalFeatureTransformer(cfg).eval()
        ours = LocalFeatureTransformer(cfg).eval()
        ours.load_state_dict(ref.state_dict())
        return ref, ours

    @staticmethod
    def _assert_same_outputs(ours, ref):
        f0, f1 = torch.randn(1, 30, 32), torch.randn(1, 20, 32)
        m0, m1 = random_mask(1, 30, 0.8, seed=3, min_valid=1), random_mask(1, 20, 0.8, seed=4, min_valid=1)
        for a, b in zip(ours(f0, f1, m0, m1), ref(f0, f1, m0, m1)):
            assert (a - b).abs().max() <= 1e-5

    def test_torch_backend_inside_kornia_loftr(self):
        """The torch fallback inside kornia's LocalFeatureTransformer (which ``.view``s the attention output)."""
        ref, ours = self._transformers()
        for layer in ours.layers:
            layer.attention = LinearAttention(eps=float(layer.attention.eps), backend="torch")
        self._assert_same_outputs(ours, ref)

    def test_swap_replaces_kornia_modules(self):
        ref, ours = self._transformers()
        assert swap_linear_attention(ours) == 2
        assert swap_linear_attention(ours) == 0
        assert all(isinstance(layer.attention, LinearAttention) for layer in ours.layers)
        self._assert_same_outputs(ours, ref)


class TestIOAttentionModule:
    def test_smoke(self):
        ins = io_inputs(2, 5, 7, 2, 4)
        for a, b in zip(IOAttention()(*ins), io_attention_ref(*ins)):
            torch.testing.assert_close(a, b)

    def test_exceptions(self):
        ins = io_inputs(1, 5, 7, 2, 4)
        with pytest.raises(ValueError, match="k_o"):
            IOAttention()(*ins[:3], ins[3][:, :, :1], *ins[4:])
        with pytest.raises(TypeError, match="mask_i"):
            IOAttention()(*ins[:6], mask_i=torch.ones(1, 5))

    def test_gradcheck(self):
        ins = io_inputs(1, 3, 4, 1, 2, dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(lambda *a: IOAttention()(*a), tuple(ins[:6]))


class TestDualSoftmaxMatcherModule:
    def test_smoke(self):
        fi, fo = torch.randn(2, 30, 16), torch.randn(2, 40, 16)
        fo[:, :30] = fi * 3
        out = DualSoftmaxMatcher(threshold=0.05)(fi, fo)
        assert set(out) == {"batch", "idx_i", "idx_o", "conf", "obj_score"}
        assert out["idx_i"].numel() > 10 and bool((out["conf"] >= 0.05).all())
        P = dual_softmax_dense(fi, fo)
        torch.testing.assert_close(out["obj_score"], P.sum(1))
        torch.testing.assert_close(out["conf"], P[out["batch"], out["idx_i"], out["idx_o"]])

    def test_dense(self):
        fi, fo = torch.randn(1, 6, 8, requires_grad=True), torch.randn(1, 9, 8)
        mi = torch.tensor([[True] * 5 + [False]])
        out = DualSoftmaxMatcher(dense=True)(fi, fo, mask_i=mi)
        torch.testing.assert_close(out["P"], dual_softmax_dense(fi, fo, mask_i=mi))
        out["obj_score"].sum().backward()
        assert fi.grad is not None and fi.grad.abs().sum() > 0

    def test_exceptions(self):
        with pytest.raises(ValueError, match="temperature"):
            DualSoftmaxMatcher(temperature=0.0)
        with pytest.raises(ValueError, match="threshold"):
            DualSoftmaxMatcher(threshold=2.0)
        with pytest.raises(ValueError, match="scale"):
            DualSoftmaxMatcher(scale="dot")
        with pytest.raises(TypeError, match="dense"):
            DualSoftmaxMatcher(dense=1)
        with pytest.raises(ValueError, match="feat_o"):
            DualSoftmaxMatcher()(torch.randn(1, 4, 8), torch.randn(1, 4, 7))


class TestTopKPruneModule:
    def test_smoke_and_gradient(self):
        score = torch.randn(2, 20)
        x = torch.randn(2, 20, 3, dtype=torch.float64, requires_grad=True)
        idx, g = TopKPrune(0.25)(score, x)
        ridx, rg = topk_prune_ref(score, 0.25, x)
        assert torch.equal(idx, ridx) and idx.shape == (2, 5)
        torch.testing.assert_close(g, rg)
        assert torch.autograd.gradcheck(lambda t: TopKPrune(5)(score, t)[1], (x,))

    def test_exceptions(self):
        with pytest.raises(ValueError, match="keep"):
            TopKPrune(0)
        with pytest.raises(TypeError, match="keep"):
            TopKPrune("3")
        with pytest.raises(ValueError, match="NaN"):
            TopKPrune(2)(torch.tensor([[0.0, float("nan"), 1.0]]))
