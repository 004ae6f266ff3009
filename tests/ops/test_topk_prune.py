"""Top-k pruning (csrc/topk_prune.h) against the stable-sort torch reference."""
from __future__ import annotations

import math
import random
import threading

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from posematcher.ops import _core
from posematcher.ops.prune import num_kept, topk_prune, topk_prune_ref
from tests.conftest import requires_core

SETTINGS = settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@requires_core
class TestTopkPruneSmoke:
    def test_example(self):
        idx, x = topk_prune(torch.tensor([[0.1, 0.9, 0.5, 0.9]]), 2, torch.arange(4.0)[None, :, None])
        assert idx.tolist() == [[1, 3]] and x[..., 0].tolist() == [[1.0, 3.0]]

    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_gathers_every_tensor(self, dtype):
        g = torch.Generator().manual_seed(0)
        score = torch.randn(3, 50, generator=g, dtype=dtype)
        feat = torch.randn(3, 50, 7, generator=g)
        pts = torch.randn(3, 50, 2, 3, generator=g, dtype=torch.float64)
        mask = torch.rand(3, 50, generator=g) < 0.5
        idx, f, p, m = topk_prune(score, 0.3, feat, pts, mask, backend="core")
        assert idx.shape == (3, 15) and idx.dtype == torch.int64
        b = torch.arange(3)[:, None]
        assert torch.equal(f, feat[b, idx]) and torch.equal(p, pts[b, idx]) and torch.equal(m, mask[b, idx])
        # the kept scores are the top 15, the dropped ones are not larger
        kept = score.gather(1, idx)
        dropped = score.clone()
        dropped.scatter_(1, idx, float("-inf"))
        assert (kept.min(1).values >= dropped.max(1).values).all()

    def test_backend_switch(self):
        score = torch.randn(2, 40)
        for backend in ("auto", "core", "torch"):
            assert torch.equal(topk_prune(score, 9, backend=backend)[0], topk_prune_ref(score, 9)[0])

    def test_noncontiguous_score(self):
        score = torch.randn(40, 3).t()
        assert not score.is_contiguous()
        assert torch.equal(topk_prune(score, 11)[0], topk_prune_ref(score, 11)[0])


@requires_core
class TestTopkPruneExceptions:
    def test_wrapper_errors(self):
        score = torch.randn(2, 6)
        with pytest.raises(ValueError, match="NaN"):
            topk_prune(torch.tensor([[0.0, float("nan")]]), 1)
        for keep in (0, -3, 0.0, 1.5, -0.2):
            with pytest.raises(ValueError, match="keep"):
                topk_prune(score, keep)
        for keep in ("2", None, True, [2]):
            with pytest.raises(TypeError, match="keep"):
                topk_prune(score, keep)
        with pytest.raises(ValueError, match="score"):
            topk_prune(score[0], 2)
        with pytest.raises(ValueError, match="M >= 1"):
            topk_prune(torch.zeros(2, 0), 1)
        with pytest.raises(TypeError, match="score"):
            topk_prune(score.numpy(), 2)
        with pytest.raises(TypeError, match="score"):
            topk_prune(score.long(), 2)
        with pytest.raises(ValueError, match=r"tensors\[1\]"):
            topk_prune(score, 2, torch.zeros(2, 6), torch.zeros(2, 5, 3))
        with pytest.raises(TypeError, match=r"tensors\[0\]"):
            topk_prune(score, 2, np.zeros((2, 6)))
        with pytest.raises(ValueError, match="backend"):
            topk_prune(score, 2, backend="gpu")
        with pytest.raises(TypeError, match="backend='core'"):
            topk_prune(score.half(), 2, backend="core")

    def test_binding_errors_name_the_argument(self):
        s = np.zeros((2, 5), np.float32)
        with pytest.raises(ValueError, match="k: expected an int in \\[1, M\\] = \\[1, 5\\]"):
            _core.core.topk_prune(s, 6)
        with pytest.raises(TypeError, match="k"):
            _core.core.topk_prune(s, 2.0)
        with pytest.raises(ValueError, match="score.*C-contiguous"):
            _core.core.topk_prune(np.zeros((5, 2), np.float32).T, 1)
        with pytest.raises(TypeError, match="score"):
            _core.core.topk_prune(np.zeros((2, 5), np.int32), 1)


@requires_core
class TestTopkPruneCardinality:
    @pytest.mark.parametrize("M,keep,K", [(10, 3, 3), (10, 10, 10), (4, 9, 4), (1, 5, 1), (10, 0.5, 5), (7, 0.5, 4),
                                          (3, 0.01, 1), (16384, 0.5, 8192), (5, 1.0, 5)])
    def test_exact_counts(self, M, keep, K):
        score = torch.randn(2, M)
        idx, x = topk_prune(score, keep, torch.randn(2, M, 3))
        assert idx.shape == (2, K) == x.shape[:2] and num_kept(keep, M) == K
        assert (idx[:, 1:] > idx[:, :-1]).all()  # sorted ascending, unique
        assert ((idx >= 0) & (idx < M)).all()

    def test_keep_all_is_identity(self):
        score = torch.randn(3, 9)
        idx, = topk_prune(score, 9)
        assert torch.equal(idx, torch.arange(9).expand(3, 9))

    def test_ties_lower_index_and_infinities(self):
        score = torch.tensor([[1.0, 2.0, 2.0, 2.0, float("-inf"), 5.0, 2.0],
                              [float("-inf")] * 3 + [float("inf")] + [float("-inf")] * 3,
                              [-0.0, 0.0, -0.0, 0.0, -1.0, -1.0, -1.0]])
        idx, = topk_prune(score, 3)
        assert idx.tolist() == [[1, 2, 5], [0, 1, 3], [0, 1, 2]]
        assert torch.equal(idx, topk_prune_ref(score, 3)[0])

    def test_batch_zero(self):
        idx, x = topk_prune(torch.zeros(0, 5), 2, torch.zeros(0, 5, 3))
        assert idx.shape == (0, 2) and x.shape == (0, 2, 3)


