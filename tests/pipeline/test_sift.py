"""The SIFT baseline on synthetic posed views (no rendering): a reference view as the query gives its pose."""
from __future__ import annotations

import numpy as np
import pytest

from posematcher.data.geometry import rotation_angle_deg
from posematcher.data.three_view import mask_to_box
from posematcher.pose import ReferenceViews, SiftEstimator, View
from tests.factories import plane_views


@pytest.fixture(scope="module")
def views():
    return plane_views(4, H=192, W=256)


class TestSift:
    def test_reference_view_as_query(self, views):
        est = SiftEstimator(views, crop_size=256)
        assert est.num_points > 100 and set(np.unique(est.view_idx)) == {0, 1, 2, 3}
        v = views[2]
        res = est.estimate(v.rgb, v.K, mask_to_box(v.mask))
        assert res.ok and res.reason is None and res.n_matches >= 20
        # measured: 0.09-0.35 degrees and 0.28-0.47 mm over the four views at 500 mm (10 mm is the ADD threshold)
        assert rotation_angle_deg(res.R, v.R) < 0.5 and np.abs(res.t - v.t).max() < 1.5
        assert res.matches["template_idx"].shape == (res.n_matches,) and 0 < res.score <= 1

    def test_blank_query_is_a_reason(self, views):
        res = SiftEstimator(views).estimate(np.zeros((192, 256, 3), np.uint8), views[0].K)
        assert not res.ok and "only 0 matches" in res.reason and res.n_matches == 0

    def test_untextured_views(self):
        v = plane_views(2)
        flat = [View(np.full_like(x.rgb, 128), x.mask, x.depth, x.K, x.R, x.t) for x in (v[0], v[1])]
        with pytest.raises(ValueError, match="no SIFT keypoint"):
            SiftEstimator(ReferenceViews.from_list(flat))

    @pytest.mark.parametrize("kw", [{"ratio": 0}, {"k": 1}, {"reproj_px": -1}, {"crop_size": 12}])
    def test_bad_config(self, views, kw):
        with pytest.raises(ValueError):
            SiftEstimator(views, **kw)
