import json

import numpy as np
import pytest

from gaussdet.errors import GaussDetError
from gaussdet.eval import evaluate_lerf_ovs
from gaussdet.io.detections import read_coco, write_coco
from gaussdet.synth.check import detection_precision_recall, write_gt_predictions
from gaussdet.synth.scene import make_scene
from gaussdet.synth.sources import DetectorNoise, simulated_detections, simulated_masks, simulated_referring
from gaussdet.synth.write import write_scene


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth_src")
    write_scene(make_scene("tiny", seed=2), out, progress=False)
    return out


def test_gt_render_scores_above_095_against_own_labels(scene_dir, tmp_path):
    pred = write_gt_predictions(scene_dir, tmp_path / "pred")
    assert evaluate_lerf_ovs(pred, scene_dir / "gt" / "lerf_ovs")["miou"] > 0.95


def test_simulated_detector_noise_knobs_and_coco_round_trip(scene_dir, tmp_path):
    cats = json.loads((scene_dir / "gt" / "scene.json").read_text())["object_categories"]
    clean = simulated_detections(scene_dir, cats, DetectorNoise(0.0, 0.0, 0.0, 0.0, 0.0), seed=0)
    pr = detection_precision_recall(scene_dir, clean)
    assert pr["precision"] == 1.0 and pr["recall"] == 1.0
    noisy = simulated_detections(scene_dir, cats, seed=0)
    pr = detection_precision_recall(scene_dir, noisy)
    assert 0.5 < pr["precision"] < 1.0 and 0.5 < pr["recall"] < 1.0  # visibly imperfect
    assert noisy.info["simulated"] is True
    write_coco(tmp_path / "d.json", noisy)
    back = read_coco(tmp_path / "d.json")
    assert back.prompts == cats and back.info["simulated"] is True
    for k, d in noisy.images.items():
        np.testing.assert_allclose(back.images[k].boxes, d.boxes, atol=2e-3)
        np.testing.assert_array_equal(back.images[k].labels, d.labels)
    again = simulated_detections(scene_dir, cats, seed=0)
    assert all(np.array_equal(again.images[k].boxes, d.boxes) for k, d in noisy.images.items())


def test_simulated_referring(scene_dir):
    gt = json.loads((scene_dir / "gt" / "scene.json").read_text())
    sents = sorted({e["sentence"] for e in gt["referring"]})
    perfect = simulated_referring(scene_dir, sents, p_correct=1.0, p_distractor=0.0, jitter=0.0)
    assert sum(len(d) for d in perfect.images.values()) > 0
    with pytest.raises(GaussDetError, match="only knows this scene's generated expressions"):
        simulated_referring(scene_dir, ["the purple elephant"])


def test_simulated_masks_layout(scene_dir, tmp_path):
    simulated_masks(scene_dir, tmp_path / "m", progress=False)
    files = sorted((tmp_path / "m").glob("*_s.npy"))
    assert len(files) == 12
    a = np.load(files[0])
    assert a.shape == (4, 96, 128) and a.dtype == np.float32 and a.min() == -1
    ranges = [np.unique(a[i][a[i] >= 0]) for i in range(4)]
    for lo, hi in zip(ranges[:-1], ranges[1:]):  # global ids: layer k follows layer k-1
        assert lo.max() < hi.min()
    assert len(ranges[1]) >= len(ranges[2]) >= len(ranges[3])  # s finer than m finer than l
