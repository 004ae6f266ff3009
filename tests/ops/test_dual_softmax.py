"""Streaming dual-softmax matcher (csrc/dual_softmax.h) against the dense torch reference."""
from __future__ import annotations

import random
import threading

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from posematcher.ops import _core
from posematcher.ops.matching import (Matches, dual_softmax_dense, dual_softmax_match, dual_softmax_match_ref,
                                      matches_from_dense)
from tests.conftest import requires_core
from tests.factories import match_features, random_mask

# Thresholds on both paths of the kernel: >= ~1/63 keeps row candidates in one GEMM pass, below a second pass runs.
THRESHOLDS = (0.0, 0.005, 0.0199, 0.05, 0.2, 0.5, 1.0)
SETTINGS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _triples(m: Matches) -> list[tuple[int, int, int]]:
    return list(zip(m.batch.tolist(), m.idx_i.tolist(), m.idx_o.tolist()))


def assert_matches_close(k: Matches, r: Matches, P: torch.Tensor, threshold: float, atol: float, rtol: float):
    """Kernel matches ``k`` vs reference matches ``r`` (dense reference ``P``): identical as sets except for pairs
    the reference itself cannot decide within tolerance (a near-tie of the row or column maximum, or P within
    tolerance of the threshold); conf and obj_score within ``atol + rtol * |ref|``."""
    P = P.detach().double()
    tol = lambda v: atol + rtol * abs(v)  # noqa: E731
    ks, rs = _triples(k), _triples(r)
    assert len(set(ks)) == len(ks)
    sk, sr = set(ks), set(rs)
    for b, i, o in sk - sr:  # kernel-only: must be (nearly) a mutual max above the threshold in the reference
        p = float(P[b, i, o])
        assert float(P[b, i].max()) - p <= tol(p), ("kernel-only match is not a near row max", b, i, o)
        assert float(P[b, :, o].max()) - p <= tol(p), ("kernel-only match is not a near column max", b, i, o)
        assert p >= threshold - tol(threshold), ("kernel-only match below the threshold", b, i, o, p)
    for b, i, o in sr - sk:  # reference-only: a near-tie with another entry, or near the threshold / zero
        p = float(P[b, i, o])
        row = P[b, i].clone()
        row[o] = -1.0
        col = P[b, :, o].clone()
        col[i] = -1.0
        explained = (p - float(row.max()) <= tol(p) or p - float(col.max()) <= tol(p)
                     or p - threshold <= tol(threshold) or p <= atol)
        assert explained, ("reference-only match the kernel missed", b, i, o, p)
    ref_conf = dict(zip(rs, r.conf.tolist()))
    for t, c in zip(ks, k.conf.tolist()):
        if t in ref_conf:
            assert abs(c - ref_conf[t]) <= tol(ref_conf[t]), ("conf", t, c, ref_conf[t])
    assert k.obj_score.shape == r.obj_score.shape and k.obj_score.dtype == r.obj_score.dtype
    torch.testing.assert_close(k.obj_score.double(), r.obj_score.double(), atol=atol, rtol=rtol)
    # sorted by (batch, idx_i), like the reference
    assert ks == sorted(ks)


def _compare(fi, fo, temperature=0.1, threshold=0.2, mi=None, mo=None, scale="sqrt_dim", atol=None, rtol=None):
    f64 = fi.dtype == torch.float64
    atol = (1e-12 if f64 else 1e-5) if atol is None else atol
    rtol = (1e-9 if f64 else 2e-4) if rtol is None else rtol
    k = dual_softmax_match(fi, fo, temperature, threshold, mi, mo, scale, backend="core")
    P = dual_softmax_dense(fi, fo, temperature, mi, mo, scale)
    r = matches_from_dense(P, threshold)  # = dual_softmax_match_ref, without computing P twice
    assert_matches_close(k, r, P, threshold, atol, rtol)
    return k, r


def _one_hot_features(B, N, M, C, perms, dtype=torch.float32, scale=4.0):
    """feat_i row i = scale * e_i; feat_o row o = scale * e_perm[o] (C >= max(N, M)): known unique matches."""
    fi = torch.zeros(B, N, C, dtype=dtype)
    fo = torch.zeros(B, M, C, dtype=dtype)
    fi[:, torch.arange(N), torch.arange(N)] = scale
    for b, perm in enumerate(perms):
        fo[b, torch.arange(M), torch.as_tensor(perm)] = scale
    return fi, fo


