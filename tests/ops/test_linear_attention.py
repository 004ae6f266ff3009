"""linear_attention: the C++ kernel (forward + backward through autograd) against the torch reference."""
from __future__ import annotations

import threading
import zlib

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from posematcher.ops import _core, linear_attention, linear_attention_ref
from posematcher.ops.attention import EPS
from tests.conftest import requires_core
from tests.factories import qkv, random_mask
from tests.ops._attention_fuzz import malformed_calls

# Head widths: float32 runs the SIMD micro-kernels for multiples of 16 (AVX-512) / 8 (AVX), float64 for
# multiples of 8 / 4, everything else goes through Eigen's general product: sample both.
WIDTHS = [1, 3, 4, 8, 16, 32]


def _tols(dtype):
    return dict(rtol=1e-4, atol=1e-5) if dtype == torch.float32 else dict(rtol=1e-9, atol=1e-11)


def _grad_tols(dtype):
    # Gradients of q and k cancel terms of size ~|g| |v| (out is a weighted mean of v): compare at that scale.
    return dict(rtol=1e-3, atol=1e-4) if dtype == torch.float32 else dict(rtol=1e-8, atol=1e-10)


def _values_and_grads(fn, q, k, v, qm, km, seed=7):
    q, k, v = (t.detach().clone().requires_grad_(True) for t in (q, k, v))
    out = fn(q, k, v, qm, km)
    g = torch.randn(out.shape, generator=torch.Generator().manual_seed(seed), dtype=out.dtype)
    return (out.detach(), *torch.autograd.grad(out, (q, k, v), g))


class TestLinearAttentionSmoke:
    @pytest.mark.parametrize("backend", ["torch", pytest.param("core", marks=requires_core)])
    def test_shape(self, backend):
        q, k, v = qkv(2, 5, 7, 3, 4)
        v = torch.randn(2, 7, 3, 6)
        assert linear_attention(q, k, v, backend=backend).shape == (2, 5, 3, 6)

    @requires_core
    def test_auto_uses_core_on_cpu_float(self):
        q, k, v = qkv(1, 4, 6, 2, 8, requires_grad=True)
        assert type(linear_attention(q, k, v).grad_fn).__name__ == "_LinearAttentionCoreBackward"
        assert type(linear_attention(q, k, v, backend="torch").grad_fn).__name__ != "_LinearAttentionCoreBackward"

    @requires_core
    def test_masked_query_rows_are_zero(self):
        q, k, v = qkv(2, 9, 11, 2, 8)
        qm = random_mask(2, 9, 0.5, seed=3)
        out = linear_attention(q, k, v, q_mask=qm, backend="core")
        assert out[~qm].abs().max() == 0
        assert out[qm].abs().min() > 0

    @requires_core
    def test_masked_keys_do_not_contribute(self):
        q, k, v = qkv(1, 6, 10, 2, 16)
        km = random_mask(1, 10, 0.6, seed=1, min_valid=1)
        out = linear_attention(q, k, v, kv_mask=km, backend="core")
        k2, v2 = k.clone(), v.clone()
        k2[~km], v2[~km] = 100.0, -50.0
        torch.testing.assert_close(linear_attention(q, k2, v2, kv_mask=km, backend="core"), out, rtol=0, atol=0)
        # and equals attention over the valid keys only
        sub = linear_attention(q, k[:, km[0]], v[:, km[0]], backend="core")
        torch.testing.assert_close(out, sub, rtol=1e-5, atol=1e-6)

    @requires_core
    def test_fully_masked_keys_give_zero(self):
        q, k, v = qkv(1, 5, 4, 2, 8)
        km = torch.zeros(1, 4, dtype=torch.bool)
        out = linear_attention(q, k, v, kv_mask=km, backend="core")
        assert out.abs().max() == 0
        torch.testing.assert_close(out, linear_attention_ref(q, k, v, None, km))

    @requires_core
    def test_non_contiguous_inputs(self):
        q, k, v = qkv(2, 6, 8, 3, 8, dtype=torch.float64, requires_grad=True)
        qt = q.transpose(1, 2).contiguous().transpose(1, 2)  # same values, non-contiguous
        vt = torch.cat([v, v], -1)[..., ::2]
        assert not qt.is_contiguous() and not vt.is_contiguous()
        out = linear_attention(qt, k, vt, backend="core")
        torch.testing.assert_close(out, linear_attention(qt.contiguous(), k, vt.contiguous(), backend="core"),
                                   rtol=0, atol=0)
        gq, gv = torch.autograd.grad(out.sum(), (q, v))  # gradients flow back through the wrapper's copies
        rq, rv = torch.autograd.grad(linear_attention_ref(qt, k, vt).sum(), (q, v))
        torch.testing.assert_close(gq, rq)
        torch.testing.assert_close(gv, rv)

    @requires_core
    def test_many_chunks_and_groups(self):
        # S spans several 1024-row reduction groups with a partial last chunk; B > 1 checks batch offsets.
        q, k, v = qkv(2, 300, 2500, 2, 32, dtype=torch.float64)
        km = random_mask(2, 2500, 0.9, seed=5)
        qm = random_mask(2, 300, 0.9, seed=6)
        got = _values_and_grads(lambda *a: linear_attention(*a, backend="core"), q, k, v, qm, km)
        ref = _values_and_grads(linear_attention_ref, q, k, v, qm, km)
        for a, b in zip(got, ref):
            torch.testing.assert_close(a, b, **_grad_tols(torch.float64))

    @requires_core
    def test_no_grad_and_inference_mode(self):
        q, k, v = qkv(1, 4, 5, 2, 8, requires_grad=True)
        ref = linear_attention_ref(q, k, v).detach()
        with torch.no_grad():
            torch.testing.assert_close(linear_attention(q, k, v, backend="core"), ref)
        with torch.inference_mode():
            torch.testing.assert_close(linear_attention(q, k, v, backend="core"), ref)

    @requires_core
    def test_double_backward_raises(self):
        q, k, v = qkv(1, 3, 4, 1, 8, dtype=torch.float64, requires_grad=True)
        out = linear_attention(q, k, v, backend="core")
        (gq,) = torch.autograd.grad(out.sum(), q, create_graph=True)
        with pytest.raises(RuntimeError):
            gq.sum().backward()


