"""posematcher.eval.diagnostics.keypoint_bias: the radial fit and residual of keypoints against their ground-truth
projections."""
from __future__ import annotations

import numpy as np
import pytest

from posematcher.eval.diagnostics import keypoint_bias


def test_radial_fit_recovers_scale_and_shift():
    rng = np.random.default_rng(0)
    c = np.array([320.0, 240.0])
    p = c + rng.normal(0, 40, (200, 2))
    kp = c + (1 - 0.005) * (p - c) + np.array([0.7, -0.3]) + rng.normal(0, 0.05, (200, 2))
    scale, shift = keypoint_bias.radial_fit(kp, p, c)
    assert scale == pytest.approx(-0.005, abs=5e-4)
    np.testing.assert_allclose(shift, [0.7, -0.3], atol=0.02)


def test_radial_residual_sign():
    c = np.zeros(2)
    p = np.array([[10.0, 0.0], [0.0, -20.0]])
    kp = np.array([[9.0, 0.5], [0.0, -22.0]])      # the first moved inward by 1 px, the second outward by 2 px
    np.testing.assert_allclose(keypoint_bias.radial_residual(kp, p, c), [-1.0, 2.0])


def test_radial_fit_rejects_bad_shapes():
    with pytest.raises(ValueError, match="kp, proj"):
        keypoint_bias.radial_fit(np.zeros((3, 2)), np.zeros((4, 2)), np.zeros(2))
    with pytest.raises(ValueError, match="N >= 2"):
        keypoint_bias.radial_fit(np.zeros((1, 2)), np.zeros((1, 2)), np.zeros(2))