@requires_core
class TestDualSoftmaxSmoke:
    def test_example(self):
        f = torch.randn(1, 10, 8)
        m = dual_softmax_match(f, f, threshold=0.0)
        assert torch.equal(m.idx_i, m.idx_o) and len(m.idx_i) == 10

    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_output_types(self, dtype):
        fi, fo = match_features(2, 30, 50, 16, dtype=dtype)
        m = dual_softmax_match(fi, fo)
        assert isinstance(m, Matches)
        for t in (m.batch, m.idx_i, m.idx_o):
            assert t.dtype == torch.int64 and t.dim() == 1 and len(t) == len(m.conf)
        assert m.conf.dtype == dtype and m.obj_score.dtype == dtype and m.obj_score.shape == (2, 50)
        assert not m.conf.requires_grad and not m.obj_score.requires_grad

    def test_backend_switch(self):
        fi, fo = match_features(1, 20, 40, 8)
        k = dual_softmax_match(fi, fo, backend="core")
        t = dual_softmax_match(fi, fo, backend="torch")
        r = dual_softmax_match_ref(fi, fo)
        assert _triples(t) == _triples(r) and torch.equal(t.obj_score, r.obj_score)
        assert _triples(k) == _triples(r)

    def test_requires_grad_and_noncontiguous_inputs(self):
        fi, fo = match_features(2, 24, 40, 8)
        fi_nc = fi.transpose(1, 2).contiguous().transpose(1, 2).requires_grad_(True)
        assert not fi_nc.is_contiguous()
        a = dual_softmax_match(fi_nc, fo, backend="core")
        b = dual_softmax_match(fi, fo, backend="core")
        assert _triples(a) == _triples(b) and torch.equal(a.obj_score, b.obj_score)

    @pytest.mark.parametrize("scale", ["sqrt_dim", "cosine"])
    @pytest.mark.parametrize("threshold", [0.0, 0.2])  # second-pass and one-pass row argmaxes
    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_multi_stripe_multi_block(self, scale, threshold, dtype):
        # N > 16 stripes of 64 rows (uneven chunks), M > 2 GEMM blocks, masks on both sides.
        fi, fo = match_features(2, 1100, 2100, 24, dtype=dtype, seed=3)
        mi, mo = random_mask(2, 1100, 0.9, seed=1), random_mask(2, 2100, 0.8, seed=2)
        _compare(fi, fo, 0.1, threshold, mi, mo, scale)
        if scale == "sqrt_dim":
            _compare(fi, fo, 0.1, threshold, None, None, scale)


