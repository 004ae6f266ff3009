"""io_attention (the IO-Layer's fused four attentions): the C++ kernel against the torch reference."""
from __future__ import annotations

import threading
import zlib

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from posematcher.ops import _core, io_attention, io_attention_ref, linear_attention
from tests.conftest import requires_core
from tests.factories import io_inputs, random_mask
from tests.ops._attention_fuzz import malformed_calls, valid_args

WIDTHS = [1, 3, 8, 16, 32]  # SIMD micro-kernel and general-product paths (see test_linear_attention.py)


def _tols(dtype):
    return dict(rtol=1e-4, atol=1e-5) if dtype == torch.float32 else dict(rtol=1e-9, atol=1e-11)


def _grad_tols(dtype):
    return dict(rtol=1e-3, atol=1e-4) if dtype == torch.float32 else dict(rtol=1e-8, atol=1e-10)


def _core_fn(*a):
    return io_attention(*a, backend="core")


def _values_and_grads(fn, ins, mi, mo, use=(0, 1, 2, 3), seed=11):
    """Outputs and the gradients of sum_j <g_j, out_j> over the outputs in `use` (None -> zeros)."""
    ins = [t.detach().clone().requires_grad_(True) for t in ins]
    outs = fn(*ins, mi, mo)
    gen = torch.Generator().manual_seed(seed)
    gs = [torch.randn(o.shape, generator=gen, dtype=o.dtype) for o in outs]
    loss = sum((outs[j] * gs[j]).sum() for j in use)
    grads = torch.autograd.grad(loss, ins, allow_unused=True)
    return [o.detach() for o in outs], [torch.zeros_like(x) if g is None else g for x, g in zip(ins, grads)]


class TestIOAttentionSmoke:
    @pytest.mark.parametrize("backend", ["torch", pytest.param("core", marks=requires_core)])
    def test_shapes(self, backend):
        ins = io_inputs(2, 6, 9, 2, 4)
        outs = io_attention(*ins, backend=backend)
        assert [tuple(o.shape) for o in outs] == [(2, 6, 2, 4), (2, 6, 2, 4), (2, 9, 2, 4), (2, 9, 2, 4)]

    @requires_core
    def test_equals_four_linear_attentions(self):
        qi, ki, vi, qo, ko, vo = io_inputs(2, 40, 70, 2, 16, dtype=torch.float64)
        mi, mo = random_mask(2, 40, 0.8, seed=1), random_mask(2, 70, 0.8, seed=2)
        got = io_attention(qi, ki, vi, qo, ko, vo, mi, mo, backend="core")
        want = (linear_attention(qi, ki, vi, mi, mi, backend="core"),
                linear_attention(qi, ko, vo, mi, mo, backend="core"),
                linear_attention(qo, ko, vo, mo, mo, backend="core"),
                linear_attention(qo, ki, vi, mo, mi, backend="core"))
        for a, b in zip(got, want):
            torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-14)

    @requires_core
    def test_value_width_differs_from_key_width(self):
        ins = list(io_inputs(1, 5, 7, 2, 8, dtype=torch.float64))
        ins[2], ins[5] = torch.randn(1, 5, 2, 3, dtype=torch.float64), torch.randn(1, 7, 2, 3, dtype=torch.float64)
        for a, b in zip(io_attention(*ins, backend="core"), io_attention_ref(*ins)):
            torch.testing.assert_close(a, b)

    @requires_core
    def test_masked_rows_zero(self):
        ins = io_inputs(1, 30, 50, 2, 16)
        mi, mo = random_mask(1, 30, 0.5, seed=4), random_mask(1, 50, 0.5, seed=5)
        si, ci, so, co = io_attention(*ins, mi, mo, backend="core")
        for o, m in ((si, mi), (ci, mi), (so, mo), (co, mo)):
            assert o[~m].abs().max() == 0 and o[m].abs().min() > 0

    @requires_core
    def test_auto_uses_core(self):
        ins = io_inputs(1, 4, 5, 1, 8, requires_grad=True)
        assert type(io_attention(*ins)[0].grad_fn).__name__ == "_IOAttentionCoreBackward"

    @requires_core
    def test_no_grad(self):
        ins = io_inputs(1, 4, 5, 1, 8, requires_grad=True)
        with torch.no_grad():
            outs = io_attention(*ins, backend="core")
        assert all(not o.requires_grad for o in outs)


