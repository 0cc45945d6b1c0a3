import json

import numpy as np
import pytest
from PIL import Image
from plyfile import PlyData, PlyElement

from gaussdet.errors import GaussDetError
from gaussdet.eval import evaluate_ref_lerf, evaluate_scannet, query_filename
from gaussdet.eval.scannet import SCANNET10, SCANNET15, SCANNET19
from gaussdet.io.gaussians import write_ply
from tests.helpers import blob_model


def _mask(path, m):
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray((m * 255).astype(np.uint8)).save(path)


def test_ref_lerf(tmp_path):
    ann = tmp_path / "ann"
    a = np.zeros((20, 30), bool)
    a[2:10, 3:12] = True
    b = np.zeros((20, 30), bool)
    b[12:18, 15:28] = True
    _mask(ann / "gt_mask" / "mug_frame_00001.png", a)
    _mask(ann / "gt_mask" / "bowl_frame_00001.png", b)
    _mask(ann / "gt_mask" / "cup_frame_00001.png", np.zeros((20, 30), bool))  # empty GT: skipped
    (ann / "json").mkdir()
    (ann / "json" / "frame_00001.json").write_text(json.dumps({"object": [
        {"category": "mug", "segmentation": "mug_frame_00001.png", "sentence": ["the red mug", "the mug left of the bowl"]},
        {"category": "bowl", "segmentation": "bowl_frame_00001.png", "sentence": ["the bowl/plate on the right"]},
        {"category": "cup", "segmentation": "cup_frame_00001.png", "sentence": ["the cup"]}]}))
    pred = tmp_path / "pred" / "frame_00001"
    _mask(pred / f"{query_filename('the red mug')}.png", a)  # 1.0
    _mask(pred / f"{query_filename('the mug left of the bowl')}.png", b)  # 0.0
    half = b.copy()
    half[:, :21] = False
    _mask(pred / f"{query_filename('the bowl/plate on the right')}.png", half)
    res = evaluate_ref_lerf(tmp_path / "pred", ann)
    assert res["num_sentences"] == 3
    ious = [it["iou"] for it in res["items"]]
    assert ious[0] == 1.0 and ious[1] == 0.0 and ious[2] == pytest.approx(half.sum() / b.sum())
    assert res["miou"] == pytest.approx(np.mean(ious))
    assert res["miou_refersplat"] == pytest.approx((0.0 + ious[2]) / 2)  # last sentence per object
    assert "/" not in query_filename("the bowl/plate on the right")


def _labels_ply(path, labels):
    arr = np.zeros(len(labels), [("x", "f4"), ("y", "f4"), ("z", "f4"), ("label", "u2")])
    arr["label"] = labels
    PlyData([PlyElement.describe(arr, "vertex")]).write(str(path))


def test_scannet_class_lists():
    assert len(SCANNET19) == 19 and len(SCANNET15) == 15 and len(SCANNET10) == 10
    assert (28, "showercurtain") in SCANNET19 and [n for _, n in SCANNET10][-1] == "toilet"


def test_scannet_with_ignored_points(tmp_path):
    # NYU40 ids: 1 wall, 2 floor, 5 chair, 11 picture (not in the 15 list), 0 unannotated
    gt = np.array([1, 1, 1, 2, 2, 5, 5, 11, 0, 0])
    _labels_ply(tmp_path / "s_vh_clean_2.labels.ply", gt)
    # predictions in 19-list order: wall=1, floor=2, chair=5, picture=11
    pred = np.array([1, 1, 2, 2, 2, 5, 1, 11, 1, 5])
    np.save(tmp_path / "p.npy", pred)
    r = evaluate_scannet(tmp_path / "p.npy", tmp_path / "s_vh_clean_2.labels.ply", "19")
    # wall: inter 2, union {0,1,2,6} = 4 -> 0.5 ; floor: inter 2, union {2,3,4} -> 2/3 ; chair: 1/2 ; picture 1
    assert r["items"]["wall"]["iou"] == pytest.approx(0.5)
    assert r["items"]["floor"]["iou"] == pytest.approx(2 / 3)
    assert r["items"]["chair"]["iou"] == pytest.approx(0.5)
    assert r["items"]["picture"]["iou"] == 1.0
    assert r["miou"] == pytest.approx((0.5 + 2 / 3 + 0.5 + 1) / 4)
    assert r["macc"] == pytest.approx((2 / 3 + 1 + 0.5 + 1) / 4)
    # 15 classes: picture is not a class -> its point is ignored; chair is class 5 in that list
    r15 = evaluate_scannet(tmp_path / "p.npy", tmp_path / "s_vh_clean_2.labels.ply", "15")
    assert "picture" not in r15["items"] and len(r15["items"]) == 3
    # opacity filter: Gaussians with opacity < 0.1 are ignored
    m = blob_model(10)
    m.opacity_logits[:] = 5.0
    m.opacity_logits[2] = -5.0  # the mispredicted wall point
    write_ply(tmp_path / "g.ply", m)
    ro = evaluate_scannet(tmp_path / "p.npy", tmp_path / "s_vh_clean_2.labels.ply", "19", tmp_path / "g.ply")
    assert ro["items"]["wall"]["iou"] == pytest.approx(2 / 3)
    np.save(tmp_path / "short.npy", pred[:5])
    with pytest.raises(GaussDetError, match="5 predictions but the ground truth has 10"):
        evaluate_scannet(tmp_path / "short.npy", tmp_path / "s_vh_clean_2.labels.ply")