@requires_core
class TestDualSoftmaxExceptions:
    def test_wrapper_errors(self):
        fi, fo = match_features(1, 4, 5, 3)
        with pytest.raises(TypeError, match="feat_i"):
            dual_softmax_match(fi.numpy(), fo)
        with pytest.raises(ValueError, match="feat_i"):
            dual_softmax_match(fi[0], fo)
        with pytest.raises(ValueError, match="feat_o"):
            dual_softmax_match(fi, fo[..., :2])
        with pytest.raises(TypeError, match="feat_o"):
            dual_softmax_match(fi, fo.double())
        with pytest.raises(TypeError, match="feat_i"):
            dual_softmax_match(fi.int(), fo.int())
        for t in (0.0, -1.0, float("nan"), float("inf"), 10 ** 400):
            with pytest.raises(ValueError, match="temperature"):
                dual_softmax_match(fi, fo, temperature=t)
        with pytest.raises(TypeError, match="temperature"):
            dual_softmax_match(fi, fo, temperature="0.1")
        for t in (-0.1, 1.5, float("nan")):
            with pytest.raises(ValueError, match="threshold"):
                dual_softmax_match(fi, fo, threshold=t)
        with pytest.raises(TypeError, match="threshold"):
            dual_softmax_match(fi, fo, threshold=None)
        with pytest.raises(ValueError, match="scale"):
            dual_softmax_match(fi, fo, scale="dot")
        with pytest.raises(TypeError, match="mask_i"):
            dual_softmax_match(fi, fo, mask_i=torch.ones(1, 4))
        with pytest.raises(ValueError, match="mask_o"):
            dual_softmax_match(fi, fo, mask_o=torch.ones(1, 4, dtype=torch.bool))
        with pytest.raises(ValueError, match="backend"):
            dual_softmax_match(fi, fo, backend="cuda")
        with pytest.raises(TypeError, match="backend='core'"):
            dual_softmax_match(fi.half(), fo.half(), backend="core")

    def test_overflow_bound(self):
        # |S| could overflow float32: a clear ValueError (the dense reference returns NaN there).
        # (the unnormalised LoFTR similarity: cosine similarities are bounded by 1 / temperature)
        fi = torch.full((1, 3, 4), 1e19)
        with pytest.raises(ValueError, match="overflow"):
            dual_softmax_match(fi, fi, scale="sqrt_dim", backend="core")
        assert torch.isnan(dual_softmax_dense(fi, fi, scale="sqrt_dim")).all()
        # float64 has the range for it
        m = dual_softmax_match(fi.double(), fi.double(), threshold=0.0, scale="sqrt_dim", backend="core")
        assert torch.isfinite(m.obj_score).all()

    def test_binding_errors_name_the_argument(self):
        a = np.zeros((1, 3, 4), np.float32)
        with pytest.raises(TypeError, match="feat_o"):
            _core.core.dual_softmax_match(a, a.astype(np.float64))
        with pytest.raises(ValueError, match="feat_i.*C-contiguous"):
            _core.core.dual_softmax_match(np.zeros((1, 4, 3), np.float32).transpose(0, 2, 1), a)
        with pytest.raises(ValueError, match="feat_o.*NaN"):
            _core.core.dual_softmax_match(a, np.full((1, 2, 4), np.nan, np.float32))
        with pytest.raises(ValueError, match="num_threads"):
            _core.core.dual_softmax_match(a, a, num_threads=-1)
        with pytest.raises(TypeError, match="mask_o"):
            _core.core.dual_softmax_match(a, a, mask_o=np.ones((1, 3), np.int8))


@requires_core
class TestDualSoftmaxCardinality:
    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    @pytest.mark.parametrize("N,M", [(6, 9), (9, 6), (1, 7), (7, 1), (1, 1)])
    def test_known_permutation(self, dtype, N, M):
        C = max(N, M)
        g = torch.Generator().manual_seed(N * 31 + M)
        perms = [torch.randperm(C, generator=g)[:M] for _ in range(2)]
        fi, fo = _one_hot_features(2, N, M, C, perms, dtype)
        m = dual_softmax_match(fi, fo, temperature=0.1, threshold=0.2)
        expect = sorted((b, int(p), o) for b in range(2) for o, p in enumerate(perms[b].tolist()) if p < N)
        assert _triples(m) == expect
        assert (m.conf > 0.99).all()

    def test_unique_and_bounded(self):
        fi, fo = match_features(3, 50, 80, 16, seed=5)
        m = dual_softmax_match(fi, fo, threshold=0.0)
        for b in range(3):
            sel = m.batch == b
            assert len(set(m.idx_i[sel].tolist())) == int(sel.sum()) <= 50
            assert len(set(m.idx_o[sel].tolist())) == int(sel.sum())
        assert (m.conf > 0).all() and (m.conf <= 1).all()
        # sum_o obj_score = sum of P <= number of rows (each row of P sums to <= 1) and obj_score <= 1
        assert (m.obj_score.sum(1) <= 50 + 1e-3).all() and (m.obj_score <= 1 + 1e-6).all()

    @pytest.mark.parametrize("N, nv", [(65, 64), (65, 33), (130, 100), (1000, 520)])
    def test_masked_rows_make_more_stripes(self, N, nv):
        """Fewer valid rows than N can cut into more (shorter) stripes than N rows would: the per-chunk column
        accumulators must hold them (this once wrote past them)."""
        g = torch.Generator().manual_seed(N + nv)
        fi, fo = torch.randn(1, N, 16, generator=g), torch.randn(1, 64, 16, generator=g)
        mi = torch.zeros(1, N, dtype=torch.bool)
        mi[0, torch.randperm(N, generator=g)[:nv]] = True
        for threshold in (0.2, 0.01):
            _compare(fi, fo, 0.1, threshold, mi, None, "cosine")

    def test_masks_zero_scores_and_no_matches(self):
        fi, fo = match_features(3, 20, 30, 8, seed=2)
        mi = torch.ones(3, 20, dtype=torch.bool)
        mo = torch.ones(3, 30, dtype=torch.bool)
        mi[0, ::2] = False      # masked tokens
        mo[1, 5:] = False       # masked points
        mi[2] = False           # fully masked batch
        m = dual_softmax_match(fi, fo, threshold=0.0, mask_i=mi, mask_o=mo)
        assert not any(b == 0 and i % 2 == 0 for b, i, _ in _triples(m))
        assert not any(b == 1 and o >= 5 for b, _, o in _triples(m))
        assert not (m.batch == 2).any()
        assert (m.obj_score[1, 5:] == 0).all() and (m.obj_score[2] == 0).all()
        # each valid column of batch 1 is a full column softmax over valid rows: sum_o obj = sum P <= 20
        assert torch.isclose(m.obj_score[1, :5].sum(), dual_softmax_dense(fi, fo, mask_i=mi, mask_o=mo)[1].sum())

    def test_empty(self):
        fi, fo = match_features(2, 0, 5, 4)
        m = dual_softmax_match(fi, fo, backend="core")
        assert len(m.conf) == 0 and m.obj_score.shape == (2, 5) and (m.obj_score == 0).all()
        fi, fo = match_features(2, 5, 0, 4)
        m = dual_softmax_match(fi, fo, backend="core")
        assert len(m.conf) == 0 and m.obj_score.shape == (2, 0)

    def test_zero_channels(self):
        fi, fo = torch.zeros(1, 3, 0), torch.zeros(1, 4, 0)
        _compare(fi, fo, threshold=0.0)