class TestLinearAttentionExceptions:
    def test_not_a_tensor(self):
        q, k, v = qkv(1, 2, 3, 1, 4)
        with pytest.raises(TypeError, match="q"):
            linear_attention(q.numpy(), k, v)

    def test_wrong_ndim(self):
        q, k, v = qkv(1, 2, 3, 1, 4)
        with pytest.raises(ValueError, match=r"q: expected shape \[B, L, H, D\]"):
            linear_attention(q[0], k, v)

    @pytest.mark.parametrize("which", ["B", "H", "D"])
    def test_mismatched_k(self, which):
        q, k, v = qkv(2, 2, 3, 2, 4)
        k = {"B": k[:1], "H": k[:, :, :1], "D": k[..., :3]}[which]
        with pytest.raises(ValueError, match="k: expected shape"):
            linear_attention(q, k, v)

    def test_mismatched_v(self):
        q, k, v = qkv(1, 2, 3, 1, 4)
        with pytest.raises(ValueError, match="v: expected shape"):
            linear_attention(q, k, v[:, :2])

    def test_integer_dtype(self):
        q, k, v = qkv(1, 2, 3, 1, 4)
        with pytest.raises(TypeError, match="q"):
            linear_attention(q.long(), k.long(), v.long())

    def test_mixed_dtypes(self):
        q, k, v = qkv(1, 2, 3, 1, 4)
        with pytest.raises(TypeError, match="one dtype"):
            linear_attention(q, k.double(), v)

    def test_mask_dtype(self):
        q, k, v = qkv(1, 2, 3, 1, 4)
        with pytest.raises(TypeError, match="q_mask"):
            linear_attention(q, k, v, q_mask=torch.ones(1, 2, dtype=torch.uint8))

    def test_mask_shape(self):
        q, k, v = qkv(1, 2, 3, 1, 4)
        with pytest.raises(ValueError, match="kv_mask"):
            linear_attention(q, k, v, kv_mask=torch.ones(1, 2, dtype=torch.bool))

    def test_bad_backend(self):
        q, k, v = qkv(1, 2, 3, 1, 4)
        with pytest.raises(ValueError, match="backend"):
            linear_attention(q, k, v, backend="cuda")

    @requires_core
    def test_core_refuses_half(self):
        q, k, v = (t.half() for t in qkv(1, 2, 3, 1, 4))
        with pytest.raises(TypeError, match="backend='core'"):
            linear_attention(q, k, v, backend="core")
        assert linear_attention(q.float(), k.float(), v.float(), backend="auto").dtype == torch.float32

    @requires_core
    @pytest.mark.parametrize("name", ["q", "k", "v"])
    def test_nonfinite_input(self, name):
        q, k, v = qkv(1, 300, 200, 2, 8)  # more than one chunk
        qm, km = random_mask(1, 300, 0.5, seed=2), random_mask(1, 200, 0.5, seed=3)
        qm[0, -1] = km[0, -1] = False
        t = {"q": q, "k": k, "v": v}[name]
        t[0, -1, 1, 3] = float("inf") if name == "v" else float("nan")  # in a masked row: still refused
        with pytest.raises(ValueError, match=f"{name}: contains NaN or Inf"):
            linear_attention(q, k, v, q_mask=qm, kv_mask=km, backend="core")

    @requires_core
    def test_zero_width_core_vs_auto(self):
        q, k, v = qkv(1, 2, 3, 1, 0)
        with pytest.raises(ValueError, match="q: expected shape"):
            linear_attention(q, k, v, backend="core")
        assert linear_attention(q, k, v).shape == (1, 2, 1, 0)  # auto: the reference handles it


