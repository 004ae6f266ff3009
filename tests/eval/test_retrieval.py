"""posematcher.eval.retrieval: the view and roll hits of the retrieval stage's candidates, counted over queries."""
from __future__ import annotations

import types

import numpy as np
import pytest
import torch

from posematcher.data.geometry import rot_z
from posematcher.eval.retrieval import candidate_hit, retrieval_recall


def _rx(deg):
    import cv2

    return cv2.Rodrigues(np.array([np.radians(deg), 0.0, 0.0]))[0]


def test_candidate_hit_separates_the_view_and_the_roll():
    R = _rx(30.0)
    h = candidate_hit(_rx(40.0), 0.0, R)                      # 10 degrees out of plane, no roll
    assert h["view_deg"] == pytest.approx(10.0) and h["roll_deg"] < 1e-6 and h["view"] and h["view_roll"]
    h = candidate_hit(_rx(50.0), 0.0, R)                      # 20 degrees out of plane: the wrong view
    assert not h["view"] and not h["view_roll"]
    h = candidate_hit(rot_z(30.0) @ R, 0.0, R)                # the right view, 30 degrees of roll left
    assert h["view"] and not h["view_roll"] and h["roll_deg"] == pytest.approx(30.0)
    # the candidate's query rotation rolls the query camera: 30 degrees of it bring the view's roll to 0
    h = candidate_hit(rot_z(30.0) @ R, 30.0, R)
    assert h["view_roll"] and h["roll_deg"] < 1e-6


def test_recall_counts_the_first_and_any_candidate():
    R = _rx(30.0)
    view_R = torch.from_numpy(np.stack([R, rot_z(45.0) @ R, _rx(80.0)]))
    # query 1: the first candidate right; query 2: only the second; query 3: none
    plan = [[(0, 0.0)], [(2, 0.0), (1, 45.0)], [(2, 0.0), (1, 0.0)]]
    calls = iter(plan)

    def retrieve(image, K, bbox):
        return [{"views": torch.tensor([v]), "rotation_deg": d, "score": 1.0, "roll": 0} for v, d in next(calls)]

    est = types.SimpleNamespace(template=types.SimpleNamespace(view_R=view_R), retrieve=retrieve)
    r = retrieval_recall(est, [(None, None, None, R)] * 3)
    assert r["n"] == 3
    assert r["top1_view"] == pytest.approx(1 / 3) and r["top1_view_roll"] == pytest.approx(1 / 3)
    # query 3: its second candidate has the right view (a roll keeps the optical axis), 45 degrees of roll off
    assert r["any_view"] == pytest.approx(1.0) and r["any_view_roll"] == pytest.approx(2 / 3)
    with pytest.raises(ValueError, match="queries"):
        retrieval_recall(est, [])
    # a candidate finds the view when any of its views does
    calls = iter([[((2, 0), 0.0)]])

    def retrieve2(image, K, bbox):
        return [{"views": torch.tensor(list(v)), "rotation_deg": d, "score": 1.0, "roll": 0} for v, d in next(calls)]

    est.retrieve = retrieve2
    r = retrieval_recall(est, [(None, None, None, R)])
    assert r["top1_view_roll"] == 1.0 and r["median_residual_roll_deg"] < 1e-6


def test_estimator_retrieve_lists_what_the_second_pass_gets(monkeypatch):
    """PoseEstimator.retrieve gives the candidates estimate sends on, best first, with that roll's best views."""
    from posematcher.pose import PoseEstimator, build_template
    from tests.factories import plane_views, tiny_pose_model

    model = tiny_pose_model(coarse={"threshold": 0.0})
    tpl = build_template(plane_views(4), model=model, weights_id="test:tiny", max_points=200, crop_size=64,
                         rotations=(0.0, 120.0, 240.0))
    est = PoseEstimator(tpl, model=model, crop_size=64, refine="none", retrieval_views=2, rotation_candidates=2)
    fixed = torch.tensor([0.1, 0.3, 0.9, 0.05, 0.2, 0.8, 0.01, 0.4, 0.03, 0.02, 0.04, 0.7])
    monkeypatch.setattr(est, "view_scores", lambda pred: fixed.clone())
    K = np.array([[400.0, 0.0, 31.5], [0.0, 400.0, 31.5], [0.0, 0.0, 1.0]])
    img = np.random.default_rng(0).integers(0, 255, (64, 64, 3), dtype=np.uint8)
    c = est.retrieve(img, K)
    assert [x["roll"] for x in c] == [2, 1] and c[0]["score"] == pytest.approx(1.7)
    assert set(c[0]["views"].tolist()) == {2, 5} and set(c[1]["views"].tolist()) == {1, 7}
    assert PoseEstimator(tpl, model=model, crop_size=64, refine="none").retrieve(img, K) == []