@requires_core
class TestDualSoftmaxTies:
    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_duplicated_points_lowest_index(self, dtype):
        # Object points 3 and 1 are copies of point 0 / 2 placed at every SIMD position: the row argmax (a tie)
        # must be the lowest index, as torch.argmax.
        C = 4
        base = 3.0 * torch.eye(C, dtype=dtype)
        fi = base[None, :2]                       # tokens e0, e1
        fo = base[[2, 0, 1, 0, 1] * 7][None]      # e0 at 1, 3, 6, ...; e1 at 2, 4, 7, ...
        m = dual_softmax_match(fi, fo, threshold=0.0)
        assert _triples(m) == [(0, 0, 1), (0, 1, 2)]
        r = dual_softmax_match_ref(fi, fo, threshold=0.0)
        assert _triples(r) == _triples(m)

    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_duplicated_tokens_lowest_index(self, dtype):
        C = 4
        base = 3.0 * torch.eye(C, dtype=dtype)
        fi = base[[1, 0, 0, 1, 2] * 30][None]     # 150 tokens: rows over several stripes and chunks
        fo = base[None, :3]
        m = dual_softmax_match(fi, fo, threshold=0.0)
        assert _triples(m) == [(0, 0, 1), (0, 1, 0), (0, 4, 2)]
        assert _triples(dual_softmax_match_ref(fi, fo, threshold=0.0)) == _triples(m)

    @pytest.mark.parametrize("threshold", [0.0, 0.2])
    def test_large_magnitude_conf_consistent(self, threshold):
        # Found by hypothesis: S ~ 1.8e7 (float32 ulp 2; the unnormalised sqrt_dim similarity).  The small-threshold path recomputes S and must get the
        # same bits as the first pass, or the confidence is off by exp(ulps) (it was 54.6 = e^4).
        fi = torch.zeros(1, 4, 4)
        fi[0, 1, :2] = torch.tensor([1941.5938, 1737.5])
        fo = torch.full((1, 1, 4), 1941.75)
        m = dual_softmax_match(fi, fo, threshold=threshold, scale="sqrt_dim", backend="core")
        assert _triples(m) == [(0, 1, 0)] and m.conf.tolist() == [1.0]
        assert m.obj_score.tolist() == [[1.0]]

    def test_all_equal_scores(self):
        fi, fo = torch.zeros(1, 5, 3), torch.ones(1, 7, 3)
        m = dual_softmax_match(fi, fo, threshold=0.0)
        assert _triples(m) == [(0, 0, 0)]
        torch.testing.assert_close(m.conf, torch.tensor([1 / 35.0]))
        torch.testing.assert_close(m.obj_score, torch.full((1, 7), 1 / 7.0))


