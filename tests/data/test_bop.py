"""BOP writer -> reader round trip on our renders, and a hand-made fixture written from the BOP format description."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import trimesh

from posematcher.data.bop import BopDataset, BopWriter, load_detections, mask_bbox, write_detections, write_ply
from posematcher.data.geometry import axis_angle
from posematcher.data.objects import ObjectModel
from posematcher.data.render import Renderer, random_light

K = np.array([[90.0, 0.0, 31.5], [0.0, 90.0, 23.5], [0.0, 0.0, 1.0]])


class TestWriterReaderRoundTrip:
    def test_frames_and_annotations(self, gl, cube, tmp_path):
        r = Renderer(64, 48)
        rng = np.random.default_rng(0)
        poses = [(axis_angle(rng.normal(size=3), rng.uniform(0, 3)), np.array([3.0, -2.0, 500.0 + 20 * i]))
                 for i in range(3)]
        outs = []
        with BopWriter(tmp_path, "train_pbr", rgb_ext=".png", depth_scale=0.1) as w:
            w.write_models([cube], [7])
            for i, (R, t) in enumerate(poses):
                o = r.render(cube, K, R, t, random_light(rng), background=(10, 20, 30))
                outs.append(o)
                w.add_frame(7, i, o.rgb, o.depth, K, [(7, R, t, o.mask)])
        ds = BopDataset(tmp_path, "train", split_type="pbr")
        assert ds.scene_ids == [7] and ds.image_ids(7) == [0, 1, 2] and ds.obj_ids == [7]
        assert ds.diameter(7) == pytest.approx(cube.diameter) and ds.symmetric_obj_ids == []
        for i, ((R, t), o) in enumerate(zip(poses, outs)):
            f = ds.read_frame(7, i)
            assert np.allclose(f["K"], K) and f["depth_scale"] == 0.1
            (oid, R2, t2), = f["gts"]
            assert oid == 7 and np.allclose(R2, R, atol=1e-12) and np.allclose(t2, t)
            assert (f["rgb"] == o.rgb).all()
            assert np.abs(f["depth"] - o.depth).max() <= 0.05 + 1e-4
            assert (ds.read_mask(7, i, 0) == o.mask).all() and (ds.read_mask(7, i, 0, visib=False) == o.mask).all()
            info = ds.scene_gt_info(7)[i][0]
            assert info["bbox_visib"] == mask_bbox(o.mask) and info["visib_fract"] == 1.0
            assert info["px_count_visib"] == int(o.mask.sum())
        inst = ds.instances()
        assert len(inst) == 3 and inst[1].im_id == 1 and inst[1].obj_id == 7
        assert json.loads((tmp_path / "models" / "objects.json").read_text())["7"]["name"] == "test/cube"

    def test_models_round_trip(self, tmp_path):
        v = np.array([[-50, -50, 0], [50, -50, 0], [50, 50, 0], [-50, 50, 0]], float)
        tex = np.random.default_rng(0).integers(0, 255, (16, 16, 3), dtype=np.uint8)
        quad = ObjectModel.from_arrays("t/quad", v, np.array([[0, 1, 2], [0, 2, 3]]),
                                       uv=np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float), texture=tex)
        m = trimesh.creation.icosphere(1, 30.0)
        cols = np.random.default_rng(1).integers(0, 255, (len(m.vertices), 4), dtype=np.uint8)
        m.visual.vertex_colors = cols
        ball = ObjectModel.from_trimesh(m, "t/ball")
        box = ObjectModel.from_trimesh(trimesh.creation.box((10.0, 20.0, 30.0)), "t/box")
        w = BopWriter(tmp_path)
        info = w.write_models([quad, ball, box])
        assert set(info) == {1, 2, 3} and info[3]["size_z"] == pytest.approx(30.0)
        (tmp_path / "test" / "000001").mkdir(parents=True)
        ds = BopDataset(tmp_path, "test")
        q2 = ds.load_model(1)
        assert q2.texture_mode == "uv" and (q2.texture == tex).all()
        assert np.allclose(q2.vertices, quad.vertices) and (q2.faces == quad.faces).all()
        assert np.allclose(q2.uv, quad.uv)
        b2 = ds.load_model(2)
        assert b2.texture_mode == "vertex" and (b2.vertex_colors == cols[:, :3]).all()
        x2 = ds.load_model(3)      # procedural texture baked into vertex colours
        assert x2.texture_mode == "vertex" and np.allclose(x2.vertices, box.vertices, atol=1e-4)
        assert x2.diameter == pytest.approx(box.diameter, rel=1e-5)

    def test_writer_errors(self, tmp_path):
        w = BopWriter(tmp_path)
        rgb = np.zeros((4, 4, 3), np.uint8)
        with pytest.raises(ValueError, match="does not fit uint16"):
            w.add_frame(1, 0, rgb, np.full((4, 4), 1e4), K, [])
        with pytest.raises(ValueError, match="depth_mm"):
            w.add_frame(1, 0, rgb, np.zeros((3, 4)), K, [])
        with pytest.raises(ValueError, match="not a rotation"):
            w.add_frame(1, 0, rgb, np.zeros((4, 4)), K, [(1, 2 * np.eye(3), np.zeros(3), np.ones((4, 4), bool))])
        with pytest.raises(ValueError, match="focal"):
            w.add_frame(1, 0, rgb, np.zeros((4, 4)), np.diag([0.0, 1.0, 1.0]), [])
        with pytest.raises(ValueError, match="rgb_ext"):
            BopWriter(tmp_path, rgb_ext=".bmp")


# ------------------------------------------------------------------------------------- the hand-made fixture
# Written by hand from bop_toolkit/docs/bop_datasets_format.md: an "lmo"-like dataset with one test image holding
# two objects (obj 1 a 100 mm cube, obj 10 symmetric), depth in 0.1 mm units, masks, targets and detections.

PLY_CUBE = """ply
format ascii 1.0
comment hand-made 100 mm cube
element vertex 8
property float x
property float y
property float z
property uchar red
property uchar green
property uchar blue
element face 12
property list uchar int vertex_indices
end_header
-50 -50 -50 255 0 0
50 -50 -50 0 255 0
50 50 -50 0 0 255
-50 50 -50 255 255 0
-50 -50 50 0 255 255
50 -50 50 255 0 255
50 50 50 255 255 255
-50 50 50 0 0 0
3 0 2 1
3 0 3 2
3 4 5 6
3 4 6 7
3 0 1 5
3 0 5 4
3 2 3 7
3 2 7 6
3 1 2 6
3 1 6 5
3 0 4 7
3 0 7 3
"""

MODELS_INFO = """{
  "1": {"diameter": 173.20508, "min_x": -50.0, "min_y": -50.0, "min_z": -50.0,
        "size_x": 100.0, "size_y": 100.0, "size_z": 100.0},
  "10": {"diameter": 164.6281, "min_x": -50.9, "min_y": -60.0, "min_z": -35.0,
         "size_x": 101.8, "size_y": 120.0, "size_z": 70.0,
         "symmetries_discrete": [[-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]]},
  "11": {"diameter": 175.889, "min_x": -36.0, "min_y": -38.0, "min_z": -87.0,
         "size_x": 72.0, "size_y": 76.0, "size_z": 174.0,
         "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
}"""

SCENE_CAMERA = """{
  "3": {"cam_K": [572.4114, 0.0, 325.2611, 0.0, 573.57043, 242.04899, 0.0, 0.0, 1.0], "depth_scale": 0.1}
}"""

SCENE_GT = """{
  "3": [
    {"cam_R_m2c": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0], "cam_t_m2c": [10.0, -20.0, 800.0], "obj_id": 1},
    {"cam_R_m2c": [0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0], "cam_t_m2c": [-5.5, 4.25, 950.0], "obj_id": 10}
  ]
}"""

SCENE_GT_INFO = """{
  "3": [
    {"bbox_obj": [2, 3, 20, 10], "bbox_visib": [2, 3, 20, 10], "px_count_all": 200, "px_count_valid": 200,
     "px_count_visib": 200, "visib_fract": 1.0},
    {"bbox_obj": [30, 20, 20, 20], "bbox_visib": [30, 20, 10, 20], "px_count_all": 400, "px_count_valid": 390,
     "px_count_visib": 200, "visib_fract": 0.5}
  ]
}"""

TARGETS = """[
  {"im_id": 3, "inst_count": 1, "obj_id": 1, "scene_id": 2},
  {"im_id": 3, "inst_count": 1, "obj_id": 10, "scene_id": 2}
]"""

DETECTIONS = """[
  {"scene_id": 2, "image_id": 3, "category_id": 1, "score": 0.5, "bbox": [2.0, 3.0, 20.0, 10.0], "time": 0.12},
  {"scene_id": 2, "image_id": 3, "category_id": 10, "score": 0.9, "bbox": [30.5, 20.0, 10.0, 20.0], "time": 0.12,
   "segmentation": {"counts": "0c0", "size": [48, 64]}}
]"""


@pytest.fixture
def fixture_root(tmp_path):
    root = tmp_path / "lmo"
    (root / "models").mkdir(parents=True)
    (root / "models" / "obj_000001.ply").write_text(PLY_CUBE)
    (root / "models" / "models_info.json").write_text(MODELS_INFO)
    sd = root / "test" / "000002"
    for sub in ("rgb", "depth", "mask_visib", "mask"):
        (sd / sub).mkdir(parents=True)
    (sd / "scene_camera.json").write_text(SCENE_CAMERA)
    (sd / "scene_gt.json").write_text(SCENE_GT)
    (sd / "scene_gt_info.json").write_text(SCENE_GT_INFO)
    rgb = np.zeros((48, 64, 3), np.uint8)
    rgb[3:13, 2:22] = (0, 0, 255)                       # BGR on disk: a red object 1
    cv2.imwrite(str(sd / "rgb" / "000003.png"), rgb)
    depth = np.zeros((48, 64), np.uint16)
    depth[3:13, 2:22] = 7500                            # 750.0 mm at depth_scale 0.1
    cv2.imwrite(str(sd / "depth" / "000003.png"), depth)
    m0 = np.zeros((48, 64), np.uint8)
    m0[3:13, 2:22] = 255
    m1 = np.zeros((48, 64), np.uint8)
    m1[20:40, 30:40] = 255
    for k, m in enumerate((m0, m1)):
        cv2.imwrite(str(sd / "mask_visib" / f"000003_{k:06d}.png"), m)
        cv2.imwrite(str(sd / "mask" / f"000003_{k:06d}.png"), m)
    (root / "test_targets_bop19.json").write_text(TARGETS)
    (root / "detections.json").write_text(DETECTIONS)
    return root


class TestHandMadeFixture:
    def test_reads_everything(self, fixture_root):
        ds = BopDataset(fixture_root, "test")
        assert ds.name == "lmo" and ds.scene_ids == [2] and ds.image_ids(2) == [3]
        f = ds.read_frame(2, 3)
        assert f["K"][0, 0] == pytest.approx(572.4114) and f["K"][1, 2] == pytest.approx(242.04899)
        assert tuple(f["rgb"][5, 5]) == (255, 0, 0) and f["rgb"].shape == (48, 64, 3)
        assert f["depth"][5, 5] == pytest.approx(750.0) and f["depth"][0, 0] == 0
        (o1, R1, t1), (o10, R10, t10) = f["gts"]
        assert (o1, o10) == (1, 10) and np.allclose(t1, [10, -20, 800]) and np.allclose(t10, [-5.5, 4.25, 950])
        assert np.allclose(R10, [[0, -1, 0], [1, 0, 0], [0, 0, 1]])
        assert ds.read_mask(2, 3, 1).sum() == 200
        inst = ds.instances(min_visib_fract=0.6)
        assert [i.obj_id for i in inst] == [1] and inst[0].bbox_visib == (2, 3, 20, 10)
        assert len(ds.instances()) == 2

    def test_models_symmetries_targets_detections(self, fixture_root):
        ds = BopDataset(fixture_root, "test")
        assert ds.obj_ids == [1, 10, 11] and ds.diameter(10) == pytest.approx(164.6281)
        assert ds.symmetric_obj_ids == [10, 11]              # models_info and bop_toolkit's lmo list agree
        disc, cont = ds.symmetries(10)
        assert len(disc) == 1 and np.allclose(disc[0][:3, :3], np.diag([-1, -1, 1])) and cont == []
        assert ds.symmetries(11)[1] == [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]
        cube = ds.load_model(1)
        assert len(cube.faces) == 12 and cube.diameter == pytest.approx(173.20508, rel=1e-6)
        assert cube.texture_mode == "vertex" and tuple(cube.vertex_colors[0]) == (255, 0, 0)
        assert ds.test_targets() == [{"im_id": 3, "inst_count": 1, "obj_id": 1, "scene_id": 2},
                                     {"im_id": 3, "inst_count": 1, "obj_id": 10, "scene_id": 2}]
        dets = load_detections(fixture_root / "detections.json")
        (a, b), = dets.values()
        assert list(dets) == [(2, 3)] and (a["obj_id"], b["obj_id"]) == (10, 1)      # sorted by score
        assert a["bbox"] == [30.5, 20.0, 10.0, 20.0] and "segmentation" in a and b["time"] == pytest.approx(0.12)

    def test_detections_round_trip_and_errors(self, fixture_root, tmp_path):
        write_detections(tmp_path / "d.json", [{"scene_id": 1, "image_id": 2, "category_id": 3, "bbox": [1, 2, 3, 4]}])
        assert load_detections(tmp_path / "d.json")[(1, 2)][0]["bbox"] == [1.0, 2.0, 3.0, 4.0]
        (tmp_path / "bad.json").write_text('[{"scene_id": 1, "image_id": 2}]')
        with pytest.raises(ValueError, match="category_id"):
            load_detections(tmp_path / "bad.json")
        (tmp_path / "bad2.json").write_text('{"scene_id": 1}')
        with pytest.raises(ValueError, match="list"):
            load_detections(tmp_path / "bad2.json")

    def test_annotations_id_follows_the_content(self, fixture_root):
        a = BopDataset(fixture_root, "test").annotations_id()
        assert a.startswith("sha256:") and len(a) == 7 + 16 and BopDataset(fixture_root, "test").annotations_id() == a
        p = fixture_root / "test" / "000002" / "scene_gt.json"
        p.write_text(SCENE_GT.replace("950.0", "951.0"))
        b = BopDataset(fixture_root, "test").annotations_id()
        assert b != a
        p.write_text(SCENE_GT)
        assert BopDataset(fixture_root, "test").annotations_id() == a

    def test_reader_errors(self, fixture_root, tmp_path):
        with pytest.raises(FileNotFoundError, match="no split 'val'"):
            BopDataset(fixture_root, "val")
        with pytest.raises(FileNotFoundError, match="no such BOP dataset"):
            BopDataset(tmp_path / "nope")
        ds = BopDataset(fixture_root, "test")
        with pytest.raises(FileNotFoundError, match="no model"):
            ds.model_path(10)
        with pytest.raises(FileNotFoundError, match="mask_visib"):
            ds.read_mask(2, 3, 5)
        with pytest.raises(ValueError, match="obj_id"):
            ds.diameter(99)
        bad = json.loads(SCENE_GT)
        bad["3"][0]["cam_R_m2c"] = [1, 0, 0, 0, 2, 0, 0, 0, 1]
        (fixture_root / "test" / "000002" / "scene_gt.json").write_text(json.dumps(bad))
        with pytest.raises(ValueError, match="not a rotation"):
            BopDataset(fixture_root, "test").gts(2, 3)