@st.composite
def prune_inputs(draw):
    dtype = draw(st.sampled_from([np.float32, np.float64]))
    B = draw(st.integers(0, 3))
    M = draw(st.integers(1, 40))
    # few distinct values: many ties, and the infinities
    values = st.sampled_from([-math.inf, -1.0, -0.0, 0.0, 0.5, 1.0, 3.0, math.inf]) | st.floats(-5, 5, width=32)
    score = draw(hnp.arrays(dtype, (B, M), elements=values))
    keep = draw(st.integers(1, 50) | st.floats(0.001, 1.0))
    return torch.from_numpy(score), keep


@requires_core
class TestTopkPruneParity:
    @SETTINGS
    @given(prune_inputs())
    def test_matches_reference(self, args):
        score, keep = args
        feat = torch.randn(score.shape[0], score.shape[1], 2, dtype=score.dtype)
        a = topk_prune(score, keep, feat, backend="core")
        b = topk_prune_ref(score, keep, feat)
        assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])

    def test_large(self):
        g = torch.Generator().manual_seed(1)
        score = torch.randint(0, 50, (2, 16384), generator=g).float()  # heavy ties
        for keep in (0.5, 100, 16383):
            assert torch.equal(topk_prune(score, keep)[0], topk_prune_ref(score, keep)[0])


@requires_core
class TestTopkPruneGradcheck:
    def test_gradcheck_gathered(self):
        g = torch.Generator().manual_seed(0)
        score = torch.randn(2, 9, generator=g, dtype=torch.float64)
        a = torch.randn(2, 9, 3, generator=g, dtype=torch.float64, requires_grad=True)
        b = torch.randn(2, 9, 2, 2, generator=g, dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(lambda x, y: topk_prune(score, 4, x, y, backend="core")[1:], (a, b))

    def test_gradient_is_scattered(self):
        score = torch.tensor([[0.3, 0.9, 0.1, 0.8]], dtype=torch.float64)
        x = torch.ones(1, 4, 2, dtype=torch.float64, requires_grad=True)
        idx, y = topk_prune(score, 2, x)
        (y * torch.tensor([2.0, 3.0], dtype=torch.float64)).sum().backward()
        assert x.grad.tolist() == [[[0, 0], [2, 3], [0, 0], [2, 3]]]
        assert not idx.requires_grad


@requires_core
class TestTopkPruneThreads:
    def test_thread_count_invariance(self):
        score = torch.randint(0, 20, (9, 40000)).double().numpy()  # > 2^16 scores a thread: really parallel
        outs = [_core.core.topk_prune(score, 12345, nt) for nt in (1, 2, 4)]
        for o in outs[1:]:
            np.testing.assert_array_equal(outs[0], o)

    def test_two_python_threads(self):
        scores = [torch.randn(4, 20000) for _ in range(2)]
        expected = [topk_prune_ref(s, 0.5)[0] for s in scores]
        ok, errors = [0, 0], []

        def work(j):
            try:
                for _ in range(10):
                    ok[j] += torch.equal(topk_prune(scores[j], 0.5)[0], expected[j])
            except Exception as exc:  # pragma: no cover - reported below
                errors.append(exc)

        threads = [threading.Thread(target=work, args=(j,)) for j in (0, 1)]
        for th in threads:
            th.start()
        for th in threads:
            th.join()
        assert not errors and ok == [10, 10]


def _malformed_topk_call(rng: random.Random):
    B, M = rng.randint(1, 4), rng.randint(1, 8)
    dt = rng.choice([np.float32, np.float64])
    kw = dict(score=np.random.default_rng(rng.randrange(1 << 30)).standard_normal((B, M)).astype(dt),
              k=rng.randint(1, M), num_threads=1)
    target = rng.choice(["score", "score", "k", "num_threads"])
    if target == "score":
        v = kw["score"]
        kind = rng.choice(["type", "dtype", "ndim", "nan", "noncontig", "empty", "none"])
        if kind == "type":
            v = rng.choice([v.tolist(), torch.from_numpy(v), 1.0, "s", object()])
        elif kind == "dtype":
            v = v.astype(rng.choice([np.int32, np.int64, np.float16, np.complex128, np.bool_, np.uint8]))
        elif kind == "ndim":
            v = rng.choice([v[0], v[None], np.float32(1.0), np.zeros((), dt)])
        elif kind == "nan":
            v = v.copy()
            v.flat[rng.randrange(v.size)] = np.nan
        elif kind == "noncontig":  # inner stride 2 with >= 2 columns
            v = np.repeat(v, 2 if M >= 2 else 4, axis=1)[:, ::2]
        elif kind == "empty":
            v = np.zeros((B, 0), dt)
        else:
            v = None
        kw["score"] = v
    elif target == "k":
        kw["k"] = rng.choice([0, -1, M + 1, 10 ** 30, 1.0, 0.5, "1", None, True, [1], np.float64(1.0)])
    else:
        kw["num_threads"] = rng.choice([-1, 1.0, "1", None, 10 ** 30, 100000])
    return kw


@requires_core
class TestTopkPruneFuzz:
    def test_malformed_calls_raise(self):
        rng = random.Random(99)
        for _ in range(1200):
            kw = _malformed_topk_call(rng)
            with pytest.raises((TypeError, ValueError)):
                _core.core.topk_prune(**kw)
        assert _core.core.topk_prune(np.array([[3.0, 1.0, 2.0]]), 2).tolist() == [[0, 2]]