def _shapes(draw, max_n=10, max_m=10, max_c=6):
    B = draw(st.integers(1, 2))
    N = draw(st.integers(1, max_n))
    M = draw(st.integers(1, max_m))
    C = draw(st.integers(1, max_c))
    return B, N, M, C


@st.composite
def moderate_inputs(draw):
    dtype = draw(st.sampled_from([np.float32, np.float64]))
    B, N, M, C = _shapes(draw)
    el = st.floats(-3, 3, width=32)
    fi = draw(hnp.arrays(dtype, (B, N, C), elements=el))
    fo = draw(hnp.arrays(dtype, (B, M, C), elements=el))
    masks = draw(st.sampled_from(["none", "i", "o", "both"]))
    mi = draw(hnp.arrays(np.bool_, (B, N))) if masks in ("i", "both") else None
    mo = draw(hnp.arrays(np.bool_, (B, M))) if masks in ("o", "both") else None
    t = draw(st.sampled_from([0.1, 0.5, 1.0]))
    thr = draw(st.sampled_from(THRESHOLDS))
    scale = draw(st.sampled_from(["sqrt_dim", "cosine"]))
    return fi, fo, mi, mo, t, thr, scale


def _t(a):
    return None if a is None else torch.from_numpy(a)


@requires_core
class TestDualSoftmaxParity:
    @SETTINGS
    @given(moderate_inputs())
    def test_moderate(self, args):
        fi, fo, mi, mo, t, thr, scale = args
        _compare(_t(fi), _t(fo), t, thr, _t(mi), _t(mo), scale)

    @SETTINGS
    @given(st.data())
    def test_large_magnitude_float64(self, data):
        # |x| up to 1e4: S up to ~1e9, the log-sum-exps stay finite, results agree with the reference.
        B, N, M, C = _shapes(data.draw)
        el = st.floats(-1e4, 1e4)
        fi = data.draw(hnp.arrays(np.float64, (B, N, C), elements=el))
        fo = data.draw(hnp.arrays(np.float64, (B, M, C), elements=el))
        mi = data.draw(st.one_of(st.none(), hnp.arrays(np.bool_, (B, N))))
        thr = data.draw(st.sampled_from(THRESHOLDS))
        k, _ = _compare(_t(fi), _t(fo), 0.1, thr, _t(mi), None, atol=1e-6, rtol=1e-4)
        assert torch.isfinite(k.obj_score).all() and torch.isfinite(k.conf).all()

    @SETTINGS
    @given(st.data())
    def test_large_magnitude_float32_exact_structure(self, data):
        # float32, |x| up to 8192, features k * 4096 (k in [-2, 2]) and C in {1, 4, 16}: every dot product is exact
        # in both implementations, so ties are exact ties and the gaps (>= ~1e7) dwarf the rounding of S (~1e2).
        B, N, M, _ = _shapes(data.draw)
        C = data.draw(st.sampled_from([1, 4, 16]))
        el = st.integers(-2, 2)
        fi = data.draw(hnp.arrays(np.int64, (B, N, C), elements=el)).astype(np.float32) * 4096
        fo = data.draw(hnp.arrays(np.int64, (B, M, C), elements=el)).astype(np.float32) * 4096
        mo = data.draw(st.one_of(st.none(), hnp.arrays(np.bool_, (B, M))))
        thr = data.draw(st.sampled_from(THRESHOLDS))
        k, r = _compare(_t(fi), _t(fo), 0.1, thr, None, _t(mo), atol=1e-6, rtol=1e-5)
        assert _triples(k) == _triples(r)

    @SETTINGS
    @given(st.data())
    def test_large_magnitude_float32_invariants(self, data):
        # Arbitrary float32 features up to 1e4 (S ~ 1e9 with rounding ~1e2, so P is only defined up to that):
        # finite results, valid matches, the same results for any thread count.
        B, N, M, C = _shapes(data.draw)
        el = st.floats(-1e4, 1e4, width=32)
        fi = data.draw(hnp.arrays(np.float32, (B, N, C), elements=el))
        fo = data.draw(hnp.arrays(np.float32, (B, M, C), elements=el))
        thr = data.draw(st.sampled_from(THRESHOLDS))
        outs = [_core.core.dual_softmax_match(fi, fo, 0.1, thr, None, None, "sqrt_dim", nt) for nt in (1, 2)]
        for x, y in zip(*outs):
            np.testing.assert_array_equal(x, y)
        b, i, o, conf, obj = outs[0]
        assert np.isfinite(obj).all() and (obj >= 0).all() and (obj <= 1 + 1e-5).all()
        assert np.isfinite(conf).all() and (conf >= thr).all() and (conf > 0).all() and (conf <= 1 + 1e-6).all()
        assert len(set(zip(b, i))) == len(b) == len(set(zip(b, o)))