class TestIOAttentionExceptions:
    def test_image_keys_rows(self):
        qi, ki, vi, qo, ko, vo = io_inputs(1, 4, 5, 1, 8)
        with pytest.raises(ValueError, match="k_i"):
            io_attention(qi, ki[:, :3], vi[:, :3], qo, ko, vo)

    def test_object_width(self):
        qi, ki, vi, qo, ko, vo = io_inputs(1, 4, 5, 1, 8)
        with pytest.raises(ValueError, match="q_o|k_o"):
            io_attention(qi, ki, vi, qo[..., :4], ko[..., :4], vo)

    def test_value_width_mismatch(self):
        qi, ki, vi, qo, ko, vo = io_inputs(1, 4, 5, 1, 8)
        with pytest.raises(ValueError, match="q_o"):
            io_attention(qi, ki, vi, qo, ko, vo[..., :4])

    def test_batch_mismatch(self):
        qi, ki, vi, qo, ko, vo = io_inputs(2, 4, 5, 1, 8)
        with pytest.raises(ValueError, match="q_o"):
            io_attention(qi, ki, vi, qo[:1], ko[:1], vo[:1])

    def test_mask_shape_and_dtype(self):
        ins = io_inputs(1, 4, 5, 1, 8)
        with pytest.raises(ValueError, match="mask_o"):
            io_attention(*ins, mask_o=torch.ones(1, 4, dtype=torch.bool))
        with pytest.raises(TypeError, match="mask_i"):
            io_attention(*ins, mask_i=torch.ones(1, 4))

    def test_modalities_dtype(self):
        qi, ki, vi, qo, ko, vo = io_inputs(1, 4, 5, 1, 8)
        with pytest.raises(TypeError):
            io_attention(qi, ki, vi, qo.double(), ko.double(), vo.double())

    def test_integer(self):
        ins = [t.int() for t in io_inputs(1, 4, 5, 1, 8)]
        with pytest.raises(TypeError):
            io_attention(*ins)

    @requires_core
    def test_core_refuses_half(self):
        ins = [t.half() for t in io_inputs(1, 4, 5, 1, 8)]
        with pytest.raises(TypeError, match="backend='core'"):
            io_attention(*ins, backend="core")

    @requires_core
    def test_nonfinite(self):
        ins = list(io_inputs(1, 200, 300, 2, 8))
        ins[4][0, 299, 1, 0] = float("inf")
        with pytest.raises(ValueError, match="k_o: contains NaN or Inf"):
            io_attention(*ins, backend="core")


@st.composite
def _io_case(draw):
    B = draw(st.integers(1, 2))
    N = draw(st.sampled_from([1, 5, 130]))
    M = draw(st.sampled_from([1, 4, 200]))
    H = draw(st.integers(1, 2))
    D = draw(st.sampled_from(WIDTHS))
    Dv = draw(st.sampled_from(WIDTHS))
    dtype = draw(st.sampled_from([torch.float32, torch.float64]))
    p_i = draw(st.sampled_from([None, 0.0, 0.6]))
    p_o = draw(st.sampled_from([None, 0.0, 0.6]))
    use = draw(st.sampled_from([(0, 1, 2, 3), (1,), (0, 3), (2,)]))
    seed = draw(st.integers(0, 2**16))
    return B, N, M, H, D, Dv, dtype, p_i, p_o, use, seed


