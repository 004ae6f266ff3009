"""Pose errors, rates, the summary.json schema and the BOP results CSV."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from posematcher.eval.metrics import RATES, pose_errors, rates, summary_dict, validate_summary
from posematcher.eval.report import BOP_HEADER, read_bop_results, write_bop_results, write_summary
from posematcher.ops import ModelIndex
from tests.factories import random_rotations

K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])


@pytest.fixture(scope="module")
def index():
    rng = np.random.default_rng(0)
    return ModelIndex(rng.uniform(-50, 50, (500, 3)))


class TestPoseErrors:
    def test_translation_offset(self, index):
        R = np.eye(3)
        t = np.array([0.0, 0.0, 800.0])
        e = pose_errors(index, False, R, t + [10.0, 0, 0], R, t, K)
        assert e["add"] == pytest.approx(10.0) and e["trans"] == pytest.approx(10.0) and e["rot"] == 0.0
        # a 10 mm shift parallel to the image at depth z moves projections by f * 10 / z (for the centred points)
        assert 500 * 10 / 850 < e["proj"] < 500 * 10 / 750

    def test_rotation_and_symmetry(self, index):
        R = random_rotations(1, 3)[0]
        t = np.array([5.0, 5.0, 700.0])
        c = math.cos(math.radians(30)), math.sin(math.radians(30))
        dR = np.array([[c[0], -c[1], 0], [c[1], c[0], 0], [0, 0, 1]])
        e = pose_errors(index, False, dR @ R, t, R, t, K)
        assert e["rot"] == pytest.approx(30.0, abs=1e-6) and e["trans"] == 0.0
        es = pose_errors(index, True, dR @ R, t, R, t, K)
        assert 0 < es["add"] < e["add"]          # ADD-S <= ADD

    def test_no_pose_is_nan(self, index):
        e = pose_errors(index, False, None, None, np.eye(3), np.zeros(3) + 500, K)
        assert all(math.isnan(v) for v in e.values())


class TestRates:
    def test_failures_count_and_thresholds_are_strict(self):
        r = rates(add=[5.0, 9.99, 10.0, math.nan], proj=[1.0, 4.9, 5.0, math.nan], rot=[1.0, 4.0, 6.0, math.nan],
                  trans=[10.0, 49.0, 10.0, math.nan], diameter=100.0)
        assert r == {"add_s_01d": 0.5, "proj_5px": 0.5, "cm5deg5": 0.5}

    def test_inf_is_a_failure(self):
        assert rates([math.inf], [math.inf], [1.0], [1.0], 100.0)["proj_5px"] == 0.0


def _summary():
    return summary_dict("posematcher", {2: {"add_s_01d": 0.5, "proj_5px": 0.25, "cm5deg5": 0.0, "n": 4},
                                        1: {"add_s_01d": 1.0, "proj_5px": 0.75, "cm5deg5": 0.5, "n": 2}}, 0.125)


class TestSummarySchema:
    def test_exact_schema(self, tmp_path):
        s = _summary()
        p = write_summary(tmp_path / "summary.json", s)
        d = json.loads(p.read_text())
        assert list(d) == ["method", "n_queries", "mean", "objects", "seconds_per_query"]
        assert d["method"] == "posematcher" and d["n_queries"] == 6 and d["seconds_per_query"] == 0.125
        assert list(d["mean"]) == list(RATES) and list(d["objects"]) == ["1", "2"]
        assert list(d["objects"]["1"]) == [*RATES, "n"] and d["objects"]["2"]["n"] == 4
        assert d["mean"] == {"add_s_01d": 0.75, "proj_5px": 0.5, "cm5deg5": 0.25}   # mean over objects
        assert all(isinstance(v, float) for v in d["mean"].values()) and isinstance(d["n_queries"], int)
        validate_summary(d)

    @pytest.mark.parametrize("mutate", [
        lambda d: d.update(extra=1),
        lambda d: d.pop("seconds_per_query"),
        lambda d: d["mean"].update(add_s_01d=1.5),
        lambda d: d["mean"].update(add_s_01d=1),
        lambda d: d["objects"]["1"].pop("n"),
        lambda d: d["objects"]["1"].update(n=3),
        lambda d: d["objects"].update({"x": d["objects"]["1"]}),
        lambda d: d.update(n_queries=6.0),
        lambda d: d.update(method=None),
    ])
    def test_violations_are_rejected(self, mutate):
        d = json.loads(json.dumps(_summary()))
        mutate(d)
        with pytest.raises(ValueError, match="summary"):
            validate_summary(d)


class TestBopResults:
    def test_round_trip_and_format(self, tmp_path):
        R = random_rotations(2, 0)
        recs = [{"scene_id": 1, "im_id": 3, "obj_id": 5, "score": 0.5, "R": R[0], "t": [1.0, 2.0, 300.0],
                 "time": 0.25},
                {"scene_id": 1, "im_id": 3, "obj_id": 6, "score": 0.0, "R": None, "t": None, "time": 0.5},
                {"scene_id": 2, "im_id": 0, "obj_id": 5, "score": 0.9, "R": R[1], "t": [0.0, 0.0, 500.0],
                 "time": 0.125}]
        p = write_bop_results(tmp_path / "x_lm-test.csv", recs)
        lines = p.read_text().splitlines()
        assert lines[0] == ",".join(BOP_HEADER) == "scene_id,im_id,obj_id,score,R,t,time"
        assert len(lines) == 3                                        # the query without a pose is left out
        f = lines[1].split(",")
        assert len(f) == 7 and len(f[4].split(" ")) == 9 and len(f[5].split(" ")) == 3
        assert float(f[6]) == pytest.approx(0.75)                      # the image's time: both its estimates
        back = read_bop_results(p)
        assert [(r["scene_id"], r["im_id"], r["obj_id"]) for r in back] == [(1, 3, 5), (2, 0, 5)]
        assert np.allclose(back[0]["R"], R[0], atol=1e-7) and np.allclose(back[1]["t"], [0, 0, 500])

    def test_malformed_file(self, tmp_path):
        p = tmp_path / "bad.csv"
        p.write_text("scene_id,im_id\n1,2\n")
        with pytest.raises(ValueError, match="header"):
            read_bop_results(p)
        p.write_text(",".join(BOP_HEADER) + "\n1,2,3,0.5,1 0 0,1 2 3,0.1\n")
        with pytest.raises(ValueError, match="9"):
            read_bop_results(p)