@requires_core
class TestDualSoftmaxThreads:
    def test_thread_count_invariance(self):
        fi, fo = match_features(2, 700, 1500, 16, seed=7)
        mi = random_mask(2, 700, 0.9, seed=3)
        for thr in (0.2, 0.0):
            outs = [_core.core.dual_softmax_match(fi.numpy(), fo.numpy(), 0.1, thr, mi.numpy(), None, "sqrt_dim", nt)
                    for nt in (1, 2, 3)]
            for other in outs[1:]:
                for x, y in zip(outs[0], other):
                    np.testing.assert_array_equal(x, y)

    def test_two_python_threads(self):
        inputs = [match_features(1, 300, 900, 16, seed=s) for s in (1, 2)]
        expected = [dual_softmax_match(fi, fo) for fi, fo in inputs]
        results: dict[int, list] = {0: [], 1: []}
        errors = []

        def work(j):
            try:
                for _ in range(4):
                    results[j].append(dual_softmax_match(*inputs[j]))
            except Exception as exc:  # pragma: no cover - reported below
                errors.append(exc)

        threads = [threading.Thread(target=work, args=(j,)) for j in (0, 1)]
        for th in threads:
            th.start()
        for th in threads:
            th.join()
        assert not errors
        for j in (0, 1):
            assert len(results[j]) == 4
            for m in results[j]:
                assert _triples(m) == _triples(expected[j])
                assert torch.equal(m.obj_score, expected[j].obj_score) and torch.equal(m.conf, expected[j].conf)


def _malformed_dual_softmax_call(rng: random.Random):
    """One malformed call to _core.dual_softmax_match: a valid call with one argument broken."""
    B, N, M, C = rng.randint(1, 3), rng.randint(1, 6), rng.randint(1, 6), rng.randint(1, 5)
    dt = rng.choice([np.float32, np.float64])
    kw = dict(feat_i=np.random.default_rng(rng.randrange(1 << 30)).standard_normal((B, N, C)).astype(dt),
              feat_o=np.random.default_rng(rng.randrange(1 << 30)).standard_normal((B, M, C)).astype(dt),
              temperature=0.1, threshold=0.2, mask_i=None, mask_o=None, scale="sqrt_dim", num_threads=1)
    target = rng.choice(["feat_i", "feat_o", "temperature", "threshold", "mask_i", "mask_o", "scale", "num_threads"])
    v = kw[target]
    if target in ("feat_i", "feat_o"):
        kind = rng.choice(["type", "dtype", "ndim", "shape", "nan", "inf", "noncontig", "none"])
        if kind == "type":
            v = rng.choice([v.tolist(), torch.from_numpy(v), 3.0, "x", object()])
        elif kind == "dtype":
            # the other float dtype: the other feature array then mismatches
            v = v.astype(rng.choice([np.int32, np.int64, np.float16, np.complex64, np.bool_,
                                     np.float64 if dt == np.float32 else np.float32]))
        elif kind == "ndim":
            v = rng.choice([v[0], v[None], v.reshape(-1)])
        elif kind == "shape":
            if target == "feat_o":
                v = np.zeros((B + 1, M, C), dt) if rng.random() < 0.5 else np.zeros((B, M, C + 1), dt)
            else:  # feat_o then mismatches
                v = np.zeros((B, N, C + 1), dt) if rng.random() < 0.5 else np.zeros((B + 1, N, C), dt)
        elif kind in ("nan", "inf"):
            v = v.copy()
            v.flat[rng.randrange(v.size)] = np.nan if kind == "nan" else rng.choice([np.inf, -np.inf])
        elif kind == "noncontig":  # inner stride 2 with >= 2 channels: never C-contiguous
            v = np.repeat(v, 2, axis=2) if v.shape[2] >= 2 else np.repeat(v, 4, axis=2)
            v = v[:, :, ::2]
        else:
            v = None
    elif target in ("temperature", "threshold"):
        bad = [0.0, -1.0, float("nan"), float("inf"), None, "0.1", [0.1], True, 10 ** 400]
        if target == "threshold":
            bad = [-0.01, 1.01, float("nan"), float("-inf"), None, "0.2", (0.2,), False, 10 ** 400]
        v = rng.choice(bad)
    elif target in ("mask_i", "mask_o"):
        L = N if target == "mask_i" else M
        bad = [np.ones((B, L), np.int8), np.ones((B, L + 1), bool), np.ones((L,), bool),
               torch.ones(B, L, dtype=torch.bool), "mask", 1.0, np.ones((B, L), np.float32)]
        if B * L >= 2:  # a (1, 1) view is contiguous whatever its strides
            bad.append(np.ones((B, 2 * L), bool)[:, ::2])
        v = rng.choice(bad)
    elif target == "scale":
        v = rng.choice(["SQRT_DIM", "dot", "", None, 1, b"cosine"])
    else:
        v = rng.choice([-1, -100, 1.5, "2", None, 10 ** 20, 5000])
    kw[target] = v
    return kw