@requires_core
class TestIOAttentionParity:
    @settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(_io_case())
    def test_values_and_grads(self, case):
        B, N, M, H, D, Dv, dtype, p_i, p_o, use, seed = case
        g = torch.Generator().manual_seed(seed)
        ins = [torch.randn(B, n, H, w, generator=g, dtype=dtype)
               for n, w in ((N, D), (N, D), (N, Dv), (M, D), (M, D), (M, Dv))]
        mi = None if p_i is None else random_mask(B, N, p_i, seed=seed + 1)
        mo = None if p_o is None else random_mask(B, M, p_o, seed=seed + 2)
        got_o, got_g = _values_and_grads(_core_fn, ins, mi, mo, use)
        ref_o, ref_g = _values_and_grads(io_attention_ref, ins, mi, mo, use)
        for a, b in zip(got_o, ref_o):
            torch.testing.assert_close(a, b, **_tols(dtype))
        for a, b in zip(got_g, ref_g):
            torch.testing.assert_close(a, b, **_grad_tols(dtype))

    def test_large_multi_group(self):
        ins = io_inputs(1, 1500, 2300, 2, 32, dtype=torch.float64, seed=9)
        mi, mo = random_mask(1, 1500, 0.9, seed=1), random_mask(1, 2300, 0.9, seed=2)
        got_o, got_g = _values_and_grads(_core_fn, ins, mi, mo)
        ref_o, ref_g = _values_and_grads(io_attention_ref, ins, mi, mo)
        for a, b in zip(got_o + got_g, ref_o + ref_g):
            torch.testing.assert_close(a, b, **_grad_tols(torch.float64))


@requires_core
class TestIOAttentionGradcheck:
    @pytest.mark.parametrize("D", [8, 3])
    @pytest.mark.parametrize("masked", [False, True])
    def test_gradcheck(self, D, masked):
        ins = io_inputs(1, 4, 6, 2, D, dtype=torch.float64, seed=2, requires_grad=True)
        mi = random_mask(1, 4, 0.7, seed=3, min_valid=1) if masked else None
        mo = random_mask(1, 6, 0.7, seed=4, min_valid=1) if masked else None
        assert torch.autograd.gradcheck(lambda *a: io_attention(*a, mi, mo, backend="core"), ins, eps=1e-6,
                                        atol=1e-7)

    def test_gradcheck_subset_of_outputs(self):
        ins = io_inputs(1, 3, 5, 1, 8, dtype=torch.float64, seed=5, requires_grad=True)
        assert torch.autograd.gradcheck(lambda *a: io_attention(*a, backend="core")[1], ins, eps=1e-6, atol=1e-7)


@requires_core
class TestIOAttentionThreads:
    def test_concurrent_python_threads(self):
        ins = io_inputs(1, 1200, 3000, 8, 32, seed=3, requires_grad=True)

        def call():
            outs = io_attention(*ins, backend="core")
            return [o.detach() for o in outs] + list(torch.autograd.grad(sum(o.sum() for o in outs), ins))

        expected = call()
        results, errors = [None, None], []
        barrier = threading.Barrier(2)

        def worker(i):
            try:
                barrier.wait()
                for _ in range(3):
                    results[i] = call()
            except Exception as exc:  # pragma: no cover
                errors.append(exc)

        ts = [threading.Thread(target=worker, args=(i,)) for i in range(2)]
        for t in ts:
            t.start()
        for t in ts:
            t.join()
        assert not errors
        for r in results:
            assert all(torch.equal(a, b) for a, b in zip(r, expected))


@requires_core
class TestIOAttentionBindingFuzz:
    @pytest.mark.parametrize("fn", ["io_attention_fwd", "io_attention_bwd"])
    def test_malformed_calls_raise(self, fn):
        binding = getattr(_core.core, fn)
        n = 0
        for desc, args in malformed_calls(fn, 1100, seed=zlib.crc32(fn.encode())):
            with pytest.raises((TypeError, ValueError)):
                binding(**args)
                pytest.fail(f"no error for: {desc}")
            n += 1
        assert n == 1100

    def test_valid_calls_of_the_generator_succeed(self):
        rng = np.random.default_rng(1)
        for fn in ("io_attention_fwd", "io_attention_bwd"):
            for _ in range(50):
                getattr(_core.core, fn)(**valid_args(fn, rng))

    def test_messages(self):
        c = _core.core
        a = np.zeros((1, 3, 1, 4), np.float32)
        b = np.zeros((1, 5, 1, 4), np.float32)
        with pytest.raises(ValueError, match=r"k_i: expected shape \[B, N, H, D\]"):
            c.io_attention_fwd(a, b, b, b, b, b)
        with pytest.raises(ValueError, match=r"mask_o: expected shape \[B, M\]"):
            c.io_attention_fwd(a, a, a, b, b, b, None, np.ones((1, 3), bool))
        with pytest.raises(ValueError, match=r"v_o: expected shape \[B, M, H, Dv\] \(Dv as v_i\)"):
            c.io_attention_fwd(a, a, a, b, b, b[..., :2].copy())
