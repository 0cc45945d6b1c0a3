import json
import shutil

import numpy as np
import pytest
from PIL import Image

from gaussdet.cli import main
from gaussdet.eval import evaluate_lerf_ovs, load_lerf_labels, query_filename


def test_real_label_files(lerf_labels):
    gt = load_lerf_labels(lerf_labels / "waldo_kitchen")
    assert set(gt) == {"frame_00053", "frame_00066"}
    f53 = gt["frame_00053"]
    assert f53["shape"] == (725, 985)
    assert f53["boxes"]["knife"].shape == (3, 4)  # three knives, one category
    assert f53["masks"]["knife"].sum() == 9503  # their union (fillPoly after int32 truncation)
    raw = json.loads((lerf_labels / "waldo_kitchen" / "frame_00066.json").read_bytes())
    assert {type(o["iscrowd"]) for o in raw["objects"]} == {int, bool}  # mixed iscrowd parsed fine
    assert b"\r\n" in (lerf_labels / "waldo_kitchen" / "frame_00053.json").read_bytes()


def _obj(cat, poly, iscrowd=0):
    xs, ys = [p[0] for p in poly], [p[1] for p in poly]
    return {"category": cat, "segmentation": [[float(x), float(y)] for x, y in poly],
            "bbox": [min(xs), min(ys), max(xs), max(ys)], "area": 0, "group": 0, "layer": 0, "iscrowd": iscrowd,
            "note": ""}


@pytest.fixture
def made_labels(tmp_path):
    """Label files in the LeRF-OVS format (as the real ones: CRLF, one polygon per object,
    a category with several objects, mixed iscrowd 0 / false), made here."""
    d = tmp_path / "made_labels" / "scene"
    d.mkdir(parents=True)
    frames = {
        "frame_00053": [_obj("knife", [(10, 10), (60, 10), (60, 30), (10, 30)]),
                        _obj("knife", [(100, 50), (140, 50), (140, 90)], iscrowd=False),
                        _obj("sake cup", [(200, 100), (260, 100), (260, 160), (200, 160)]),
                        _obj("plate", [(30, 120), (150, 120), (150, 200), (30, 200)])],
        "frame_00066": [_obj("plate", [(40, 40), (120, 40), (120, 100), (40, 100)]),
                        _obj("spoon", [(150, 20), (170, 20), (170, 140), (150, 140)], iscrowd=False)],
    }
    for f, objs in frames.items():
        text = json.dumps({"info": {"name": f"{f}.jpg", "width": 300, "height": 220}, "objects": objs}, indent=1)
        (d / f"{f}.json").write_bytes(text.replace("\n", "\r\n").encode())
    return d


def _save(path, mask):
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray((mask * 255).astype(np.uint8)).save(path)


def test_hand_checked_ious(tmp_path, made_labels):
    labels = made_labels
    gt = load_lerf_labels(labels)
    pred = tmp_path / "pred"
    cats53 = list(gt["frame_00053"]["masks"])
    knife = gt["frame_00053"]["masks"]["knife"]
    _save(pred / "frame_00053" / "knife.png", knife)  # perfect
    other = cats53[1] if cats53[0] == "knife" else cats53[0]
    _save(pred / "frame_00053" / f"{query_filename(other)}.png", np.zeros_like(knife))  # empty
    # half overlap: keep the first half of the GT pixels (in raster order) of a third category
    third = [c for c in cats53 if c not in ("knife", other)][0]
    m = gt["frame_00053"]["masks"][third]
    half = m.copy()
    idx = np.flatnonzero(m)
    half.flat[idx[len(idx) // 2:]] = False
    _save(pred / "frame_00053" / f"{query_filename(third)}.png", half)
    res = evaluate_lerf_ovs(pred, labels)
    by = {(it["frame"], it["query"]): it["iou"] for it in res["items"]}
    assert by[("frame_00053", "knife")] == 1.0
    assert by[("frame_00053", other)] == 0.0
    assert by[("frame_00053", third)] == pytest.approx(len(idx) // 2 / len(idx))
    n = len(res["items"])
    assert res["miou"] == pytest.approx(sum(by.values()) / n)  # every missing pair counts as 0
    assert sum("missing" in p for p in res["problems"]) == n - 3


def test_bad_prediction_files_count_as_documented(tmp_path, made_labels):
    labels = tmp_path / "labels"
    labels.mkdir()
    shutil.copy(made_labels / "frame_00053.json", labels)
    gt = load_lerf_labels(labels)["frame_00053"]["masks"]
    pred = tmp_path / "pred" / "frame_00053"
    pred.mkdir(parents=True)
    cats = list(gt)
    Image.fromarray(np.zeros((10, 10), np.uint8)).save(pred / f"{query_filename(cats[0])}.png")  # wrong size
    (pred / f"{query_filename(cats[1])}.png").write_bytes(b"garbage")  # unreadable
    grey = (gt[cats[2]] * 200).astype(np.uint8)
    grey[0, 0] = 17  # not binary: thresholded at 128
    Image.fromarray(grey).save(pred / f"{query_filename(cats[2])}.png")
    res = evaluate_lerf_ovs(tmp_path / "pred", labels)
    by = {it["query"]: it["iou"] for it in res["items"]}
    assert by[cats[0]] == 0.0 and by[cats[1]] == 0.0 and by[cats[2]] == 1.0
    text = "\n".join(res["problems"])
    assert "size 10x10" in text and "unreadable" in text and "not binary" in text


def test_multi_scene_mean_of_means_and_localization(tmp_path, made_labels):
    labels = tmp_path / "labels"
    for s in ("a", "b"):
        (labels / s).mkdir(parents=True)
        shutil.copy(made_labels / "frame_00066.json", labels / s)
    gt = load_lerf_labels(labels / "a")["frame_00066"]
    cat = list(gt["masks"])[0]
    _save(tmp_path / "pred" / "a" / "frame_00066" / f"{query_filename(cat)}.png", gt["masks"][cat])
    sc = np.zeros(gt["shape"], np.float32)
    x1, y1, x2, y2 = gt["boxes"][cat][0]
    sc[int((y1 + y2) / 2), int((x1 + x2) / 2)] = 1.0
    (tmp_path / "scores" / "a" / "frame_00066").mkdir(parents=True)
    np.save(tmp_path / "scores" / "a" / "frame_00066" / f"{query_filename(cat)}.npy", sc)
    res = evaluate_lerf_ovs(tmp_path / "pred", labels, tmp_path / "scores")
    na = res["scenes"]["a"]["num_pairs"]
    assert res["scenes"]["a"]["miou"] == pytest.approx(1 / na) and res["scenes"]["b"]["miou"] == 0.0
    assert res["miou"] == pytest.approx(0.5 / na)
    assert res["scenes"]["a"]["localization_accuracy"] == pytest.approx(1 / na)


def test_cli_json(tmp_path, made_labels, capsys):
    (tmp_path / "pred").mkdir()
    assert main(["eval", "lerf-ovs", "--pred", str(tmp_path / "pred"), "--labels", str(made_labels), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["miou"] == 0.0 and res["items"]
    assert main(["eval", "lerf-ovs", "--pred", str(tmp_path / "none"), "--labels", str(tmp_path / "nolabels")]) == 2
