"""torch.compile(fullgraph=True) through the posematcher::* custom ops matches eager, forward and backward."""
from __future__ import annotations

import pytest
import torch
from torch import nn

from posematcher.nn import DualSoftmaxMatcher, IOAttention, LinearAttention, TopKPrune
from posematcher.ops import library
from tests.conftest import requires_core
from tests.factories import io_inputs, qkv, random_mask

pytestmark = requires_core


class _Tiny(nn.Module):
    """Self attention, IO attention, matching and pruning, as in one PoseMatcher IO-Layer + pruning step."""

    def __init__(self, dense: bool = False) -> None:
        super().__init__()
        self.proj = nn.Linear(8, 8)
        self.la, self.io = LinearAttention(), IOAttention()
        self.match, self.prune = DualSoftmaxMatcher(threshold=0.0, dense=dense), TopKPrune(5)

    def forward(self, x, y, mx, my):
        B, N, C = x.shape
        M = y.shape[1]
        q, o = self.proj(x).view(B, N, 2, C // 2), self.proj(y).view(B, M, 2, C // 2)
        a = self.la(q, q, q, mx, mx)  # one tensor as q, k and v
        si, ci, so, co = self.io(q, q, q, o, o, o, mx, my)
        fi, fo = (a + si + ci).reshape(B, N, C), (so + co).reshape(B, M, C)
        r = self.match(fi, fo, mx, my)
        idx, g = self.prune(r["obj_score"], fo)
        return fi, g, idx, r["idx_i"], r["idx_o"], r["conf"]


def _inputs():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, 12, 8, generator=g, requires_grad=True)
    y = torch.randn(2, 20, 8, generator=g, requires_grad=True)
    return x, y, random_mask(2, 12, 0.8, seed=1, min_valid=1), random_mask(2, 20, 0.8, seed=2, min_valid=1)


class TestCustomOps:
    def test_registered(self):
        for name in library.OPS:
            ns, op = name.split("::")
            assert hasattr(getattr(torch.ops, ns), op), name

    def test_opcheck_attention(self):
        q, k, v = qkv(1, 4, 6, 2, 3, dtype=torch.float64, requires_grad=True)
        m = random_mask(1, 6, 0.7, seed=1, min_valid=1)
        torch.library.opcheck(torch.ops.posematcher.linear_attention, (q, k, v, None, m, 1e-6))
        ins = io_inputs(1, 3, 4, 1, 2, dtype=torch.float64, requires_grad=True)
        torch.library.opcheck(torch.ops.posematcher.io_attention, (*ins[:6], None, None, 1e-6))

    def test_opcheck_selection(self):
        torch.library.opcheck(torch.ops.posematcher.topk_prune, (torch.randn(2, 9), 3))
        f = torch.randn(1, 10, 8)
        torch.library.opcheck(torch.ops.posematcher.dual_softmax_match, (f, f, 0.1, 0.0, None, None, "sqrt_dim"),
                              test_utils=("test_schema", "test_autograd_registration"))

    def test_registered_autograd_matches_function(self):
        q, k, v = qkv(1, 5, 6, 2, 3, dtype=torch.float64, requires_grad=True)
        out = torch.ops.posematcher.linear_attention(q, k, v, None, None, 1e-6)[0]
        assert torch.autograd.gradcheck(lambda a, b, c: torch.ops.posematcher.linear_attention(
            a, b, c, None, None, 1e-6)[0], (q, k, v))
        g = torch.randn_like(out)
        torch.testing.assert_close(torch.autograd.grad(out, (q, k, v), g),
                                   torch.autograd.grad(LinearAttention()(q, k, v), (q, k, v), g))


class TestCompile:
    def test_no_graph_breaks(self):
        torch._dynamo.reset()
        with torch._dynamo.config.patch(capture_dynamic_output_shape_ops=True):
            ex = torch._dynamo.explain(_Tiny())(*_inputs())
        assert ex.graph_break_count == 0, ex.break_reasons
        assert ex.graph_count == 1

    # inductor (torch.compile's default backend) compiles C++ for ~40 s on a busy 2-core machine: slow-marked,
    # run it with `pytest -m slow tests/nn/test_compile.py`.
    @pytest.mark.parametrize("backend", ["eager", "aot_eager", pytest.param("inductor", marks=pytest.mark.slow)])
    def test_fullgraph_matches_eager(self, backend):
        torch._dynamo.reset()
        torch.manual_seed(0)
        model = _Tiny()
        compiled = torch.compile(model, fullgraph=True, backend=backend)
        x, y, mx, my = _inputs()
        got, want = compiled(x, y, mx, my), model(x, y, mx, my)
        for a, b in zip(got, want):
            if a.is_floating_point():
                torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-6)
            else:
                assert torch.equal(a, b)
        assert got[3].numel() > 0  # some matches
        ga = torch.autograd.grad(got[0].sum() + got[1].square().sum(), (x, y, *model.proj.parameters()))
        gb = torch.autograd.grad(want[0].sum() + want[1].square().sum(), (x, y, *model.proj.parameters()))
        for a, b in zip(ga, gb):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)

    def test_fullgraph_dense_matcher(self):
        torch._dynamo.reset()
        model = _Tiny(dense=True)
        got = torch.compile(model, fullgraph=True, backend="eager")(*_inputs())
        want = model(*_inputs())
        torch.testing.assert_close(got[0], want[0])
        assert torch.equal(got[3], want[3])


class TestCompiledErrors:
    def test_nan_score_raises_when_compiled(self):
        torch._dynamo.reset()
        f = torch.compile(lambda s: TopKPrune(2)(s)[0], fullgraph=True, backend="eager")
        assert f(torch.tensor([[0.0, 2.0, 1.0]])).tolist() == [[1, 2]]
        with pytest.raises(ValueError, match="NaN"):
            f(torch.tensor([[0.0, float("nan"), 1.0]]))