@st.composite
def _la_case(draw):
    B = draw(st.integers(1, 2))
    L = draw(st.sampled_from([1, 2, 7, 130]))
    S = draw(st.sampled_from([1, 3, 129, 300]))
    H = draw(st.integers(1, 3))
    D = draw(st.sampled_from(WIDTHS))
    Dv = draw(st.sampled_from(WIDTHS))
    dtype = draw(st.sampled_from([torch.float32, torch.float64]))
    p_q = draw(st.sampled_from([None, 0.0, 0.5, 1.0]))  # 0.0: fully masked rows
    p_k = draw(st.sampled_from([None, 0.0, 0.5, 1.0]))
    seed = draw(st.integers(0, 2**16))
    return B, L, S, H, D, Dv, dtype, p_q, p_k, seed


@requires_core
class TestLinearAttentionParity:
    @settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(_la_case())
    def test_values_and_grads(self, case):
        B, L, S, H, D, Dv, dtype, p_q, p_k, seed = case
        q, k, _ = qkv(B, L, S, H, D, dtype=dtype, seed=seed)
        v = torch.randn(B, S, H, Dv, dtype=dtype, generator=torch.Generator().manual_seed(seed + 1))
        qm = None if p_q is None else random_mask(B, L, p_q, seed=seed + 2)
        km = None if p_k is None else random_mask(B, S, p_k, seed=seed + 3)
        got = _values_and_grads(lambda *a: linear_attention(*a, backend="core"), q, k, v, qm, km)
        ref = _values_and_grads(linear_attention_ref, q, k, v, qm, km)
        torch.testing.assert_close(got[0], ref[0], **_tols(dtype))
        for a, b in zip(got[1:], ref[1:]):
            torch.testing.assert_close(a, b, **_grad_tols(dtype))

    @pytest.mark.parametrize("L,S", [(1, 1), (1, 200), (200, 1)])
    def test_single_rows(self, L, S):
        q, k, v = qkv(1, L, S, 2, 16, dtype=torch.float64)
        got = _values_and_grads(lambda *a: linear_attention(*a, backend="core"), q, k, v, None, None)
        ref = _values_and_grads(linear_attention_ref, q, k, v, None, None)
        for a, b in zip(got, ref):
            torch.testing.assert_close(a, b, **_grad_tols(torch.float64))


