"""Boxes refined to masks (--refine-masks): the simulated refiner, the per-image cache, a run."""

import json

import numpy as np
import pytest

from gaussdet.cli import main
from gaussdet.config import DetectorConfig, RunConfig
from gaussdet.detect.refine import BoxRefiner, make_refiner, refine_scene
from gaussdet.errors import ConfigError
from gaussdet.io.detections import Detections, ImageDetections, read_coco
from gaussdet.io.rle import decode, encode
from gaussdet.io.scene import open_scene
from gaussdet.synth.sources import gt_instance_mask
from gaussdet.vasd.stats import VASDConfig
from tests.helpers import tiny_synth_scene


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("refine")
    sc, gt, ids = tiny_synth_scene(root, seed=3)
    return {"root": root, "scene": sc, "gt": gt, "ids": ids}


def _boxes(inst):
    """The visible instances' boxes in an instance map: {instance: [x0, y0, x1, y1]}."""
    out = {}
    for i in np.unique(inst[inst >= 0]):
        ys, xs = np.nonzero(inst == i)
        if len(xs) >= 50:
            out[int(i)] = np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], float)
    return out


def test_the_simulated_refiner_segments_the_object_its_box_holds(scene):
    s = open_scene(scene["scene"])
    cam = s.cameras[0]
    inst = gt_instance_mask(scene["scene"], cam)
    boxes = _boxes(inst)
    assert len(boxes) >= 2
    ref = make_refiner("simulated", scene_dir=scene["scene"], seed=0)
    ids = list(boxes)
    masks = ref.masks(np.zeros((cam.height, cam.width, 3), np.uint8), np.stack([boxes[i] for i in ids]), cam.name)
    ious = []
    for i, m in zip(ids, masks):
        m = decode(m, cam.height, cam.width)
        truth = inst == i
        ious.append((m & truth).sum() / (m | truth).sum())
    assert np.median(ious) >= 0.6 and max(ious) >= 0.8, ious  # edge noise, an object taken in now and then
    again = ref.masks(np.zeros((cam.height, cam.width, 3), np.uint8), np.stack([boxes[i] for i in ids]), cam.name)
    assert again == masks  # seeded
    # a box on nothing gets a blob inside the box, not an object outside it
    empty = np.argwhere(inst < 0)
    y, x = empty[len(empty) // 2]
    box = np.array([[max(x - 3, 0), max(y - 3, 0), x + 3, y + 3]], float)
    blob = decode(ref.masks(np.zeros((cam.height, cam.width, 3), np.uint8), box, cam.name)[0], cam.height, cam.width)
    ys, xs = np.nonzero(blob)
    if (inst[int(box[0, 1]):int(box[0, 3]), int(box[0, 0]):int(box[0, 2])] < 0).mean() > 0.9:
        assert len(xs) and xs.min() >= box[0, 0] - 1 and xs.max() <= box[0, 2] and ys.max() <= box[0, 3]


class _Counting(BoxRefiner):
    name = "counting"

    def __init__(self):
        super().__init__({"v": 1})
        self.calls = 0

    def masks(self, image, boxes, image_name=""):
        self.calls += 1
        h, w = image.shape[:2]
        out = []
        for b in boxes:
            m = np.zeros((h, w), bool)
            m[int(b[1]):int(b[3]), int(b[0]):int(b[2])] = True
            out.append(encode(m))
        return out


def test_refine_scene_fills_what_lacks_a_mask_and_keeps_its_work(scene, tmp_path):
    s = open_scene(scene["scene"])
    cam = s.cameras[0]
    own = np.zeros((cam.height, cam.width), bool)
    own[:3, :3] = True
    d = ImageDetections(np.array([[1, 1, 10, 8], [5, 5, 20, 20]], np.float32), np.array([0, 0]),
                        np.array([np.nan, np.nan], np.float32), cam.width, cam.height, [encode(own), None])
    det = Detections(["mug"], {cam.name: d})
    ref = _Counting()
    out = refine_scene(s, det, ref, tmp_path / "cache", progress=False)
    got = out.images[cam.name]
    assert (got.mask(0) == own).all()  # a detection's own mask is kept
    assert got.mask(1)[5:20, 5:20].all() and got.mask(1).sum() == 15 * 15 and ref.calls == 1
    refine_scene(s, det, ref, tmp_path / "cache", progress=False)
    assert ref.calls == 1  # reused from the per-image cache
    moved = Detections(["mug"], {cam.name: ImageDetections(d.boxes + 1, d.labels, d.scores, d.width, d.height,
                                                           d.masks)})
    refine_scene(s, moved, ref, tmp_path / "cache", progress=False)
    assert ref.calls == 2  # other boxes: refined again
    (tmp_path / "cache" / ref.key() / f"{cam.name}.json").write_text("{not json")
    refine_scene(s, moved, ref, tmp_path / "cache", progress=False)
    assert ref.calls == 3  # a damaged entry is made again


def test_refine_configuration_is_checked():
    with pytest.raises(ConfigError, match="refine_masks must be one of"):
        DetectorConfig(name="simulated", refine_masks="sam9")
    with pytest.raises(ConfigError, match="--label-maps masks"):
        RunConfig(labels=("mug",), detector=DetectorConfig(name="simulated", refine_masks="simulated"))
    RunConfig(labels=("mug",), detector=DetectorConfig(name="simulated", refine_masks="simulated"),
              vasd=VASDConfig(label_maps="masks"))


def test_a_run_refines_the_sentences_boxes(scene, tmp_path, capsys):
    """`--refine-masks simulated`: the referring detector's boxes become masks in
    OUT/detections/referring_refined.json (COCO segmentation), and the label maps paint
    them (--label-maps masks is implied); with --label-maps boxes it is a one-line error."""
    gt = scene["gt"]
    sentence = gt["referring"][0]["sentence"]
    out = tmp_path / "out"
    args = ["run", str(scene["scene"]), "--out", str(out), "--labels", ";".join(gt["object_categories"]),
            "--referring", sentence, "--groups", str(scene["ids"]), "--detector", "simulated",
            "--output-views", gt["eval_frames"][0]]
    assert main([*args, "--refine-masks", "simulated"]) == 0
    said = capsys.readouterr()
    assert "masks from boxes: SIMULATED" in said.out + said.err  # the instrument says what it is
    raw, refined = read_coco(out / "detections" / "referring.json"), read_coco(out / "detections" /
                                                                             "referring_refined.json")
    n = sum(len(d) for d in raw.images.values())
    assert n > 0 and all(d.masks is None for d in raw.images.values())
    assert sum(m is not None for d in refined.images.values() for m in (d.masks or [])) == n
    run = json.loads((out / "run.json").read_text())
    assert run["detector"]["refine_masks"] == "simulated" and run["vasd"]["label_maps"] == "masks"
    capsys.readouterr()
    assert main([*args, "--out", str(tmp_path / "bad"), "--refine-masks", "simulated", "--label-maps", "boxes"]) == 2
    err = capsys.readouterr().err
    assert "--label-maps masks" in err and err.count("\n") == 1


def test_a_runs_refined_masks_are_kept_until_what_they_are_made_from_changes(scene, tmp_path):
    """OUT/detections/referring_refined.json is reused by the next run, and made again when
    the ground truth the simulated refiner reads changes in place (for a model refiner: the
    images), even though the boxes' file and the sentence are the same."""
    import shutil

    from gaussdet.grouping.build import GroupingConfig
    from gaussdet.pipeline import Pipeline

    sc = tmp_path / "scene"
    shutil.copytree(scene["scene"], sc)
    gt = scene["gt"]
    cfg = RunConfig(labels=tuple(gt["object_categories"]), referring=(gt["referring"][0]["sentence"],),
                    grouping=GroupingConfig(given=str(scene["ids"])),
                    detector=DetectorConfig(name="simulated", refine_masks="simulated"),
                    vasd=VASDConfig(label_maps="masks"), views=(gt["eval_frames"][0],))

    def computed():
        pipe = Pipeline(open_scene(sc), cfg, tmp_path / "out", progress=False, log=lambda *a: None)
        pipe.run(write_outputs=False)
        return set(pipe.store.computed)

    assert "masks from boxes (referring)" in computed()
    assert "masks from boxes (referring)" not in computed()  # the same inputs: reused
    meta = json.loads((sc / "gt" / "scene.json").read_text())
    meta["note"] = "edited in place"  # the same path, other bytes
    (sc / "gt" / "scene.json").write_text(json.dumps(meta))
    assert "masks from boxes (referring)" in computed()