@requires_core
class TestDualSoftmaxFuzz:
    def test_malformed_calls_raise(self):
        rng = random.Random(1234)
        n = 0
        for _ in range(1200):
            kw = _malformed_dual_softmax_call(rng)
            with pytest.raises((TypeError, ValueError)):
                _core.core.dual_softmax_match(**kw)
            n += 1
        assert n == 1200
        # the extension still works afterwards
        f = np.eye(3, dtype=np.float32)[None] * 3
        b, i, o, conf, obj = _core.core.dual_softmax_match(f, f)
        assert list(i) == [0, 1, 2] == list(o)


class TestDefaults:
    """The ops', the nn module's and the C++ binding's defaults are the model's coarse matching (CoarseConfig)."""

    def test_signatures_agree_with_the_model_config(self):
        import inspect

        from posematcher.model.coarse_matcher import CoarseMatcher
        from posematcher.model.config import CoarseConfig
        from posematcher.nn import DualSoftmaxMatcher

        cfg = CoarseConfig()
        want = {"temperature": cfg.temperature, "threshold": cfg.threshold, "scale": cfg.scale}
        assert want == {"temperature": 0.1, "threshold": 0.1, "scale": "cosine"}     # the paper's
        for fn in (dual_softmax_match, dual_softmax_match_ref, dual_softmax_dense, matches_from_dense,
                   DualSoftmaxMatcher.__init__, CoarseMatcher.__init__):
            params = inspect.signature(fn).parameters
            got = {k: params[k].default for k in want if k in params}
            assert got and got == {k: want[k] for k in got}, (fn.__qualname__, got)
        m = DualSoftmaxMatcher()
        assert (m.temperature, m.threshold, m.scale) == (cfg.temperature, cfg.threshold, cfg.scale)

    def test_default_calls_match_the_explicit_config(self):
        from posematcher.model.config import CoarseConfig

        cfg = CoarseConfig()
        fi, fo = match_features(1, 40, 60, 16, seed=5)
        fi = fi * torch.linspace(0.2, 3.0, 40)[None, :, None]      # cosine and sqrt_dim differ on these
        kw = {"temperature": cfg.temperature, "threshold": cfg.threshold, "scale": cfg.scale}
        for backend in ("torch", "core") if _core.HAS_CORE else ("torch",):
            a, b = dual_softmax_match(fi, fo, backend=backend), dual_softmax_match(fi, fo, backend=backend, **kw)
            assert _triples(a) == _triples(b) and len(_triples(a)) > 0 and torch.equal(a.obj_score, b.obj_score)
        torch.testing.assert_close(dual_softmax_dense(fi, fo), dual_softmax_dense(fi, fo, cfg.temperature,
                                                                                  scale=cfg.scale))
        assert not torch.allclose(dual_softmax_dense(fi, fo), dual_softmax_dense(fi, fo, scale="sqrt_dim"))
        if _core.HAS_CORE:      # the raw binding's own defaults
            x, y = fi.numpy(), fo.numpy()
            raw = _core.core.dual_softmax_match(x, y)
            exp = _core.core.dual_softmax_match(x, y, cfg.temperature, cfg.threshold, None, None, cfg.scale)
            assert all(np.array_equal(u, v) for u, v in zip(raw, exp))