@requires_core
class TestLinearAttentionGradcheck:
    @pytest.mark.parametrize("D,Dv", [(8, 8), (3, 5)])  # SIMD and general-product paths
    @pytest.mark.parametrize("masked", [False, True])
    def test_gradcheck(self, D, Dv, masked):
        q, k, _ = qkv(2, 3, 4, 2, D, dtype=torch.float64, seed=3, requires_grad=True)
        v = torch.randn(2, 4, 2, Dv, dtype=torch.float64, requires_grad=True)
        qm = random_mask(2, 3, 0.7, seed=1) if masked else None
        km = random_mask(2, 4, 0.7, seed=2, min_valid=1) if masked else None
        assert torch.autograd.gradcheck(lambda a, b, c: linear_attention(a, b, c, qm, km, backend="core"),
                                        (q, k, v), eps=1e-6, atol=1e-7)


@requires_core
class TestLinearAttentionThreads:
    def test_thread_count_does_not_change_results(self):
        q, k, v = qkv(2, 700, 2100, 4, 32, seed=1)
        prev = torch.get_num_threads()
        try:
            torch.set_num_threads(1)
            one = linear_attention(q, k, v, backend="core")
            torch.set_num_threads(2)
            two = linear_attention(q, k, v, backend="core")
        finally:
            torch.set_num_threads(prev)
        assert torch.equal(one, two)

    def test_concurrent_python_threads(self):
        # The binding releases the GIL: two Python threads in the kernel at once must not interfere.
        q, k, v = qkv(1, 2000, 3000, 8, 32, seed=2, requires_grad=True)
        g = torch.randn(1, 2000, 8, 32)

        def call():
            out = linear_attention(q, k, v, backend="core")
            return (out.detach(), *torch.autograd.grad(out, (q, k, v), g))

        expected = call()
        results, errors = [None, None], []
        barrier = threading.Barrier(2)

        def worker(i):
            try:
                barrier.wait()
                for _ in range(3):
                    results[i] = call()
            except Exception as exc:  # pragma: no cover - reported below
                errors.append(exc)

        ts = [threading.Thread(target=worker, args=(i,)) for i in range(2)]
        for t in ts:
            t.start()
        for t in ts:
            t.join()
        assert not errors
        for r in results:
            for a, b in zip(r, expected):
                assert torch.equal(a, b)


@requires_core
class TestLinearAttentionBindingFuzz:
    @pytest.mark.parametrize("fn", ["linear_attention_fwd", "linear_attention_bwd"])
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
        # The fuzz cases are mutations of these: make sure the base calls are valid.
        from tests.ops._attention_fuzz import valid_args

        rng = np.random.default_rng(0)
        for fn in ("linear_attention_fwd", "linear_attention_bwd"):
            for _ in range(50):
                getattr(_core.core, fn)(**valid_args(fn, rng))

    def test_messages_name_the_argument(self):
        c = _core.core
        q = np.zeros((1, 2, 1, 4), np.float32)
        with pytest.raises(ValueError, match=r"kv_mask: expected shape \[B, S\]"):
            c.linear_attention_fwd(q, q, q, None, np.ones((1, 3), bool))
        with pytest.raises(TypeError, match="v: dtype float64 differs"):
            c.linear_attention_fwd(q, q, q.astype(np.float64))
        with pytest.raises(ValueError, match=r"kv: expected shape \[B, H, D, Dv \+ 1\]"):
            c.linear_attention_bwd(q, q, q, None, None, q, np.zeros((1, 1, 4, 4), np.float32), q)
        with pytest.raises(ValueError, match="eps"):
            c.linear_attention_fwd(q, q, q, eps=0.0)
        assert EPS == 1e-6
